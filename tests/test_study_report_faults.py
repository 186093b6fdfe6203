"""The report of a study with faults: the exact analysis is compared with the trials without a
fault (n/a where every trial faulted), and the headline names the faults. Every fault once
counted as "neither" in the rates' denominators, so a study where nothing completed reported a
false-stop rate of 0 with an interval holding the analysis ("analysis in CI? yes") and mean
insertions 0.000 against the analysis' 2.473.

Also: the report's stamp (versions, UTC time, outside what a resume compares), its terms, the
pruned mass of the analysis, the model's rows standing in for unvisited statuses, and the bank
tier's assumption as `studies.bank.Bank.draw` draws."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from studies import report, summary
from twin.cli import main


def _episodes(monkeypatch, faults):
    """run_episode replaced: trial seeds for which `faults(seed)` holds end on a fault with a
    number-bearing text (`seed % 3` strokes first, all in R1); the others stop correctly after
    two strokes (R1, then M)."""
    import twin.episode
    from reliability.records import EpisodeRecord, IterationRecord

    def run_episode(scenario, offset_mm, seed, variant):
        if faults(seed):
            k = seed % 3
            rows = [IterationRecord(iteration=i, action=0, true_status=1,
                                    true_offset_mm=offset_mm, perception=1, estimate=1,
                                    reliability=0.5, inserted=0) for i in range(k)]
            return EpisodeRecord(
                variant=variant, initial_offset_mm=offset_mm, seed=seed, outcome="fault",
                insertions=k, iterations=rows,
                fault=f"stroke not perceived at t = {1 + seed % 7:.3f} s: its largest |counts| "
                      f"is {seed % 100}.0, below 100000")
        rows = [IterationRecord(iteration=0, action=0, true_status=1, true_offset_mm=offset_mm,
                                perception=1, estimate=1, reliability=0.5, inserted=0),
                IterationRecord(iteration=1, action=-1, true_status=0, true_offset_mm=0.0,
                                perception=0, estimate=0, reliability=0.999, inserted=1,
                                stop=True)]
        return EpisodeRecord(variant=variant, initial_offset_mm=offset_mm, seed=seed,
                             outcome="correct_stop", insertions=2, iterations=rows)

    monkeypatch.setattr(twin.episode, "run_episode", run_episode)


def _study(capsys, out, trials):
    rc = main(["study", "--quiet", "--trials", str(trials), "--workers", "1", "--offset-range",
               "0.8", "0.9", "--out", str(out)])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    return stdout, json.loads((out / "summary.json").read_text()), \
        (out / "report.html").read_text()


def test_a_study_where_every_trial_faulted_compares_nothing(tmp_path, capsys, monkeypatch):
    _episodes(monkeypatch, lambda seed: True)
    stdout, full, page = _study(capsys, tmp_path / "s", 3)
    for v in ("with_memory", "without_memory"):
        h = full["headline"][v]
        assert (h["trials_compared"], h["faults"]) == (0, 3)
        assert h["analysis_inside_ci"] is None and h["analysis_no_stop_inside_ci"] is None
        assert h["measured_false_stop_rate"] is None and h["measured_ci95"] is None
        assert h["measured_mean_insertions"] is None
        # the three texts differ in their numbers only: one kind, named by its first text
        assert h["most_common_fault_count"] == 3
        assert h["most_common_fault"].startswith("stroke not perceived at t = ")
        line = next(ln for ln in stdout.splitlines() if ln.lstrip().startswith(f"{v}:"))
        assert "compared: n/a (3 faults, no trial without one)" in line
        assert "in the measured CI95" not in line
    assert stdout.count("faults: 3 of 3 trials ended on a fault; the most common (3 of them")\
        == 2
    text = re.sub(r"<[^>]+>", " ", page)
    assert "Faults." in text and "3 of 3 trials ended on a fault" in text
    assert text.count("n/a (3 faults, no trial without one)") == 4  # 2 figures x 2 variants
    cells = re.findall(r"<td>(yes|<b>no</b>)</td>", page)
    assert cells == []  # no "analysis in CI?" answer for a study that compared nothing


def test_faulted_trials_are_left_out_of_the_comparison(tmp_path, capsys, monkeypatch):
    _episodes(monkeypatch, lambda seed: seed % 2 == 1)
    stdout, full, page = _study(capsys, tmp_path / "s", 12)
    rows = [r.split(",") for r in (tmp_path / "s" / "trials.csv").read_text().splitlines()[1:]]
    for v in ("with_memory", "without_memory"):
        mine = [r for r in rows if r[0] == v]
        n_fault = sum(r[4] == "fault" for r in mine)
        assert 0 < n_fault < 12
        m = 12 - n_fault
        h, s = full["headline"][v], full["per_variant"][v]
        assert (h["trials_compared"], h["faults"]) == (m, n_fault)
        # over the m trials without a fault: 0 false stops of m, 2 insertions each
        assert h["measured_false_stop_rate"] == 0.0
        assert h["measured_ci95"] == pytest.approx(summary.clopper_pearson(0, m))
        assert h["measured_no_stop_ci95"] == pytest.approx(summary.clopper_pearson(0, m))
        assert h["measured_mean_insertions"] == pytest.approx(2.0)
        assert h["analysis_inside_ci"] == (h["measured_ci95"][0] <= h["analysis_false_stop"]
                                           <= h["measured_ci95"][1])
        # the summary's figures over all trials are as documented (faults' strokes counted)
        ins = [int(r[5]) for r in mine]
        assert s["mean_insertions"] == pytest.approx(np.mean(ins))
        line = next(ln for ln in stdout.splitlines() if ln.lstrip().startswith(f"{v}:"))
        assert f"exact analysis vs the {m} trials without a fault: false stop" in line
        assert f"faults: {n_fault} of 12 trials ended on a fault" in stdout
    assert "faulted trials left out)" in page
    # The false-stop-by-offset bins count the trials without a fault only.
    trials = {"initial_offset_mm": np.array([0.85, 0.85, 0.85]),
              "outcome": np.array(["fault", "false_stop", "correct_stop"])}
    b = summary.false_stop_by_offset(trials, 0.8, 0.9, 0.1)
    assert b["n"].tolist() == [2] and b["k"].tolist() == [1]


def test_the_report_is_stamped_and_defines_its_terms(tmp_path, capsys, monkeypatch):
    _episodes(monkeypatch, lambda seed: seed % 2 == 1)
    _, full, page = _study(capsys, tmp_path / "s", 4)
    import importlib.metadata

    from twin import __version__

    info = full["info"]
    assert info["ffc_twin_version"] == __version__
    assert info["numpy_version"] == np.__version__
    assert info["drake_version"] == importlib.metadata.version("drake")
    assert info["torch_version"] == importlib.metadata.version("torch")
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", info["report_written_utc"])
    assert f"(UTC) by ffc-twin {__version__} (drake " in page
    text = re.sub(r"<[^>]+>", "", page)
    assert "false stop: a stop while the true status is outside M" in text
    assert "K = memory.max_iterations = 10, the most insertions a trial makes" in text
    assert "fault: the episode ended on a named error" in text
    assert "trials that made at least one stroke" in text
    # The analysis' pruned mass, in the headline and per initial status.
    for v in ("with_memory", "without_memory"):
        assert full["headline"][v]["analysis_pruned_mass"] == \
            full["analysis"][v]["model"]["mean"]["pruned_mass"]
    assert "probability mass the analysis pruned" in text and "pruned mass" in text
    # Only R1 and M were visited: the other statuses' rows of "measured p(z|s) as independent"
    # are the model's, and the report says so.
    assert full["analysis"]["with_memory"]["model_rows_for"] == [-3, -2, -1, 2, 3]
    assert ("the rows of statuses no stroke of this study visited are the memory's own "
            "p(z|s) rows, not measured ones (with memory: L3, L2, L1, R2, R3" in text)


def test_the_mae_counts_the_trials_with_a_stroke():
    """A trial that faulted before its first stroke has no status in the log: the MAE is over
    the others (what the README and the report's terms now say)."""
    trials = {"trial": np.array([0, 1]), "outcome": np.array(["fault", "correct_stop"])}
    its = {k: np.array(v) for k, v in {
        "trial": [1], "iteration": [0], "perception": [2], "estimate": [2], "true_status": [2],
        "reliability": [np.nan], "stop": [0]}.items()}
    assert summary.per_iteration(trials, its, 2)["mae"] == [2.0, 2.0]


def test_the_bank_assumption_says_what_the_draw_does():
    text = report.assumption("bank", {"bank_neighbors": 5, "bank_offsets": "offsets.csv"})
    assert ("drawn uniformly among the K = study.bank_neighbors = 5 series of the true region "
            "whose offsets are nearest to the stroke's continuous offset") in text
    assert "meta.csv, or the offsets.csv" in text
    assert "This bank's offsets come from its offsets.csv." in text
    assert "strokes are assumed independent given the offset" in text
    text = report.assumption("bank", {"bank_neighbors": 1,
                                      "bank_offsets": "none (drawn per region)"})
    assert "K = study.bank_neighbors = 1" in text and "drawn per region" in text
    assert "nearest series to the continuous offset" not in text


@pytest.mark.parametrize(("x", "digits", "text"), [
    (0.99999, 4, "0.99999"), (0.9999638770334925, 4, "0.999964"),
    (0.999998788951313, 4, "0.9999988"), (0.99999999942, 4, "1 - 5.80e-10"),
    (1 - 2 ** -53, 4, "1 - 1.11e-16"), (0.99996, 3, "0.99996"), (0.9996, 3, "0.9996"),
    (1.0, 4, "1.0000"), (0.0, 4, "0.0000"), (0.9999, 4, "0.9999"), (0.5, 4, "0.5000"),
    (2.05e-05, 4, "2.05e-05"), (0.00099999, 4, "1.00e-03"), (0.001, 3, "0.001"),
    (2.47384, 3, "2.474"), (None, 4, "–"), (float("nan"), 4, "–"), (7, 4, "7")])
def test_a_rate_below_1_never_reads_as_1_nor_one_above_0_as_0(x, digits, text):
    """A success rate of 0.99999 (2 false stops in 200,000) and its CI printed 1.0000 and
    [1.0000, 1.0000] beside the false stops, in the report's tables and the console line."""
    assert report._fmt(x, digits) == text


def test_the_console_line_shows_a_rate_just_below_1(capsys):
    from studies.cmd_study import _print_summary

    s = {"trials": 200000, "completed": 200000, "success_rate_completed": 0.99999,
         "ci95": [0.9999638770334925, 0.999998788951313], "false_stops": 2, "no_stop": 0,
         "faults": 0, "mean_insertions": 2.47384, "max_insertions": 6}
    h = {"analysis_false_stop": 2.05e-05, "analysis_no_stop": 1.33e-10,
         "analysis_e_insertions_all": 2.473, "trials_compared": 200000, "faults": 0,
         "analysis_inside_ci": True, "analysis_no_stop_inside_ci": True,
         "measured_mean_insertions": 2.47384}
    _print_summary({"variants": ["with_memory"], "per_variant": {"with_memory": s},
                    "headline": {"with_memory": h}}, Path("out"))
    line = capsys.readouterr().out
    assert "success rate (completed) 0.99999 CI95 [0.999964, 0.9999988], false stops 2" in line
    assert "1.0000" not in line


def _ten_trials():
    """4 correct stops (1, 2, 2, 3 strokes), 2 false stops (1, 1), 3 no-stops (5 each: K = 5)
    and 1 fault before any stroke."""
    outcome = np.array(["correct_stop"] * 4 + ["false_stop"] * 2 + ["no_stop"] * 3 + ["fault"],
                       dtype=object)
    return {"outcome": outcome, "insertions": np.array([1, 2, 2, 3, 1, 1, 5, 5, 5, 0]),
            "fault": np.array([""] * 9 + ["arm.status error 3 at t=1.5"], dtype=object)}


def test_the_summary_denominators_by_hand():
    """studies/summary.py's definitions: completed = correct + false stops (not the no-stops,
    not the fault); the success rate and its Clopper-Pearson interval over the completed; the
    mean strokes of a stop over the completed; the false-stop rate over all N; the measured
    rates the analysis is compared with over the trials without a fault."""
    s = summary.variant_summary(_ten_trials())
    assert (s["trials"], s["completed"], s["correct_stops"], s["false_stops"], s["no_stop"],
            s["faults"]) == (10, 6, 4, 2, 3, 1)
    assert s["success_rate_completed"] == pytest.approx(4 / 6)
    assert s["ci95"] == pytest.approx(summary.clopper_pearson(4, 6))
    assert s["ci95"] != pytest.approx(summary.clopper_pearson(4, 10))
    assert s["mean_insertions_stopped"] == pytest.approx((1 + 2 + 2 + 3 + 1 + 1) / 6)
    assert s["mean_insertions"] == pytest.approx(25 / 10)
    assert s["mean_insertions_without_fault"] == pytest.approx(25 / 9)
    assert s["false_stop_rate"] == pytest.approx(2 / 10)
    assert s["false_stop_ci95"] == pytest.approx(summary.clopper_pearson(2, 10))
    assert s["trials_without_fault"] == 9
    m = summary.headline_measured(s)
    assert m["trials_compared"] == 9
    assert m["measured_false_stop_rate"] == pytest.approx(2 / 9)
    assert m["measured_ci95"] == pytest.approx(summary.clopper_pearson(2, 9))
    assert m["measured_no_stop_rate"] == pytest.approx(3 / 9)


def test_the_most_common_fault_is_the_most_frequent_kind():
    """fault_kinds: most common first; texts alike up to their numbers are one kind, named by
    the first of them. A rare fault seen first does not lead."""
    texts = ["rare fault", "arm error 3 at t=1.0", "arm error 3 at t=2.5", "arm error 4 at t=7"]
    assert summary.fault_kinds(texts) == [(3, "arm error 3 at t=1.0"), (1, "rare fault")]
    tr = {"outcome": np.array(["fault"] * 4 + ["correct_stop"] * 6, dtype=object),
          "insertions": np.array([0, 1, 1, 2] + [1] * 6),
          "fault": np.array(texts + [""] * 6, dtype=object)}
    s = summary.variant_summary(tr)
    assert (s["most_common_fault"], s["most_common_fault_count"]) == ("arm error 3 at t=1.0", 3)
