"""Saving, loading and running a trained TCN: `load_model(model_dir)` -> `Classifier`.

A model folder holds `model.safetensors` (the state dict, pickle-free) and `config.json`
(`TcnConfig`); training adds its curve, validation confusion, split and model card. An
ensemble of K TCNs (one shared config) stores every member in the same safetensors file, keys
prefixed `member<j>.`, with metadata `members = K`; `Classifier.predict` then averages the
members' softmax probabilities.
`model_dir` None or "" means the model shipped in `perception/default_model/`.
A folder holding `SWAP_MARKER` (a `perception train` swap cut short: parts of two models) is
refused by every loader (`check_whole`), naming where the previous model's files are.
"""

import numbers
import os
import threading
import warnings
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from perception.data import (
    FLOAT32_MAX,
    PLAUSIBLE_COUNTS,
    FileProblem,
    RangeWarning,
    fix_length,
    regular_file_stat,
    repaired_in_memory,
)
from perception.tcn import (
    CONFIG_NAME,
    LastStepEnsemble,
    Tcn,
    TcnConfig,
    Workspace,
    inference_copy,
)

WEIGHTS_NAME = "model.safetensors"
# Per-member session label-transition matrices (`perception.sessions`), when trained with them.
TRANSITIONS_NAME = "session_transitions.json"
# The weights' `session_transitions` metadata for a model trained without maps: a maps file
# later found in its folder (copied from another model) is refused, not read. (Weights saved
# before this was recorded have neither value; their folder's file is read as it is.)
NO_TRANSITIONS = "none"


class ModelError(ValueError):
    """A model folder that cannot be loaded; the message names the folder/file."""


def refuse_nul(path) -> None:
    """ModelError where `path` holds a NUL byte (no file can be named so: os.stat's own
    ValueError, "embedded null byte", named nothing), with the path as repr."""
    text = os.fspath(path)
    if ("\0" if isinstance(text, str) else b"\0") in text:
        raise ModelError(f"{text!r}: a path with a NUL byte names no file")


def folder_file_bytes(path, advice: str = "", what: str = "it") -> bytes | None:
    """The bytes of a file of a model folder (training.json, session_transitions.json,
    split.json, ...), or None where there is none (a dangling symlink too: the readers'
    "absent"). One that is there but no regular file, checked before it is opened (a FIFO
    blocked every command loading the model for ever), or cannot be read is a ModelError
    naming it and what it is (`advice`, where given, after it; `what`: the file, as "cannot
    read <what>" says it)."""
    path = Path(path)
    refuse_nul(path)
    tail = f": {advice}" if advice else ""
    try:  # (NotADirectory: a model "folder" that is a file, which its loader names as such)
        if regular_file_stat(path, missing=(FileNotFoundError, NotADirectoryError)) is None:
            return None
    except FileProblem as e:
        raise ModelError(f"{path}: cannot read {what}: {e.text}{tail}") from None
    try:
        return path.read_bytes()
    except FileNotFoundError:  # (removed since the stat)
        return None
    except OSError as e:
        raise ModelError(f"{path}: cannot read {what}: {e.strerror or e}{tail}") from None


# Written by `perception train`'s swap (perception.train._swap) into the model folder before its
# first rename and removed after its last, naming the hidden folder the previous model's files
# went to: a kill -9 inside the swap left the new model's first files beside none of the rest
# (weights without split.json/training.json), which every loader took for a model, and the
# previous one hidden in that backup for ever.
SWAP_MARKER = ".swap-in-progress"


def interrupted_swap_backup(model_dir) -> Path | None:
    """The backup folder the `SWAP_MARKER` in `model_dir` names (the previous model's files;
    it may be gone, or name none: returned as None then). Only meaningful where the marker
    exists (`interrupted_swap`)."""
    model_dir = Path(model_dir)
    marker = model_dir / SWAP_MARKER
    try:
        # (a regular file, checked before it is opened: a FIFO of that name blocked every
        # loader's `check_whole` for ever; the swap writes a file, so it names no backup)
        if regular_file_stat(marker) is None:
            return None
        lines = marker.read_text(encoding="utf-8", errors="replace").splitlines()
    except (OSError, ValueError):  # (ValueError: FileProblem, or a NUL in the path)
        return None
    names = [line.strip() for line in lines if line.strip() and not line.startswith("#")]
    # (a bare hidden name inside the folder, as the swap writes it; anything else is not ours)
    if not names or "/" in names[-1] or not names[-1].startswith(".training-backup-"):
        return None
    return model_dir / names[-1]


