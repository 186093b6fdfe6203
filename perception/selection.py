"""Which perception model perceives which strokes, and the memory matrix that goes with it.

Path logic shared by the episode diagrams and the study runner; imports no pydrake (the
study's bank tier uses it without building a diagram).
"""

import dataclasses as dc
import warnings
from collections import OrderedDict
from importlib import resources
from pathlib import Path

# Which packaged model perceives which strokes when `perception.model_dir` is "": the simulated
# station's strokes are perceived by the model trained on the twin's own strokes (the study's
# pipeline repeated in the twin: record labelled strokes over offsets, train, export p(z|s));
# recordings and hardware by the model trained on the published real recordings.
DOMAINS = ("twin", "real")


def model_dir_for(scenario, domain: str = "twin") -> str:
    """The model folder for strokes of `domain`: perception.model_dir when set, else the
    packaged model of that domain (the twin model falls back to the real one if absent)."""
    from perception.model import resolve_model_dir

    if domain not in DOMAINS:
        raise ValueError(f"domain must be one of {DOMAINS}, got {domain!r}")
    if scenario.perception.model_dir:
        return str(resolve_model_dir(scenario.perception.model_dir))
    if domain == "twin":
        twin = resources.files("perception") / "twin_model"
        if (twin / "model.safetensors").is_file():
            return str(twin)
    return str(resolve_model_dir(None))


class MatrixFallbackWarning(UserWarning):
    """The memory falls back to the study's counts for a model with no p(z|s) of its own."""


def no_matrix_note(model_dir: str) -> str:
    return (f"model {model_dir} has no perception_matrix.json: the memory uses the study's "
            "published Table 2 counts, which describe the study's network, not this one (export "
            "this model's with `ffc-twin perception export --model DIR --data DIR` or "
            "`--from-cv`, or set memory.counts_file)")


def _file_sha256(path: Path) -> str | None:
    import hashlib

    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def model_matrix(model_dir: str):
    """(path, "") of the model's own exported p(z|s), `perception_matrix.json` in its folder,
    or (None, why not): none there, or one exported from other weights (a folder retrained
    since: its `model_sha256` is not the weights' fingerprint). An export written before
    exports carried the fingerprint is taken as the model's, and so is one that recorded the
    sha256 of the weights file's bytes (the fingerprint before it was taken over the content)."""
    exported = Path(model_dir) / "perception_matrix.json"
    if not exported.is_file():
        return None, no_matrix_note(model_dir)
    other = exported_from_other_weights(exported, model_dir)
    if other:
        return None, (f"{other}: retrained since), so the memory uses the study's published "
                      "Table 2 counts instead; export this model's again (`ffc-twin perception "
                      "export --model DIR ...`)")
    return exported, ""


def _counts_document(counts_file):
    """The JSON value of `counts_file` as the memory reads it
    (`reliability.memory.read_counts_document`: a regular file, checked before it is opened,
    UTF-8 with or without a BOM), None where it cannot be read or is no JSON (a CSV): the
    memory's loader then names what is wrong with it. (Read here on their own, with read_text
    and json.loads, a BOM made a file the memory uses unreadable to the notes, whose warnings
    were then dropped, and a FIFO blocked `simulate` for ever.)"""
    from reliability.filter import FilterError
    from reliability.memory import read_counts_document

    try:
        return read_counts_document(counts_file)
    except (OSError, FilterError):
        return None


def exported_from_other_weights(counts_file, model_dir) -> str:
    """'' when the p(z|s) export `counts_file` describes the weights in `model_dir` (or says
    nothing of its weights: the study's Table 2, a hand-written file), else why not (its
    `model_sha256` against the folder's fingerprint; an export stamped with the weights file's
    byte hash, as before the fingerprint was taken over the content, still belongs)."""
    from perception.model import WEIGHTS_NAME, ModelError, weights_fingerprint

    doc = _counts_document(counts_file)
    if not isinstance(doc, dict):
        return ""  # an unreadable file: the memory's loader names what is wrong with it
    recorded = doc.get("model_sha256")
    if recorded is None:
        return ""
    try:
        current = weights_fingerprint(model_dir)
    except ModelError:
        return ""  # no weights: loading the model says so
    if recorded in (current, _file_sha256(Path(model_dir) / WEIGHTS_NAME)):
        return ""
    return (f"{counts_file} was exported from other weights (model_sha256 "
            f"{str(recorded)[:12]}..., the weights in {model_dir} {current[:12]}...")


class CountsModelMismatchWarning(UserWarning):
    """memory.counts_file (or --counts) is the p(z|s) of other weights than the perception's."""


