"""Stratified k-fold cross-validation of the TCN training recipe (single models and ensembles).

`cross_validate(dataset, tcn_config, train_config, folds=5, members=1, repeats=1)` splits the
labelled series into `folds` class-stratified folds (`perception.data.stratified_kfold`); for
each fold it trains `members` TCNs on the other folds (member seeds derived from the training
seed, the fold and the repeat) and scores them on the fold they never saw. It reports the
accuracy of every single member and of the ensemble (mean of the members' softmax
probabilities), as mean and standard deviation over folds x repeats, plus pooled confusion
matrices. Used to choose training settings (`ffc-twin perception train --cv K`); it holds out
every labelled series, the training command's validation series included, so where settings are
chosen by comparing CV figures that split took part in the choice (training.json's
`contains_validation_series`). `by_session`: leave-one-session-out folds instead;
`by_blocks`: blocked folds (`perception.data.blocked_kfold`), which hold out strokes away from
the trained ones.

Held-out folds are only scored, never used to pick an epoch: the recipe must use
`select="last"` (a fixed number of epochs), otherwise the fold accuracies would be optimistic.
"""

import dataclasses as dc
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from perception.data import Dataset, blocked_kfold, session_folds, stratified_kfold
from perception.evaluate import confusion_matrix
from perception.tcn import TcnConfig


def member_seed(seed: int, member: int, fold: int = 0, repeat: int = 0) -> int:
    """Seed of ensemble member `member` (fold/repeat keep CV runs independent)."""
    ss = np.random.SeedSequence([int(seed), int(member), int(fold), int(repeat)])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def member_probs(models, series: np.ndarray, sessions=None) -> np.ndarray:
    """(K, N, n_classes) softmax probabilities of each model on (N, T, C) series.

    `sessions` (one recording session per series, `Dataset.sessions()`): a model trained with
    session transitions maps its probabilities to each series' session labels
    (`perception.sessions.apply`); None reads every series on the anchor's scale."""
    from perception.sessions import apply

    x = torch.from_numpy(np.ascontiguousarray(series, dtype=np.float32))
    out = []
    for m in models:
        m.eval()
        with torch.no_grad():
            p = softmax(m(x).numpy().astype(np.float64))
        out.append(apply(p, getattr(m, "session_transitions", None), sessions))
    return np.stack(out)


def train_members(train_set: Dataset, valid_set: Dataset, tcn_config: TcnConfig, cfg,
                  members: int, *, fold: int = 0, repeat: int = 0,
                  on_member: Callable | None = None, epoch_iter: Callable | None = None,
                  on_epoch: Callable | None = None, member_offset: int = 0):
    """Train `members` TCNs on `train_set` (seeds from `member_seed`); list of TrainResult.

    Member j gets `member_seed(cfg.seed, member_offset + j, fold, repeat)` (an offset gives a
    second, independent set of members, e.g. the student of self-training)."""
    from perception.train import train

    if members < 1:
        raise ValueError(f"members must be >= 1, got {members}")
    results = []
    for j in range(members):
        mcfg = dc.replace(cfg, seed=member_seed(cfg.seed, member_offset + j, fold, repeat))
        res = train(train_set, valid_set, tcn_config, mcfg, on_epoch=on_epoch,
                    epoch_iter=epoch_iter)
        results.append(res)
        if on_member:
            on_member(j, res)
    return results


