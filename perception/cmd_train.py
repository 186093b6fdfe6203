"""`ffc-twin perception train`: train the TCN on labelled recordings (and twin data).

Real folders (`--data`, several allowed) are deduplicated by content and split by class into
train/validation (`--val-fraction`, seeded); `--synthetic` folders only join the training side.
The split and the stratified `--cv` folds are drawn in load order (the `--data` folders' order,
then each index.txt's lines): the same series in another order give another split, so the order
is part of the recipe (training.json's `command` records it).
The output folder gets the weights (safetensors), config.json, training_curve.csv,
validation_confusion.json, split.json (the files on each side, with content hashes) and
MODEL_CARD.md. `--ensemble K` trains K TCNs on the same training side (their probabilities are
averaged); `--select last` trains a fixed `--epochs` and keeps the final weights, so the
validation split only measures; `--cv FOLDS` first cross-validates the same recipe on all
`--data` series and stores the report in training.json and the card (`--cv-sessions`: also
leave-one-recording-session-out, what a new session would see; `--cv-blocks`: also K blocked
folds, `perception.data.blocked_kfold`, strokes away from the trained ones). Each CV holds out
the validation series too (training.json's `contains_validation_series`), and leaves out the
`--synthetic` series beside `--data` (`synthetic_excluded`). `--unlabeled DIR` with
`--pseudo-threshold P` makes the recipe self-training (`perception/pseudo.py`): a teacher trained
on the training side pseudo-labels the unlabelled series it is confident about, and the saved
model is a student trained on both (inside each fold as well, with `--cv`). training.json
records the region width δ the labels mean (`label_width_mm`, which the scenario checks compare
with regions.width_mm: `perception.train.training_label_width`): a twin dataset's offsets.csv
bounds it, any other folder means the published δ = 0.5 mm; folders of different widths are
warned of and recorded as null. It records the samples per series of the training side before
the T cut (`stroke_samples` {min, max}: `twin.scenario_fit.stroke_fit` warns of a scenario whose
strokes leave it), the sensor rate they were sampled at where the data say it (`sample_rate_hz`,
from a twin dataset's offsets.csv stamp line; null for recordings or folders that differ), each
twin dataset's whole stamp line (`dataset_stamps`: the seed and engine it was generated with,
the width, rate and versions; recordings have none), the scenario (`scenario`: its absolute
file, name and bytes' sha256, `twin.provenance.scenario_record`) and
`twin.provenance.versions()`. Series
longer than twice T (the model would read under half of each, and the loaders refuse them) are
refused, naming the file.
"""

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_quiet_argument,
    add_scenario_arguments,
    in_path_type,
    int_between,
    out_dir_type,
    refuse_out_dir_onto_inputs,
    seed_type,
    thread_count,
)


class UnstampedSyntheticWarning(UserWarning):
    """A --synthetic folder that `ffc-twin dataset generate` did not write (no offsets.csv)."""


# Each member is a whole training run (and each CV fold trains as many): 1e20 ran without end.
# 100 members average away member noise long before; the shipped models use 5.
MAX_ENSEMBLE = 100
# The CV holds every repeat's out-of-fold probabilities at once ((repeats, N, classes), from the
# start): 1e20 failed in numpy's allocation, named as --cv. 1000 repeats of 5 folds are 5000
# trainings of the recipe.
MAX_CV_REPEATS = 1000

# Held (flock, twin.cli_common.output_lock) inside --out by the run writing it, for the whole
# run; hidden and no `*.txt` (no loader reads it), not a model file (`model_files`), removed
# when the run ends. (Not `.training-*`, the staging folders' names, which `staging_folder`
# globs for a dead run's.)
LOCK_NAME = ".perception-train.lock"


class MissingClassWarning(UserWarning):
    """A status -n..n with no training series: the model never learns it."""


class LabelWidthWarning(UserWarning):
    """The training folders' labels are regions of different widths (or of one not known)."""


TRAIN_OPTIONS = ("epochs", "patience", "val_fraction", "batch_size", "lr", "weight_decay",
                 "gain_jitter", "offset_jitter", "noise_std", "max_shift", "label_smoothing",
                 "mixup", "ema_decay", "select", "session_transitions")


