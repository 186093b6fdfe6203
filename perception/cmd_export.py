"""`ffc-twin perception export`: the perception probability matrix p(z|s) for the memory module,
from a model's predictions on a labelled folder (the study built its Table 2 this way), or with
`--from-cv` from the pooled out-of-fold confusion of the cross-validation its training command
ran (every labelled series perceived by ensembles that never trained on it: the largest unseen
evaluation the data allows); `--from-cv sessions` from its leave-one-session-out CV (every series
perceived by ensembles that never saw its recording session: p(z|s) for a new session);
`--from-cv blocks` from its blocked CV (`--cv-blocks`: strokes away from the trained ones). A CV
that left out the model's --synthetic training series (training.json's `synthetic_excluded`;
for one written before that field, n_train + n_validation - the CV's n, or "count not recorded")
is of the recipe without them, and the matrix's `source` says so.

The matrix records `in_training_split`: how many of the series it counts the model trained on
(its split.json, as `perception evaluate --json` counts them; 0 for `--split validation`, and
0 for `--from-cv`, whose every count is an out-of-fold prediction by models that never trained
on that series; null where it cannot be told: `--split all` of a model folder without a
readable split.json of its weights, said by a note on stderr). A p(z|s) with
`in_training_split` > 0 is optimistic (fewer confusions than unseen strokes give): where a
command's memory takes it, a `perception.selection.CountsTrainingOverlapWarning` says so (and,
more softly, where it is null: `training_overlap_note`)."""

from pathlib import Path

from twin.cli_common import (
    add_json_argument,
    add_scenario_arguments,
    float_between,
    out_file_type,
)


def add_arguments(parser):
    from perception.cmd_common import add_model_data_arguments

    add_model_data_arguments(parser, data_required=False)
    parser.add_argument("--from-cv", nargs="?", const="folds",
                        choices=("folds", "sessions", "blocks"), default=None,
                        metavar="folds|sessions|blocks",
                        help="use the model's cross-validation confusion instead of evaluating "
                             "on --data: `folds` (the default) the stratified CV (training.json "
                             "`cv`, ensemble, out-of-fold), `sessions` the leave-one-session-out "
                             "CV (`cv_sessions`: what a new recording session would see), "
                             "`blocks` the blocked CV (`cv_blocks`: strokes away from the "
                             "trained ones)")
    parser.add_argument("--out", metavar="FILE", required=True, type=out_file_type,
                        help="p(z|s) JSON file to write (an existing one only with --force; "
                             "never a file the export reads: the model folder's own files, "
                             "--scenario, the --data index and series)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite --out if it exists")
    from reliability.memory import MAX_COUNT

    # Bounded as the memory's reader bounds it (its counts): 1e308 overflowed the row sums
    # into an all-zero p(z|s) that the memory then refused.
    parser.add_argument("--smoothing", type=float_between(0.0, MAX_COUNT), default=0.0,
                        help="pseudo-counts added to every cell before normalising, 0 to "
                             f"{MAX_COUNT:.0e} (default 0)")
    add_scenario_arguments(parser)
    add_json_argument(parser)


def run(args) -> int:
    from perception.cmd_common import torch_threads

    with torch_threads(1):  # (the caller's count back after it)
        return _export(args)