def cross_validate(dataset: Dataset, tcn_config: TcnConfig, cfg, *, folds: int = 5,
                   members: int = 1, repeats: int = 1,
                   log: Callable[[str], None] | None = None,
                   unlabeled: Dataset | None = None,
                   pseudo_threshold: float | None = None, by_session: bool = False,
                   by_blocks: bool = False) -> dict:
    """Stratified k-fold CV of the recipe (see the module doc). Returns a JSON-able report.

    With `unlabeled` (and `pseudo_threshold`) the recipe is self-training
    (`perception.pseudo.self_train`), run whole inside each fold: the teacher trains on the
    fold's training part only, unlabelled copies of any labelled series are dropped, and the
    student is scored on the held-out fold.

    `by_session`: leave-one-session-out instead of stratified folds (`perception.data.
    session_folds`; `folds` is ignored, `repeats` must stay 1): each recording session is held
    out once and scored by a recipe trained on the other sessions only. Random folds put
    recordings of every session on both sides; this split says what a *new* session would see.

    `by_blocks`: `folds` blocked folds (`perception.data.blocked_kfold`; `repeats` must stay 1,
    the split is fixed): each run of consecutive recordings of one session and one label is cut
    into consecutive parts, so a held-out stroke's file-number neighbours (0.05 mm apart in the
    published sweep) are mostly held out with it, where stratified folds put them in training.
    """
    if cfg.select != "last":
        raise ValueError('cross-validation needs a fixed epoch count (TrainConfig.select = '
                         f'"last"), got select={cfg.select!r}')
    if dataset.labels is None:
        raise ValueError("cross-validation needs labelled series")
    if by_session and by_blocks:
        raise ValueError("by_session and by_blocks are two splits: ask for one")
    if by_session:
        if repeats != 1:  # (a repeat would score the very same split again)
            raise ValueError(f"repeats = {repeats}: leave-one-session-out has one split only "
                             "(repeats must be 1)")
        session_splits = session_folds(dataset.files)
        folds = len(session_splits)
    if by_blocks:
        if repeats != 1:
            raise ValueError(f"repeats = {repeats}: the blocked split is fixed, one split only "
                             "(repeats must be 1)")
        block_splits = blocked_kfold(dataset.files, dataset.labels, folds)  # (refused here)
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if (unlabeled is None) != (pseudo_threshold is None):
        raise ValueError("self-training needs both an unlabelled set and a pseudo-label "
                         f"threshold (got unlabeled={'set' if unlabeled is not None else None}, "
                         f"pseudo_threshold={pseudo_threshold})")
    if pseudo_threshold is not None:
        from perception.pseudo import check_threshold, self_train

        pseudo_threshold = check_threshold(pseudo_threshold)
        labelled_hashes = set(dataset.hashes)
    nc = tcn_config.n_classes
    n = tcn_config.n
    single, ensemble, rows = [], [], []
    # Out-of-fold ensemble probabilities of every series, per repeat (each series is held out
    # exactly once per repeat): which recordings the recipe misreads, not only how many.
    oof = np.full((repeats, len(dataset), nc), np.nan)
    oof_fold = np.full((repeats, len(dataset)), -1, dtype=np.int64)
    conf_single = np.zeros((nc, nc), dtype=np.int64)
    conf_ens = np.zeros((nc, nc), dtype=np.int64)
    # Per repeat: the pooled confusions above count every series once per repeat.
    conf_ens_by_repeat = np.zeros((repeats, nc, nc), dtype=np.int64)
    # Pooled correct/total per source folder (parent of each series file), single and ensemble.
    folder = [Path(f).parent.name for f in dataset.files]
    by_folder = {name: [0, 0, 0, 0] for name in dict.fromkeys(folder)}
    t0 = time.perf_counter()
    for r in range(repeats):
        if by_session:
            splits = [(tr, va) for _, tr, va in session_splits]
        elif by_blocks:
            splits = block_splits
        else:
            splits = stratified_kfold(dataset.labels, folds,
                                      seed=member_seed(cfg.seed, 10**6, 0, r))
        for f, (tr, va) in enumerate(splits):
            train_set, valid_set = dataset.subset(tr), dataset.subset(va)
            y = valid_set.labels + n
            sessions = valid_set.sessions()
            extra = {}
            if pseudo_threshold is None:
                results = train_members(train_set, valid_set, tcn_config, cfg, members,
                                        fold=f, repeat=r)
            else:
                st = self_train(train_set, valid_set, tcn_config, cfg, members, unlabeled,
                                pseudo_threshold, fold=f, repeat=r,
                                exclude_hashes=labelled_hashes)
                results = st.students
                teacher = member_probs([t.model for t in st.teachers], valid_set.series,
                                       sessions)
                extra = {"pseudo": st.pseudo.summary(),
                         "teacher_accuracy": float((teacher.mean(0).argmax(1) == y).mean())}
                if log:
                    log(f"repeat {r} fold {f}: teacher {100 * extra['teacher_accuracy']:.2f} %, "
                        f"{len(st.pseudo.dataset)} pseudo-labelled series kept")
            probs = member_probs([res.model for res in results], valid_set.series, sessions)
            accs = [float((p.argmax(1) == y).mean()) for p in probs]
            oof[r, va] = probs.mean(0)
            oof_fold[r, va] = f
            ens_pred = probs.mean(0).argmax(1)
            ens_acc = float((ens_pred == y).mean())
            for p in probs:
                conf_single += confusion_matrix(y, p.argmax(1), nc)
            conf_ens += confusion_matrix(y, ens_pred, nc)
            conf_ens_by_repeat[r] += confusion_matrix(y, ens_pred, nc)
            for i, gi in enumerate(va):
                cell = by_folder[folder[gi]]
                cell[0] += int(sum(p[i].argmax() == y[i] for p in probs))
                cell[1] += len(probs)
                cell[2] += int(ens_pred[i] == y[i])
                cell[3] += 1
            single.extend(accs)
            ensemble.append(ens_acc)
            if by_session:
                extra["session"] = session_splits[f][0]
                extra["valid_class_counts"] = np.bincount(y, minlength=nc).tolist()
                extra["ensemble_confusion"] = confusion_matrix(y, ens_pred, nc).tolist()
            rows.append({"repeat": r, "fold": f, "n_train": len(train_set),
                         "n_valid": len(valid_set), "member_accuracy": accs,
                         "ensemble_accuracy": ens_acc, **extra})
            if log:
                where = f"session {extra['session']}" if by_session else f"repeat {r} fold {f}"
                log(f"{where}: members "
                    + " ".join(f"{100 * a:.2f}" for a in accs)
                    + f" %, ensemble {100 * ens_acc:.2f} % ({time.perf_counter() - t0:.0f} s)")
    single_a, ens_a = np.array(single), np.array(ensemble)
    report = {
        "split": "session" if by_session else "blocks" if by_blocks else "stratified",
        "folds": folds, "members": members, "repeats": repeats, "n": len(dataset),
        "train_config": dc.asdict(cfg),
        "tcn_config": {k: v for k, v in tcn_config.to_dict().items()
                       if k not in ("channel_mean", "channel_std")},
        "single_mean": float(single_a.mean()), "single_std": float(single_a.std()),
        "ensemble_mean": float(ens_a.mean()), "ensemble_std": float(ens_a.std()),
        "by_folder": {name: {"single_accuracy": c[0] / c[1], "ensemble_accuracy": c[2] / c[3],
                             "n": c[3] // repeats} for name, c in by_folder.items()},
        "single_confusion": conf_single.tolist(), "ensemble_confusion": conf_ens.tolist(),
        "rows": rows, "seconds": round(time.perf_counter() - t0, 1),
        "predictions": _predictions(dataset, oof, oof_fold,
                                    [s for s, _, _ in session_splits] if by_session else None),
    }
    if repeats > 1:
        # p(z|s) counts must count each series once (`perception export --from-cv`).
        report["ensemble_confusion_by_repeat"] = conf_ens_by_repeat.tolist()
    if by_session:
        # Sessions differ in size (8 to 360 series): the pooled figure weights each series once.
        report["ensemble_pooled"] = float(np.trace(conf_ens) / conf_ens.sum())
    if pseudo_threshold is not None:
        report["pseudo_threshold"] = pseudo_threshold
        report["unlabeled_n"] = len(unlabeled)
        report["teacher_mean"] = float(np.mean([row["teacher_accuracy"] for row in rows]))
        report["pseudo_kept_mean"] = float(np.mean([row["pseudo"]["kept"] for row in rows]))
    return report


def _predictions(dataset: Dataset, oof: np.ndarray, oof_fold: np.ndarray,
                 held_sessions: list[str] | None) -> list[dict]:
    """One JSON-able row per series and repeat: its held-out fold (or held-out session), the
    true status, the ensemble's out-of-fold prediction and probabilities (statuses -n..n)."""
    n = (oof.shape[2] - 1) // 2
    sessions = dataset.sessions()
    out = []
    for r in range(oof.shape[0]):
        for i in range(len(dataset)):
            p = oof[r, i]
            f = int(oof_fold[r, i])
            out.append({"file": dataset.files[i], "session": sessions[i], "repeat": r,
                        "fold": held_sessions[f] if held_sessions else f,
                        "true": int(dataset.labels[i]), "predicted": int(p.argmax()) - n,
                        "p": [float(v) for v in p]})
    return out


def misread(report: dict) -> list[dict]:
    """The rows of `report["predictions"]` whose out-of-fold prediction is wrong."""
    return [row for row in report.get("predictions", []) if row["predicted"] != row["true"]]


# Strokes recorded within this many recordings of a stroke with another label (same session).
LABEL_CHANGE_WINDOW = 5


def label_change_split(predictions: list[dict], window: int = LABEL_CHANGE_WINDOW) -> dict | None:
    """Out-of-fold errors near a change of label in recording order and elsewhere.

    A stroke is "near" when its session holds a stroke with another true label whose recording
    number (`perception.data.recording_number`) is at most `window` away. The published
    sessions were recorded in blocks of one region each, stepping the offset (the study's
    0.05 mm sweep), so strokes near a change are the ones whose offset lies near a region
    boundary, if the blocks step in offset order (the published data do not say). Returns
    {"window", "near": [misread, n], "far": [misread, n]}, or None when no prediction row has a
    numbered file name."""
    from perception.data import recording_number

    numbered = [(recording_number(row["file"]), row) for row in predictions]
    numbered = [(num, row) for num, row in numbered if num is not None]
    if not numbered:
        return None
    by_session: dict[str, list[tuple[int, int]]] = {}
    for num, row in numbered:
        by_session.setdefault(row["session"], []).append((num, row["true"]))
    out = {"window": window, "near": [0, 0], "far": [0, 0]}
    for num, row in numbered:
        near = any(t != row["true"] and abs(k - num) <= window
                   for k, t in by_session[row["session"]])
        cell = out["near" if near else "far"]
        cell[0] += int(row["predicted"] != row["true"])
        cell[1] += 1
    return out


def write_predictions(report: dict, path, path_of: Callable[[str], str] = str) -> None:
    """`report["predictions"]` as CSV: file, session, repeat, fold, true, predicted, p_<status>
    (`path_of` spells each file's path)."""
    import csv

    rows = report["predictions"]
    nc = len(rows[0]["p"]) if rows else 0
    n = (nc - 1) // 2
    # (a file path that is no UTF-8, `lat\xe4n`: lone surrogates in Python, written as the
    # escape `\udce4`, not refused after the whole cross-validation)
    with open(path, "w", newline="", encoding="utf-8", errors="backslashreplace") as fh:
        w = csv.writer(fh)
        w.writerow(["file", "session", "repeat", "fold", "true", "predicted"]
                   + [f"p_{s:+d}" for s in range(-n, n + 1)])
        for row in rows:
            w.writerow([path_of(row["file"]), row["session"], row["repeat"], row["fold"],
                        row["true"], row["predicted"]] + [f"{v:.4f}" for v in row["p"]])


def format_cv(report: dict) -> str:
    k = report["members"]
    by_session = report.get("split") == "session"
    if by_session:
        head = f"leave-one-session-out CV ({report['folds']} sessions)"
    elif report.get("split") == "blocks":
        head = (f"{report['folds']}-fold blocked CV (runs of one session and label cut into "
                "consecutive parts)")
    else:
        head = f"{report['folds']}-fold stratified CV x {report['repeats']} repeat(s)"
    lines = [f"{head} on {report['n']} series, {k} member(s) per fold "
             f"({report['seconds']:.0f} s):",
             f"  single TCN: {100 * report['single_mean']:.2f} % +- "
             f"{100 * report['single_std']:.2f} (over {len(report['rows']) * k} models)"]
    if k > 1:
        lines.append(f"  ensemble of {k}: {100 * report['ensemble_mean']:.2f} % +- "
                     f"{100 * report['ensemble_std']:.2f} (over {len(report['rows'])} folds)")
    if "pseudo_threshold" in report:
        lines.append(f"  self-training: teacher {100 * report['teacher_mean']:.2f} % (mean over "
                     f"folds), {report['pseudo_kept_mean']:.0f} of {report['unlabeled_n']} "
                     f"unlabelled series pseudo-labelled per fold (top probability >= "
                     f"{report['pseudo_threshold']})")
    if by_session:
        lines.append(f"  pooled over series: ensemble {100 * report['ensemble_pooled']:.2f} %")
        for row in report["rows"]:
            teacher = (f", teacher {100 * row['teacher_accuracy']:.2f} %"
                       if "teacher_accuracy" in row else "")
            lines.append(f"  session {row['session']} ({row['n_valid']} series, per status "
                         f"{row['valid_class_counts']}): ensemble "
                         f"{100 * row['ensemble_accuracy']:.2f} %{teacher}")
    for name, c in report.get("by_folder", {}).items():
        lines.append(f"  {name} ({c['n']} series): single {100 * c['single_accuracy']:.2f} %"
                     + (f", ensemble {100 * c['ensemble_accuracy']:.2f} %" if k > 1 else ""))
    if "predictions" in report:
        wrong = misread(report)
        near = sum(abs(row["predicted"] - row["true"]) == 1 for row in wrong)
        lines.append(f"  misread out of fold: {len(wrong)} of {len(report['predictions'])} "
                     f"({near} to a neighbouring region)")
        split = label_change_split(report["predictions"])
        if split is not None:
            (wn, nn), (wf, nf) = split["near"], split["far"]
            lines.append(f"  within {split['window']} recordings of a change of label (same "
                         f"session, file-number order): {wn} misread of {nn}; further away: "
                         f"{wf} of {nf}")
    return "\n".join(lines)
