"""Figures of a finished study, from the store's columns (pure numpy + scipy; no plotting).

Definitions (per variant, N trials):
- completed = correct stops + false stops (a "no stop" ran K insertions without stopping;
  a "fault" is neither);
- success_rate_completed = correct / completed, with the exact Clopper–Pearson 95 % interval
  (`scipy.stats.beta`); null when nothing completed;
- mean_insertions / max_insertions over all N trials (strokes made, a no-stop counts K);
  `mean_insertions_stopped` is the mean over completed trials (the exact analysis' E[insertions
  | stop]);
- per-iteration MAE (Fig. 7E): the mean |true status| at iteration i over the trials that made
  at least one stroke (a trial that faulted before its first stroke has no status logged), a
  trial that has stopped or faulted keeping the status of its last stroke (the FFC stays where
  it was);
- the comparison with the exact analysis (`headline_measured`, the false-stop-by-offset bins) is
  over the trials without a fault (correct stops + false stops + no stops): the analysis has no
  faults, and a fault counted as "neither" would pull every measured rate towards 0.
"""

import math
import re

import numpy as np

OUTCOME_NAMES = ("correct_stop", "false_stop", "no_stop", "fault")


def clopper_pearson(k: int, n: int, level: float = 0.95):
    """Exact binomial interval [lo, hi] for k successes in n trials; [0, 1] for n = 0."""
    from scipy.stats import beta

    if n <= 0:
        return [0.0, 1.0]
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return [lo, hi]


def variant_summary(trials: dict) -> dict:
    outcome = trials["outcome"]
    n = int(outcome.size)
    counts = {o: int(np.count_nonzero(outcome == o)) for o in OUTCOME_NAMES}
    completed = counts["correct_stop"] + counts["false_stop"]
    ins = trials["insertions"]
    stopped = (outcome == "correct_stop") | (outcome == "false_stop")
    faulted = outcome == "fault"
    kinds = fault_kinds(trials["fault"][faulted].tolist()) if "fault" in trials else []
    return {
        "trials": n,
        "completed": completed,
        "success_rate_completed": (counts["correct_stop"] / completed) if completed else None,
        "ci95": clopper_pearson(counts["correct_stop"], completed),
        "false_stops": counts["false_stop"],
        "no_stop": counts["no_stop"],
        "mean_insertions": float(ins.mean()) if n else None,
        "max_insertions": int(ins.max()) if n else 0,
        "faults": counts["fault"],  # completed + no_stop + faults = trials
        # Beyond the --json line (in summary.json and the report):
        "correct_stops": counts["correct_stop"],
        "mean_insertions_stopped": float(ins[stopped].mean()) if stopped.any() else None,
        "false_stop_rate": counts["false_stop"] / n if n else None,
        "false_stop_ci95": clopper_pearson(counts["false_stop"], n),
        # What the exact analysis is compared with: the trials without a fault.
        "trials_without_fault": n - counts["fault"],
        "mean_insertions_without_fault": (float(ins[~faulted].mean()) if (~faulted).any()
                                          else None),
        "most_common_fault": kinds[0][1] if kinds else None,
        "most_common_fault_count": kinds[0][0] if kinds else 0,
    }


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def fault_kinds(texts) -> list:
    """[(count, text)] of fault texts, most common first (ties: the first seen first). Texts
    alike up to their numbers (a stroke's index, a sim time, a measured peak) are one kind,
    named by the first of them: the same fault at another time is not another fault."""
    kinds = {}
    for t in texts:
        entry = kinds.setdefault(_NUMBER.sub("#", str(t)), [0, str(t)])
        entry[0] += 1
    return sorted(((c, t) for c, t in kinds.values()), key=lambda ct: -ct[0])