def _export(args) -> int:
    from perception.cmd_common import load_model_and_data, training_overlap
    from perception.evaluate import evaluate, format_report
    from perception.export import MatrixError, perception_matrix, write_matrix
    from perception.model import weights_fingerprint
    from twin.cli_common import CliError, emit_json, existing_output_file, load_scenario_from_args

    scenario = load_scenario_from_args(args)
    # Even with --force: an export over the model's own weights or training record destroyed
    # the model it describes.
    _refuse_out_onto_inputs(args, _inputs(args, scenario))
    if existing_output_file(args.out) and not args.force:  # (a device or stdout is written)
        # before the evaluation: a p(z|s) someone wrote or exported is not replaced unasked
        raise CliError(f"--out {args.out} exists; pass --force to overwrite it")
    if args.from_cv:
        return _run_from_cv(args, scenario)
    if not args.data:
        raise CliError("--data DIR is required (or --from-cv)")
    clf, ds, model_dir = load_model_and_data(args, scenario)
    _refuse_out_onto_inputs(args, [("the --data series file", f) for f in ds.files])
    result = evaluate(clf, ds)
    print(format_report(result, title=f"model {model_dir} on {', '.join(args.data)} "
                                      f"(split: {args.split})"))
    model_name = _model_name(model_dir)
    # Recorded in the matrix (not only the note on stderr): a memory that later takes this
    # p(z|s) can tell it counted series the model trained on (perception.selection warns).
    seen = training_overlap(model_dir, ds.hashes)
    try:
        doc = perception_matrix(result["confusion"], model=model_name,
                                smoothing=args.smoothing, accuracy=result["accuracy"],
                                data=[str(d) for d in args.data], split=args.split,
                                in_training_split=seen,
                                model_sha256=weights_fingerprint(model_dir))
    except MatrixError as e:
        raise CliError(str(e)) from None
    path = write_matrix(doc, args.out)
    # (None: no split.json of these weights to tell, recorded as null, never as 0: the note on
    # stderr came with the data, `load_model_and_data`)
    print(f"wrote p(z|s) from {doc['n_series']} series to {path}"
          + (f" ({seen} of them in the model's training split: `in_training_split`)"
             if seen else
             " (how many of them the model trained on is unknown: `in_training_split` null)"
             if seen is None else ""))
    if args.json:
        emit_json({"out": str(path), "n_series": doc["n_series"],
                   "accuracy": result["accuracy"], "in_training_split": seen,
                   "probabilities": doc["probabilities"]})
    return 0


def _run_from_cv(args, scenario) -> int:
    import json

    import numpy as np

    from perception.export import MatrixError, perception_matrix, write_matrix
    from perception.model import (
        ModelError,
        resolve_model_dir,
        stamp_mismatch,
        weights_fingerprint,
    )
    from twin.cli_common import CliError, emit_json

    if args.data:
        raise CliError("--from-cv takes no --data (the confusion comes from the model's CV)")
    if args.split != "all":
        raise CliError(f"--from-cv takes no --split {args.split} (the confusion covers every "
                       "series the cross-validation held out)")
    model_dir = resolve_model_dir(args.model if args.model is not None
                                  else scenario.perception.model_dir)
    info = model_dir / "training.json"
    sessions = args.from_cv == "sessions"
    field, flag = {"folds": ("cv", "--cv FOLDS"), "sessions": ("cv_sessions", "--cv-sessions"),
                   "blocks": ("cv_blocks", "--cv FOLDS --cv-blocks")}[args.from_cv]
    missing = CliError(f"{info}: no cross-validation confusion in `{field}` (train with "
                       f"{flag})")
    try:
        whole = json.loads(info.read_text())
        cv = whole[field]
        if not isinstance(cv, dict):
            raise missing
        key = "ensemble_confusion" if cv.get("members", 1) > 1 else "single_confusion"
        confusion = cv[key]
        repeats = cv.get("repeats", 1)
        if repeats != 1:
            # The pooled counts hold every series once per repeat: the p(z|s) counts (and the
            # evidence memory.alpha's pseudo-counts are weighed against) must hold it once.
            key = "ensemble_confusion_by_repeat"
            if key not in cv:
                raise CliError(f"{info}: `{field}` pools {repeats} CV repeats (each series "
                               f"counted {repeats} times) and was written before the per-repeat "
                               "confusions were recorded: retrain to export it")
            confusion = cv[key][0]
    except FileNotFoundError:
        raise CliError(f"{info}: not found (--from-cv needs a model trained with {flag})") from None
    except (KeyError, IndexError, TypeError, json.JSONDecodeError):
        raise missing from None
    except (OSError, UnicodeDecodeError) as e:
        raise CliError(f"{info}: cannot read: {getattr(e, 'strerror', None) or e}") from None
    try:
        counts = np.asarray(confusion, dtype=float)
        if counts.ndim != 2 or not counts.sum() > 0:
            raise ValueError
    except (TypeError, ValueError):
        raise CliError(f"{info}: `{field}.{key}` is not a matrix of counts") from None
    # The accuracy of this matrix itself, pooled over series (each counts once); the mean over
    # folds (or sessions, which differ in size) is in the source line.
    accuracy = float(np.trace(counts) / counts.sum())
    fold_mean = cv.get("ensemble_mean", cv.get("single_mean"))
    mean_text = ("" if isinstance(fold_mean, bool) or not isinstance(fold_mean, (int, float)) else
                 f"; mean over the {'sessions' if sessions else 'folds'} {float(fold_mean):.4f}")
    kind = "ensemble" if cv.get("members", 1) > 1 else "single"
    # The CV ran on the --data series only: a model that also trained on --synthetic series is
    # of a recipe the CV models lacked them in.
    excluded = cv.get("synthetic_excluded")
    if excluded is None:  # (a training.json from before the field was recorded)
        excluded = _synthetic_left_out(whole, cv)
    recipe = "the training recipe"
    if excluded is None:
        recipe = ("the training recipe without its --synthetic series (count not recorded; "
                  "the model itself also trained on them)")
    elif isinstance(excluded, int) and not isinstance(excluded, bool) and excluded > 0:
        recipe = (f"the training recipe without its {excluded} synthetic series (the model "
                  "itself also trained on them)")
    if sessions:
        source = (f"leave-one-session-out cross-validation ({cv.get('folds')} sessions), "
                  f"out-of-session {kind} predictions of {recipe}{mean_text}")
    elif args.from_cv == "blocks":
        source = (f"{cv.get('folds')}-fold blocked cross-validation (runs of one session and "
                  f"label cut into consecutive parts), out-of-fold {kind} predictions of "
                  f"{recipe}{mean_text}")
    else:
        source = (f"{cv.get('folds')}-fold cross-validation, out-of-fold "
                  f"{kind} predictions of {recipe}{mean_text}")
    if repeats != 1:
        source += f"; the first of its {repeats} repeats (each series once)"
    try:
        # The CV is the training run's that saved these weights (training rewrites both, and
        # stamps training.json with their fingerprint: one copied in is refused).
        fingerprint = weights_fingerprint(model_dir)
        why = stamp_mismatch(whole, model_dir, "training.json")
    except ModelError as e:
        raise CliError(str(e)) from None
    if why:
        raise CliError(why)
    try:
        # (every count an out-of-fold prediction: by models that never trained on its series)
        doc = perception_matrix(confusion, model=_model_name(model_dir),
                                smoothing=args.smoothing, accuracy=accuracy, source=source,
                                in_training_split=0, model_sha256=fingerprint)
    except MatrixError as e:
        raise CliError(f"{info}: {e}") from None
    path = write_matrix(doc, args.out)
    print(f"wrote p(z|s) from {doc['n_series']} out-of-fold predictions to {path}")
    if args.json:
        emit_json({"out": str(path), "n_series": doc["n_series"], "accuracy": doc["accuracy"],
                   "in_training_split": 0, "probabilities": doc["probabilities"]})
    return 0


