"""Everything a finished study writes into `--out`, computed from the store alone.

- `report.html`: self-contained (figures base64-embedded, no external file, opens from disk).
  Headline: measured false-stop rate and mean insertions against the exact analysis of the
  p(z|s) the memory module uses (the matrix the TCN was exported with), in the tier's world
  (`studies.tiers.analysis_truth_kernel`: the TCN tiers' continuous offsets cross the regions'
  real widths, σ = 0 included; summary.json's `analysis_world`), and the false-stop rate
  against the initial offset within the regions — what correlated perception errors cost. The
  comparison is over the trials without a fault (the analysis has none); where there are faults
  the headline says how many and names the most common.
- `fig7_A.png` … `fig7_F.png` (the study's Fig. 7, variants side by side), `fig7.png` (all six),
  `false_stop_vs_offset.png`, `false_stop_within_region.png`.
- `summary.json` (everything below), `summary.csv` (one row per variant), `per_iteration.csv`.
- raw results: `trials.csv` (one row per trial and variant) and `iterations.csv` (one row per
  stroke; gzip-compressed as `iterations.csv.gz` beyond 200,000 rows), beside `study.sqlite`.
"""

import base64
import contextlib
import csv
import gzip
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from studies import figures, summary
from studies.store import StudyStore
from twin.cli_common import atomic_output, write_atomic
from twin.provenance import utc_now, versions

PLAIN_CSV_MAX_ROWS = 200_000
# How text the study writes (report.html, the CSV files) spells a character UTF-8 has no
# bytes for: a path that is no UTF-8 (a folder named in Latin-1, `lat\xe4n`) reaches Python as
# lone surrogates ('\udce4'), which a strict encoder refused after the whole study had run,
# losing its report. Written as the escape `\udce4` instead, the path stays readable.
# (summary.json needs nothing: json.dumps escapes them, and json.loads gives the path back.)
TEXT_ERRORS = "backslashreplace"

ASSUMPTIONS = {
    "physics": "Full Drake closed loop per trial (station, sensor model, TCN, memory): strokes "
               "of one episode share the physical state, so their perception errors may be "
               "correlated through the continuous offset.",
    "matrix": "Perceptions drawn independently from p(z|s) given the region status (the memory "
              "module's own model); the status follows the actions exactly. This tier must "
              "reproduce the exact analysis; any difference is Monte Carlo noise.",
}


def assumption(tier: str, info: dict) -> str:
    """The tier's assumption as the report states it (the bank's: with its K and offsets file,
    as `studies.bank.Bank.draw` draws)."""
    if tier != "bank":
        return ASSUMPTIONS.get(tier, "")
    k = info.get("bank_neighbors", "study.bank_neighbors")
    source = str(info.get("bank_offsets", ""))
    this = (f"This bank's offsets come from its {source}." if source.endswith(".csv") else
            "This bank has neither file: its series are drawn per region.")
    return ("Each stroke's series is drawn from a bank of recorded/generated series of the true "
            "region. With an offsets file (meta.csv, or the offsets.csv `ffc-twin dataset "
            "generate` writes; meta.csv read first) it is drawn uniformly among the "
            f"K = study.bank_neighbors = {k} series of the true region whose offsets are nearest "
            "to the stroke's continuous offset (all of the region's series where it has fewer; "
            "K = 1 is the nearest one): strokes are assumed independent given the offset. "
            "Without either file it is drawn uniformly among the true region's series: strokes "
            f"are assumed independent given the region. {this} The within-episode noise of one "
            "physical cable/socket is not modelled beyond the bank's own spread. The TCN "
            "perceives every drawn series.")


def provenance() -> dict:
    """What wrote the report and when (into `info`: neither hashed nor compared on resume)."""
    return dict(versions(), report_written_utc=utc_now())


