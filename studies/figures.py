"""PNG figures of a study: the study's Fig. 7 A–F for both variants, and the headline plots.

Every function takes the pure series of `studies.summary` and writes one PNG (Agg backend, no
display). Panels follow the study's Fig. 7: A memory revisions per iteration, B perception vs
memory accuracy, C reliability of correct / incorrect / all estimates, D stopped tests and their
success rate, E mean absolute status error, F cumulative success rate.
"""

from pathlib import Path

import numpy as np

PANELS = {
    "A": "memory revisions of the perception",
    "B": "perception vs memory accuracy",
    "C": "reliability of the estimates",
    "D": "stopped tests and their success rate",
    "E": "mean absolute status error (MAE)",
    "F": "cumulative success rate",
}

LABELS = {"with_memory": "with memory", "without_memory": "without memory",
          "bayes_stop": "Bayes-optimal stop"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _upto(series):
    """Iterations up to the last with strokes (at least 1)."""
    strokes = np.asarray(series["strokes"])
    last = int(np.max(np.flatnonzero(strokes > 0))) + 1 if np.any(strokes > 0) else 1
    return np.asarray(series["iteration"][:last]), last


# Per-iteration proportions from fewer strokes than this are drawn hollow: a late iteration
# reached by one stuck trial swings between 0 and 1 and must not read as a trend.
FEW_STROKES = 10


def _mark_few(ax, it, y, counts):
    """Hollow markers where a proportion or mean `y` rests on fewer than FEW_STROKES `counts`
    (its own: strokes, stops or incorrect estimates); the legend names it once per axes."""
    few = (np.asarray(counts) < FEW_STROKES) & np.isfinite(y)
    if few.any():
        label = f"from < {FEW_STROKES} samples"
        ax.plot(it[few], y[few], "o", mfc="white", mec="black", ms=7, zorder=5,
                label=None if label in ax.get_legend_handles_labels()[1] else label)


def draw_panel(ax, letter, series, gamma_target=None, upto=None):
    """One Fig. 7 panel of one variant; `upto`: iterations shown (default: up to the last with
    strokes), the same for every variant of a figure."""
    it, k = _upto(series)
    if upto is not None:
        k = min(int(upto), len(series["iteration"]))
        it = np.asarray(series["iteration"][:k])
    g = {key: np.asarray(v[:k], dtype=float) for key, v in series.items() if key != "iteration"}
    if letter == "A":
        if not np.any(g["revisions"] > 0):
            ax.text(0.5, 0.5, "no revisions (ŝ = z without memory)" if np.all(
                np.isnan(g["reliability_all"])) else "no revisions", ha="center", va="center",
                transform=ax.transAxes)
        ax.bar(it, g["revisions"], color="tab:blue", label="revisions (count)")
        ax.set_ylabel("revised perceptions")
        ax2 = ax.twinx()
        ax2.plot(it, g["mean_abs_revision"], "o-", color="tab:red", label="mean |revision|")
        ax2.set_ylabel("mean |ŝ − z| of revisions", color="tab:red")
        ax2.set_ylim(0, max(3.0, np.nanmax(np.r_[g["mean_abs_revision"], 0]) * 1.1))
    elif letter == "B":
        ax.plot(it, g["perception_accuracy"], "s--", label="perception z")
        ax.plot(it, g["memory_accuracy"], "o-", label="memory ŝ")
        _mark_few(ax, it, g["memory_accuracy"], g["strokes"])
        ax.set_ylabel("accuracy")
        ax.set_ylim(0, 1.05)
    elif letter == "C":
        if np.all(np.isnan(g["reliability_all"])):
            ax.text(0.5, 0.5, "no reliability (γ undefined\nwithout memory)", ha="center",
                    va="center", transform=ax.transAxes)
        else:
            ax.plot(it, g["reliability_correct"], "o-", label="correct estimates")
            ax.plot(it, g["reliability_incorrect"], "x--", label="incorrect estimates")
            ax.plot(it, g["reliability_all"], "s:", label="all estimates")
            _mark_few(ax, it, g["reliability_all"], g["strokes"])
            if "incorrect_estimates" in g:  # (a summary written before it counted them)
                _mark_few(ax, it, g["reliability_incorrect"], g["incorrect_estimates"])
            if gamma_target is not None:
                ax.axhline(gamma_target, color="grey", lw=0.8, label=f"γ target {gamma_target}")
        ax.set_ylabel("mean reliability γ")
        ax.set_ylim(0, 1.05)
    elif letter == "D":
        ax.bar(it, g["stopped"], color="tab:green", label="stopped tests")
        ax.set_ylabel("stopped tests")
        ax2 = ax.twinx()
        ax2.plot(it, g["stopped_success_rate"], "o-", color="tab:purple",
                 label="success rate of stops")
        ax2.set_ylabel("success rate of stops", color="tab:purple")
        _mark_few(ax2, it, g["stopped_success_rate"], g["stopped"])
        ax2.set_ylim(0, 1.05)
    elif letter == "E":
        ax.plot(it, g["mae"], "o-")
        ax.set_ylabel("MAE of |s| (regions)")
        ax.set_ylim(bottom=0)
    elif letter == "F":
        ax.plot(it, g["cumulative_success_rate"], "o-")
        ax.set_ylabel("cumulative success rate")
        ax.set_ylim(0, 1.05)
    ax.set_xlabel("iteration")
    ax.set_xticks(it)
    ax.grid(alpha=0.3)
    if letter in ("B", "C") and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="lower right")