def _synthetic_left_out(whole, cv):
    """The --synthetic series a CV left out (its `synthetic_excluded`) for a training.json
    written before that was recorded: 0 for a model without --synthetic series, or a twin-only
    one (no --data: its CV ran on the synthetic series themselves); else the training series
    the CV never held, n_train + n_validation - the CV's n (it ran on the --data series only),
    where those are recorded and leave a positive count; None where they do not (left out,
    count unknown). A 0 here once said "of the training recipe" for a CV without them."""
    synthetic, data = whole.get("synthetic"), whole.get("data")
    if not (isinstance(synthetic, list) and synthetic and isinstance(data, list) and data):
        return 0
    counts = (whole.get("n_train"), whole.get("n_validation"), cv.get("n"))
    if all(isinstance(c, int) and not isinstance(c, bool) for c in counts):
        left = counts[0] + counts[1] - counts[2]
        if left > 0:
            return left
    return None


def _inputs(args, scenario) -> list:
    """(what, path) of the files the export reads or that make up its model: the model
    folder's training outputs (its weights, config, training record, split, session maps, CV
    predictions, model card), --scenario and each --data folder's index."""
    from perception.data import INDEX_NAME
    from perception.model import resolve_model_dir
    from perception.train import TRAINING_OUTPUTS

    model_dir = resolve_model_dir(args.model if args.model is not None
                                  else scenario.perception.model_dir)
    out = [("the model file", model_dir / name) for name in TRAINING_OUTPUTS]
    if getattr(args, "scenario", None):
        out.append(("--scenario", args.scenario))
    out += [("the --data index", Path(d) / INDEX_NAME) for d in (args.data or [])]
    return out


def _refuse_out_onto_inputs(args, inputs) -> None:
    from twin.cli_common import CliError, same_file

    for what, path in inputs:
        if same_file(args.out, path):
            raise CliError(f"--out {args.out} is the same file as {what} {path}: the export "
                           "would replace it (even with --force); give another file")


def _model_name(model_dir) -> str:
    from perception.model import default_model_dir

    if model_dir.resolve() == default_model_dir().resolve():
        return "default (perception/default_model)"
    return str(model_dir)