def counts_mismatch_note(counts_file, model_dir) -> str:
    """A note for a named counts file that describes other weights than the model perceiving
    ('' when it fits or says nothing of its weights): it is used as named, but the memory then
    believes another network's errors."""
    other = exported_from_other_weights(counts_file, model_dir)
    if not other:
        return ""
    return (f"memory.counts_file {other}, which perceive the strokes): the memory believes "
            "another network's errors (export this model's p(z|s) with `ffc-twin perception "
            "export --model DIR ...`, or name its own)")


class CountsTrainingOverlapWarning(UserWarning):
    """The p(z|s) the memory takes counted series its model trained on (`in_training_split` of
    a `perception export`): optimistic, fewer confusions than strokes it never saw give."""


def training_overlap_note(counts_file, *, drawn: bool = False) -> str:
    """A note for a p(z|s) export whose counts include series the exporting model trained on
    (its `in_training_split` > 0: `perception export --data` of a folder holding training
    series, `--split all` or `train`), '' otherwise (`--split validation`, `--from-cv`: 0; an
    export from before the field was written, the study's Table 2, a CSV: nothing recorded).
    An export that could not tell (`in_training_split` null: `--split all` of a model folder
    without a readable split.json of its weights) gets a softer note, that it may be
    optimistic: a count of 0 once stood for "unknown", and a p(z|s) counted on 378 training
    series of 472 was taken in silence.

    `drawn`: the p(z|s) is the one perceptions are drawn from (the matrix tier, `reliability
    analyze --truth-counts`), not only the memory's belief: then the figures it gives are the
    optimistic ones, and the note says so."""
    doc = _counts_document(counts_file)
    if not isinstance(doc, dict):  # (a JSON list, a number: no export either)
        return ""  # an unreadable file: the memory's loader names what is wrong with it
    unknown = "in_training_split" in doc and doc["in_training_split"] is None
    seen = doc.get("in_training_split")
    total = doc.get("n_series")
    of = (f" of its {total}" if isinstance(total, int) and not isinstance(total, bool)
          else "")
    effect = ("the figures computed with the perceptions drawn from it are optimistic too"
              if drawn else "the memory trusts its perceptions more than they deserve")
    how = "export with `ffc-twin perception export --split validation` or `--from-cv`"
    if unknown:
        return (f"{counts_file}: whether the p(z|s) counted series the exporting model trained "
                "on is unknown (`in_training_split` null: the model folder it was exported "
                "from had no readable split.json of its weights); if it did, it is optimistic "
                f"and {effect} ({how}, from a model folder with its split.json)")
    if isinstance(seen, bool) or not isinstance(seen, int) or seen <= 0:
        return ""  # (a value that is no count: the memory's loader refuses it)
    return (f"{counts_file}: the p(z|s) counted {seen}{of} series the exporting model "
            "trained on (`in_training_split`), so it is optimistic: fewer confusions than "
            f"strokes the model never saw give, and {effect} ({how})")


class ReplayTrainingOverlapWarning(UserWarning):
    """The emulator replays recordings the perception model trained on (`hil run
    --emulator-info` of a replay emulator): the episode's perceptions are optimistic, and its
    outcome tests the plumbing, not how well the model reads strokes it never saw."""


def replay_overlap_note(folder, model_dir, n: int) -> str:
    """A note for a replay of `folder` (published format) perceived by the model in
    `model_dir`, where some of its series are ones the model trained on (by content hash,
    against its split.json), or where that cannot be told; '' where none are, or where the
    folder cannot be read now (the emulator read it when it started; its own errors said
    why). The default emulator folder, offset_sweep, is mostly the shipped model's training
    series, and a run against it used to say nothing of it."""
    from perception import data as D
    from perception.cmd_common import training_hashes

    try:
        hashes = {D.series_hash(sf.values) for sf, _ in D.read_labelled_folder(folder, n=n)}
    except (D.DataError, OSError):
        return ""
    trained, why = training_hashes(model_dir)
    test = ("replay a folder of recordings the model never trained on to measure perception; "
            "as it is, the run tests the plumbing")
    if trained is None:
        return (f"the emulator replays {folder}; whether the perception model {model_dir} "
                f"trained on its series is unknown ({why}): if it did, the episode's "
                f"perceptions are optimistic ({test})")
    seen = len(hashes & trained)
    if not seen:
        return ""
    return (f"the emulator replays {folder}: {seen} of its {len(hashes)} series are ones the "
            f"perception model {model_dir} trained on, so the episode's perceptions are "
            f"optimistic ({test})")