def headline_measured(s: dict) -> dict:
    """The measured figures the exact analysis is compared with, from `variant_summary` `s`:
    rates and mean insertions over the trials without a fault (None, with no interval, where
    every trial faulted: nothing to compare)."""
    m = s["trials_without_fault"]
    return {"trials_compared": m, "faults": s["faults"],
            "measured_false_stop_rate": s["false_stops"] / m if m else None,
            "measured_ci95": clopper_pearson(s["false_stops"], m) if m else None,
            "measured_no_stop_rate": s["no_stop"] / m if m else None,
            "measured_no_stop_ci95": clopper_pearson(s["no_stop"], m) if m else None,
            "measured_mean_insertions": s["mean_insertions_without_fault"],
            "measured_mean_insertions_stopped": s["mean_insertions_stopped"],
            "most_common_fault": s["most_common_fault"],
            "most_common_fault_count": s["most_common_fault_count"]}


JSON_KEYS = ("trials", "completed", "success_rate_completed", "ci95", "false_stops", "no_stop",
             "faults", "mean_insertions", "max_insertions")


def json_summary(per_variant: dict, wall_s: float) -> dict:
    """The `--json` line's figures: the issue's keys per variant plus `faults` (so that the
    outcomes add up to the trials), and wall_s. `ffc-twin study --json` adds a top-level
    `notes` where the study has any: a list of strings, warnings led by "warning: ", the notes
    the report shows and summary.json's `info.notes` joins with "; " (`studies.cmd_study`);
    absent without notes."""
    out = {v: {k: s[k] for k in JSON_KEYS} for v, s in per_variant.items()}
    out["wall_s"] = float(wall_s)
    return out


def _mean(x):
    return float(np.mean(x)) if np.size(x) else math.nan


def per_iteration(trials: dict, its: dict, max_iterations: int) -> dict:
    """The Fig. 7 A–F series of one variant, iterations 0..K-1 (lists, nan where undefined)."""
    K = int(max_iterations)
    n = int(trials["trial"].size)
    out = {k: [] for k in ("iteration", "strokes", "revisions", "mean_abs_revision",
                           "perception_accuracy", "memory_accuracy", "reliability_correct",
                           "reliability_incorrect", "incorrect_estimates", "reliability_all",
                           "stopped",
                           "stopped_success_rate", "mae", "cumulative_success_rate")}
    # MAE with carry-forward: status per trial at iteration i.
    pos = {int(t): j for j, t in enumerate(trials["trial"].tolist())}
    row_of = np.array([pos[int(t)] for t in its["trial"].tolist()], dtype=np.int64) if n else \
        np.zeros(0, np.int64)
    current = np.full(n, np.nan)
    correct_so_far = 0
    for i in range(K):
        sel = its["iteration"] == i
        z, est, s = its["perception"][sel], its["estimate"][sel], its["true_status"][sel]
        rel, stop = its["reliability"][sel], its["stop"][sel].astype(bool)
        rev = est != z
        out["iteration"].append(i)
        out["strokes"].append(int(sel.sum()))
        out["revisions"].append(int(rev.sum()))
        out["mean_abs_revision"].append(_mean(np.abs(est[rev] - z[rev])))
        out["perception_accuracy"].append(_mean(z == s))
        out["memory_accuracy"].append(_mean(est == s))
        ok = est == s
        out["reliability_correct"].append(_mean(rel[ok][np.isfinite(rel[ok])]))
        out["reliability_incorrect"].append(_mean(rel[~ok][np.isfinite(rel[~ok])]))
        # (how many: a mean of a few is drawn hollow, `figures._mark_few`)
        out["incorrect_estimates"].append(int(np.count_nonzero(~ok & np.isfinite(rel))))
        out["reliability_all"].append(_mean(rel[np.isfinite(rel)]))
        out["stopped"].append(int(stop.sum()))
        good = int(np.count_nonzero(stop & (s == 0)))
        out["stopped_success_rate"].append(good / int(stop.sum()) if stop.any() else math.nan)
        correct_so_far += good
        out["cumulative_success_rate"].append(correct_so_far / n if n else math.nan)
        current[row_of[sel]] = np.abs(s)
        out["mae"].append(_mean(current[np.isfinite(current)]) if n else math.nan)
    return out