def interrupted_swap(model_dir) -> str | None:
    """The message for a model folder a `perception train` swap was cut short in (its
    `SWAP_MARKER` is there: the folder holds part of one model, part of another), or None."""
    model_dir = resolve_model_dir(model_dir)
    marker = model_dir / SWAP_MARKER
    if not (marker.exists() or marker.is_symlink()):
        return None
    backup = interrupted_swap_backup(model_dir)
    if backup is not None and backup.is_dir():
        where = f"the previous model's files are in {backup}"
        back = f", or move {backup}'s files back and remove {marker}"
    else:
        where = "no backup of a previous model is left"
        back = ""
    return (f"{model_dir}: an interrupted `perception train` swap ({marker} is there: the "
            f"folder may hold parts of two models); {where}; rerun the train with --force"
            f"{back}")


def check_whole(model_dir) -> None:
    """ModelError where `model_dir` holds an interrupted `perception train` swap
    (`interrupted_swap`): what every loader checks before it reads the folder."""
    why = interrupted_swap(model_dir)
    if why:
        raise ModelError(why)


class OutputNotFinite(ValueError):
    """The network's output for some series is not finite; `indices` are those series'
    positions in the batch. `implausible_input`: their inputs lie far beyond any reading (the
    data's fault); else the model itself is broken."""

    def __init__(self, message: str, indices, implausible_input: bool = True):
        super().__init__(message)
        self.indices = [int(i) for i in indices]
        self.implausible_input = bool(implausible_input)


def default_model_dir() -> Path:
    return Path(str(resources.files("perception.default_model")))


def resolve_model_dir(model_dir=None) -> Path:
    """The folder `model_dir` names (None/"": the shipped default model); ModelError for a
    path with a NUL byte (`refuse_nul`: every file in it would raise "embedded null byte")."""
    if model_dir in (None, ""):
        return default_model_dir()
    refuse_nul(model_dir)
    return Path(model_dir)


def weights_fingerprint(model_dir=None) -> str:
    """sha256 of the folder's weights: what ties an export of this model (its p(z|s)) to the
    weights it describes, so a retrained folder's old export is not taken for the new's.

    Taken over the content, not the file's bytes: every tensor (name, dtype, shape, data) in
    name order and the metadata sorted by key (safetensors writes its metadata map in an order
    that differs between processes), so the same weights saved twice give the same fingerprint.
    The metadata holds the config and the session maps' sha256, so both are covered."""
    return safetensors_fingerprint(resolve_model_dir(model_dir) / WEIGHTS_NAME)


def stamp_mismatch(doc, model_dir, name: str) -> str:
    """Why `doc` (a model folder's split.json or training.json, parsed) does not describe the
    folder's weights: its `model_sha256` (written by `perception train`) is another
    `weights_fingerprint`; "" when it matches or has none (written before the stamp)."""
    stamp = doc.get("model_sha256") if isinstance(doc, dict) else None
    if stamp is None:
        return ""
    mine = weights_fingerprint(model_dir)
    if stamp == mine:
        return ""
    return (f"{Path(model_dir) / name}: written for other weights (model_sha256 {str(stamp)[:12]}…, "
            f"this folder's weights {mine[:12]}…): copied from another model folder? Retrain, "
            f"or put back the {name} its training wrote")


def _safetensors_header(raw: bytes) -> tuple[dict, int]:
    """(JSON header, where the data buffer starts) of a safetensors file's bytes: a u64
    little-endian header size, the JSON header, then the buffer. ValueError (JSON's) where the
    header is no JSON."""
    import json

    size = int.from_bytes(raw[:8], "little")
    return json.loads(raw[8:8 + size]), 8 + size


def safetensors_fingerprint(path) -> str:
    """`weights_fingerprint` of one safetensors file."""
    import hashlib
    import json

    path = Path(path)
    raw = folder_file_bytes(path, what="weights")
    if raw is None:
        raise ModelError(f"{path}: cannot read weights: No such file or directory")
    try:
        header, buffer = _safetensors_header(raw)
        data = memoryview(raw)[buffer:]
        h = hashlib.sha256()
        h.update(json.dumps(header.pop("__metadata__", None) or {}, sort_keys=True).encode())
        for name in sorted(header):
            entry = header[name]
            start, end = (int(v) for v in entry["data_offsets"])
            h.update(json.dumps([name, entry["dtype"], entry["shape"]]).encode())
            h.update(data[start:end])
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ModelError(f"{path}: not a safetensors file ({e})") from None
    return h.hexdigest()


def _text_sha256(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode()).hexdigest()


def _config_json(config: dict) -> dict:
    """A config dict as JSON gives it back (tuples as lists), for comparing saved and loaded."""
    import json

    return json.loads(json.dumps(config, sort_keys=True))