def reads_counts(variant) -> bool:
    """Whether the controller variant `variant` (a name of `reliability.memory.POLICIES`, or a
    policy) believes a p(z|s): every policy but the no-memory baseline (`NoMemoryPolicy`:
    u = -z, a stop at the first z = 0, no belief). An unknown name: True (its own error comes
    where the policy is made). Where it is False no memory reads the counts file, and what
    `with_model_matrix` warns of it would concern nothing the run does."""
    from reliability.memory import POLICIES, NoMemoryPolicy

    if isinstance(variant, str):
        cls = POLICIES.get(variant)
        return cls is None or not issubclass(cls, NoMemoryPolicy)
    return not isinstance(variant, NoMemoryPolicy)


def with_model_matrix(scenario, model_dir: str, *, memory: bool = True):
    """The scenario with memory.counts_file set to the model's exported p(z|s) when the
    scenario names none, so the memory believes what this perception actually does. A model
    without an export of its own (`model_matrix`) leaves the study's counts in place, with a
    `MatrixFallbackWarning`. A p(z|s) that counted series the model trained on (named or the
    model's own) is used, with a `CountsTrainingOverlapWarning` (`training_overlap_note`).

    `memory`: whether a memory reads the p(z|s) (`reads_counts` of the variant). False (the
    no-memory baseline, `simulate --no-memory`, `hil run --no-memory`): the same scenario,
    and none of these warnings, which would speak of a belief the run does not have."""
    if scenario.memory.counts_file:
        if not memory:
            return scenario
        note = counts_mismatch_note(scenario.memory.counts_file, model_dir)
        if note:
            warnings.warn(note, CountsModelMismatchWarning, stacklevel=2)
        note = training_overlap_note(scenario.memory.counts_file)
        if note:
            warnings.warn(note, CountsTrainingOverlapWarning, stacklevel=2)
        return scenario
    exported, why = model_matrix(model_dir)
    if exported is None:
        if memory:
            warnings.warn(why, MatrixFallbackWarning, stacklevel=2)
        return scenario
    note = training_overlap_note(exported) if memory else ""
    if note:
        warnings.warn(note, CountsTrainingOverlapWarning, stacklevel=2)
    return dc.replace(scenario, memory=dc.replace(scenario.memory, counts_file=str(exported)))


# model folder -> (its weights' fingerprint, Classifier), loaded once per process (read-only)
# so a study worker loads the weights once, not once per episode. The fingerprint is checked
# at each call: a folder retrained in this process (a notebook) is loaded again, as its p(z|s)
# export is checked against the new weights, and its old network dropped. At most the
# MAX_CACHED_MODEL_FOLDERS folders used last are kept (a study uses one or two): a network
# is ~2 MB, and a session looking at 30 model folders once held 30 of them, and every
# retrained version of each.
MAX_CACHED_MODEL_FOLDERS = 4
_CLASSIFIERS: "OrderedDict[str, tuple]" = OrderedDict()


def scenario_classifier(scenario, domain: str = "twin"):
    """The perception model for strokes of `domain` (see `model_dir_for`), cached per process
    (`MAX_CACHED_MODEL_FOLDERS`) so a study worker loads the weights once, not once per
    episode."""
    from perception.model import ModelError, load_model, weights_fingerprint

    folder = model_dir_for(scenario, domain)
    try:
        fingerprint = weights_fingerprint(folder)
    except ModelError:
        return load_model(folder)  # (no readable weights: loading says what is wrong)
    cached = _CLASSIFIERS.pop(folder, None)
    if cached is None or cached[0] != fingerprint:
        cached = None  # (other weights: the old network is let go before the new one loads)
        cached = (fingerprint, load_model(folder))
    _CLASSIFIERS[folder] = cached  # (the newest last)
    while len(_CLASSIFIERS) > MAX_CACHED_MODEL_FOLDERS:
        _CLASSIFIERS.popitem(last=False)
    return cached[1]


def perception_for(scenario, hardware: bool, *, memory: bool = True):
    """(scenario, classifier) for a controller perceiving the simulated station's strokes
    (`hardware` False: the model trained on the twin's strokes) or real ones (True: the model
    trained on the recordings), with memory.counts_file set to that model's exported p(z|s)
    when the scenario names none. `memory`: whether the controller's policy reads it
    (`reads_counts`; False: nothing warned of it, `with_model_matrix`)."""
    domain = "real" if hardware else "twin"
    classifier = scenario_classifier(scenario, domain)  # (a missing model: its own error first)
    return with_model_matrix(scenario, model_dir_for(scenario, domain), memory=memory), \
        classifier