def add_arguments(parser):
    import argparse

    parser.add_argument("--data", metavar="DIR", action="append", default=[],
                        type=in_path_type,
                        help="labelled folder of real series (index.txt); repeat for more. "
                             "The order of the --data folders and of their index.txt lines is "
                             "part of the recipe: the validation split and the stratified --cv "
                             "folds are drawn (seeded) over the series in load order, so "
                             "another order of the same series gives another split and other "
                             "weights (training.json's command records the order)")
    parser.add_argument("--synthetic", metavar="DIR", action="append", default=[],
                        type=in_path_type,
                        help="labelled folder of twin series, used for training only; repeatable."
                             " With no --data (twin-only training) the validation split is "
                             "drawn from these, in their load order as for --data; their "
                             "order is the training side's either way")
    parser.add_argument("--unlabeled", metavar="DIR", action="append", default=[],
                        type=in_path_type,
                        help="folder of unlabelled real series (*.txt) for self-training: a "
                             "teacher trained on the training side pseudo-labels them, the model "
                             "is a student trained on both (perception/pseudo.py); repeatable")
    parser.add_argument("--pseudo-threshold", type=float, default=None, metavar="P",
                        help="keep an unlabelled series when the teacher's top class probability "
                             "is >= P, in (0, 1] (needed with --unlabeled)")
    parser.add_argument("--out", metavar="DIR", required=True, type=out_dir_type,
                        help="model folder to write (not one of the input folders, nor a "
                             "dataset's)")
    parser.add_argument("--seed", type=seed_type, default=None,
                        help="random seed (default: the scenario's random_seed)")
    parser.add_argument("--epochs", type=int, default=None,
                        help="maximum epochs, 1 to 1_000_000 (default 300)")
    parser.add_argument("--patience", type=int, default=None,
                        help="early-stopping patience in epochs, 1 to 1_000_000 (default 100; "
                             "--select best only)")
    parser.add_argument("--val-fraction", type=float, default=None,
                        help="fraction of each class held out for validation (default 0.2)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="training series per optimiser step (default 32)")
    parser.add_argument("--lr", type=float, default=None,
                        help="AdamW learning rate, cosine-annealed to 2 %% of it (default 3e-3)")
    parser.add_argument("--weight-decay", type=float, default=None,
                        help="AdamW weight decay (default 0.01)")
    parser.add_argument("--label-smoothing", type=float, default=None,
                        help="cross-entropy label smoothing (default 0)")
    parser.add_argument("--mixup", type=float, default=None, metavar="ALPHA",
                        help="mixup with a Beta(ALPHA, ALPHA) blend per batch (default 0 = off)")
    parser.add_argument("--select", choices=("best", "last"), default=None,
                        help="best: keep the epoch with the best validation macro-F1 (early "
                             "stopping; optimistic validation figure); last: train --epochs and "
                             "keep the final weights (validation only measures). Default best")
    parser.add_argument("--session-transitions", action="store_true", default=None,
                        help="learn a label-transition matrix per recording session (file name "
                             "date): the TCN keeps one scale (the largest session's), each "
                             "session maps it to its own labels; evaluation applies the series' "
                             "session (perception/sessions.py)")
    parser.add_argument("--ensemble", type=int_between(1, MAX_ENSEMBLE, "a member count"),
                        default=1, metavar="K",
                        help="train K TCNs on the same training series and average their "
                             f"probabilities, 1 to {MAX_ENSEMBLE} (default 1)")
    parser.add_argument("--cv", type=int, default=0, metavar="FOLDS",
                        help="first run stratified FOLDS-fold cross-validation of the same recipe "
                             "on all --data series (the --synthetic ones when there is no --data; "
                             "needs --select last) and print/store its report (default 0 = off)")
    parser.add_argument("--cv-repeats", type=int_between(1, MAX_CV_REPEATS, "a repeat count"),
                        default=1,
                        help="repeat the --cv cross-validation with other fold splits, 1 to "
                             f"{MAX_CV_REPEATS} (default 1; needs --cv)")
    parser.add_argument("--cv-sessions", action="store_true",
                        help="also run leave-one-session-out cross-validation of the same recipe "
                             "(each recording session, the YYMMDD prefix of the file names, held "
                             "out once; needs --select last): what a new session would see")
    parser.add_argument("--cv-blocks", action="store_true",
                        help="also run a blocked cross-validation of the same recipe with the --cv "
                             "FOLDS (needs --cv): each run of consecutive recordings of one "
                             "session and one label (file-number order) is cut into FOLDS "
                             "consecutive parts, so a held-out stroke's neighbours, 0.05 mm apart, "
                             "are mostly held out with it (perception.data.blocked_kfold; one "
                             "split, --cv-repeats repeats the stratified one only): strokes away "
                             "from the trained ones, where file numbers follow the offset, as in "
                             "the published sweeps (a twin dataset's `twin-N` series, offsets "
                             "drawn at random, keep their index order: no farther than stratified "
                             "folds)")
    parser.add_argument("--normalize", action=argparse.BooleanOptionalAction, default=None,
                        help="per-channel input normalisation (default: the scenario's "
                             "perception.normalize, off)")
    parser.add_argument("--dropout", type=float, default=None,
                        help="TCN dropout (default: TcnConfig's, 0.1)")
    parser.add_argument("--gain-jitter", type=float, default=None,
                        help="augmentation: per-channel gain factor 1 +- U(this) (default 0)")
    parser.add_argument("--offset-jitter", type=float, default=None,
                        help="augmentation: per-channel offset +- U(this) counts (default 0)")
    parser.add_argument("--noise-std", type=float, default=None,
                        help="augmentation: white noise sigma in counts (default 0)")
    parser.add_argument("--max-shift", type=int, default=None,
                        help="augmentation: the recording's start moved up to +- this many "
                        "samples (the window runs on along the series' own later samples, or "
                        "holds its zeroed first sample; default 0)")
    parser.add_argument("--ema-decay", type=float, default=None,
                        help="weight moving average per step, 0 = off (default 0)")
    # One thread by default: the shipped models' count, so the same command gives the same
    # weights on any machine; and on 2 shared cores the small convolutions ran 3-8x faster on
    # one thread than on two (2026-12-24).
    parser.add_argument("--threads", type=thread_count, default=1,
                        help="torch threads, 1..256 (default 1). The same seed, thread count and "
                             "machine give identical weights; another thread count (or CPU) sums "
                             "in another order, which gives a different but equivalent model "
                             "whose weights drift further apart with every epoch (the shipped "
                             "models used 1)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite a model already in --out (the old model's CV predictions and "
                             "perception_matrix*.json there are removed)")
    add_scenario_arguments(parser)
    add_quiet_argument(parser)
    add_json_argument(parser)


def run(args) -> int:
    from perception.cmd_common import torch_threads

    with torch_threads(args.threads):  # (the caller's count back after it)
        return _run(args)


def _run(args) -> int:
    import dataclasses as dc
    import warnings
    from pathlib import Path

    from perception import data as D
    from perception.train import TrainConfig
    from twin.cli_common import load_scenario_from_args, output_lock

    scenario = load_scenario_from_args(args)
    pc = scenario.perception
    seed = scenario.random_seed if args.seed is None else args.seed
    out = Path(args.out)
    if args.cv < 0 or args.cv == 1:
        raise CliError(f"--cv must be 0 (off) or >= 2 folds, got {args.cv}")
    if args.cv_repeats > 1 and not args.cv:
        # (--cv-sessions has one split only: the sessions, each held out once)
        raise CliError(f"--cv-repeats {args.cv_repeats} needs --cv FOLDS (it repeats the "
                       "stratified cross-validation with other fold splits; --cv-sessions has "
                       "one split)")

    cfg = TrainConfig(seed=seed)
    for name in TRAIN_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            cfg = dc.replace(cfg, **{name: value})
    try:
        cfg.validate(length=pc.length)
    except ValueError as e:
        raise CliError(str(e)) from None
    if args.cv_blocks and not args.cv:
        raise CliError("--cv-blocks needs --cv FOLDS (the blocked split uses as many folds)")
    if args.cv_sessions and cfg.select != "last":
        raise CliError("--cv-sessions needs --select last (a fixed epoch count): held-out "
                       "sessions are only scored, never used to pick an epoch")
    if args.cv and cfg.select != "last":
        raise CliError("--cv needs --select last (a fixed epoch count): folds are only scored, "
                       "never used to pick an epoch")
    if args.patience is not None and cfg.select == "last":
        raise CliError(f"--patience {args.patience} does nothing with --select last (all "
                       "--epochs are trained, the final weights kept): drop it, or use "
                       "--select best for early stopping")

    if args.unlabeled and args.pseudo_threshold is None:
        raise CliError("--unlabeled needs --pseudo-threshold P (the teacher confidence to keep "
                       "a pseudo-label, e.g. 0.9)")
    if args.pseudo_threshold is not None:
        from perception.pseudo import check_threshold

        if not args.unlabeled:
            raise CliError("--pseudo-threshold needs --unlabeled DIR (the series to pseudo-label)")
        try:
            check_threshold(args.pseudo_threshold)
        except ValueError as e:
            raise CliError(f"--pseudo-threshold: {e}") from None
    if args.unlabeled and not args.data:
        raise CliError("--unlabeled needs --data (self-training starts from labelled recordings)")

    if not args.data and not args.synthetic:
        raise CliError("give --data DIR (recordings) and/or --synthetic DIR (twin series)")
    # The slots decide what the card calls real and what the validation split measures.
    for d in args.data:
        if D.is_twin_dataset(d):
            raise CliError(f"--data {d} is a twin dataset (its offsets.csv was written by "
                           "`ffc-twin dataset generate`): pass it as --synthetic DIR (--data "
                           "is for recordings, which the validation split is drawn from)")
    for d in args.unlabeled:
        if D.is_twin_dataset(d):
            raise CliError(f"--unlabeled {d} is a twin dataset (its offsets.csv was written by "
                           "`ffc-twin dataset generate`): pass it as --synthetic DIR (--unlabeled "
                           "is for unlabelled recordings, which self-training pseudo-labels)")
    for d in args.synthetic:
        if Path(d).is_dir() and not D.is_twin_dataset(d):  # (a missing one: its own error)
            warnings.warn(f"--synthetic {d} has no offsets.csv from `ffc-twin dataset "
                          "generate`: its series are taken as twin strokes (recordings go in "
                          "--data)", UnstampedSyntheticWarning, stacklevel=3)  # (run's caller)
    # --force or not: the model's files were written among the series without a word.
    refuse_out_dir_onto_inputs(
        out, "--out", [(f"--{o}", d) for o in ("data", "synthetic", "unlabeled")
                       for d in getattr(args, o)],
        [("index.txt", "a dataset")], "the model's files")
    # Locked for the whole run, and checked under the lock: two runs into one new --out both
    # exited 0, the second replacing the first's model without --force; a second one is now
    # refused at once, naming the first's pid (and the swap checks again: `replace_model`).
    with output_lock(out, LOCK_NAME, "`perception train`"):
        _check_out(out, args.force)
        return _train_into(args, scenario, cfg, seed, out)


def _check_out(out, force: bool) -> None:
    """Refuse (CliError) an --out holding a model without `force`, and one with a folder
    under a model file's name (the swap would not replace it) with it."""
    from perception.model import interrupted_swap
    from perception.train import model_files

    # A swap a kill -9 cut short: the folder holds parts of two models (maybe none of this
    # list), and --force is the way to a whole one (the previous one's backup then goes too).
    why = interrupted_swap(out) if out.is_dir() else None
    if why and not force:
        raise CliError(why)
    # The p(z|s) exports too: a folder holding only a user's perception_matrix.json once lost
    # it to a retraining without --force.
    present = model_files(out)
    if present and not force:
        raise CliError(f"{out} already holds {', '.join(present[:4])}"
                       f"{' ...' if len(present) > 4 else ''} (use --force to overwrite)")
    folders = [name for name in present if (out / name).is_dir() and not (out / name).is_symlink()]
    if folders:
        raise CliError(f"{out / folders[0]} is a folder where the model's file goes: --force "
                       "replaces model files only; move it away, or give another --out")


def _train_into(args, scenario, cfg, seed, out) -> int:
    """`run`'s loading, training and the new model's move into `out` (locked by `run`)."""
    import numpy as np

    from perception import data as D
    from perception.tcn import TcnConfig
    from perception.train import (
        ModelSwapError,
        card_to_merge,
        hand_written_card_lines,
        replace_model,
        save_training,
    )
    from twin import provenance
    from twin.cli_common import emit_json, progress

    pc = scenario.perception
    # {file, name, sha256} of the scenario loaded: read before the training, the file as it was
    # loaded (`twin.provenance.scenario_record`, as simulate and hil run --json record it)
    scenario_record = provenance.scenario_record(args.scenario, args.scenario_name)
    # Twin-only training (no --data): the twin series are split like recordings would be, so
    # the validation figure is in-domain; evaluate on recordings with `perception evaluate`.
    twin_only = not args.data
    try:
        real = D.load_folders(args.data or args.synthetic, pc.length, n=scenario.regions.n)
        train_idx, valid_idx = D.stratified_split(real.labels, cfg.val_fraction, seed)
        train_set, valid_set = real.subset(train_idx), real.subset(valid_idx)
        synthetic_n = len(train_set) if twin_only else 0
        synthetic_duplicates = 0
        if args.synthetic and not twin_only:
            syn = D.load_folders(args.synthetic, pc.length, n=scenario.regions.n)
            # A twin series identical to a recording is that recording (kept once, on its own
            # side of the split: a copy of a validation series would leak it into training).
            recorded = dict(zip(real.hashes, zip(real.files, real.labels.tolist(), strict=True),
                                strict=True))
            keep = []
            for i, h in enumerate(syn.hashes):
                if h not in recorded:
                    keep.append(i)
                elif recorded[h][1] != int(syn.labels[i]):
                    raise D.DataError(f"{syn.files[i]}: labelled {int(syn.labels[i])}, but its "
                                      f"values are identical to {recorded[h][0]}, labelled "
                                      f"{recorded[h][1]}")
            synthetic_duplicates = len(syn.duplicates) + len(syn) - len(keep)
            syn = syn.subset(keep)
            synthetic_n = len(syn)
            train_set = D.concat(train_set, syn)
        unlabeled = None
        if args.unlabeled:
            unlabeled = D.load_folders(args.unlabeled, pc.length, n=scenario.regions.n,
                                       labelled=False)
    except D.DataError as e:
        raise CliError(str(e)) from None
    # Twin-only: every duplicate dropped was a twin series (the training folders' own copies).
    if twin_only:
        synthetic_duplicates = len(real.duplicates)
    duplicates = synthetic_duplicates + (0 if twin_only else len(real.duplicates))
    _check_classes(train_set, args.synthetic if twin_only else args.data + args.synthetic)
    if len(valid_set) == 0:
        raise CliError("validation split is empty (more data or a larger --val-fraction)")
    _check_validation_classes(train_set, valid_set, args.synthetic if twin_only else args.data)

    label_width = _label_width(args, scenario)

    normalize = pc.normalize if args.normalize is None else args.normalize
    try:
        tcn_config = TcnConfig(length=pc.length, normalize=normalize,
                               n_classes=2 * scenario.regions.n + 1)
        if args.dropout is not None:
            tcn_config = TcnConfig.from_dict(dict(tcn_config.to_dict(), dropout=args.dropout))
    except ValueError as e:
        raise CliError(str(e)) from None
    padded = int(train_set.padded.sum() + valid_set.padded.sum())
    if padded:
        print(f"note: {padded} series shorter than T = {pc.length} samples (perception.length), "
              "padded with their last sample")
    print(f"training on {len(train_set)} series ({synthetic_n} synthetic), validating on "
          f"{len(valid_set)} {'twin' if twin_only else 'real'} series; "
          f"{duplicates} duplicate(s) dropped"
          f"{f' ({synthetic_duplicates} synthetic)' if synthetic_duplicates else ''}; "
          f"seed {seed}")
    bar = None

    def epoch_iter(epochs):
        nonlocal bar
        bar = progress(epochs, desc="epochs", quiet=args.quiet)
        return bar

    def on_epoch(rec):
        if bar is not None and hasattr(bar, "set_postfix"):
            bar.set_postfix(loss=f"{rec.train_loss:.3f}", val_acc=f"{rec.val_accuracy:.3f}",
                            val_f1=f"{rec.val_macro_f1:.3f}")

    if args.cv_sessions:
        # Before any training: a single-session set (a twin dataset: one folder) fails here
        # at once, not after the stratified cross-validation has run.
        try:
            D.session_folds(real.files)
        except (ValueError, D.DataError) as e:
            raise CliError(f"--cv-sessions: {e}") from None
    if args.cv_blocks:
        # (as --cv-sessions: a fold the blocked split leaves empty is refused before training)
        try:
            D.blocked_kfold(real.files, real.labels, args.cv)
        except ValueError as e:
            raise CliError(f"--cv-blocks: {e}") from None
    cv_report = None
    if args.cv:
        if args.synthetic and not twin_only:
            print(f"note: cross-validation uses the --data series only (not the {synthetic_n} "
                  "--synthetic series the model trains on: recorded in training.json, "
                  "synthetic_excluded)")
        print(f"cross-validating: {args.cv} folds x {args.cv_repeats} repeat(s), "
              f"{args.ensemble} member(s) per fold")
        cv_report = _cross_validate(args, real, tcn_config, cfg, unlabeled, f"--cv {args.cv}",
                                    folds=args.cv, repeats=args.cv_repeats)

    session_report = None
    if args.cv_sessions:
        print(f"cross-validating: leave one recording session out, {args.ensemble} member(s) "
              "per fold")
        session_report = _cross_validate(args, real, tcn_config, cfg, unlabeled,
                                         "--cv-sessions", by_session=True)

    blocks_report = None
    if args.cv_blocks:
        print(f"cross-validating: {args.cv} blocked folds (runs of one session and label cut "
              f"into consecutive parts), {args.ensemble} member(s) per fold")
        blocks_report = _cross_validate(args, real, tcn_config, cfg, unlabeled, "--cv-blocks",
                                        folds=args.cv, by_blocks=True)

    def on_member(j, res):
        if args.ensemble > 1:
            acc_j = float(np.trace(res.val_confusion) / res.val_confusion.sum())
            print(f"member {j + 1}/{args.ensemble}: validation accuracy {100 * acc_j:.2f} % "
                  f"(epoch {res.best_epoch})")

    from perception.train import TrainingDiverged

    try:
        result, pseudo, trained_lengths = _train(args, cfg, tcn_config, train_set, valid_set,
                                                 unlabeled, real, on_member, on_epoch,
                                                 epoch_iter)
    except TrainingDiverged as e:
        raise CliError(str(e)) from None
    command = _command_line(args, seed)
    kept = hand_written_card_lines(card_to_merge(out))

    def write(stage):
        return save_training(stage, result, train_set=train_set, valid_set=valid_set,
                             train_config=cfg, data=args.data, synthetic=args.synthetic,
                             command=command, threads=args.threads,
                             duplicates=duplicates,
                             synthetic_duplicates=synthetic_duplicates, cv_report=cv_report,
                             pseudo=pseudo, session_report=session_report,
                             blocks_report=blocks_report,
                             label_width=label_width, scenario=scenario_record,
                             trained_lengths=trained_lengths)

    def report(summary, removed, aside):  # (as the new model moves in, interrupts held)
        if removed:
            print(f"removed from {out}, as they describe the model trained before: "
                  + ", ".join(removed) + " (export the new model's p(z|s) again)")
        if aside is not None:
            print(f"note: {out / 'MODEL_CARD.md'} had no generated part to update (no "
                  f"`perception train` markers): kept as {aside}; the new card is written "
                  "beside it")
        acc = summary["val_accuracy"]
        what = f"ensemble of {args.ensemble}" if args.ensemble > 1 else \
            f"epoch {result.best_epoch} of {len(result.history)}"
        print(f"{what}: validation accuracy "
              f"{100 * acc:.2f} % ({int(np.trace(result.val_confusion))}/{len(valid_set)}), "
              f"macro-F1 {summary['val_macro_f1']:.4f}, {result.seconds:.1f} s; wrote {out}")
        if kept:
            print(f"note: {out / 'MODEL_CARD.md'} keeps its {kept} hand-written line(s) outside "
                  "the generated part; they were written about the model trained before: "
                  "review them")
        if args.json:
            emit_json(summary)

    # The whole new model is written aside first; only then do the old model's files (its
    # p(z|s) exports, CV predictions) go and the new ones move in, in one step, undone on a
    # file error. The errors name the path in `out`; one the swap could not undo says what
    # `out` holds (not "left as it was").
    try:
        replace_model(out, write, report, force=args.force)
    except ModelSwapError as e:
        raise CliError(f"{e.filename}: {e.strerror or e}") from None
    except OSError as e:
        if e.filename is None:
            raise
        raise CliError(f"{e.filename}: {e.strerror or e}: the new model was not saved (the "
                       "folder is left as it was)") from None
    return 0



def _label_width(args, scenario):
    """`perception.train.training_label_width` of the labelled folders (--data, --synthetic;
    --unlabeled ones take the teacher's labels), said where it is not the published δ: the
    model's statuses mean regions that wide (training.json's `label_width_mm`, which the
    scenario checks compare with regions.width_mm)."""
    import warnings

    from perception.model import PUBLISHED_WIDTH_MM
    from perception.train import training_label_width

    width, widths = training_label_width(args.data + args.synthetic,
                                         scenario.regions.width_mm)
    if width is None:
        unfixed = "not fixed by its offsets.csv"
        warnings.warn("the training folders' labels are regions of different widths ("
                      + ", ".join(f"{d}: {unfixed if w is None else f'{w:g} mm'}"
                                  for d, w in widths.items())
                      + "): the model's statuses would mean no one mm range (recorded in "
                      "training.json: label_width_mm null)", LabelWidthWarning, stacklevel=2)
    elif width != PUBLISHED_WIDTH_MM:
        print(f"note: the labels are regions δ = {width:g} mm wide (the twin dataset's "
              f"offsets.csv), not the published {PUBLISHED_WIDTH_MM:g} mm: recorded in "
              "training.json (label_width_mm); scenarios of another regions.width_mm are "
              "warned of")
    return width, widths


def _check_validation_classes(train_set, valid_set, folders) -> None:
    """Warn (MissingClassWarning) when the validation split lacks statuses the training side
    has: it is drawn from `folders` only (--data, the real series), so --synthetic can train
    statuses the recordings lack, and the validation accuracy then says nothing of them (a
    one-status --data headlined 100 %)."""
    import warnings

    from perception.evaluate import status_labels

    trained, validated = train_set.class_counts(), valid_set.class_counts()
    unchecked = [label for i, label in enumerate(status_labels(train_set.n))
                 if trained[i] and not validated[i]]
    if unchecked:
        where = ", ".join(str(d) for d in folders)
        warnings.warn(f"{where}: the validation split holds no series of status(es) "
                      f"{', '.join(unchecked)}, which the model is trained on: its validation "
                      "accuracy is of the other statuses only (a status with one series goes "
                      "to training: more recordings of it, or `perception evaluate` on "
                      "recordings that hold it)", MissingClassWarning, stacklevel=2)


def _check_classes(train_set, folders) -> None:
    """Refuse (CliError) a training side of fewer than two statuses: a one-class model reads
    every stroke as that status, and its validation split, that status alone, headlined
    100 %. Warn (MissingClassWarning) of each status -n..n with no training series: the model
    never learns it (training.json and the card record them: `save_training`)."""
    import warnings

    from perception.evaluate import status_labels

    n = train_set.n
    counts = train_set.class_counts()
    labels = status_labels(n)
    present = [label for i, label in enumerate(labels) if counts[i]]
    missing = [label for i, label in enumerate(labels) if not counts[i]]
    where = ", ".join(str(d) for d in folders)
    if len(present) < 2:
        held = f"status {present[0]} only" if present else "no series"
        raise CliError(f"{where}: the training side holds {held}; a classifier needs series of "
                       f"two or more of the statuses -{n}..{n} (one trained on a single status "
                       "reads every stroke as it, and its validation figure is that status "
                       "alone)")
    if missing:
        warnings.warn(f"{where}: no training series of status(es) {', '.join(missing)}: the "
                      f"model is trained on {len(present)} of the {2 * n + 1} statuses and "
                      "never reads the others (recorded in training.json and the model card)",
                      MissingClassWarning, stacklevel=2)


def _train(args, cfg, tcn_config, train_set, valid_set, unlabeled, real, on_member, on_epoch,
           epoch_iter):
    """(result, self-training summary or None, the samples of each series the final model(s)
    trained on before the T cut: the training side's, and the kept pseudo-labelled ones')."""
    import numpy as np

    from perception.train import ensemble_result, train_ensemble

    pseudo = None
    if unlabeled is not None:
        from perception.pseudo import self_train

        # Copies of any labelled series (either side, or a dropped duplicate) never train
        # under a pseudo-label.
        labelled = set(real.hashes) | set(train_set.hashes)
        print(f"self-training: teacher of {args.ensemble} TCN(s) on the training side, then "
              f"pseudo-labels for {len(unlabeled)} unlabelled series")
        st = self_train(train_set, valid_set, tcn_config, cfg, args.ensemble, unlabeled,
                        args.pseudo_threshold, exclude_hashes=labelled, log=print,
                        on_member=on_member, on_epoch=on_epoch, epoch_iter=epoch_iter)
        result = ensemble_result(st.students, valid_set)
        teacher = ensemble_result(st.teachers, valid_set)
        pseudo = dict(st.pseudo.summary(), threshold=args.pseudo_threshold,
                      folders=[str(d) for d in args.unlabeled], n_unlabeled=len(unlabeled),
                      teacher_val_accuracy=float(np.trace(teacher.val_confusion)
                                                 / teacher.val_confusion.sum()),
                      teacher_seconds=round(sum(t.seconds for t in st.teachers), 1))
        result.seconds += pseudo["teacher_seconds"]
        return result, pseudo, np.concatenate([train_set.lengths, st.pseudo.dataset.lengths])
    result = train_ensemble(train_set, valid_set, tcn_config, cfg, members=args.ensemble,
                            on_member=on_member, on_epoch=on_epoch, epoch_iter=epoch_iter)
    return result, pseudo, train_set.lengths


def _cross_validate(args, real, tcn_config, cfg, unlabeled, option: str, **split) -> dict:
    """`perception.cv.cross_validate` of the recipe on the --data series, `split` its folds
    (stratified `folds`/`repeats`, `by_session`, `by_blocks`), printed; a refusal of the split
    is the CliError of `option`."""
    from perception.cv import cross_validate, format_cv

    try:
        report = cross_validate(real, tcn_config, cfg, members=args.ensemble,
                                log=None if args.quiet else print, unlabeled=unlabeled,
                                pseudo_threshold=args.pseudo_threshold, **split)
    except ValueError as e:
        raise CliError(f"{option}: {e}") from None
    print(format_cv(report))
    return report


def _command_line(args, seed) -> str:
    """The `ffc-twin perception train` command that reproduces this run (options spelled out)."""
    import shlex

    words = ["ffc-twin", "perception", "train"]
    for d in args.data:
        words += ["--data", str(d)]
    for d in args.synthetic:
        words += ["--synthetic", str(d)]
    for d in args.unlabeled:
        words += ["--unlabeled", str(d)]
    if args.pseudo_threshold is not None:
        words += ["--pseudo-threshold", str(args.pseudo_threshold)]
    words += ["--out", str(args.out), "--seed", str(seed)]
    for name in TRAIN_OPTIONS + ("dropout",):
        value = getattr(args, name)
        if value is True:  # a flag
            words.append("--" + name.replace("_", "-"))
        elif value is not None:
            words += ["--" + name.replace("_", "-"), str(value)]
    if args.normalize is not None:
        words.append("--normalize" if args.normalize else "--no-normalize")
    if args.ensemble != 1:
        words += ["--ensemble", str(args.ensemble)]
    if args.cv:
        words += ["--cv", str(args.cv)]
        if args.cv_repeats != 1:
            words += ["--cv-repeats", str(args.cv_repeats)]
    if args.cv_sessions:
        words.append("--cv-sessions")
    if args.cv_blocks:
        words.append("--cv-blocks")
    words += ["--threads", str(args.threads)]
    if args.scenario:
        words += ["--scenario", str(args.scenario)]
    if args.scenario_name:
        words += ["--scenario-name", str(args.scenario_name)]
    return shlex.join(words)
