"""Pieces shared by the perception subcommands: model and data options, split selection, the
torch thread count."""

import contextlib
import sys

from twin.cli_common import CliError

SPLITS = ("all", "validation", "train")


def add_model_data_arguments(parser, data_required: bool = True):
    from twin.cli_common import in_path_type

    parser.add_argument("--data", metavar="DIR", action="append", required=data_required,
                        type=in_path_type,
                        help="labelled folder (index.txt + series files); repeat for more")
    parser.add_argument("--model", metavar="DIR", default=None, type=in_path_type,
                        help="model folder (default: the scenario's perception.model_dir, "
                             "else the shipped default model)")
    parser.add_argument("--split", choices=SPLITS, default="all",
                        help="keep only the series the model held out for validation (or "
                             "trained on), matched by content via the model's split.json")


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op thread count `n` inside the block, the caller's back after it (returned
    or raised): a command run in process (`twin.cli.main([...])` from a notebook, the tests)
    left torch on its --threads, one refused before any work included, and every later
    computation of that process on that count. `perception evaluate/export/train`, `bench
    perception` and `bench study` run in one."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def load_model_and_data(args, scenario, deduplicate: bool = True):
    """(classifier, dataset, model_dir) for --model/--data/--split; user errors -> CliError.

    `deduplicate`: identical series kept once (perception.data.load_folders); evaluation
    passes False unless asked, so that every listed file is scored."""
    import json

    from perception import data as D
    from perception.model import (
        ModelError,
        folder_file_bytes,
        load_model,
        resolve_model_dir,
        stamp_mismatch,
    )

    model_arg = args.model if args.model is not None else scenario.perception.model_dir
    model_dir = resolve_model_dir(model_arg)
    try:
        clf = load_model(model_dir)
    except ModelError as e:
        raise CliError(str(e)) from None
    try:
        ds = D.load_folders(args.data, clf.config.length, n=clf.n, deduplicate=deduplicate)
    except D.DataError as e:
        raise CliError(str(e)) from None
    if args.split != "all":
        split_file = model_dir / "split.json"
        try:
            # (a regular file, checked before it is opened: a FIFO blocked for ever)
            raw = folder_file_bytes(split_file)
            if raw is None:
                raise CliError(f"{split_file}: not found (--split needs a model trained by "
                               "`ffc-twin perception train`)")
            split = json.loads(raw.decode("utf-8-sig"))
            wanted = {item["sha1"] for item in split[args.split]}
            why = stamp_mismatch(split, model_dir, "split.json")
        except ModelError as e:  # (no regular file; the weights' fingerprint, for the stamp)
            raise CliError(str(e)) from None
        except UnicodeDecodeError as e:  # a ValueError: before the malformed-JSON case
            raise CliError(f"{split_file}: not UTF-8 text ({e.reason} at byte {e.start})") \
                from None
        except (KeyError, TypeError, ValueError) as e:  # ValueError: JSONDecodeError, or an
            # integer beyond Python's digit limit
            raise CliError(f"{split_file}: malformed ({e})") from None
        if why:
            raise CliError(why)
        keep = [i for i, h in enumerate(ds.hashes) if h in wanted]
        if not keep:
            raise CliError(f"none of the series in {', '.join(args.data)} is in the model's "
                           f"{args.split} split")
        ds = ds.subset(keep)
    elif (seen := training_overlap(model_dir, ds.hashes)):
        print(f"note: {seen} of the {len(ds)} series were in this model's training split "
              f"({model_dir / 'split.json'}); `--split validation` keeps only series it never "
              "trained on", file=sys.stderr)
    elif seen is None:  # (no readable split.json of these weights: nothing says 0)
        print(unknown_overlap_note(training_hashes(model_dir)[1]), file=sys.stderr)
    warn_no_contact(ds, scenario.hardware.min_stroke_peak_counts)
    new = unknown_sessions(clf, ds, model_dir)
    if new:
        anchors = sorted({t["anchor"] for t in clf.transitions if t is not None})
        how = (f"read on the scale of {', '.join(anchors)}" if anchors else
               "not in this model's training split (split.json), read on its one scale")
        card = model_dir / "MODEL_CARD.md"
        try:
            # (a FIFO there is refused unopened, and says nothing here; the card is notes)
            text = (folder_file_bytes(card) or b"").decode("utf-8", errors="replace")
            measured = "leave-one-session-out" in text
        except ModelError:
            measured = False
        print("note: recording session(s) "
              + ", ".join(f"{name or '(no name)'} ({count} series)"
                        for name, count in new.items())
              + f" not trained on: {how}; a new session reads lower than the sessions a "
              "model knows ("
              + ("its model card's leave-one-session-out figure" if measured else
                 "`perception train --cv-sessions` measures by how much")
              + "). The session is the YYMMDD of a `YYMMDD-N.txt` file "
              "name, else the folder's name: recordings of a known session keep its maps only "
              "under their published names", file=sys.stderr)
    return clf, ds, model_dir