def _common_upto(per_variant) -> int:
    """Iterations to show in every column: up to the last with strokes in any variant."""
    return max(_upto(series)[1] for series in per_variant.values())


def fig7_panel(letter, per_variant, path, gamma_target=None):
    """One Fig. 7 panel, the variants side by side."""
    plt = _plt()
    names = list(per_variant)
    fig, axes = plt.subplots(1, len(names), figsize=(4.8 * len(names), 3.4), squeeze=False)
    upto = _common_upto(per_variant)
    for ax, v in zip(axes[0], names, strict=True):
        draw_panel(ax, letter, per_variant[v], gamma_target, upto)
        ax.set_title(f"{letter}: {LABELS.get(v, v)}", fontsize=10)
    fig.suptitle(f"Fig. 7{letter} — {PANELS[letter]}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def fig7_grid(per_variant, path, gamma_target=None):
    """All six panels: rows A–F, one column per variant."""
    plt = _plt()
    names = list(per_variant)
    fig, axes = plt.subplots(6, len(names), figsize=(5.0 * len(names), 19), squeeze=False)
    upto = _common_upto(per_variant)
    for r, letter in enumerate(PANELS):
        for c, v in enumerate(names):
            draw_panel(axes[r][c], letter, per_variant[v], gamma_target, upto)
            axes[r][c].set_title(f"{letter}: {PANELS[letter]} — {LABELS.get(v, v)}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def false_stop_vs_offset(by_offset, analysis_steps, region_edges, path, title):
    """False-stop rate per initial-offset bin (with CP 95 % band) vs the exact analysis.

    `by_offset`: {variant: summary.false_stop_by_offset(...)}; `analysis_steps`: {variant:
    [(lo, hi, p_false_stop), ...]} per region (the model's constant rate over each region).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4))
    colors = {"with_memory": "tab:blue", "without_memory": "tab:orange"}
    for v, b in by_offset.items():
        c = colors.get(v)
        ax.step(b["centres"], b["rate"], where="mid", color=c, label=f"measured, {LABELS.get(v, v)}")
        ax.fill_between(b["centres"], b["lo"], b["hi"], step="mid", color=c, alpha=0.10, lw=0)
        for k, (lo, hi, p) in enumerate(analysis_steps.get(v, [])):
            ax.hlines(p, lo, hi, colors=c, linestyles="--", lw=1.5,
                      label=f"exact analysis, {LABELS.get(v, v)}" if k == 0 else None)
    for e in region_edges:
        ax.axvline(e, color="grey", lw=0.5)
    ax.set_xlabel("initial offset e₀ (mm)")
    ax.set_ylabel("false-stop rate (symlog: linear below 1e-3)")
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_ylim(bottom=0)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def false_stop_within_region(within, path, analysis_mean=None):
    """False-stop rate vs the position of e₀ inside its region (pooled outside M, and M)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), squeeze=False)
    colors = {"with_memory": "tab:blue", "without_memory": "tab:orange"}
    for ax, part in zip(axes[0], ("outside_M", "M"), strict=True):
        for v, w in within.items():
            b = w[part]
            c = colors.get(v)
            ax.plot(b["centres"], b["rate"], "o-", color=c, label=LABELS.get(v, v))
            ax.fill_between(b["centres"], b["lo"], b["hi"], color=c, alpha=0.15)
            if analysis_mean and v in analysis_mean and analysis_mean[v].get(part) is not None:
                ax.axhline(analysis_mean[v][part], color=c, ls="--", lw=1,
                           label=f"exact analysis, {LABELS.get(v, v)}")
        ax.set_xlabel("position of e₀ within its region (0 = left edge, 1 = right edge)")
        ax.set_ylabel("false-stop rate")
        ax.set_title("the regions outside M, pooled" if part == "outside_M" else "region M")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
