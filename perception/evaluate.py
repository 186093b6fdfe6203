"""Evaluation of a classifier on a labelled set: accuracy, confusion, per-class figures.

Confusion matrices put the true status on rows and the predicted status on columns, both
ordered -n..n (L3 L2 L1 M R1 R2 R3 for n = 3, the study's Table 1 order).
"""

from pathlib import Path

import numpy as np


class NoContactWarning(UserWarning):
    """Series of a labelled folder that saw no contact (`no_contact_series`): scored as given,
    though the rig and `simulate` would refuse such a stroke."""


def no_contact_series(ds, min_peak_counts: float) -> list[tuple[int, float]]:
    """(index, peak |counts|) of each series of Dataset `ds` (raw counts, as the loaders give
    them unless asked to normalise) that saw no contact by the rule the rig's driver and
    `simulate`'s perception refuse a stroke by (`perception.system.no_contact`:
    hardware.min_stroke_peak_counts; 0 = off): rest noise, read by the TCN as M, under whatever
    label. The published series are zeroed counts, as the driver's strokes are. The peak is over
    the samples the loader keeps, the first T and `Dataset.tail` (the length policy's padding
    repeats a sample, so it adds no peak): at the default T = 66, every published recording
    whole (58-75 samples); the model reads the first T."""
    from perception.system import no_contact, stroke_peak

    if not min_peak_counts > 0 or not len(ds):
        return []
    kept = np.concatenate([ds.series, ds.tail], axis=1)
    return [(i, stroke_peak(x)) for i, x in enumerate(kept)
            if no_contact(i, x, min_peak_counts)]


def no_contact_text(files, peaks, min_peak_counts: float, shown: int = 5) -> str:
    """'their largest |counts| stays below ...: a.txt (peak 8.4), ...', what the warnings and
    errors on a folder's series that saw no contact (`no_contact_series`) say after their
    count; the first `shown` files named."""
    names = ", ".join(f"{f} (peak {p:.1f})"
                      for f, p in list(zip(files, peaks, strict=True))[:shown])
    return ("their largest |counts| stays below "
            f"hardware.min_stroke_peak_counts = {min_peak_counts:g}, the rule by which the rig "
            f"and `simulate` refuse a stroke (every published stroke peaks at 55 or more): "
            f"{names}{', ...' if len(files) > shown else ''}")


def no_contact_tally(dead_labels, labels, n: int):
    """(tally, most) of the series that saw no contact (`no_contact_series`) per status -n..n:
    tally[s] = (those of status s, every series of status s) with `labels` every series'
    label and `dead_labels` those of the series that saw none; `most`: the statuses more than
    half of whose series saw none (a dataset cannot teach such a region, a bank draws a thin
    sample of it). `tally_text` words a tally."""
    labels = [int(x) for x in labels]
    dead_labels = [int(x) for x in dead_labels]
    tally = {s: (dead_labels.count(s), labels.count(s)) for s in range(-n, n + 1)}
    return tally, [s for s, (dead, total) in tally.items() if dead > total / 2]


def tally_text(tally, statuses, n: int) -> str:
    """'M 2 of 12, R1 7 of 12': `no_contact_tally`'s counts of `statuses`, by region name."""
    names = dict(zip(range(-n, n + 1), status_names(n), strict=True))
    return ", ".join(f"{names[s]} {tally[s][0]} of {tally[s][1]}" for s in statuses)


def status_names(n: int):
    return [f"L{-s}" if s < 0 else ("M" if s == 0 else f"R{s}") for s in range(-n, n + 1)]


def status_labels(n: int):
    """Each status -n..n with its region's name, as messages and the model card write it:
    '-3 (L3)', ..., '+0 (M)', ..., '+3 (R3)'."""
    return [f"{s:+d} ({name})" for s, name in zip(range(-n, n + 1), status_names(n), strict=True)]


def confusion_matrix(true_idx, pred_idx, n_classes: int) -> np.ndarray:
    """(n_classes, n_classes) int counts; inputs are class indices 0..n_classes-1."""
    true_idx = np.asarray(true_idx, dtype=np.int64)
    pred_idx = np.asarray(pred_idx, dtype=np.int64)
    if true_idx.shape != pred_idx.shape:
        raise ValueError(f"true {true_idx.shape} and predicted {pred_idx.shape} differ in shape")
    for name, a in (("true", true_idx), ("predicted", pred_idx)):
        if a.size and (a.min() < 0 or a.max() >= n_classes):
            raise ValueError(f"{name} class index outside 0..{n_classes - 1}")
    conf = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(conf, (true_idx, pred_idx), 1)
    return conf