def save_tcn(model, model_dir) -> Path:
    """Write one Tcn, or a list of Tcns (an ensemble with one shared TcnConfig)."""
    from safetensors.torch import save

    models = list(model) if isinstance(model, (list, tuple)) else [model]
    if not models:
        raise ValueError("no model to save")
    config = models[0].config.to_dict()
    for j, m in enumerate(models[1:], 1):
        if m.config.to_dict() != config:
            raise ValueError(f"ensemble member {j} has another TcnConfig than member 0 "
                             "(members must share the config and input normalisation)")
    for j, m in enumerate(models):
        bad = [k for k, v in m.state_dict().items() if not torch.isfinite(v).all()]
        if bad:
            who = f" of ensemble member {j}" if len(models) > 1 else ""
            raise ValueError(f"non-finite weights{who} in {bad[:3]}: not a model (nothing saved)")
    import json

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    # The config travels inside the weights file too: config.json edited later (a length, the
    # normalisation, a dilation: none changes a tensor's shape) is caught when loading.
    metadata = {"format": "pt", "config": json.dumps(config, sort_keys=True)}
    if len(models) == 1:
        state = {k: v.detach().contiguous().clone() for k, v in models[0].state_dict().items()}
    else:
        state = {f"member{j}.{k}": v.detach().contiguous().clone()
                 for j, m in enumerate(models) for k, v in m.state_dict().items()}
        metadata["members"] = str(len(models))
    transitions = [getattr(m, "session_transitions", None) for m in models]
    maps_text = None
    if any(t is not None for t in transitions):
        maps_text = json.dumps({"members": transitions}) + "\n"
        # The maps are part of the model (a series of a listed session is read through them):
        # the weights record their hash, so a folder that lost or changed them is refused.
        metadata["session_transitions"] = _text_sha256(maps_text)
    else:
        metadata["session_transitions"] = NO_TRANSITIONS
    weights = model_dir / WEIGHTS_NAME
    # Serialised in memory, written by Python: a full disk is an OSError naming the file
    # (safetensors' own writer raised a SafetensorError that named only its temporary file).
    try:
        weights.write_bytes(save(state, metadata=metadata))
        _canonical_header(weights)
    except OSError as e:
        if e.filename is None:  # (a write's ENOSPC carries no path)
            raise OSError(e.errno, e.strerror or str(e), str(weights)) from e
        raise
    models[0].config.save(model_dir / CONFIG_NAME)
    # A file written over keeps its mode (older saves made it private, 0600); give it the mode
    # the folder's other files get (config.json's, made under the umask: reading the umask
    # would set it process-wide).
    weights.chmod((model_dir / CONFIG_NAME).stat().st_mode & 0o777)
    maps = model_dir / TRANSITIONS_NAME
    if maps_text is not None:
        maps.write_text(maps_text)
    elif maps.exists():  # an overwritten folder must not keep another model's maps
        maps.unlink()
    return model_dir


def _canonical_header(path: Path) -> None:
    """Rewrite a safetensors file's JSON header with its metadata in key order.

    safetensors writes the metadata map in an order that changes between saves (a hash map),
    so the same weights gave different bytes (a `cmp` or `sha256sum` of two same-seed trainings
    disagreed). The tensors' entries and the data buffer are kept as written; their offsets are
    relative to the buffer, so only the header and its size change (padded with spaces to a
    multiple of 8, as safetensors pads it)."""
    import json

    raw = path.read_bytes()
    header, start = _safetensors_header(raw)
    meta = header.pop("__metadata__", None)
    ordered = ({"__metadata__": dict(sorted(meta.items()))} if meta else {}) | header
    text = json.dumps(ordered, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(len(text).to_bytes(8, "little") + text + raw[start:])


def model_config(model_dir=None) -> TcnConfig:
    """The TcnConfig of the model in `model_dir` (what it reads and reports), without loading
    the weights."""
    model_dir = resolve_model_dir(model_dir)
    check_whole(model_dir)
    try:
        return TcnConfig.load(model_dir / CONFIG_NAME)
    except (ValueError, FileNotFoundError) as e:
        raise ModelError(str(e)) from None


def model_length(model_dir=None) -> int:
    """The series length T the model in `model_dir` reads (its TcnConfig)."""
    return model_config(model_dir).length


# The region width δ (mm) the published recordings' labels mean: the study's δ, its connector
# clearance. A model folder whose training.json records no `label_width_mm` (the shipped models,
# trained before `perception train` recorded it: perception/default_model on the recordings,
# perception/twin_model on twin series of the default scenario, δ = 0.5 mm too) is read as
# trained on such labels.
PUBLISHED_WIDTH_MM = 0.5
TRAINING_NAME = "training.json"


def training_report(model_dir, says: str) -> tuple[Path, dict | None]:
    """(path, the JSON object) of `model_dir`'s training.json, None for the object where there
    is none. One that is there but unusable (no regular file, checked before it is opened: a
    FIFO would block for ever; not UTF-8, a BOM allowed; no JSON object) is a ModelError
    naming it, with `says` (what the report says that its reader wants) in the advice: taken
    for "records nothing", it once dropped a warning in silence."""
    import json

    path = resolve_model_dir(model_dir) / TRAINING_NAME
    advice = f"mend it, or put back the one `perception train` wrote; it says {says}"
    raw = folder_file_bytes(path, advice)
    if raw is None:
        return path, None
    try:
        doc = json.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as e:  # (a ValueError: before JSON's)
        raise ModelError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}): {advice}") \
            from None
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}:{e.lineno}: not valid JSON ({e.msg}): {advice}") from None
    except ValueError as e:  # an integer beyond Python's digit limit (4300)
        raise ModelError(f"{path}: not valid JSON ({e}): {advice}") from None
    if not isinstance(doc, dict):
        raise ModelError(f"{path}: a JSON {type(doc).__name__}, not the object `perception "
                         f"train` writes: {advice}")
    return path, doc


