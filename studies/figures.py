"""PNG figures of a study: the study's Fig. 7 A–F for both variants, and the headline plots.

Every function takes the pure series of `studies.summary` and writes one PNG (Agg backend, no
display), in one piece (`_save`). Panels follow the study's Fig. 7: A memory revisions per
iteration, B perception vs memory accuracy, C reliability of correct / incorrect / all
estimates, D stopped tests and their success rate, E mean absolute status error, F cumulative
success rate.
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


def _subplots(*grid, figsize, **kwargs):
    """(Figure, axes) drawn off-screen without pyplot: the process's matplotlib backend (a
    notebook's inline one) stays as it was (`matplotlib.use("Agg")` switched it for good)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **kwargs)


def _save(fig, path, dpi) -> Path:
    """`fig` as a PNG at `path`, in one piece (twin.cli_common.atomic_output): a full disk left
    a cut figure in place of the complete one (a report rewritten by --resume), and its error
    named the study's folder, not the figure."""
    from twin.cli_common import atomic_output

    with atomic_output(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    return Path(path)


def _upto(series):
    """Iterations up to the last with strokes (at least 1)."""
    strokes = np.asarray(series["strokes"])
    last = int(np.max(np.flatnonzero(strokes > 0))) + 1 if np.any(strokes > 0) else 1
    return np.asarray(series["iteration"][:last]), last


# Every per-iteration proportion or mean of Fig. 7 from fewer samples than this is drawn hollow,
# each by its own count (strokes, revisions, correct / incorrect estimates, stops, trials): a
# late iteration reached by one stuck trial swings between 0 and 1 and must not read as a trend.
FEW_STROKES = 10
# One colour per variant in the false-stop figures: a variant's measured curve and its analysis
# line share it, and no two variants of a figure do (`variant_colors`).
VARIANT_COLORS = {"with_memory": "tab:blue", "without_memory": "tab:orange",
                  "bayes_stop": "tab:green"}
PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
           "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def variant_colors(names) -> dict:
    """{variant: colour} for the variants of one figure. A policy of reliability.memory.POLICIES
    has its own colour in every figure (VARIANT_COLORS, then PALETTE's others in POLICIES'
    order); any other name the first PALETTE colour no variant of `names` has (the palette
    repeats past its 10 colours)."""
    from reliability.memory import POLICIES

    fixed = dict(VARIANT_COLORS)
    spare = [c for c in PALETTE if c not in fixed.values()]
    for k, v in enumerate(v for v in POLICIES if v not in VARIANT_COLORS):
        fixed[v] = spare[k % len(spare)]
    names = list(dict.fromkeys(names))
    out = {v: fixed[v] for v in names if v in fixed}
    for v in names:
        if v not in out:
            unused = [c for c in PALETTE if c not in out.values()]
            out[v] = unused[0] if unused else PALETTE[len(out) % len(PALETTE)]
    return out


def _mark_few(ax, it, y, counts):
    """Hollow markers where a proportion or mean `y` rests on fewer than FEW_STROKES `counts`
    (its own: strokes, stops or incorrect estimates); the legend names it once per axes."""
    few = (np.asarray(counts) < FEW_STROKES) & np.isfinite(y)
    if few.any():
        label = f"from < {FEW_STROKES} samples"
        ax.plot(it[few], y[few], "o", mfc="white", mec="black", ms=7, zorder=5,
                label=None if label in ax.get_legend_handles_labels()[1] else label)


def _trials_of(g) -> float:
    """The trials the cumulative success rate is over (`summary.per_iteration`: correct stops
    so far / every trial), read back from the series: correct stops / that rate where any trial
    stopped correctly; else the trials with a stroke (those that faulted before their first
    stroke are in neither series), a lower bound."""
    if "stopped" in g and "stopped_success_rate" in g:
        good = np.cumsum(np.rint(np.nan_to_num(g["stopped"] * g["stopped_success_rate"])))
        rate = g["cumulative_success_rate"]
        known = np.flatnonzero(np.isfinite(rate) & (rate > 0))
        if known.size:
            j = known[-1]
            return float(np.rint(good[j] / rate[j]))
    return float(g["strokes"][0])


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
        _mark_few(ax2, it, g["mean_abs_revision"], g["revisions"])
        ax2.set_ylim(0, max(3.0, np.nanmax(np.r_[g["mean_abs_revision"], 0]) * 1.1))
    elif letter == "B":
        ax.plot(it, g["perception_accuracy"], "s--", label="perception z")
        ax.plot(it, g["memory_accuracy"], "o-", label="memory ŝ")
        _mark_few(ax, it, g["perception_accuracy"], g["strokes"])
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
                _mark_few(ax, it, g["reliability_correct"],
                          g["strokes"] - g["incorrect_estimates"])
                _mark_few(ax, it, g["reliability_incorrect"], g["incorrect_estimates"])
            elif "memory_accuracy" in g:  # the correct estimates: accuracy × strokes
                _mark_few(ax, it, g["reliability_correct"],
                          np.rint(np.nan_to_num(g["memory_accuracy"]) * g["strokes"]))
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
        # (over the trials with a stroke so far, each keeping its last status: every trial
        # with a stroke made one at iteration 0)
        _mark_few(ax, it, g["mae"], np.full(len(it), g["strokes"][0]))
        ax.set_ylabel("MAE of |s| (regions)")
        ax.set_ylim(bottom=0)
    elif letter == "F":
        ax.plot(it, g["cumulative_success_rate"], "o-")
        _mark_few(ax, it, g["cumulative_success_rate"], np.full(len(it), _trials_of(g)))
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
    names = list(per_variant)
    fig, axes = _subplots(1, len(names), figsize=(4.8 * len(names), 3.4), squeeze=False)
    upto = _common_upto(per_variant)
    for ax, v in zip(axes[0], names, strict=True):
        draw_panel(ax, letter, per_variant[v], gamma_target, upto)
        ax.set_title(f"{letter}: {LABELS.get(v, v)}", fontsize=10)
    fig.suptitle(f"Fig. 7{letter} — {PANELS[letter]}", fontsize=11)
    fig.tight_layout()
    return _save(fig, path, 110)


def fig7_grid(per_variant, path, gamma_target=None):
    """All six panels: rows A–F, one column per variant."""
    names = list(per_variant)
    fig, axes = _subplots(6, len(names), figsize=(5.0 * len(names), 19), squeeze=False)
    upto = _common_upto(per_variant)
    for r, letter in enumerate(PANELS):
        for c, v in enumerate(names):
            draw_panel(axes[r][c], letter, per_variant[v], gamma_target, upto)
            axes[r][c].set_title(f"{letter}: {PANELS[letter]} — {LABELS.get(v, v)}", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, 90)


def _runs(mask):
    """(start, stop) of each run of consecutive True entries of `mask` (stop exclusive)."""
    m = np.r_[False, np.asarray(mask, dtype=bool), False]
    d = np.flatnonzero(np.diff(m.astype(int)))
    return list(zip(d[::2], d[1::2], strict=True))


def _point_with_ci(ax, x, rate, lo, hi, color, label, marker="o"):
    """One measured rate at `x` with its CP 95 % interval as an error bar (a lone bin: a
    stair or band of one point draws nothing)."""
    ax.errorbar([x], [rate], yerr=[[max(rate - lo, 0.0)], [max(hi - rate, 0.0)]], fmt=marker,
                color=color, capsize=4, ms=6, label=label)


def draw_false_stop_vs_offset(ax, by_offset, analysis_steps, region_edges):
    """The false-stop-vs-offset plot on `ax` (see `false_stop_vs_offset`).

    Each bin is drawn over its own edges (`stairs`: the outer bins at full width) with its CP
    band; bins without trials are gaps, not a [0, 1] band. A study from one fixed offset (one
    bin of zero width, and analysis steps with lo == hi) is a point with its error bar and a
    marker for the analysis."""
    single = []  # the x of zero-width bins (a fixed-offset study), for the x limits
    colors = variant_colors(list(by_offset) + list(analysis_steps))
    for v, b in by_offset.items():
        c = colors[v]
        label = f"measured, {LABELS.get(v, v)}"
        edges = np.asarray(b["edges"], dtype=float)
        n = np.asarray(b["n"])
        rate, lo, hi = (np.asarray(b[key], dtype=float) for key in ("rate", "lo", "hi"))
        if len(edges) == 2 and edges[1] <= edges[0]:
            if n[0] > 0:
                _point_with_ci(ax, edges[0], rate[0], lo[0], hi[0], c, label)
            single.append(edges[0])
        else:
            runs = _runs(n > 0)
            for a, z in runs:
                ax.stairs(rate[a:z], edges[a:z + 1], baseline=None, color=c, lw=1.5,
                          label=label if (a, z) == runs[0] else None)
                ax.stairs(hi[a:z], edges[a:z + 1], baseline=lo[a:z], fill=True, color=c,
                          alpha=0.10, lw=0)
        for k, (lo_mm, hi_mm, p) in enumerate(analysis_steps.get(v, [])):
            alabel = f"exact analysis, {LABELS.get(v, v)}" if k == 0 else None
            if hi_mm > lo_mm:
                ax.hlines(p, lo_mm, hi_mm, colors=c, linestyles="--", lw=1.5, label=alabel)
            else:  # the analysis at one offset: a marker beside the measured point
                ax.plot([lo_mm], [p], "D", mfc="none", mec=c, mew=1.5, ms=9, ls="none",
                        label=alabel)
                single.append(lo_mm)
    for e in region_edges:
        ax.axvline(e, color="grey", lw=0.5)
    if single and not region_edges:
        x = float(np.mean(single))
        ax.set_xlim(x - 0.25, x + 0.25)


def false_stop_vs_offset(by_offset, analysis_steps, region_edges, path, title):
    """False-stop rate per initial-offset bin (with CP 95 % band) vs the exact analysis.

    `by_offset`: {variant: summary.false_stop_by_offset(...)}; `analysis_steps`: {variant:
    [(lo, hi, p_false_stop), ...]} per region (the model's constant rate over each region; one
    step with lo == hi for a study from one fixed offset).
    """
    fig, ax = _subplots(figsize=(9, 4))
    draw_false_stop_vs_offset(ax, by_offset, analysis_steps, region_edges)
    ax.set_xlabel("initial offset e₀ (mm)")
    ax.set_ylabel("false-stop rate, trials without a fault\n(symlog: linear below 1e-3)",
                  fontsize=9)
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_ylim(bottom=0)
    ax.set_title(title, fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path, 110)


def draw_false_stop_within_region(ax, part, within, analysis_mean=None):
    """One panel of `false_stop_within_region` on `ax`: `part` is "outside_M" or "M". Bins
    without trials are left out (a gap, not a [0, 1] band); a lone bin is a point with its
    error bar."""
    drawn = False
    colors = variant_colors(within)
    for v, w in within.items():
        b = w[part]
        c = colors[v]
        x = np.asarray(b["centres"], dtype=float)
        rate, lo, hi = (np.asarray(b[key], dtype=float) for key in ("rate", "lo", "hi"))
        runs = _runs(np.asarray(b["n"]) > 0)
        for a, z in runs:
            label = LABELS.get(v, v) if (a, z) == runs[0] else None
            if z - a == 1:
                _point_with_ci(ax, x[a], rate[a], lo[a], hi[a], c, label)
            else:
                ax.plot(x[a:z], rate[a:z], "o-", color=c, label=label)
                ax.fill_between(x[a:z], lo[a:z], hi[a:z], color=c, alpha=0.15)
        drawn = drawn or bool(runs)
        if analysis_mean and v in analysis_mean and analysis_mean[v].get(part) is not None:
            ax.axhline(analysis_mean[v][part], color=c, ls="--", lw=1,
                       label=f"exact analysis, {LABELS.get(v, v)}")
    if not drawn:
        ax.text(0.5, 0.5, "no trials started here", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlim(0, 1)


def false_stop_within_region(within, path, analysis_mean=None):
    """False-stop rate vs the position of e₀ inside its region (pooled outside M, and M)."""
    fig, axes = _subplots(1, 2, figsize=(10, 3.6), squeeze=False)
    for ax, part in zip(axes[0], ("outside_M", "M"), strict=True):
        draw_false_stop_within_region(ax, part, within, analysis_mean)
        ax.set_xlabel("position of e₀ within its region (0 = left edge, 1 = right edge)")
        ax.set_ylabel("false-stop rate (trials without a fault)", fontsize=9)
        ax.set_title("the regions outside M, pooled" if part == "outside_M" else "region M")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path, 110)