def per_class_accuracy(conf: np.ndarray) -> np.ndarray:
    """Recall of each true class (nan where a class has no series)."""
    conf = np.asarray(conf, dtype=np.float64)
    rows = conf.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(rows > 0, np.diag(conf) / rows, np.nan)


def per_class_precision_f1(conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(precision, F1) per class of a confusion matrix (rows = true, columns = predicted); nan
    where a class is never predicted (precision) or neither true nor predicted (F1)."""
    conf = np.asarray(conf, dtype=np.float64)
    tp = np.diag(conf)
    rows, cols = conf.sum(axis=1), conf.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(cols > 0, tp / cols, np.nan)
        f1 = np.where(rows + cols > 0, 2 * tp / (rows + cols), np.nan)
    return precision, f1


def macro_f1(conf: np.ndarray) -> float:
    """Mean F1 over the classes present in the truth (absent classes are left out)."""
    conf = np.asarray(conf, dtype=np.float64)
    tp = np.diag(conf)
    rows = conf.sum(axis=1)
    cols = conf.sum(axis=0)
    present = rows > 0
    if not present.any():
        return float("nan")
    denom = rows + cols
    f1 = np.where(denom > 0, 2 * tp / np.where(denom > 0, denom, 1), 0.0)
    return float(f1[present].mean())


def evaluate(classifier, dataset) -> dict:
    """Figures of `classifier` (a perception.model.Classifier) on a labelled Dataset."""
    if dataset.labels is None:
        raise ValueError("evaluation needs a labelled folder (index.txt)")
    n = classifier.n
    if dataset.n != n:
        raise ValueError(f"data labels are -{dataset.n}..{dataset.n} but the model has "
                         f"statuses -{n}..{n}")
    from perception.data import DataError, session_named_by
    from perception.model import OutputNotFinite, predict_loaded

    session_list = dataset.sessions()
    try:
        z, probs = predict_loaded(classifier, dataset.series, session_list)
    except OutputNotFinite as e:
        files = ", ".join(dataset.files[i] for i in e.indices[:5])
        more = f" and {len(e.indices) - 5} more" if len(e.indices) > 5 else ""
        raise DataError(f"{files}{more}: {str(e).partition(': ')[2]}") from None
    conf = confusion_matrix(dataset.labels + n, z + n, 2 * n + 1)
    wrong = np.flatnonzero(z != dataset.labels)
    acc = float(np.trace(conf) / max(1, conf.sum()))
    # Accuracy per recording session (perception.data.session_of): a model is much better on
    # sessions it trained on than on a new one (default model card), so a low session stands out.
    # "map": which labels a session was read in (its own map, the anchor's scale for a session
    # the model never trained on, or the one scale of a model without session maps); "named_by":
    # a published `YYMMDD-N.txt` name or, for any other name, the folder (data.session_of).
    sessions = np.array(session_list)
    ok = z == dataset.labels
    known = classifier.known_sessions() if hasattr(classifier, "known_sessions") else set()
    by_session = {}
    for name in sorted(set(sessions.tolist())):
        members = np.flatnonzero(sessions == name)
        by_session[str(name)] = {
            "n": int(members.size), "accuracy": float(ok[members].mean()),
            "map": ("own" if name in known else "anchor") if known else "single scale",
            "named_by": sorted({session_named_by(dataset.files[i]) for i in members})}
    # Files whose values repeat an earlier listed file's: each is scored (a measurer's n is the
    # index's line count); identical values under two labels cannot both be read right.
    first_of: dict = {}
    identical, conflicts = 0, []
    for i, digest in enumerate(dataset.hashes or []):
        if digest in first_of:
            identical += 1
            j = first_of[digest]
            if dataset.labels[i] != dataset.labels[j]:
                conflicts.append([dataset.files[i], int(dataset.labels[i]), dataset.files[j],
                                  int(dataset.labels[j])])
        else:
            first_of[digest] = i
    return {
        "n": int(len(dataset)),
        "accuracy": acc,
        "confusion": conf.tolist(),
        "repaired_nan": int(dataset.repaired_nan),
        "statuses": list(range(-n, n + 1)),
        "per_class_accuracy": [None if np.isnan(v) else float(v)
                               for v in per_class_accuracy(conf)],
        **{key: [None if np.isnan(v) else float(v) for v in values]
           for key, values in zip(("per_class_precision", "per_class_f1"),
                                  per_class_precision_f1(conf), strict=True)},
        "macro_f1": macro_f1(conf),
        "padded": int(np.sum(dataset.padded)),
        "duplicates_dropped": len(dataset.duplicates),
        "identical_files": identical,
        "identical_label_conflicts": conflicts,
        "by_session": by_session,
        "misclassified": [{"file": dataset.files[i], "true": int(dataset.labels[i]),
                           "predicted": int(z[i]), "p": float(probs[i].max())} for i in wrong],
    }


def format_report(result: dict, title: str = "") -> str:
    n = (len(result["statuses"]) - 1) // 2
    names = status_names(n)
    lines = []
    if title:
        lines.append(title)
    lines.append(f"series: {result['n']}  accuracy: {100 * result['accuracy']:.2f} %  "
                 f"macro-F1: {result['macro_f1']:.4f}  NaN samples repaired: "
                 f"{result['repaired_nan']}  padded: {result['padded']}")
    if result.get("duplicates_dropped"):
        lines.append(f"identical series kept once: {result['duplicates_dropped']} duplicate "
                     "file(s) not counted (same values as another listed file)")
    if result.get("identical_files"):
        lines.append(f"identical series: {result['identical_files']} file(s) repeat the values "
                     "of another listed file, each scored (--deduplicate counts them once)")
    for f, lab, g, other in result.get("identical_label_conflicts", [])[:5]:
        lines.append(f"  identical values, two labels: {f} ({lab:+d}) and {g} ({other:+d}): "
                     "one of them is necessarily misread")
    lines.append("confusion (rows = true, columns = predicted):")
    lines.append("      " + "".join(f"{s:>6}" for s in names)
                 + "     recall  precision      F1")
    # (results written before precision/F1 were recorded: recall alone)
    none = [None] * len(names)
    for name, row, acc, prec, f1 in zip(names, result["confusion"], result["per_class_accuracy"],
                                        result.get("per_class_precision", none),
                                        result.get("per_class_f1", none), strict=True):
        def pct(v):
            return "        -" if v is None else f"{100 * v:7.2f} %"
        lines.append(f"{name:>6}" + "".join(f"{v:>6}" for v in row) + "  " + pct(acc)
                     + "  " + pct(prec) + "  " + ("     -" if f1 is None else f"{f1:6.4f}"))
    sessions = result.get("by_session", {})
    if sessions:
        def label(c):
            where = "" if c.get("named_by", ["file name"]) == ["file name"] else ", by folder"
            return f"{c.get('map', 'single scale')}{where}"
        lines.append("per recording session (series, labels read in): " + ", ".join(
            f"{name or '(no name)'} {100 * c['accuracy']:.1f} % ({c['n']}, {label(c)})"
            for name, c in sessions.items()))
        if any(c.get("map") == "anchor" for c in sessions.values()):
            lines.append("  anchor = a session the model has no map for, read on its anchor "
                         "session's scale; the session is the YYMMDD of a `YYMMDD-N.txt` file "
                         "name, else the folder's name")
    for m in result["misclassified"][:20]:
        lines.append(f"  wrong: {m['file']} true {m['true']:+d} predicted {m['predicted']:+d} "
                     f"(p={m['p']:.2f})")
    if len(result["misclassified"]) > 20:
        lines.append(f"  ... {len(result['misclassified']) - 20} more")
    return "\n".join(lines)


def write_heatmap(conf, path, title: str = "") -> None:
    """Confusion heat map PNG, row-normalised colours, counts printed in the cells; in the
    format `path`'s extension names (PNG without one). Written in one piece
    (`twin.cli_common.atomic_output`): a full disk or an interrupt while it is drawn or saved
    leaves the earlier file as it was, never a cut one; an OSError names `path`."""
    from matplotlib.figure import Figure  # (no pyplot: the caller's backend stays as it is)

    from twin.cli_common import atomic_output

    conf = np.asarray(conf)
    n = (conf.shape[0] - 1) // 2
    names = status_names(n)
    rows = conf.sum(axis=1, keepdims=True)
    frac = np.divide(conf, np.where(rows > 0, rows, 1))
    fig = Figure(figsize=(5.2, 4.4), dpi=120)
    ax = fig.subplots()
    im = ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
    for i in range(conf.shape[0]):
        for j in range(conf.shape[1]):
            if conf[i, j]:
                ax.text(j, i, str(conf[i, j]), ha="center", va="center",
                        color="white" if frac[i, j] > 0.5 else "black", fontsize=8)
    ax.set_xticks(range(len(names)), names)
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("perceived status z")
    ax.set_ylabel("true status s")
    if title:
        ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="row fraction")
    fig.tight_layout()
    # (a file object has no extension to tell matplotlib the format: the name's, else PNG;
    # atomic_output makes the folders, as `perception export` does)
    fmt = Path(path).suffix[1:].lower() or "png"
    with atomic_output(path, "wb") as f:
        fig.savefig(f, format=fmt)