def versions_text(entries) -> str:
    """`StudyStore.unit_versions` as the report says it: each version set that computed units,
    with how many (a resumed study may hold units of several)."""
    parts = []
    for e in entries:
        n = e.get("units", 0)
        runs = f"{n} (unit, variant) run{'' if n == 1 else 's'}"
        if "versions" in e:  # (a runs row this version cannot read)
            parts.append(f"{e['versions']}: {runs}")
        elif all(v == "unknown" for k, v in e.items() if k != "units"):
            parts.append(f"versions not recorded (an ffc-twin that records none, before or "
                         f"after the recorded runs): {runs}")
        else:
            parts.append(f"ffc-twin {e.get('ffc_twin_version')} (drake {e.get('drake_version')}"
                         f", torch {e.get('torch_version')}, numpy {e.get('numpy_version')}): "
                         f"{runs}")
    return "; ".join(parts) or "none"


def _b64_png(path: Path) -> str:
    return base64.b64encode(Path(path).read_bytes()).decode("ascii")


def _fmt(x, digits=4):
    """`digits` decimals, with the figures that tell a value from 0 and 1 where those would
    hide them: below 1e-3 (or where `digits` decimals round it to 0) 3 significant figures
    (2.05e-05); below 1 where `digits` decimals round it to 1, the decimals that show its
    distance from 1 to 2 significant figures (0.99999, 0.9999988: a success rate of 0.99999
    beside 2 false stops printed 1.0000), and closer than 1e-8 to 1 that distance
    (1 - 5.77e-10). Exactly 0 and 1 keep `digits` decimals."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, float):
        fixed = f"{x:.{digits}f}"
        if x != 0 and (abs(x) < 1e-3 or float(fixed) == 0):
            return f"{x:.2e}"
        if x < 1 and float(fixed) == 1:
            gap = 1.0 - x  # (exact: x is within a factor 2 of 1)
            if gap < 1e-8:  # (more 9s than one reads: 1 - 1.11e-16, a sum's rounding)
                return f"1 - {gap:.2e}"
            decimals = max(digits, 1 - math.floor(math.log10(gap)))
            return f"{x:.{decimals}f}".rstrip("0")
        return fixed
    return html.escape(str(x))


def _notes(info) -> str:
    """The study command's notes (the memory's p(z|s), the bank and its overlap with the
    model's training split) as a paragraph above the headline."""
    if not info.get("notes"):
        return ""
    return "<p class=\"note\"><b>Notes.</b> " + html.escape(str(info["notes"])) + "</p>"