def false_stop_by_offset(trials: dict, lo: float, hi: float, bin_mm: float = 0.05):
    """False-stop rate per initial-offset bin over the trials without a fault (the analysis'
    denominator): centres, rate, CI lo/hi, counts (a study from one fixed offset, lo == hi: one
    bin of zero width holding every such trial)."""
    if hi <= lo:
        edges = np.array([lo, lo], dtype=float)
    else:
        # equal bins of about bin_mm covering exactly [lo, hi] (a last bin past hi would be
        # part-empty and its centre off the range)
        edges = np.linspace(lo, hi, max(1, round((hi - lo) / bin_mm)) + 1)
    keep = trials["outcome"] != "fault"
    off = np.asarray(trials["initial_offset_mm"], dtype=float)[keep]
    fs = trials["outcome"][keep] == "false_stop"
    which = np.clip(np.searchsorted(edges, off, side="right") - 1, 0, len(edges) - 2)
    n = np.bincount(which, minlength=len(edges) - 1)
    k = np.bincount(which, weights=fs, minlength=len(edges) - 1).astype(int)
    ci = np.array([clopper_pearson(int(a), int(b)) for a, b in zip(k, n, strict=True)])
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(n > 0, k / np.maximum(n, 1), np.nan)
    return {"centres": 0.5 * (edges[:-1] + edges[1:]), "edges": edges, "n": n, "k": k,
            "rate": rate, "lo": ci[:, 0], "hi": ci[:, 1]}


def false_stop_within_region(trials: dict, edges_mm, width_mm: float, n_regions: int,
                             bins: int = 10):
    """False-stop rate vs the position within the initial region (0 = its left edge, 1 = right).

    Pooled over the regions other than M (whose width differs); shows whether offsets near a
    region boundary fail more often than the region's average (correlated misperception). Over
    the trials without a fault, as the analysis it is drawn against.
    """
    from twin.regions import region_interval, status_of_offset

    keep = trials["outcome"] != "fault"
    off = np.asarray(trials["initial_offset_mm"], dtype=float)[keep]
    s0 = np.atleast_1d(status_of_offset(off, edges_mm, width_mm, n_regions, clip=True))
    lo = np.array([region_interval(int(s), edges_mm, width_mm)[0] for s in s0])
    hi = np.array([region_interval(int(s), edges_mm, width_mm)[1] for s in s0])
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.clip((off - lo) / np.where(hi > lo, hi - lo, 1.0), 0, 1)
    fs = trials["outcome"][keep] == "false_stop"
    out = {}
    for name, mask in (("outside_M", s0 != 0), ("M", s0 == 0)):
        which = np.minimum((frac[mask] * bins).astype(int), bins - 1)
        n = np.bincount(which, minlength=bins)
        k = np.bincount(which, weights=fs[mask], minlength=bins).astype(int)
        ci = np.array([clopper_pearson(int(a), int(b)) for a, b in zip(k, n, strict=True)])
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = np.where(n > 0, k / np.maximum(n, 1), np.nan)
        out[name] = {"centres": (np.arange(bins) + 0.5) / bins, "n": n, "k": k, "rate": rate,
                     "lo": ci[:, 0], "hi": ci[:, 1]}
    return out


def status_weights(lo: float, hi: float, edges_mm, width_mm: float, n_regions: int):
    """P(s0 = s) for e0 ~ U[lo, hi] with clipped labels, s = -n..n (for the exact analysis)."""
    from twin.regions import region_interval, status_of_offset

    w = np.zeros(2 * n_regions + 1)
    span = hi - lo
    if span <= 0:
        # One offset: its own status, by the labelling rule the trials use (an edge shared by
        # two closed intervals belongs to one region: M's edges are insertable).
        w[status_of_offset(lo, edges_mm, width_mm, n_regions) + n_regions] = 1.0
        return w
    for k, s in enumerate(range(-n_regions, n_regions + 1)):
        a, b = region_interval(s, edges_mm, width_mm)
        if s == -n_regions:
            a = -math.inf
        if s == n_regions:
            b = math.inf
        w[k] = max(0.0, min(b, hi) - max(a, lo)) / span
    return w / w.sum()