def label_width_mm(model_dir=None) -> float:
    """The region width δ (mm) the statuses of the model in `model_dir` mean: its
    training.json's `label_width_mm` (`perception train` records its training folders' width),
    NaN where that is null (folders of different widths: `label_widths_mm` lists them), and
    PUBLISHED_WIDTH_MM where the folder has no training.json or it records no width (written
    before `perception train` recorded it). The file is read as UTF-8 with or without a BOM.
    A training.json that is there but cannot be read (no regular file, checked before it is
    opened: a FIFO would block for ever; not UTF-8; no JSON object), and a recorded value that
    is not a positive number of mm, are a ModelError naming the file: taken as recording no
    width, a model of 0.3 mm labels read as the published 0.5 mm, and the scenario's warning of
    a width mismatch was lost."""
    import math

    path, doc = training_report(model_dir, "the region width the model's labels mean")
    if doc is None:
        return PUBLISHED_WIDTH_MM  # (no report to read: the labels' width is the published)
    if "label_width_mm" not in doc:
        return PUBLISHED_WIDTH_MM
    width = doc["label_width_mm"]
    if width is None:
        return math.nan
    if isinstance(width, bool) or not isinstance(width, numbers.Real) \
            or not math.isfinite(width) or width <= 0:
        raise ModelError(f"{path}: label_width_mm = {width!r}: must be a positive number of mm "
                         "(the region width the model's labels mean) or null")
    return float(width)


def regions_mismatch(model_n: int, regions_n: int, model_dir) -> str | None:
    """The message for a model whose statuses are not the scenario's regions (None: they are):
    the memory would read its -n..n on another scale."""
    if model_n == regions_n:
        return None
    return (f"{model_dir} reports statuses -{model_n}..{model_n} "
            f"({2 * model_n + 1} regions), the scenario's regions.n = {regions_n} "
            f"({2 * regions_n + 1}): train one with this scenario (`ffc-twin perception train "
            f"--scenario ...`) or give the scenario the model's regions")


def model_folder_not_found(model_dir) -> str:
    """The message for a model folder that is not there, saying where a relative path led (a
    scenario's perception.model_dir is read from the working directory, not the file's)."""
    from perception.data import path_note

    return f"{model_dir}: model folder not found{path_note(model_dir)}"


def load_tcn(model_dir=None) -> Tcn:
    """The Tcn of a single-model folder, in eval mode (an ensemble folder: `load_members`)."""
    members = load_members(model_dir)
    if len(members) != 1:
        raise ModelError(f"{resolve_model_dir(model_dir) / WEIGHTS_NAME}: an ensemble of "
                         f"{len(members)} TCNs (use load_members or load_model)")
    return members[0]