def warn_no_contact(ds, min_peak_counts: float) -> None:
    """Warn (a `perception.evaluate.NoContactWarning`, on stderr) of the series of `ds` that saw
    no contact (`perception.evaluate.no_contact_series`): the rig's driver and `simulate`
    refuse such a stroke (a fault, never perceived), and a bank study drops it, but a labelled
    folder is the user's, scored as given: its figures then count rest noise read under the
    folder's labels (as M, mostly), which no deployed stroke is. 0 = off."""
    import warnings

    from perception.evaluate import NoContactWarning, no_contact_series, no_contact_text

    dead = no_contact_series(ds, min_peak_counts)
    if not dead:
        return
    warnings.warn(f"{len(dead)} of the {len(ds)} series saw no contact: "
                  + no_contact_text([ds.files[i] for i, _ in dead], [p for _, p in dead],
                                    min_peak_counts)
                  + ". They are scored all the same, under their labels: a wrong or unplugged "
                  "sensor, or a pad off the FFC, when they were recorded? (`--scenario` sets "
                  "hardware.min_stroke_peak_counts; 0 turns this check off)",
                  NoContactWarning, stacklevel=2)


def training_side(model_dir) -> tuple[set, set] | None:
    """(recording sessions, content hashes) of the model's training side, from its split.json;
    None when it has no readable one. A session named by its folder comes from a path written
    relative to the training's working directory: match the series by hash as well."""
    from perception.data import session_of

    side, _ = _read_training_side(
        model_dir, lambda items: ({session_of(item["file"]) for item in items},
                                  {item["sha1"] for item in items}))
    return side


def unknown_sessions(clf, ds, model_dir=None) -> dict | None:
    """{session: series} of `ds`'s recording sessions the model never trained on: for a
    session-mapped model those it has no map for (read on its anchor's scale); for a model with
    one scale those neither on its split.json's training side nor holding a series trained on
    (None: no readable split.json to tell, or no `model_dir`)."""
    import collections

    sessions = ds.sessions()
    known = clf.known_sessions()
    if not known:
        side = None if model_dir is None else training_side(model_dir)
        if side is None:
            return None
        names, hashes = side
        # (a Dataset built by hand may carry no hashes: its sessions by name only)
        known = names | {s for s, h in zip(sessions, ds.hashes or [None] * len(sessions),
                                           strict=True) if h in hashes}
    return dict(sorted(collections.Counter(s for s in sessions if s not in known).items()))


def _read_training_side(model_dir, take):
    """(`take`(the items of the training side of the split.json in `model_dir`), "") or
    (None, why not): none there, unreadable (no regular file, checked before it is opened: a
    FIFO blocked `perception evaluate` for ever; not UTF-8 text, with or without a BOM, or not
    JSON included; an item `take` finds malformed), or written for other weights (its
    `model_sha256` stamp)."""
    import json
    from pathlib import Path

    from perception.model import ModelError, folder_file_bytes, stamp_mismatch

    split_file = Path(model_dir) / "split.json"
    try:
        raw = folder_file_bytes(split_file)
    except ModelError as e:  # (it names the file and what it is)
        return None, str(e)
    if raw is None:
        return None, f"{split_file}: not found"
    try:
        split = json.loads(raw.decode("utf-8-sig"))
        why = stamp_mismatch(split, model_dir, "split.json")
        if why:
            return None, why  # (another model's split: `--split` refuses it too)
        return take(split["train"]), ""
    except (OSError, KeyError, TypeError, ValueError, ModelError) as e:  # (ValueError: JSON)
        return None, f"{split_file}: unreadable ({getattr(e, 'strerror', None) or e})"


def training_hashes(model_dir) -> tuple[set | None, str]:
    """(content hashes of the series the model in `model_dir` trained on, "") from its
    split.json, or (None, why not) (`_read_training_side`)."""
    return _read_training_side(model_dir, lambda items: {item["sha1"] for item in items})


def training_overlap(model_dir, hashes) -> int | None:
    """How many of the series with content `hashes` (`Dataset.hashes`) the model in
    `model_dir` trained on (its split.json); None when that cannot be told: no readable
    split.json, or one of other weights (`training_hashes`; `--split` names the fault). Not 0:
    an export recording 0 is taken for a p(z|s) of unseen series, and a folder holding the
    model's training series read so was never warned of (`perception.selection`)."""
    trained, _ = training_hashes(model_dir)
    if trained is None:
        return None
    return sum(h in trained for h in hashes)


def unknown_overlap_note(why: str) -> str:
    """The stderr note of an evaluation or export over `--split all` whose overlap with the
    model's training split is unknown (`training_overlap` None; `why`: `training_hashes`')."""
    return (f"note: how many of these series the model trained on is unknown ({why}): a figure "
            "or p(z|s) over them may count training series (`in_training_split` null); a model "
            "folder with its own split.json tells, and `--split validation` keeps only series it "
            "never trained on")
