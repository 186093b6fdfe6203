"""`ffc-twin perception evaluate`: accuracy and confusion of a model on labelled folders.

The last stdout line (with --json) is `{"n", "accuracy", "confusion" (rows = true status -n..n,
columns = predicted), "repaired_nan", ..., "in_training_split" (how many of the series the model
trained on, by content hash: a figure over them is not a held-out one; null where it cannot be
told, no readable split.json of the model's weights: a note on stderr says so),
"sessions_not_trained_on" ({session: series} the model never trained on: read on the anchor's scale by a session-mapped
model; absent from its split.json's training side for a model with one scale, null when it has
no split.json)}`. "by_session" gives each recording session's n,
accuracy, the labels it was read in ("own" map, the "anchor"'s scale, or a model's "single
scale") and whether its name came from the "file name" (`YYMMDD-N.txt`) or the "folder".
Every file the index lists is scored ("identical_files" counts repeats of another file's
values, "identical_label_conflicts" lists `[file, label, earlier file, its label]` for repeats
labelled otherwise); `--deduplicate` (and `--split`, a selection by content) counts them once
("duplicates_dropped").
"""

from twin.cli_common import (
    add_json_argument,
    add_scenario_arguments,
    out_file_type,
    thread_count,
)

# Formats matplotlib writes without extra packages.
HEATMAP_FORMATS = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff",
                   ".webp")


def heatmap_type(text: str) -> str:
    """argparse type of --heatmap: an image file name matplotlib can write."""
    import argparse
    from pathlib import Path

    if Path(text).suffix.lower() not in HEATMAP_FORMATS:
        raise argparse.ArgumentTypeError(f"{text}: not an image file name (one of "
                                         f"{', '.join(HEATMAP_FORMATS)})")
    return out_file_type(text)


def add_arguments(parser):
    from perception.cmd_common import add_model_data_arguments

    add_model_data_arguments(parser)
    parser.epilog = ("A model trained with session transitions reads each series in the labels "
                     "of its recording session: the YYMMDD of a `YYMMDD-N.txt` file name, else "
                     "the name of the folder holding the file; a session it never trained on "
                     "is read on its anchor's scale. The report says which labels each session "
                     "was read in (`by_session` in the JSON).")
    parser.add_argument("--heatmap", metavar="PNG", default=None, type=heatmap_type,
                        help="also write a confusion heat map to this PNG file")
    parser.add_argument("--deduplicate", action="store_true",
                        help="count series with identical values once (default: every file the "
                             "index lists is scored, and repeats are reported; with --split, "
                             "which selects by content, always once)")
    parser.add_argument("--threads", type=thread_count, default=1,
                        help="torch threads, 1..256 (default 1)")
    add_scenario_arguments(parser)
    add_json_argument(parser)


def run(args) -> int:
    from perception.cmd_common import torch_threads

    with torch_threads(args.threads):  # (the caller's count back after it)
        return _evaluate(args)


def _evaluate(args) -> int:
    import sys
    import time

    from perception.cmd_common import (
        load_model_and_data,
        training_overlap,
        unknown_sessions,
    )
    from perception.evaluate import evaluate, format_report, write_heatmap
    from twin.cli_common import emit_json, load_scenario_from_args

    scenario = load_scenario_from_args(args)
    # --split picks the model's own split by content hash (split.json): content-level, like the
    # training that made it, so a series two folders share counts once there.
    clf, ds, model_dir = load_model_and_data(
        args, scenario, deduplicate=args.deduplicate or args.split != "all")
    t0 = time.perf_counter()
    result = evaluate(clf, ds)
    seconds = time.perf_counter() - t0
    print(format_report(result, title=f"model {model_dir} on {', '.join(args.data)} "
                                      f"(split: {args.split})"))
    print(f"inference: {seconds * 1e3:.1f} ms for {result['n']} series")
    failed = False
    if args.heatmap:
        try:
            write_heatmap(result["confusion"], args.heatmap,
                          title=f"{result['n']} series, accuracy {100 * result['accuracy']:.2f} %")
            print(f"wrote {args.heatmap}")
        except OSError as e:  # the figures above (and the JSON line below) still stand
            print(f"error: --heatmap {args.heatmap}: cannot write: {e}", file=sys.stderr)
            failed = True
    if args.json:
        # (for a session-mapped model: the sessions by_session says were read on the anchor's
        # scale; for one with one scale: those its split.json's training side never held)
        not_trained = unknown_sessions(clf, ds, model_dir)
        emit_json({"n": result["n"], "accuracy": result["accuracy"],
                   "confusion": result["confusion"], "repaired_nan": result["repaired_nan"],
                   "statuses": result["statuses"],
                   "per_class_accuracy": result["per_class_accuracy"],
                   "per_class_precision": result["per_class_precision"],
                   "per_class_f1": result["per_class_f1"],
                   "macro_f1": result["macro_f1"], "padded": result["padded"],
                   "duplicates_dropped": result["duplicates_dropped"],
                   "identical_files": result["identical_files"],
                   "identical_label_conflicts": result["identical_label_conflicts"],
                   "by_session": result["by_session"],
                   "misclassified": result["misclassified"], "model": str(model_dir),
                   "split": args.split, "in_training_split": training_overlap(model_dir, ds.hashes),
                   "sessions_not_trained_on": not_trained})
    return 1 if failed else 0