def load_members(model_dir=None) -> list[Tcn]:
    """The Tcn(s) of a model folder, in eval mode: one, or every member of an ensemble. Every
    stored tensor's name and shape is compared with those its config.json implies
    (`expected_shapes`) before a Tcn is built: a ModelError naming the file and the tensor."""
    import json

    from safetensors.torch import load

    model_dir = resolve_model_dir(model_dir)
    weights = model_dir / WEIGHTS_NAME
    if not model_dir.is_dir():
        raise ModelError(model_folder_not_found(model_dir))
    check_whole(model_dir)  # (before "weights not found": a swap cut short before they came)
    if not weights.is_file():
        hint = (" (the default model is not trained yet: run `ffc-twin perception train ... "
                "--out perception/default_model`)" if model_dir == default_model_dir() else "")
        raise ModelError(f"{weights}: weights not found{hint}")
    try:
        config = TcnConfig.load(model_dir / CONFIG_NAME)
    except (ValueError, FileNotFoundError) as e:
        raise ModelError(str(e)) from None
    # Read here and parsed from bytes, as save_tcn writes them: safetensors' own file readers
    # refuse a path that is not UTF-8 ("Path ... is not valid UTF-8": a model folder under
    # such a name was saved, then could not be loaded).
    try:
        raw = weights.read_bytes()
    except OSError as e:
        raise ModelError(f"{weights}: cannot read weights: {e.strerror or e}") from None
    try:
        state = load(raw)
        metadata = _safetensors_header(raw)[0].get("__metadata__") or {}
    except Exception as e:  # safetensors raises its own error types
        raise ModelError(f"{weights}: cannot read weights: {e}") from None
    saved_config = metadata.get("config")
    if saved_config is not None:  # weights saved before the config travelled with them: none
        try:
            saved = _config_json(json.loads(saved_config))
        except ValueError:
            raise ModelError(f"{weights}: metadata config is not JSON") from None
        if not isinstance(saved, dict):
            raise ModelError(f"{weights}: metadata config is not a JSON object")
        current = _config_json(config.to_dict())
        changed = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
        if changed:
            detail = "; ".join(f"{k}: {current.get(k)!r} (saved {saved.get(k)!r})"
                               for k in changed[:4])
            raise ModelError(f"{model_dir / CONFIG_NAME}: does not match the config these weights "
                             f"were trained with ({detail}); restore config.json or retrain")
    k = metadata.get("members")
    if k is None:
        states = [state]
    else:
        try:
            k = int(k)
            if k < 2:
                raise ValueError
        except ValueError:
            raise ModelError(f"{weights}: metadata members = {metadata['members']!r} is not an "
                             "integer >= 2") from None
        states = [{} for _ in range(k)]
        for key, v in state.items():
            head, _, rest = key.partition(".")
            j = head[len("member"):]
            if not head.startswith("member") or not j.isdigit() or int(j) >= k or not rest:
                raise ModelError(f"{weights}: tensor {key!r} is not member0..member{k - 1}.*")
            states[int(j)][rest] = v
    expected = expected_shapes(config)
    members = []
    for j, st in enumerate(states):
        prefix = "" if k is None else f"member{j}."
        # Before the Tcn is built: a config.json whose shapes the weights do not have (channels
        # [16, 400000, 64] written beside them) allocated its GBs first, then failed.
        mismatch = _shape_mismatch(st, expected)
        if mismatch:
            key, why = mismatch
            raise ModelError(f"{weights}: tensor {prefix}{key!r} {why} "
                             f"{model_dir / CONFIG_NAME} (channels {config.channels}, "
                             f"kernel_size {config.kernel_size}, in_channels "
                             f"{config.in_channels}, n_classes {config.n_classes}) implies: "
                             "weights and config of two models?")
        bad = [key for key, v in st.items() if not torch.isfinite(v).all()]
        if bad:
            who = "" if k is None else f" (member {j})"
            raise ModelError(f"{weights}: non-finite weights{who} in {bad[:3]}: not a usable "
                             "model (retrain it)")
        model = Tcn(config)
        try:
            model.load_state_dict(st)
        except RuntimeError as e:
            who = "" if k is None else f" (member {j})"
            raise ModelError(f"{weights}: weights{who} do not match "
                             f"{model_dir / CONFIG_NAME}: {e}") from None
        model.eval()
        members.append(model)
    _attach_transitions(model_dir, members, metadata.get("session_transitions"))
    return members


def expected_shapes(config: TcnConfig) -> dict[str, tuple[int, ...]]:
    """{name: shape} of the state dict of `Tcn(config)`, computed without allocating it (the
    module built on torch's "meta" device holds shapes, no data)."""
    with torch.device("meta"):
        model = Tcn(config)
    return {name: tuple(t.shape) for name, t in model.state_dict().items()}


def _shape_mismatch(state: dict, expected: dict) -> tuple[str, str] | None:
    """(tensor name, what is wrong with it against) for the first tensor (in the module's
    order) that `state` has in another shape than `expected` (`expected_shapes`) or lacks,
    else the first `state` has that `expected` lacks; None where every name and shape agree."""
    for name, shape in expected.items():
        if name not in state:
            return name, "is missing, but is part of the Tcn that"
        if tuple(state[name].shape) != shape:
            return name, f"has shape {list(state[name].shape)}, not the {list(shape)} that"
    for name in state:
        if name not in expected:
            return name, "is not in the Tcn that"
    return None