def _sig(x, digits=3):
    """`digits` significant figures, one format for every size (a fixed number of decimals
    shows 0.003 as 0.00 beside 1.00e-04, inverting which is smaller)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}g}"


def _table(headers, rows):
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def empirical_confusion(its: dict, n: int, fallback) -> tuple[np.ndarray, np.ndarray]:
    """(p(z|s), counts) measured over every stroke of a study (rows without strokes:
    `fallback`'s; `counts` tells which)."""
    size = 2 * n + 1
    c = np.zeros((size, size))
    np.add.at(c, (its["true_status"] + n, its["perception"] + n), 1.0)
    rows = c.sum(axis=1)
    out = np.array(fallback, dtype=float, copy=True)
    ok = rows > 0
    out[ok] = c[ok] / rows[ok, None]
    return out, c.astype(np.int64)


def analyses(scenario, variants, weights, its_by_variant, tier):
    """Exact analysis per variant: of the memory's p(z|s), and (surrogate/physics tiers) of the
    per-stroke confusion the study measured, treated as independent strokes; both in the
    tier's world (`studies.tiers.analysis_truth_kernel`)."""
    from reliability.analysis import analyze, default_prune
    from studies.tiers import actuation_truth_kernel, analysis_truth_kernel, make_policy

    out = {}
    n = scenario.regions.n
    # The world the tier simulates. With actuation noise the truth moves by the clipped
    # kernel (an analysis without it described another world: every "in CI?" row said no);
    # the physics arm lands each cycle ε ~ N(0, σ²) off (twin.primitive). The TCN tiers move
    # a continuous offset, so theirs is the real-widths kernel at σ = 0 too (Eq. 1 there
    # moved the truth by exactly u, out of a 0.838 mm wide M that a move of ±δ often leaves
    # the FFC in: the "independent" column lay a third above a bank's independent draws).
    truth_kernel = analysis_truth_kernel(scenario, tier)
    # The tree is as wide as the actuation noise makes it: at σ = 0 the real-widths kernel
    # splits mass only where a moved region straddles an edge (a few nodes more than Eq. 1,
    # the same time), so the fine prune stays there.
    prune = default_prune(actuation_truth_kernel(scenario))
    for v in variants:
        policy = make_policy(scenario, v)
        entry = {"model": analyze(policy, truth_kernel=truth_kernel, initial=weights,
                                  prune=prune),
                 "matrix": policy.matrix.tolist()}
        if tier != "matrix" and its_by_variant[v]["trial"].size:
            emp, counts = empirical_confusion(its_by_variant[v], n, policy.matrix)
            entry["independent_measured"] = analyze(policy, truth_matrix=emp,
                                                    truth_kernel=truth_kernel, initial=weights,
                                                    prune=prune)
            entry["measured_confusion"] = counts.tolist()
            # statuses no stroke visited: their rows are the model's (said in the report)
            entry["model_rows_for"] = [int(k - n) for k in
                                       np.flatnonzero(counts.sum(axis=1) == 0)]
        out[v] = entry
    return out


def _write_csv(path, header, rows):
    """In one piece (a full disk once left a cut trials.csv beside a finished summary)."""

    with atomic_output(path, "wb") as raw:
        if str(path).endswith(".gz"):
            # mtime 0: gzip's header would carry the time of writing, so the same study
            # (another worker count, a rerun) gave other bytes for the same rows; the name in
            # the header is the output's, not the temporary file's.
            z = gzip.GzipFile(filename=str(path), mode="wb", fileobj=raw, mtime=0)
        else:
            z = contextlib.nullcontext(raw)
        with z as zf:  # (GzipFile's close writes its trailer, not closing `raw`)
            # (UTF-8, a path that is none escaped: TEXT_ERRORS)
            f = io.TextIOWrapper(zf, encoding="utf-8", errors=TEXT_ERRORS, newline="",
                                 write_through=True)
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
            f.flush()
            f.detach()  # (`raw` is closed by atomic_output, after its fsync)


def write_raw(store: StudyStore, out_dir: Path):
    trials_path = out_dir / "trials.csv"
    cur = store.conn.execute(
        "SELECT variant, trial, initial_offset_mm, seed, outcome, insertions, fault FROM trials "
        "ORDER BY variant, trial")
    _write_csv(trials_path, ["variant", "trial", "initial_offset_mm", "seed", "outcome",
                             "insertions", "fault"], cur)
    n_it = store.count("iterations")
    it_path = out_dir / ("iterations.csv" if n_it <= PLAIN_CSV_MAX_ROWS else "iterations.csv.gz")
    for stale in ("iterations.csv", "iterations.csv.gz"):
        if (out_dir / stale).exists() and out_dir / stale != it_path:
            (out_dir / stale).unlink()
    cur = store.conn.execute(
        "SELECT variant, trial, iteration, action, true_status, true_offset_mm, perception, "
        "estimate, reliability, inserted, zero_mass, stop FROM iterations "
        "ORDER BY variant, trial, iteration")
    _write_csv(it_path, ["variant", "trial", "iteration", "action", "true_status",
                         "true_offset_mm", "perception", "estimate", "reliability", "inserted",
                         "zero_mass", "stop"], cur)
    return trials_path, it_path


# Entries of `analyses` kept as they are in summary.json (the others: an analysis' figures).
_AS_IS = ("measured_confusion", "matrix", "model_rows_for")


def build(store: StudyStore, out_dir, scenario, *, tier: str, variants, offset_range_mm,
          wall_s: float, info: dict, replay_html: Path = None) -> dict:
    """Write every output of a finished study; returns the full summary dict."""
    from studies.tiers import analysis_world

    out_dir = Path(out_dir)
    # The writer of the report, and every version set that computed the study's units (after
    # `--resume` under another version, more than one).
    info = dict(info, **provenance(), units_by_versions=store.unit_versions())
    r = scenario.regions
    K = scenario.memory.max_iterations
    lo, hi = offset_range_mm
    trials = {v: store.trial_table(v) for v in variants}
    its = {v: store.iteration_table(v) for v in variants}
    per_variant = {v: summary.variant_summary(trials[v]) for v in variants}
    per_iter = {v: summary.per_iteration(trials[v], its[v], K) for v in variants}
    for v in variants:
        per_variant[v]["mae_per_iteration"] = per_iter[v]["mae"]
    weights = summary.status_weights(lo, hi, r.edges_mm, r.width_mm, r.n)
    exact = analyses(scenario, variants, weights, its, tier)

    # Figures.
    figs = {}
    gamma = scenario.memory.gamma_target
    for letter in figures.PANELS:
        figs[f"fig7_{letter}"] = figures.fig7_panel(letter, per_iter,
                                                    out_dir / f"fig7_{letter}.png", gamma)
    figs["fig7"] = figures.fig7_grid(per_iter, out_dir / "fig7.png", gamma)
    from twin.regions import region_interval

    # Bins of ~400 trials each where that leaves them >= 0.05 mm wide (else 0.05 mm: 77 bins
    # over the default range), and at least 7: studies under 2,800 trials get 7 equal bins
    # (0.548 mm over the default range, about a region's width but not aligned with the region
    # edges: M is wider than the others, and summary.false_stop_by_offset bins equally).
    n_trials = max(int(trials[variants[0]]["trial"].size), 1)
    bin_mm = max(0.05, (hi - lo) / max(7, n_trials // 400)) if hi > lo else 1.0
    by_offset = {v: summary.false_stop_by_offset(trials[v], lo, hi, bin_mm) for v in variants}
    steps = {}
    for v in variants:
        steps[v] = []
        for k, s in enumerate(range(-r.n, r.n + 1)):
            a, b = region_interval(s, r.edges_mm, r.width_mm)
            a, b = max(a, lo), min(b, hi)
            if b > a:
                steps[v].append((a, b, exact[v]["model"]["per_status"][k]["p_false_stop"]))
        if hi <= lo:  # one fixed offset: the analysis of its own status, at that offset
            k = int(np.argmax(weights))  # (status_weights: 1 for that status, by its rule)
            steps[v].append((lo, lo, exact[v]["model"]["per_status"][k]["p_false_stop"]))
    binning = f"bins {bin_mm:.3g} mm" if hi > lo else f"one fixed offset {lo:g} mm"
    edges = sorted({x for s in range(-r.n, r.n + 1) for x in region_interval(s, r.edges_mm,
                                                                            r.width_mm)})
    figs["false_stop_vs_offset"] = figures.false_stop_vs_offset(
        by_offset, steps, [e for e in edges if lo <= e <= hi], out_dir / "false_stop_vs_offset.png",
        f"{tier} tier: false-stop rate vs initial offset ({binning}, CP 95 % band) "
        f"vs exact analysis per region")
    within = {v: summary.false_stop_within_region(trials[v], r.edges_mm, r.width_mm, r.n)
              for v in variants}
    w_out = weights.copy()
    w_out[r.n] = 0
    an_mean = {}
    for v in variants:
        ps = np.array([p["p_false_stop"] for p in exact[v]["model"]["per_status"]])
        an_mean[v] = {"outside_M": float(ps @ w_out / w_out.sum()) if w_out.sum() else None,
                      "M": float(ps[r.n])}
    figs["false_stop_within_region"] = figures.false_stop_within_region(
        within, out_dir / "false_stop_within_region.png", an_mean)

    # Headline comparison.
    headline = {}
    for v in variants:
        m = exact[v]["model"]["mean"]
        # Over the trials without a fault; None ("n/a") where every trial faulted.
        row = summary.headline_measured(per_variant[v])
        ci, nci = row["measured_ci95"], row["measured_no_stop_ci95"]
        row.update({
            "analysis_false_stop": m["p_false_stop"],
            "analysis_inside_ci": bool(ci[0] <= m["p_false_stop"] <= ci[1]) if ci else None,
            "analysis_no_stop": m["p_no_stop"],
            "analysis_no_stop_inside_ci": (bool(nci[0] <= m["p_no_stop"] <= nci[1]) if nci
                                           else None),
            "analysis_e_insertions_all": m["e_insertions_all"],
            "analysis_e_insertions_given_stop": m["e_insertions"],
            "analysis_pruned_mass": m["pruned_mass"]})
        if "independent_measured" in exact[v]:
            im = exact[v]["independent_measured"]["mean"]
            row["independent_measured_false_stop"] = im["p_false_stop"]
            row["independent_measured_no_stop"] = im["p_no_stop"]
            row["independent_measured_e_insertions_all"] = im["e_insertions_all"]
        headline[v] = row

    full = {"tier": tier, "variants": list(variants), "per_variant": per_variant,
            "headline": headline, "per_iteration": per_iter,
            "analysis": {v: {k: (x if k in _AS_IS else
                                 {"mean": x["mean"], "per_status": x["per_status"]})
                             for k, x in e.items()} for v, e in exact.items()},
            # How the analysis moved the true status (the tier's world: studies.tiers)
            "analysis_world": analysis_world(scenario, tier),
            "initial_status_weights": weights.tolist(), "offset_range_mm": list(offset_range_mm),
            "wall_s": wall_s, "info": info}
    write_atomic(out_dir / "summary.json", json.dumps(summary_jsonable(full), indent=1,
                                                      allow_nan=False))
    cols = ["trials", "completed", "success_rate_completed", "ci95", "false_stops", "no_stop",
            "faults", "mean_insertions", "max_insertions", "mean_insertions_stopped"]
    _write_csv(out_dir / "summary.csv", ["variant"] + cols,
               [[v] + [per_variant[v][c] for c in cols] for v in variants])
    pi_keys = [k for k in next(iter(per_iter.values())) if k != "iteration"]
    _write_csv(out_dir / "per_iteration.csv", ["variant", "iteration"] + pi_keys,
               [[v, i] + [per_iter[v][k][i] for k in pi_keys] for v in variants
                for i in per_iter[v]["iteration"]])
    trials_csv, its_csv = write_raw(store, out_dir)
    write_atomic(out_dir / "report.html",
                 _html(full, figs, scenario, info, trials_csv, its_csv, replay_html)
                 .encode("utf-8", TEXT_ERRORS))
    return full


def summary_jsonable(obj):
    from twin.cli_common import _jsonable

    return _jsonable(obj)


def fault_text(s: dict) -> str:
    """One variant's faults as the headline states them ("" without faults), from its
    `variant_summary`."""
    if not s["faults"]:
        return ""
    return (f"{s['faults']} of {s['trials']} trials ended on a fault; the most common "
            f"({s['most_common_fault_count']} of them, alike up to their numbers): "
            f"{s['most_common_fault']}")


def in_ci_text(h: dict, key: str) -> str:
    """The headline's "analysis in CI?" answer as plain text: yes / no / n/a (N faults)."""
    inside = h[key]
    if inside is None:
        return f"n/a ({h['faults']} fault{'' if h['faults'] == 1 else 's'}, no trial without one)"
    return "yes" if inside else "no"


def world_text(world: dict, n: int) -> str:
    """How the analysis moved the true status (summary.json's `analysis_world`), as the
    headline says it."""
    sigma = world["actuation_sigma_mm"]
    if world["status_moves"] == "shift":
        return (f"the true status moves by exactly the action, s ← clip(s + u, −{n}, {n}) "
                "(the study's Eq. 1: this tier's world)")
    noise = (f" plus ε ~ N(0, σ²), σ = memory.actuation_sigma_mm = {sigma:g} mm" if sigma > 0
             else " (no actuation noise: memory.actuation_sigma_mm = 0)")
    return ("the true status is the region of a continuous offset, uniform within its region "
            "(its real width: M = [P_L, P_R], the others δ), that an action u moves by "
            f"u·δ{noise} and whose landing is labelled clipped to ±{n} (the clipped "
            "real-widths kernel, reliability.filter.transition_kernel)")


def _independent_text(tier: str) -> str:
    """What the headline's last column is (the TCN tiers have one)."""
    if tier == "matrix":
        return ""
    return (" The column \"analysis, measured p(z|s) as independent\" re-runs the analysis, in "
            "the same world, with the confusion measured over this study's strokes: the "
            "tier's own perception, its strokes taken as independent given the region.")


def outside_ci_text(tier: str, n: int) -> str:
    """Why an analysis can lie outside the measured interval, for `tier`: the headline's
    list (the models' differences besides correlation included)."""
    if tier == "matrix":
        return ("<p>This tier simulates the analysis' own model, so an analysis outside the "
                "measured Clopper–Pearson interval is Monte Carlo noise (a 95 % interval misses "
                "one row in 20) or a defect.</p>")
    reasons = (
        "the tier's perception differs from the memory's p(z|s) (the TCN's errors on these "
        "strokes are not those its p(z|s) counts): the first column only; the column "
        "\"measured p(z|s) as independent\" takes the measured confusion;",
        "perception errors correlated between the strokes of an episode, not independent given "
        "the region (strokes near one offset: the bank with an offsets file, the physics twin's "
        "shared state) — the cost this headline is named for;",
        "the offset within a region is not uniform after moves, as the analysis takes it: a "
        "move of u·δ from a given offset lands at one place, so where in its region an episode "
        "started decides which region its later strokes meet; initial offsets that cover a "
        "region only in part (one fixed offset, a range that cuts a region) are not uniform "
        "within it either;",
        f"the analysis clips the true status at ±{n}, forgetting how far past it an action "
        f"pushed the FFC, while this tier's offset remembers it: pushed two regions past "
        f"R{n} (to \"R{n + 2}\", labelled R{n}), u = −{n} brings the analysis' status back "
        "to M and the tier's offset to two regions short of it;",
        "Monte Carlo noise: a 95 % interval misses one row in 20.")
    return ("<p>Where an analysis lies outside the measured Clopper–Pearson interval, the "
            "reasons can be:</p><ul>" + "".join(f"<li>{html.escape(r)}</li>" for r in reasons)
            + "</ul>")


def _html(full, figs, scenario, info, trials_csv, its_csv, replay_html):
    tier = full["tier"]
    pv, hl = full["per_variant"], full["headline"]
    variants = full["variants"]
    label = figures.LABELS
    K = scenario.memory.max_iterations
    head_rows = []
    for v in variants:
        h = hl[v]
        compared = (f"{h['trials_compared']}" + (f" ({h['faults']} faulted trials left out)"
                                                 if h["faults"] else ""))
        for what, key, inside in (("false stops", "false_stop", "analysis_inside_ci"),
                                  ("no stop within K", "no_stop", "analysis_no_stop_inside_ci")):
            ci = h["measured_ci95"] if key == "false_stop" else h["measured_no_stop_ci95"]
            answer = in_ci_text(h, inside)
            head_rows.append([
                label.get(v, v), what, _fmt(h[f"measured_{key}_rate"]),
                f"[{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else "–", compared,
                _fmt(h[f"analysis_{key}"]),
                "<b>no</b>" if answer == "no" else html.escape(answer),
                _fmt(h.get(f"independent_measured_{key}"))])
        head_rows.append([
            label.get(v, v), "insertions (mean)", _fmt(h["measured_mean_insertions"], 3), "",
            compared, _fmt(h["analysis_e_insertions_all"], 3), "",
            _fmt(h.get("independent_measured_e_insertions_all"), 3)])
        head_rows.append([
            label.get(v, v), "probability mass the analysis pruned", "", "", "",
            _sig(h["analysis_pruned_mass"]), "", ""])
    headline = _table(
        ["variant", "figure", "measured (over the trials compared)", "CP 95 %",
         "trials compared (without a fault)", "exact analysis", "analysis in CI?",
         "analysis, measured p(z|s) as independent"], head_rows)
    faults = [f"{label.get(v, v)}: {fault_text(pv[v])}" for v in variants if pv[v]["faults"]]
    fault_note = ""
    if faults:
        fault_note = (
            "<p class=\"note\"><b>Faults.</b> " + html.escape("; ".join(faults)) + ". A fault "
            "is neither a stop nor a no stop, and the exact analysis has none: the comparison "
            "below is over the trials without a fault (n/a where there are none). If faults "
            "depend on the offset, those trials are not uniform over the offset range as the "
            "analysis assumes. Every fault's text is in trials.csv's <code>fault</code> "
            "column.</p>")
    sum_rows = []
    for v in variants:
        s = pv[v]
        sum_rows.append([label.get(v, v), s["trials"], s["completed"],
                         _fmt(s["success_rate_completed"]),
                         f"[{_fmt(s['ci95'][0])}, {_fmt(s['ci95'][1])}]", s["false_stops"],
                         s["no_stop"], s["faults"], _fmt(s["mean_insertions"], 3),
                         s["max_insertions"],
                         " ".join(_sig(x) for x in s["mae_per_iteration"])])
    summary_table = _table(["variant", "trials", "completed", "success rate (completed)",
                            "CP 95 %", "false stops", "no stop", "faults",
                            "mean insertions (all trials)", "max insertions",
                            "MAE of |s| per iteration 0..K-1 (regions)"],
                           sum_rows)
    per_status = []
    for v in variants:
        for p in full["analysis"][v]["model"]["per_status"]:
            per_status.append([label.get(v, v), p["s0"], _fmt(p["p_correct"]),
                               _fmt(p["p_false_stop"]), _fmt(p["p_no_stop"]),
                               _fmt(p["e_insertions"], 3), _sig(p["pruned_mass"])])
    per_status_table = _table(["variant", "s0", "P(correct)", "P(false stop)", "P(no stop)",
                               "E[ins | stop]", "pruned mass"], per_status)

    n = scenario.regions.n
    from perception.evaluate import status_names

    names = status_names(n)
    first = full["analysis"][variants[0]]
    mat = np.asarray(first["matrix"])
    matrix_table = _table(["true \\ perceived"] + names,
                          [[names[i]] + [_fmt(float(x), 4) for x in row]
                           for i, row in enumerate(mat)])
    zeros = int(np.count_nonzero(mat == 0))
    matrix_note = (f"<p>The memory's p(z|s) (memory.counts_file = "
                   f"{html.escape(str(info.get('memory_counts_file', '')))}, memory.alpha = "
                   f"{scenario.memory.alpha:g}) has {zeros} zero entries: a perception the "
                   f"matrix calls impossible for a status rules that status out for good, so "
                   f"one error of that kind can make the memory certain of a wrong status "
                   f"(smoothing α > 0 avoids it).</p>" if zeros else "")
    confusion = ""
    if "measured_confusion" in first:
        conf = np.asarray(first["measured_confusion"])
        confusion = (f"<p>Perception measured over this study's strokes (the "
                     f"{html.escape(variants[0])} variant; counts, rows = true status):</p>" +
                     _table(["true \\ perceived"] + names,
                            [[names[i]] + [str(int(x)) for x in row]
                             for i, row in enumerate(conf)]))
    fallback = [f"{label.get(v, v)}: {', '.join(names[s + n] for s in rows)}"
                for v in variants
                if (rows := full["analysis"][v].get("model_rows_for"))]
    fallback_note = ""
    if fallback:
        fallback_note = (
            "<p class=\"note\">In the column \"analysis, measured p(z|s) as independent\", "
            "the rows of statuses no stroke of this study visited are the memory's own p(z|s) "
            "rows, not measured ones (" + html.escape("; ".join(fallback)) + ").</p>")
    terms = (
        "<h2>Terms</h2><ul>"
        "<li><b>insertion</b>: one stroke of Algorithm 1 (a try at inserting the FFC, perceived "
        "by the tactile sensor); <b>K</b> = memory.max_iterations = "
        f"{K}, the most insertions a trial makes.</li>"
        "<li><b>correct stop</b>: the policy stops (declares the FFC inserted) while its true "
        "status is M; <b>false stop</b>: a stop while the true status is outside M.</li>"
        "<li><b>no stop</b>: K insertions without a stop (counts K insertions).</li>"
        "<li><b>fault</b>: the episode ended on a named error (an arm, sensor or simulation "
        "fault, e.g. a stroke that saw no contact) before a stop or K insertions: neither a stop "
        "nor a no stop; its insertions are the strokes its memory processed before it.</li>"
        "<li><b>completed</b> = correct stops + false stops; completed + no stop + faults = "
        "trials. The summary's mean insertions are over all trials; the headline's are over "
        "the trials without a fault, as the analysis' E[insertions] (a no stop counting K).</li>"
        "<li><b>MAE of |s|</b> at iteration i: the mean |true status| over the trials that "
        "made at least one stroke (a trial that faulted before its first has no status "
        "logged), a trial that stopped or faulted keeping the status of its last stroke.</li>"
        "<li><b>pruned mass</b>: the probability of the perception sequences the exact "
        "analysis dropped as too unlikely (below its threshold); its figures add up to 1 − "
        "that.</li></ul>")
    written = (f"<p>Written {html.escape(str(info.get('report_written_utc', '')))} (UTC) by "
               f"ffc-twin {html.escape(str(info.get('ffc_twin_version', '')))} (drake "
               f"{html.escape(str(info.get('drake_version', '')))}, torch "
               f"{html.escape(str(info.get('torch_version', '')))}, numpy "
               f"{html.escape(str(info.get('numpy_version', '')))}); the study's units were "
               f"computed by {html.escape(versions_text(info.get('units_by_versions', ())))}."
               "</p>")

    def img(key, alt):
        return (f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,'
                f'{_b64_png(figs[key])}"/><figcaption>{html.escape(alt)}</figcaption></figure>')

    fig7 = "".join(img(f"fig7_{k}", f"Fig. 7{k}: {t}") for k, t in figures.PANELS.items())
    info_rows = [[html.escape(str(k)),
                  html.escape(versions_text(v) if k == "units_by_versions" else str(v))]
                 for k, v in info.items()]
    replay = ""
    if replay_html is not None and Path(replay_html).is_file():
        doc = Path(replay_html).read_text(encoding="utf-8", errors="replace")
        replay = ("<h2>Meshcat replay</h2><p>" + html.escape(Path(replay_html).name) +
                  "</p><iframe style='width:100%;height:600px;border:1px solid #ccc' srcdoc=\"" +
                  html.escape(doc, quote=True) + "\"></iframe>")
    css = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
           "table{border-collapse:collapse;margin:1em 0;font-size:13px}"
           "td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}"
           "th{background:#f3f3f3}img{max-width:100%}figure{margin:1em 0}"
           ".note{background:#fffbe6;border:1px solid #e6d98c;padding:.6em 1em}")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>ffc-twin study — {html.escape(tier)} tier</title>
<style>{css}</style></head><body>
<h1>Monte Carlo reliability study — {html.escape(tier)} tier</h1>
<p>{pv[variants[0]]['trials']} trials per variant, initial offsets uniform over
[{full['offset_range_mm'][0]:.3f}, {full['offset_range_mm'][1]:.3f}] mm, same offsets and seeds for
every variant; wall time of this invocation {full['wall_s']:.1f} s up to this report (after
`--resume`: the last invocation only).</p>
{written}
<p class="note"><b>Assumption of this tier.</b> {html.escape(assumption(tier, info))}</p>
{_notes(info)}
<h2>Headline: what correlated perception errors cost</h2>
{fault_note}
<p>The memory module assumes every stroke's perception is independent given the region. The exact
analysis computes the false-stop rate, the rate of episodes with no stop within K insertions and
the expected insertions under that assumption for the p(z|s) the memory uses, in a world where
{html.escape(world_text(full["analysis_world"], n))}; the measured
figures come from this study (rates and means over the trials without a fault, the column
"trials compared").{_independent_text(tier)}</p>
{outside_ci_text(tier, n)}
{headline}
{fallback_note}
{img('false_stop_vs_offset', 'False-stop rate against the initial offset, with the exact analysis per region')}
{img('false_stop_within_region', 'False-stop rate against the position of the initial offset within its region')}
<h2>Summary</h2>
{summary_table}
<h2>Fig. 7 A–F ({'the variants side by side' if len(variants) > 1 else variants[0]})</h2>
{fig7}
<h2>Exact analysis per initial status (memory's p(z|s))</h2>
{matrix_table}
{matrix_note}
{confusion}
{per_status_table}
{terms}
{replay}
<h2>Run</h2>
{_table(['key', 'value'], info_rows)}
<p>Raw results: <code>{html.escape(trials_csv.name)}</code>, <code>{html.escape(its_csv.name)}</code>,
<code>study.sqlite</code>, <code>summary.json</code>, <code>summary.csv</code>,
<code>per_iteration.csv</code> beside this file.</p>
</body></html>
"""