def _attach_transitions(model_dir: Path, members, recorded: str | None) -> None:
    """Give each member its session transitions from `session_transitions.json`, if any.
    `recorded`: the maps' sha256 the weights were saved with (NO_TRANSITIONS: saved without
    maps; None: saved before the weights recorded either)."""
    import json

    from perception.sessions import check_transitions

    path = model_dir / TRANSITIONS_NAME
    if recorded == NO_TRANSITIONS:
        # A stray file, if read, would move every series of its sessions to other labels.
        if path.exists() or path.is_symlink():
            raise ModelError(f"{path}: this model was trained without session maps (its weights "
                             f"{model_dir / WEIGHTS_NAME} record none): remove "
                             f"{TRANSITIONS_NAME} (copied from another model?) or retrain")
        return
    # (a regular file, checked before it is opened: a FIFO of that name blocked every loader)
    raw = folder_file_bytes(path, "restore the maps the model was saved with, or retrain")
    if raw is None:
        if recorded is not None:
            raise ModelError(f"{path}: missing, but the weights in {model_dir / WEIGHTS_NAME} "
                             "were trained with these session maps (without them every series "
                             "would read on the anchor's scale): restore it or retrain")
        return
    try:
        # (as read_text read it, which save_tcn's write_text wrote: UTF-8, newlines universal)
        text = raw.decode("utf-8").replace("\r\n", "\n").replace("\r", "\n")
    except UnicodeDecodeError as e:
        raise ModelError(f"{path}: cannot read: {e}") from None
    if recorded is not None and _text_sha256(text) != recorded:
        raise ModelError(f"{path}: not the session maps the weights in {model_dir / WEIGHTS_NAME} "
                         "were saved with (edited or copied from another model): restore it "
                         "or retrain")
    try:
        docs = json.loads(text)["members"]
        if not isinstance(docs, list) or len(docs) != len(members):
            raise ValueError(f"expected a list of {len(members)} member entries")
        for j, (m, doc) in enumerate(zip(members, docs, strict=True)):
            if doc is not None:
                m.session_transitions = check_transitions(doc, m.config.n_classes,
                                                          f"member {j}")
    except (KeyError, TypeError, ValueError) as e:  # JSONDecodeError is a ValueError
        raise ModelError(f"{path}: {e}") from None


def predict_loaded(classifier, series, sessions):
    """`classifier.predict(series, sessions=...)` for series the loader read: it warned of
    their repairs and ranges already, naming the files, so a Classifier's own warnings stay
    off (they named batch indices a second time); a stand-in's predict is called as it is."""
    if isinstance(classifier, Classifier):
        return classifier.predict(series, sessions=sessions, warn=False)
    return classifier.predict(series, sessions=sessions)


def _warn_implausible(peak: float, what: str):
    if peak > PLAUSIBLE_COUNTS:
        warnings.warn(f"{what}: samples up to {peak:.3g} counts, far beyond any sensor reading "
                      f"(the recordings peak at 607; over {PLAUSIBLE_COUNTS:g} is not one): "
                      "a unit mix-up? Its class means nothing", RangeWarning, stacklevel=4)


class Classifier:
    """Batched inference of a trained TCN, or an ensemble of TCNs, on tactile series.

    `model`: a Tcn or a list of Tcns sharing one TcnConfig (an ensemble: the probabilities are
    the mean of the members' softmax probabilities, computed in one stacked pass).
    `predict(series_batch)` takes a (T, 3) or (N, T, 3) array, or a list of (L_i, 3) arrays of
    lengths from T/2 to 2T; NaN samples are repaired (a `RepairWarning`) and lengths fixed with
    the loader's policy (`perception.data`): a series under half the model's T samples or over
    twice them, or with more than 10 % NaN/inf samples in all or in its first T, is a
    ValueError naming its index, counts beyond any sensor reading anywhere in it a
    `RangeWarning`. It returns (z, probs): z (N,) int64 statuses in -n..n and probs (N, 7)
    float32 class probabilities (columns = statuses -n..n). Runs under torch.inference_mode
    (no_grad without autograd bookkeeping) on the current `torch.get_num_threads()` threads
    (it never changes that setting). Safe to call from several threads at once: each thread
    keeps its own fast-path workspace (for the shipped 5-TCN ensemble in chunks of 64: 8.0 MB,
    up to ~16 MB with a remainder's set, held while the Classifier lives; a deep copy starts
    without).
    """

    # Series per fast-path call: chunks of 32-128 keep the per-layer activations in cache (on
    # one core a 3-member ensemble ran ~2x faster per series than in chunks of 1024; with the
    # workspace 32, 64 and 128 were within the machine's noise, 64 a little ahead).
    def __init__(self, model, model_dir=None, batch_size: int = 64):
        members = list(model) if isinstance(model, (list, tuple)) else [model]
        if not members:
            raise ValueError("Classifier needs at least one Tcn")
        if isinstance(batch_size, bool) or not isinstance(batch_size, numbers.Integral) \
                or batch_size < 1:
            raise ValueError(f"batch_size = {batch_size!r}: must be an integer >= 1")
        self.models = [inference_copy(m) for m in members]
        # Session label maps per member (None: trained without; `perception.sessions`).
        self.transitions = [getattr(m, "session_transitions", None) for m in members]
        self.model = self.models[0]
        # One member is an ensemble of one (its planned path and workspace too).
        self.fast = LastStepEnsemble(members)
        # The fast path's intermediates, reused per thread (`perception.tcn.Workspace`).
        self._workspaces = threading.local()
        self.config = members[0].config
        self.model_dir = None if model_dir is None else str(model_dir)
        self.batch_size = int(batch_size)
        # The region width δ (mm) its statuses mean (`label_width_mm`: `load_model` reads its
        # folder's; one built in memory is taken as trained on the published δ).
        self.label_width_mm = PUBLISHED_WIDTH_MM

    @property
    def members(self) -> int:
        return len(self.models)

    @property
    def n(self) -> int:
        return self.config.n

    @property
    def statuses(self) -> np.ndarray:
        return np.arange(-self.n, self.n + 1)

    def prepare(self, series_batch, *, warn: bool = True) -> np.ndarray:
        """(N, T, 3) float32 array at the model's length from any accepted input. `warn`:
        False for series the loader read (`perception.data`: it warned of their repairs and
        ranges already, naming their files)."""
        length = self.config.length
        c = self.config.in_channels
        if isinstance(series_batch, np.ndarray) or torch.is_tensor(series_batch):
            arr = _as_float64(series_batch)
            if arr.ndim == 2:
                arr = arr[None]
            if arr.ndim != 3 or arr.shape[2] != c:
                raise ValueError(f"series batch must be (T, {c}) or (N, T, {c}), got {arr.shape}")
        else:
            items = [_as_float64(s) for s in series_batch]
            same = bool(items) and all(s.shape == items[0].shape for s in items)
            arr = np.stack(items) if same and items[0].ndim == 2 else None
        # The common case (between T and the ceiling, every value a float32 number) needs no
        # repair: one cut and cast for the batch (a list of 1024 raw 70-sample series: 8.7 ->
        # 1.6 ms here). A longer batch takes the slow path, which refuses it by index.
        if arr is not None and arr.shape[2] == c and length <= arr.shape[1] <= 2 * length:
            # Over the whole series (a NaN anywhere propagates: the slow path counts them), as
            # the loader's limit holds for all of it too; so is the range check, as the
            # loader's and `classify_stroke`'s (a sample beyond the window the model reads is
            # the same stream's fault).
            magnitude = np.abs(arr)
            if float(magnitude.max(initial=0.0)) <= FLOAT32_MAX:
                window = arr[:, :length]
                peaks = magnitude.max(axis=(1, 2), initial=0.0)
                if warn and (peak := float(peaks.max(initial=0.0))) > PLAUSIBLE_COUNTS:
                    which = np.flatnonzero(peaks > PLAUSIBLE_COUNTS)
                    _warn_implausible(peak, f"series {', '.join(map(str, which[:10]))}"
                                            + (" ..." if which.size > 10 else ""))
                return window.astype(np.float32)
        if arr is not None:
            items = list(arr)
        out = np.empty((len(items), length, c), dtype=np.float32)
        # (the loader's floor: a shorter series would be mostly padding, read with confidence
        # as whatever its last sample resembles; and its ceiling: the model would read under
        # half of a longer one, at a faster sample rate the samples before contact)
        shortest, longest = max(1, length // 2), 2 * length
        for i, s in enumerate(items):
            if s.ndim != 2 or s.shape[1] != c or s.shape[0] < shortest:
                raise ValueError(f"series {i}: shape {s.shape}, expected (L, {c}) with L >= "
                                 f"{shortest} (half the model's {length} samples)")
            repaired = repaired_in_memory(s, f"series {i}", warn=warn, window=length)
            # (after the NaN limits: a series failing both is named for its bad samples)
            if s.shape[0] > longest:
                raise ValueError(f"series {i}: {s.shape[0]} samples, at most {longest} accepted "
                                 f"(twice the model's {length} samples: it reads only the first "
                                 f"{length}, under half of this series; recorded at a higher "
                                 "sample rate?)")
            if warn:
                # (over the whole series, as the fast path's)
                _warn_implausible(float(np.abs(repaired).max(initial=0.0)), f"series {i}")
            out[i], _ = fix_length(repaired, length)
        return out

    def member_logits(self, series_batch, *, warn: bool = True) -> np.ndarray:
        """(K, N, n_classes) logits of each member (K = 1 for a single TCN)."""
        x = self.prepare(series_batch, warn=warn)
        chunks = []
        # inference_mode: no_grad without autograd bookkeeping (the outputs go straight to numpy)
        with torch.inference_mode():
            for start in range(0, x.shape[0], self.batch_size):
                chunk = torch.from_numpy(x[start:start + self.batch_size])
                chunks.append(self.fast(chunk, self._workspace()))
        if not chunks:
            return np.zeros((self.members, 0, self.config.n_classes), dtype=np.float32)
        return torch.cat(chunks, dim=1).numpy()

    def __getstate__(self):
        state = self.__dict__.copy()
        del state["_workspaces"]  # (a threading.local cannot be copied; caches only)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._workspaces = threading.local()

    def _workspace(self) -> Workspace:
        ws = getattr(self._workspaces, "ws", None)
        if ws is None:
            ws = self._workspaces.ws = Workspace()
        return ws

    def logits(self, series_batch) -> np.ndarray:
        """(N, n_classes): a single TCN's logits; for an ensemble the log of the averaged
        probabilities (so that softmax(logits) is what `predict` returns)."""
        member = self.member_logits(series_batch)
        if self.members == 1:
            return member[0]
        return np.log(np.maximum(_softmax(member).mean(axis=0), 1e-30)).astype(np.float32)

    def known_sessions(self) -> set:
        """Recording sessions this model reads in their own labels: every member's anchor and
        mapped sessions (empty for a model trained without session transitions)."""
        out = set()
        for t in self.transitions:
            if t is not None:
                out.update(t["transitions"])
                if t.get("anchor"):
                    out.add(t["anchor"])
        return out

    def check_session(self, session: str, where: str = "session") -> str:
        """`session` ("" = the anchor's scale) if this model can read it, else ValueError naming
        `where` and the sessions it knows. A model without session maps has one scale and
        accepts only "" (a named session would silently read on that scale)."""
        if session and session not in self.known_sessions():
            known = ", ".join(sorted(self.known_sessions())) or "none (no session maps)"
            raise ModelError(f"{where} = {session!r}: model {self.model_dir or '(in memory)'} "
                             f"has no label map for that recording session (known: {known}; "
                             "retrain with that session's labelled strokes as one more --data)")
        return session

    def predict(self, series_batch, sessions=None, *, warn: bool = True):
        """`sessions` (one recording session name per series, optional): a model trained with
        session transitions reports each series in its own session's labels; without, or for a
        session it never trained on, on its anchor session's scale. `warn`: False for series
        the loader read (it warned already, naming the files; see `prepare`)."""
        from perception.sessions import apply

        member = _softmax(self.member_logits(series_batch, warn=warn))
        if sessions is not None:
            if len(sessions) != member.shape[1]:
                raise ValueError(f"{len(sessions)} sessions for {member.shape[1]} series")
            member = np.stack([apply(p, t, sessions)
                               for p, t in zip(member, self.transitions, strict=True)])
        probs = member.mean(axis=0).astype(np.float32)
        bad = np.flatnonzero(~np.isfinite(probs).all(axis=1))
        if bad.size:
            # argmax would read NaN as class 0 (status -n): refuse instead.
            peak = float(np.abs(self.prepare(series_batch, warn=False)[bad]).max())
            why = ("far beyond any sensor reading" if peak > PLAUSIBLE_COUNTS else
                   "ordinary readings: the model itself is broken (a diverged training), "
                   f"retrain {self.model_dir or 'it'}")
            raise OutputNotFinite(f"series {', '.join(str(int(i)) for i in bad[:10])}: the "
                                  f"network's output is not finite (inputs up to {peak:.3g} "
                                  f"counts, {why})", bad, peak > PLAUSIBLE_COUNTS)
        z = probs.argmax(axis=1).astype(np.int64) - self.n
        return z, probs


def _as_float64(series) -> np.ndarray:
    """A float64 array of `series`; a torch tensor of any dtype and device, also one that
    requires grad (numpy has no bfloat16 and refuses a tensor in an autograd graph)."""
    if torch.is_tensor(series):
        series = series.detach().cpu().to(torch.float64).numpy()
    return np.asarray(series, dtype=np.float64)


def _softmax(logits: np.ndarray) -> np.ndarray:
    """Softmax over the last axis."""
    with np.errstate(over="ignore", invalid="ignore"):  # non-finite logits: predict refuses
        e = np.exp(logits - logits.max(axis=-1, keepdims=True))
        return e / e.sum(axis=-1, keepdims=True)


def load_model(model_dir=None) -> Classifier:
    """A Classifier for a model folder (None/"" = the shipped default model, single or
    ensemble)."""
    path = resolve_model_dir(model_dir)
    members = load_members(path)
    classifier = Classifier(members if len(members) > 1 else members[0], model_dir=path)
    classifier.label_width_mm = label_width_mm(path)
    return classifier
