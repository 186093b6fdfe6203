"""`ffc-twin study`: outputs, the --json line, bad input refused before any work."""

import json
import sqlite3

import numpy as np
import pytest

from twin.cli import main

JSON_KEYS = {"trials", "completed", "success_rate_completed", "ci95", "false_stops", "no_stop",
             "faults", "mean_insertions", "max_insertions"}


def _run(capsys, *argv):
    rc = main(["study", "--quiet", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_matrix_study_outputs_and_json(tmp_path, capsys):
    out = tmp_path / "s"
    rc, stdout, err = _run(capsys, "--perception", "matrix", "--trials", 300, "--workers", 1,
                           "--out", out, "--json")
    assert rc == 0, err
    last = json.loads(stdout.strip().splitlines()[-1])
    assert set(last) == {"with_memory", "without_memory", "wall_s", "notes"}
    # the notes the report and summary.json keep (info.notes), a list
    assert last["notes"] == ["memory p(z|s) and the perceptions drawn: the study's published "
                             "Table 2 counts (--counts FILE for another)"]
    assert json.loads((out / "summary.json").read_text())["info"]["notes"] == last["notes"][0]
    for v in ("with_memory", "without_memory"):
        s = last[v]
        assert set(s) == JSON_KEYS
        assert s["trials"] == 300
        assert s["completed"] + s["no_stop"] + s["faults"] == 300
        lo, hi = s["ci95"]
        assert 0 <= lo <= s["success_rate_completed"] <= hi <= 1
        assert 1 <= s["mean_insertions"] <= s["max_insertions"] <= 10
    for name in ["report.html", "summary.json", "summary.csv", "trials.csv", "iterations.csv",
                 "per_iteration.csv", "fig7.png", "false_stop_vs_offset.png",
                 "false_stop_within_region.png"] + [f"fig7_{k}.png" for k in "ABCDEF"]:
        assert (out / name).is_file(), name
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and 'src="http' not in html
    # The headline compares false stops and no stops with the exact analysis.
    for v in ("with_memory", "without_memory"):
        h = json.loads((out / "summary.json").read_text())["headline"][v]
        lo, hi = h["measured_no_stop_ci95"]
        assert lo <= h["measured_no_stop_rate"] <= hi
        assert h["analysis_no_stop_inside_ci"] == (lo <= h["analysis_no_stop"] <= hi)
    assert "no stop within K" in html and "MAE of |s| per iteration 0..K-1 (regions)" in html
    assert html.count("<img") >= 8 and "exact analysis" in html
    assert "the packaged default.yaml (`Default`)" in html  # the scenario by name, not only hash
    # The matrix tier perceives with no model, and its Run table says so (it once showed "–").
    info = json.loads((out / "summary.json").read_text())["info"]
    assert info["model"] == "none (p(z|s) draws: no TCN)"
    assert "<td>model</td><td>none (p(z|s) draws: no TCN)</td>" in html
    # At rest the store is one plain file (no -wal/-shm: a reader who cannot write the
    # folder can open it) ...
    assert sorted(p.name for p in out.glob("study.sqlite*")) == ["study.sqlite"]
    db = sqlite3.connect(out / "study.sqlite")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    assert db.execute("SELECT COUNT(*) FROM trials").fetchone()[0] == 600
    n_it = db.execute("SELECT COUNT(*) FROM iterations").fetchone()[0]
    assert n_it == db.execute("SELECT SUM(insertions) FROM trials").fetchone()[0]
    trials_csv = (out / "trials.csv").read_text().splitlines()
    assert len(trials_csv) == 601 and trials_csv[0].startswith("variant,trial,initial_offset_mm")
    # `reliability replay` reads the study's own iterations.csv: one test per variant and trial.
    rc = main(["reliability", "replay", "--log", str(out / "iterations.csv"), "--out",
               str(tmp_path / "replayed.csv"), "--json"])
    replayed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and replayed["tests"] == 600 and replayed["rows"] == n_it
    assert sorted(p.name for p in out.glob("study.sqlite*")) == ["study.sqlite"]  # ... read only
    # Each variant with its own policy: the study's actions and stops come back exactly.
    assert replayed["action_mismatches"] == 0 and replayed["stops_before_log_end"] == 0
    assert replayed["settings"]["policy"] == ["with_memory", "without_memory"]
    # ... and so do its estimates, reliabilities and stop flags, row by row.
    assert replayed["rows_with_recorded_decisions"] == n_it
    for key in ("estimate", "reliability", "stop"):
        assert replayed[f"{key}_mismatches"] == 0, replayed["decision_mismatch_details"]
    assert replayed["rows_with_actual"] == n_it and 0 < replayed["perception_accuracy"] <= 1
    # The headline compares with the exact analysis of the memory's p(z|s).
    from reliability.analysis import analyze
    from studies.summary import status_weights
    from studies.tiers import make_policy
    from twin.scenario import LoadScenario

    full = json.loads((out / "summary.json").read_text())
    sc = LoadScenario()
    e = sc.regions.edges_mm
    w = status_weights(e[0] - 1.5, e[1] + 1.5, e, sc.regions.width_mm, sc.regions.n)
    assert full["initial_status_weights"] == pytest.approx(w.tolist())
    for v in ("with_memory", "without_memory"):
        exact = analyze(make_policy(sc, v), initial=w)["mean"]
        h = full["headline"][v]
        assert h["analysis_false_stop"] == pytest.approx(exact["p_false_stop"])
        assert h["analysis_e_insertions_all"] == pytest.approx(exact["e_insertions_all"])
        assert h["measured_false_stop_rate"] == last[v]["false_stops"] / 300
    assert len(full["per_iteration"]["with_memory"]["mae"]) == 10
    # Without --resume the folder is refused; with it, nothing is left to do and the summary
    # is the same.
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 300, "--out", out)
    assert rc == 2 and "--resume" in err
    first = json.loads((out / "summary.json").read_text())
    rc, stdout, err = _run(capsys, "--perception", "matrix", "--trials", 300, "--out", out,
                           "--resume", "--json")
    assert rc == 0, err
    again = json.loads((out / "summary.json").read_text())
    assert again["per_variant"] == first["per_variant"]
    assert again["info"]["units_run_now"] == 0


@pytest.mark.parametrize("argv, message", [
    (["--trials", "0"], "--trials 0: must be >= 1"),
    (["--trials", "-3"], "--trials -3: must be >= 1"),
    (["--workers", "0"], "--workers 0: must be 1..1024"),
    (["--workers", "100000"], "--workers 100000: must be 1..1024 with --backend process"),
    (["--offset-range", "-5", "1"], "outside the workspace"),
    (["--offset-range", "1", "-1"], "lo <= hi"),
    (["--offset-range", "nan", "1"], "must be finite numbers"),
    (["--sensor", "bank:/nonexistent/bank", "--model", "/nonexistent/model"],
     "/nonexistent/model: model folder not found"),
    (["--sensor", "sideways"], "expected `physics` or `bank:DIR`"),
    (["--sensor", "bank:/x", "--perception", "matrix"], "uses no sensor"),
    (["--counts", "/nonexistent/counts.json", "--perception", "matrix"], "file not found"),
    (["--variants", "with_memory,telepathy", "--perception", "matrix"], "unknown variant"),
    (["--perception", "matrix", "--model", "/nonexistent"], "runs no TCN: drop --model"),
    (["--perception", "matrix", "--replay", "auto"], "the matrix tier has none"),
    (["--trials", "3", "--replay", "7"], "trial 7 is not one of this study's trials 0..2"),
    (["--trials", "3", "--replay", "1:foo"], "variant 'foo' is not one of this study's"),
    (["--perception", "matrix", "--bank-neighbors", "3"], "apply to the bank tier"),
    (["--no-bank-cache"], "apply to the bank tier"),
    # A typo of 1e12 trials was a list of 5e8 units (MemoryError, or the OOM killer).
    (["--perception", "matrix", "--trials", "1000000000000"], "units, more than 1,000,000"),
    (["--perception", "matrix", "--unit-size", "1000000000"], "at most 100,000 trials per unit"),
])
def test_bad_input_is_refused_before_work(tmp_path, capsys, argv, message):
    out = tmp_path / "never"
    rc, _, err = _run(capsys, *argv, "--out", out)
    assert rc == 2
    assert message in err
    assert not out.exists()


def test_an_unwritable_out_folder_is_one_error_line(tmp_path, capsys, monkeypatch):
    """A read-only --out raised sqlite3's `unable to open database file` as a traceback.
    (Tests run as root here, which writes anywhere: the refusal is sqlite's, simulated.)"""
    import studies.store

    def refuse(*args, **kwargs):
        raise sqlite3.OperationalError("unable to open database file")

    monkeypatch.setattr(studies.store.sqlite3, "connect", refuse)
    out = tmp_path / "ro"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 5, "--out", out)
    assert rc == 2
    assert f"{out}: cannot write the study there (unable to open database file)" in err


def test_offset_margin_outside_workspace_names_the_field(tmp_path, capsys):
    sc = tmp_path / "wide.yaml"
    sc.write_text("Default:\n  study:\n    offset_margin_mm: 2.0\n")
    rc, _, err = _run(capsys, "--scenario", sc, "--perception", "matrix", "--out", tmp_path / "o")
    assert rc == 2 and f"study.offset_margin_mm = 2 ({sc}:3 (scenario `Default`))" in err
    assert "workspace" in err


def test_refuses_to_resume_into_another_scenario(tmp_path, capsys):
    out = tmp_path / "s"
    # --resume where no study is yet (a requeued job passes it every time): one is started,
    # and it says so (a mistyped --out would otherwise rerun everything in silence).
    rc, stdout, err = _run(capsys, "--perception", "matrix", "--trials", 50, "--out", out,
                           "--resume")
    assert rc == 0, err
    assert f"--resume: no study in {out} yet: starting one" in stdout
    rc, stdout, err = _run(capsys, "--perception", "matrix", "--trials", 50, "--out", out,
                           "--resume")
    assert rc == 0 and "resuming:" in stdout and "starting one" not in stdout
    other = tmp_path / "other.yaml"
    other.write_text("Default:\n  memory:\n    gamma_target: 0.99\n")
    before = sqlite3.connect(out / "study.sqlite").execute(
        "SELECT COUNT(*) FROM trials").fetchone()[0]
    rc, _, err = _run(capsys, "--scenario", other, "--perception", "matrix", "--trials", 50,
                      "--out", out, "--resume")
    assert rc == 2
    assert "refusing to resume" in err and "scenario differs" in err
    # The changed field is named, not only the texts' hashes.
    assert "scenario differs (memory.gamma_target: stored 0.999, this run 0.99;" in err
    named = tmp_path / "named"
    rc, _, err = _run(capsys, "--scenario", other, "--perception", "matrix", "--trials", 50,
                      "--out", named)
    assert rc == 0, err
    assert f"{other} (`Default`)" in (named / "report.html").read_text()
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 60, "--out", out, "--resume")
    assert rc == 2 and "trials: stored '50', this run '60'" in err
    after = sqlite3.connect(out / "study.sqlite").execute(
        "SELECT COUNT(*) FROM trials").fetchone()[0]
    assert before == after


def test_an_empty_out_path_is_refused(tmp_path, capsys, monkeypatch):
    """Path("") is the working directory: a study wrote all its files there."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["study", "--perception", "matrix", "--trials", "5", "--out", ""])
    assert e.value.code == 2 and "--out: an empty path" in capsys.readouterr().err
    (tmp_path / "s.yaml").write_text("Default:\n  study:\n    out_dir: ''\n")
    rc, _, err = _run(capsys, "--scenario", "s.yaml", "--perception", "matrix", "--trials", 5)
    assert rc == 2 and "study.out_dir is empty" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.yaml"]


def test_a_corrupt_store_is_named_on_resume(tmp_path, capsys):
    out = tmp_path / "s"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--out", out)
    assert rc == 0, err
    (out / "study.sqlite").write_bytes(b"garbage\n")
    for suffix in ("-wal", "-shm"):
        (out / f"study.sqlite{suffix}").unlink(missing_ok=True)
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--out", out, "--resume")
    assert rc == 2
    assert f"{out / 'study.sqlite'}: not a readable study store (file is not a database)" in err


@pytest.mark.parametrize("edit, message", [
    ("UPDATE trials SET outcome = 'banana', insertions = -7 WHERE trial = 0 AND "
     "variant = 'with_memory'",
     "table trials, row (trial 0, variant 'with_memory'): outcome 'banana' is none of "
     "correct_stop, false_stop"),
    ("UPDATE trials SET insertions = -7 WHERE trial = 0 AND variant = 'with_memory'",
     "table trials, row (trial 0, variant 'with_memory'): insertions -7 is not an integer "
     "0..10 (K = memory.max_iterations)"),
    ("DELETE FROM trials WHERE trial = 1 AND variant = 'with_memory'; DELETE FROM iterations "
     "WHERE trial = 1 AND variant = 'with_memory'",
     "table units, row (unit 0, variant 'with_memory'): n_trials 3, but table trials holds 2 "
     "of its rows"),
])
def test_a_store_edited_by_hand_is_refused_on_resume(tmp_path, capsys, edit, message):
    """A hand-edited study.sqlite resumed silently: "with_memory: 3 trials, completed 2 ...
    mean insertions -1.000", or 2 trials of a --trials 3 study whose marker said 3."""
    out = tmp_path / "s"
    args = ("--perception", "matrix", "--trials", 3, "--workers", 1, "--out", out)
    rc, _, err = _run(capsys, *args)
    assert rc == 0, err
    db = sqlite3.connect(out / "study.sqlite")
    db.executescript(edit)
    db.close()
    rc, stdout, err = _run(capsys, *args, "--resume")
    assert rc == 2 and "report:" not in stdout
    assert (f"{out / 'study.sqlite'}: not this study's rows as it wrote them (edited or damaged "
            f"since): {message}") in err
    assert "restore the store from a copy, or choose another --out" in err


@pytest.mark.parametrize("old_store", [False, True])
def test_a_resumed_study_names_every_version_that_computed_its_units(tmp_path, capsys,
                                                                     monkeypatch, old_store):
    """The report and summary.json named only the resuming version, also for the units an
    older one computed, and the store kept no versions. Each version set is listed with its
    units; a store made before they were recorded resumes, its units' versions unknown."""
    import twin

    out = tmp_path / "s"
    args = ("--perception", "matrix", "--trials", 4, "--unit-size", 2, "--workers", 1,
            "--out", out)
    rc, _, err = _run(capsys, *args)
    assert rc == 0, err
    first = twin.__version__
    db = sqlite3.connect(out / "study.sqlite")
    # unit 1 (trials 2, 3) as a run stopped before it left it: none of its rows
    db.executescript("DELETE FROM units WHERE unit = 1; DELETE FROM trials WHERE unit = 1; "
                     "DELETE FROM iterations WHERE trial >= 2; "
                     "DELETE FROM unit_runs WHERE unit = 1;")
    if old_store:  # (made by a version before the store recorded them)
        db.executescript("DROP TABLE unit_runs; DROP TABLE runs;")
    db.commit()
    db.close()
    monkeypatch.setattr(twin, "__version__", "9.9.9")
    rc, stdout, err = _run(capsys, *args, "--resume")
    assert rc == 0, err
    assert "resuming: 2 (unit, variant) runs already committed" in stdout
    info = json.loads((out / "summary.json").read_text())["info"]
    assert info["ffc_twin_version"] == "9.9.9"  # (the report's writer)
    listed = info["units_by_versions"]
    # (units no run recorded last, and not said to be the earlier: an older ffc-twin may
    # also have resumed the store after a newer one)
    assert [(e["ffc_twin_version"], e["units"]) for e in listed] == \
        ([("9.9.9", 2), ("unknown", 2)] if old_store else [(first, 2), ("9.9.9", 2)])
    assert set(listed[0]) == {"ffc_twin_version", "drake_version", "torch_version",
                              "numpy_version", "units"}
    page = (out / "report.html").read_text()
    if old_store:
        assert "the study's units were computed by ffc-twin 9.9.9 (drake " in page
        assert "; versions not recorded (an ffc-twin that records none, before or after the " \
               "recorded runs): 2 (unit, variant) runs.</p>" in page
    else:
        assert f"the study's units were computed by ffc-twin {first} (drake " in page
        assert "; ffc-twin 9.9.9 (drake " in page and "): 2 (unit, variant) runs.</p>" in page


def test_a_study_from_one_fixed_offset_is_reported(tmp_path, capsys):
    """lo == hi once ran every trial and then failed in the report (no offset bins), and
    --resume failed the same way: the results could never be reported."""
    out = tmp_path / "fixed"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--offset-range",
                      "0.3", "0.3", "--out", out)
    assert rc == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["per_variant"]["with_memory"]["trials"] == 20
    assert (out / "report.html").is_file()
    # On a region edge: the analysis starts every trial where the trials start, in M (edges
    # are insertable), not half in M and half in R1.
    from twin.scenario import LoadScenario

    p_r = LoadScenario().regions.edges_mm[1]
    edge = tmp_path / "edge"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--offset-range",
                      str(p_r), str(p_r), "--out", edge, "--variants", "without_memory")
    assert rc == 0, err
    summary = json.loads((edge / "summary.json").read_text())
    assert summary["initial_status_weights"] == [0, 0, 0, 1, 0, 0, 0]


def test_physics_tier_without_twin_episode_is_an_import_error(tmp_path, capsys, monkeypatch):
    """A build without twin/episode.py fails as any missing module does (CONTRIBUTING: no
    "not implemented yet" fallback), before any work."""
    import sys

    monkeypatch.setitem(sys.modules, "twin.episode", None)  # `import twin.episode` raises
    out = tmp_path / "p"
    with pytest.raises(ImportError, match="twin.episode"):
        _run(capsys, "--trials", 1, "--out", out)
    assert not out.exists()


def _faulting_episodes(monkeypatch):
    """run_episode replaced by one whose episodes all end on a named fault (a stroke the
    perception could not read) after 1 + seed % 5 logged strokes."""
    import twin.episode
    from reliability.records import EpisodeRecord, IterationRecord

    def run_episode(scenario, offset_mm, seed, variant):
        k = 1 + seed % 5
        rows = [IterationRecord(iteration=i, action=0, true_status=1, true_offset_mm=offset_mm,
                                perception=1, estimate=1, reliability=0.5, inserted=0)
                for i in range(k)]
        return EpisodeRecord(variant=variant, initial_offset_mm=offset_mm, seed=seed,
                             outcome="fault", insertions=k, iterations=rows,
                             fault="stroke not perceived at t = 1.000 s: no contact")

    monkeypatch.setattr(twin.episode, "run_episode", run_episode)


def test_faults_are_counted_in_the_console_line_and_the_json(tmp_path, capsys, monkeypatch):
    """Faulted trials are neither completed nor no stop: the console line and --json name
    them, so that completed + no stop + faults = trials (they were missing from both)."""
    _faulting_episodes(monkeypatch)
    out = tmp_path / "f"
    rc, stdout, err = _run(capsys, "--trials", 2, "--workers", 1, "--offset-range", 0.8, 0.9,
                           "--out", out, "--json")
    assert rc == 0, err
    last = json.loads(stdout.strip().splitlines()[-1])
    summary = json.loads((out / "summary.json").read_text())["per_variant"]
    for v in ("with_memory", "without_memory"):
        s = last[v]
        assert set(s) == JSON_KEYS
        assert (s["completed"], s["no_stop"], s["faults"]) == (0, 0, 2)
        assert s["faults"] == summary[v]["faults"]
        # a fault's strokes count in the mean / max over all trials (not in the stopped mean)
        rows = [r.split(",") for r in (out / "trials.csv").read_text().splitlines()[1:]
                if r.startswith(v + ",")]
        assert [r[4] for r in rows] == ["fault", "fault"]
        ins = [1 + int(r[3]) % 5 for r in rows]
        assert [int(r[5]) for r in rows] == ins
        assert s["mean_insertions"] == pytest.approx(np.mean(ins))
        assert s["max_insertions"] == max(ins)
        assert summary[v]["mean_insertions_stopped"] is None
        line = next(ln for ln in stdout.splitlines() if ln.lstrip().startswith(f"{v}:"))
        assert "completed 0," in line and "no stop 0, faults 2," in line


def test_report_embeds_a_replay_html(tmp_path, capsys):
    """The meshcat replay hook: a replay file given to the report is embedded (srcdoc)."""
    from studies import report
    from studies.store import StudyStore
    from twin.regions import offset_range
    from twin.scenario import LoadScenario

    out = tmp_path / "s"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 40, "--out", out)
    assert rc == 0, err
    replay = tmp_path / "replay.html"
    replay.write_text("<html><body><p>meshcat \"scene\" & <b>trial 0</b></p></body></html>")
    sc = LoadScenario()
    store = StudyStore(out / "study.sqlite")
    try:
        report.build(store, out, sc, tier="matrix", variants=("with_memory", "without_memory"),
                     offset_range_mm=offset_range(sc.regions.edges_mm, 1.5), wall_s=1.0,
                     info={}, replay_html=replay)
    finally:
        store.close()
    html = (out / "report.html").read_text()
    assert "<h2>Meshcat replay</h2>" in html and "srcdoc=" in html
    assert "meshcat &quot;scene&quot; &amp; &lt;b&gt;trial 0" in html


def test_replay_of_a_study_log_uses_the_study_memory_settings(tmp_path, capsys):
    """A study run with another p(z|s) (and γ) is replayed with those, read from its store."""
    import csv
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[1] / "perception/default_model/perception_matrix.json"
    counts = tmp_path / "counts.json"
    counts.write_text(shipped.read_text())
    scen = tmp_path / "alpha.yaml"
    scen.write_text("Default:\n  memory:\n    gamma_target: 0.99\n")
    out = tmp_path / "s"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 40, "--workers", 1,
                      "--variants", "with_memory", "--counts", counts, "--scenario", scen,
                      "--out", out)
    assert rc == 0, err
    log = out / "iterations.csv"
    # The counts file changes after the study: the replay uses the counts the study ran with.
    counts.write_text(json.dumps({"counts": (np.eye(7, dtype=int) * 10 + 1).tolist()}))
    rc = main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "r.csv"),
               "--json"])
    stdout, err = capsys.readouterr()
    assert rc == 0 and "memory settings of the study's stored scenario" in stdout
    assert "changed since the study ran" in err
    rep = json.loads(stdout.strip().splitlines()[-1])
    assert rep["settings"]["gamma"] == 0.99
    # The file the study used is named, not the temporary copy the replay read its text from.
    assert rep["settings"]["counts"] == str(counts.resolve())
    # ... and a resume of the study with the changed file is refused.
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 40, "--workers", 1,
                      "--variants", "with_memory", "--counts", counts, "--scenario", scen,
                      "--out", out, "--resume")
    assert rc == 2 and "p(z|s) differs" in err
    # The recorded run and the replay agree on every action and every stop.
    assert rep["action_mismatches"] == 0 and rep["stops_before_log_end"] == 0
    with open(tmp_path / "r.csv", newline="") as f:
        header = next(csv.reader(f))
    assert len(header) == len(set(header)), header  # the replay's columns do not shadow the log's
    assert {"replay_estimate", "replay_reliability", "replay_stop", "estimate"} <= set(header)
    with open(tmp_path / "r.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rep["stopped_tests"] == sum(r["stop"] == "1" for r in rows) > 0
    assert all(r["stop"] == r["replay_stop"] and r["estimate"] == r["replay_estimate"]
               and abs(float(r["reliability"]) - float(r["replay_reliability"])) < 1e-6
               for r in rows)
    # Without the store beside it, the default settings are used and a note says so.
    lone = tmp_path / "lone" / "iterations.csv"
    lone.parent.mkdir()
    lone.write_text(log.read_text())
    rc = main(["reliability", "replay", "--log", str(lone), "--out", str(tmp_path / "r2.csv")])
    _, err = capsys.readouterr()
    assert rc == 0 and "no study.sqlite is beside it" in err
    # A gzip-compressed log (a large study writes iterations.csv.gz) replays the same.
    import gzip

    packed = out / "iterations.csv.gz"
    packed.write_bytes(gzip.compress(log.read_bytes()))
    rc = main(["reliability", "replay", "--log", str(packed), "--out", str(tmp_path / "r3.csv"),
               "--json"])
    rep3 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and rep3["rows"] == rep["rows"] and rep3["reliability_mismatches"] == 0
    packed.unlink()
    # Another study's log beside this store is refused, not replayed with its settings.
    other = tmp_path / "other"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 7, "--workers", 1,
                      "--variants", "with_memory", "--out", other)
    assert rc == 0, err
    (out / "iterations.csv").write_text((other / "iterations.csv").read_text())
    rc = main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "r4.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "holds 40 tests" in err and "not this log's study" in err


@pytest.mark.parametrize("how", ["sigterm", "group_sigterm", "worker_killed"])
def test_a_stopped_study_keeps_its_units_and_says_so(tmp_path, how):
    """SIGTERM (a scheduler's stop; Slurm's scancel signals the whole process group) ends the
    study like Ctrl-C: finished units kept, a --resume hint, no worker tracebacks, no hang. A
    worker killed outright (out of memory) ends it too, with exit status 1 and the same hint
    (a multiprocessing.Pool waited for the lost task forever)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "s"
    argv = [sys.executable, "-m", "twin.cli", "study", "--perception", "matrix", "--trials",
            "2000000", "--unit-size", "2000", "--workers", "2", "--quiet", "--out", str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        units = 0
        while time.monotonic() < deadline and proc.poll() is None and units == 0:
            time.sleep(0.5)
            if (out / "study.sqlite").exists():
                try:
                    units = sqlite3.connect(out / "study.sqlite").execute(
                        "SELECT COUNT(*) FROM units").fetchone()[0]
                except sqlite3.Error:
                    units = 0
        assert units > 0 and proc.poll() is None
        if how == "sigterm":
            os.kill(proc.pid, signal.SIGTERM)
        elif how == "group_sigterm":
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            children = open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split()
            assert children, "no worker processes"
            os.kill(int(children[0]), signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == (1 if how == "worker_killed" else 143), err  # 128 + SIGTERM
    assert "--resume" in err and "Traceback" not in err and "ForkPoolWorker" not in err
    if how == "worker_killed":
        assert "a study worker process died" in err
    kept = sqlite3.connect(out / "study.sqlite").execute("SELECT COUNT(*) FROM units").fetchone()
    assert kept[0] >= units


def test_the_report_analyses_the_world_a_noisy_matrix_study_simulates(tmp_path, capsys):
    """With actuation noise the matrix tier's truth moves by the clipped kernel; the report's
    exact analysis must model that world too (it analysed a noise-free truth: every "in CI?"
    row said no at 200k trials)."""
    scen = tmp_path / "noisy.yaml"
    scen.write_text("Default:\n  memory:\n    actuation_sigma_mm: 0.15\n    max_iterations: 4\n")
    out = tmp_path / "s"
    rc, said, err = _run(capsys, "--perception", "matrix", "--trials", 20000, "--workers", 2,
                         "--scenario", scen, "--out", out)
    assert rc == 0, err
    head = json.loads((out / "summary.json").read_text())["headline"]
    for v in ("with_memory", "without_memory"):
        h = head[v]
        assert h["analysis_no_stop_inside_ci"], (v, h)
        assert h["analysis_inside_ci"], (v, h)
    # The memory keeps searching under noise (about two in three after 4 strokes), the
    # analysis says so, and it is not the noise-free figure.
    assert 0.6 < head["with_memory"]["analysis_no_stop"] < 0.7
    # And the study said why before it ran: σ caps γ below γ_target (a warning on stderr, as
    # `simulate` and `reliability analyze` say it, not among stdout's notes; a kept note).
    assert "ffc-twin: warning: actuation σ = 0.15 mm moves" in err
    assert "settle the memory at γ = 0.998405, below γ_target = 0.999" in err
    assert "settle the memory" not in said
    assert "settle the memory" in (out / "report.html").read_text()


def test_a_matrix_study_records_the_strokes_whose_belief_lost_all_mass(tmp_path, capsys):
    """The R3 row also reads L3: the filter moves +3, R3's mass is pushed past +n, and the next
    reading contradicts what is left (zero mass). The store keeps the flag per stroke, as the
    replay of its own log recomputes it."""
    counts = [[50 if i == j else 0 for j in range(7)] for i in range(7)]
    counts[6] = [10, 0, 0, 0, 0, 0, 40]
    cfile = tmp_path / "zm.json"
    cfile.write_text(json.dumps({"counts": counts}))
    out = tmp_path / "zm"
    assert main(["study", "--perception", "matrix", "--trials", "400", "--counts", str(cfile),
                 "--offset-range", "1.7", "1.9", "--variants", "with_memory", "--out", str(out),
                 "--quiet"]) == 0
    capsys.readouterr()
    db = sqlite3.connect(out / "study.sqlite")
    stored = db.execute("SELECT SUM(zero_mass) FROM iterations").fetchone()[0]
    db.close()
    assert stored > 0
    assert main(["reliability", "replay", "--log", str(out / "iterations.csv"), "--out",
                 str(tmp_path / "r.csv"), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert replayed["zero_mass_events"] == stored and replayed["zero_mass_mismatches"] == 0


def test_a_report_that_cannot_be_written_keeps_every_unit_and_says_resume(tmp_path, capsys,
                                                                         monkeypatch):
    """A full disk while writing the report once ended in a traceback (no summary, no hint) and
    left a cut trials.csv beside a written summary.json: now one line naming the path and
    --resume, no cut file, and --resume writes the report."""
    import errno
    import os

    out = tmp_path / "s"
    real_fsync = os.fsync
    calls = {"n": 0}

    def fsync(fd):  # the third output (per_iteration.csv's, after summary.json/.csv) fails
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 40, "--out", out)
    assert rc == 2, err
    assert "cannot write the report (" in err and "No space left on device" in err
    assert "run the same command with --resume to write it" in err
    assert not (out / "per_iteration.csv").exists() and not (out / "trials.csv").exists()
    assert not [p for p in os.listdir(out) if p.endswith(".tmp")]
    monkeypatch.undo()
    rc, stdout, err = _run(capsys, "--perception", "matrix", "--trials", 40, "--out", out,
                           "--resume", "--json")
    assert rc == 0, err
    assert len((out / "trials.csv").read_text().splitlines()) == 2 * 40 + 1


def test_a_studys_results_without_their_store_are_not_replaced(tmp_path, capsys):
    """The store deleted to save space (the largest file), a new study on the folder replaced
    trials.csv, summary.json and the report in silence."""
    out = tmp_path / "s"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 30, "--out", out)
    assert rc == 0, err
    before = (out / "trials.csv").read_bytes()
    for p in out.glob("study.sqlite*"):
        p.unlink()
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 10, "--out", out)
    assert rc == 2
    assert f"{out} holds a study's results (summary.json, summary.csv, trials.csv" in err
    assert "no study.sqlite" in err
    assert (out / "trials.csv").read_bytes() == before


def test_resume_where_no_store_is_follows_a_plain_runs_rules(tmp_path, capsys):
    """A requeued job passes --resume every time: in a folder with other files and no store it
    was refused ("not empty; nothing to resume") where the same command without --resume
    started the study. It starts one now, says so, and leaves the other files alone; a study's
    results without their store are refused as a plain run refuses them."""
    out = tmp_path / "X"
    out.mkdir()
    (out / "notes.txt").write_text("hi\n")
    rc, stdout, err = _run(capsys, "--perception", "matrix", "--trials", 3, "--out", out,
                           "--resume")
    assert rc == 0, err
    assert f"--resume: no study in {out} yet: starting one" in stdout
    assert (out / "notes.txt").read_text() == "hi\n" and (out / "report.html").is_file()
    for p in out.glob("study.sqlite*"):
        p.unlink()
    before = (out / "trials.csv").read_bytes()
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 3, "--out", out, "--resume")
    assert rc == 2 and f"{out} holds a study's results (summary.json" in err
    assert (out / "trials.csv").read_bytes() == before


def _fail_unit(monkeypatch, error, unit=2):
    import studies.runner

    real = studies.runner.run_unit_timed

    def run_unit_timed(tier, u, variant):
        if u.index == unit:
            raise error
        return real(tier, u, variant)

    monkeypatch.setattr(studies.runner, "run_unit_timed", run_unit_timed)


@pytest.mark.parametrize("error, says", [
    (MemoryError("Unable to allocate 1.53 MiB for an array"),
     "unit 2 (with_memory) ran out of memory (Unable to allocate 1.53 MiB"),
    (sqlite3.OperationalError("database is locked"),
     "database is locked; 2 (unit, variant) runs finished, kept in it: another program holds "
     "a lock"),
])
def test_a_unit_out_of_memory_or_a_locked_store_is_one_line_with_the_units_kept(
        tmp_path, capsys, monkeypatch, error, says):
    """A worker's MemoryError was 'stopped by the error below' and a 40-line traceback naming
    no unit; another program's lock on the store a bare traceback without the units kept."""
    if isinstance(error, sqlite3.OperationalError):
        from studies.store import StudyStore

        real = StudyStore.write_rows

        def write_rows(self, unit_index, *args):
            if unit_index == 1:
                raise error
            return real(self, unit_index, *args)

        monkeypatch.setattr(StudyStore, "write_rows", write_rows)
    else:
        _fail_unit(monkeypatch, error)
    out = tmp_path / "s"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 50, "--unit-size", 10,
                      "--workers", 1, "--out", out)
    # out of memory: exit 1 as any command's (it ran; its resources failed), one worker: no
    # "fewer --workers"; a locked store: exit 2
    assert rc == (1 if isinstance(error, MemoryError) else 2) and says in err, err
    assert "--resume" in err and "Traceback" not in err and "fewer --workers" not in err
    monkeypatch.undo()
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 50, "--unit-size", 10,
                      "--workers", 1, "--out", out, "--resume")
    assert rc == 0, err


def test_out_of_memory_while_writing_the_report_keeps_the_units_and_says_resume(
        tmp_path, capsys, monkeypatch):
    import studies.cmd_study

    def report(*args, **kwargs):
        raise MemoryError()

    monkeypatch.setattr(studies.cmd_study, "_report", report)
    out = tmp_path / "s"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--out", out)
    assert rc == 1 and "out of memory while writing the report" in err and "--resume" in err


def test_the_user_error_types_are_found_without_importing_anything(tmp_path):
    """Handling an error imported torch (perception.model) to know its error types: out of
    memory, the import itself failed (a second traceback)."""
    import subprocess
    import sys

    script = ("import sys; from twin.cli import _user_errors, _USER_ERRORS; _user_errors(); "
              "print(sorted(m for m in ('torch', 'pydrake', 'scipy') if m in sys.modules)); "
              "import importlib; "
              "print(all(isinstance(getattr(importlib.import_module(m), n), type) "
              "for m, n in _USER_ERRORS))")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120)
    assert out.stdout.split() == ["[]", "True"], out.stderr


def test_a_scenarios_worker_count_out_of_range_names_the_field_and_file(tmp_path, capsys):
    """`study.workers: 2000` in a scenario was reported as '--workers 2000', an option the user
    never gave."""
    sc = tmp_path / "w.yaml"
    sc.write_text("Default:\n  study:\n    workers: 2000\n")
    rc, _, err = _run(capsys, "--scenario", sc, "--perception", "matrix", "--out", tmp_path / "o")
    assert rc == 2 and f"study.workers = 2000 ({sc}:3 (scenario `Default`)): must be 1..1024" in err, err


def test_the_header_says_how_many_workers_start_when_units_are_fewer(tmp_path, capsys):
    """--workers 8 on a study of 2 (unit, variant) runs said '8 worker(s)'; 2 start."""
    rc, out, _ = _run(capsys, "--perception", "matrix", "--trials", 20, "--workers", 8,
                      "--out", tmp_path / "s")
    assert rc == 0 and "8 worker(s) (2 started: one per unfinished (unit, variant) run)" in out


def test_an_offset_range_beyond_the_arms_reach_is_refused_before_work(tmp_path, capsys):
    """The physics tier starts every trial at its offset: an arm with less reach than the
    range ran units, then stopped on the first offset beyond it (naming `offset_mm`, and a
    narrower range is another study, not a --resume)."""
    sc = tmp_path / "reach.yaml"
    sc.write_text("Default:\n  arm: {max_lateral_mm: 1.0}\n  study: {trials: 1000000000000}\n")
    out = tmp_path / "o"
    rc, _, err = _run(capsys, "--scenario", sc, "--trials", 4, "--out", out)
    assert rc == 2 and f"study.offset_margin_mm = 1.5 ({sc} (scenario `Default`))" in err, err
    assert "beyond the arm's lateral reach ±arm.max_lateral_mm = ±1 mm" in err
    assert not out.exists()
    # the matrix tier moves no arm; a scenario's trial count is named as the field it is
    rc, _, err = _run(capsys, "--scenario", sc, "--perception", "matrix", "--out", out)
    assert rc == 2 and f"study.trials = 1000000000000 ({sc}:3 (scenario `Default`)) in units of" in err, err


def test_a_scenario_the_stroke_checks_refuse_is_named_with_its_file(tmp_path, capsys):
    sc = tmp_path / "sr20.yaml"
    sc.write_text("Default:\n  sensor: {sample_rate: 20}\n")
    rc, _, err = _run(capsys, "--scenario", sc, "--trials", 2, "--out", tmp_path / "o")
    assert rc == 2 and f"scenario {sc}:2 (scenario `Default`): " in err and "a stroke lasts" in err, err


def test_a_physics_study_says_once_when_actuation_noise_caps_gamma(tmp_path, capfd):
    # Each worker's controller warned again, on stderr and never in the report (capfd: the
    # workers' stderr is their own file descriptor 2); the study warns once, on stderr.
    scen = tmp_path / "noisy.yaml"
    scen.write_text("Default:\n  memory:\n    actuation_sigma_mm: 0.1\n    max_iterations: 2\n")
    out = tmp_path / "s"
    rc, said, err = _run(capfd, "--trials", 2, "--workers", 2, "--variants", "with_memory",
                         "--counts", "study", "--scenario", scen, "--out", out)
    assert rc == 0, err
    assert err.count("settle the memory at γ = 0.998991") == 1  # (the study's own warning)
    assert "settle the memory" not in said
    assert "settle the memory" in (out / "report.html").read_text()


def test_a_resume_with_another_pz_s_names_the_memorys_counts_not_two_hashes(tmp_path, capsys):
    """`--resume --counts FILE` on a study made without --counts (or the reverse) was refused
    with 'scenario differs (stored sha256 …, this run …)' beside the p(z|s) line: the hashed
    text blanks memory.counts_file one way with a file and another without. The refusal
    stays, and names the memory's p(z|s) only."""
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[1] / "perception/default_model/perception_matrix.json"
    counts = tmp_path / "counts.json"
    counts.write_text(shipped.read_text())
    made = {"plain": [], "counts": ["--counts", counts]}
    for first, then in (("plain", "counts"), ("counts", "plain")):
        out = tmp_path / first
        rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--out", out,
                          *made[first])
        assert rc == 0, err
        rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--out", out,
                          "--resume", *made[then])
        assert rc == 2, err
        assert "refusing to resume" in err and "the memory's p(z|s) differs" in err, err
        assert "scenario differs" not in err and "stored sha256" not in err, err
        table2 = "the study's published Table 2 counts (no memory.counts_file)"
        named = "memory.counts_file, content sha256 "
        a, b = (table2, named) if first == "plain" else (named, table2)
        assert f"(stored: {a}" in err and f"this run: {b}" in err, err
    # another field beside it is still named, by field
    other = tmp_path / "other.yaml"
    other.write_text("Default:\n  memory:\n    gamma_target: 0.99\n")
    rc, _, err = _run(capsys, "--scenario", other, "--perception", "matrix", "--trials", 20,
                      "--out", tmp_path / "plain", "--resume", "--counts", counts)
    assert rc == 2 and "scenario differs (memory.gamma_target: stored 0.999, this run 0.99" in err
    assert "the memory's p(z|s) differs" in err


def test_a_resume_of_a_store_with_no_pz_s_record_says_none_was_recorded(tmp_path, capsys):
    """A store made before its identity held `memory_counts` was refused naming a p(z|s) file
    'content sha256 None…' it never had."""
    import sqlite3

    out = tmp_path / "old"
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--out", out)
    assert rc == 0, err
    with sqlite3.connect(out / "study.sqlite") as db:
        db.execute("delete from meta where key = 'memory_counts'")
    rc, _, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--out", out, "--resume")
    assert rc == 2 and "the memory's p(z|s) differs (stored: none recorded (a study made " \
        "before ffc-twin stored its p(z|s))" in err, err
    assert "sha256 None" not in err


def test_a_physics_studys_scenario_fit_warnings_are_warnings_with_their_file_and_line(
        tmp_path):
    """`simulate` warns `ffc-twin: warning: FILE:LINE (scenario `Name`): regions.width_mm =
    0.4 differs ...` on stderr; a physics study printed the same as `  scenario: ...` among
    its notes on stdout, without where. Checked before any work (`prepare`), no episode run."""
    import warnings

    from studies.cmd_study import prepare
    from twin.cli import build_parser
    from twin.scenario_fit import ScenarioFitWarning

    scen = tmp_path / "width.yaml"
    scen.write_text("Default:\n  regions:\n    width_mm: 0.4\n")
    args = build_parser().parse_args(["study", "--scenario", str(scen), "--trials", "1",
                                      "--offset-range", "-0.5", "0.5", "--out",
                                      str(tmp_path / "s")])
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        notes = prepare(args)[-1]
    where = f"{scen}:3 (scenario `Default`): regions.width_mm = 0.4 differs from"
    said = [str(w.message) for w in seen if issubclass(w.category, ScenarioFitWarning)]
    assert any(m.startswith(where) for m in said), said
    assert any(n.startswith(f"warning: {where}") for n in notes), notes  # (the report's)


def test_a_counts_file_counted_on_training_series_is_a_warning_and_a_note(tmp_path, capsys,
                                                                         repo_root):
    """A p(z|s) exported from series its model trained on (`in_training_split` > 0) is
    optimistic: the study says so on stderr and in its notes, in the matrix tier too (its
    perceptions are drawn from it); the model's own out-of-fold export says nothing."""
    doc = json.loads((repo_root / "perception/default_model/perception_matrix.json").read_text())
    own = tmp_path / "own.json"
    own.write_text(json.dumps(dict(doc, in_training_split=0)))
    seen = tmp_path / "seen.json"
    seen.write_text(json.dumps(dict(doc, in_training_split=111)))
    for counts, warned in ((own, False), (seen, True)):
        out = tmp_path / counts.stem
        rc, stdout, err = _run(capsys, "--perception", "matrix", "--trials", 20, "--workers", 1,
                               "--counts", counts, "--out", out, "--json")
        assert rc == 0, err
        notes = json.loads(stdout.strip().splitlines()[-1])["notes"]
        said = "counted 111 of its 472 series the exporting model trained on"
        assert (said in err) is warned
        assert any(said in n for n in notes) is warned


def test_the_pz_s_warnings_of_a_tcn_study_come_only_where_a_memory_variant_reads_it(
        tmp_path, repo_root):
    """A physics (or bank) study of `--variants without_memory` alone runs no memory: the
    counts file it names is read by nothing, and the study warned of it (counted on training
    series, or another model's) all the same. The matrix tier draws its perceptions from the
    file, so there it is warned of without a memory too. Checked in `prepare`, no episode run."""
    import warnings

    from perception.selection import CountsModelMismatchWarning, CountsTrainingOverlapWarning
    from studies.cmd_study import prepare
    from twin.cli import build_parser

    def seen_export(model):
        doc = json.loads((repo_root / f"perception/{model}/perception_matrix.json").read_text())
        f = tmp_path / f"{model}.json"
        f.write_text(json.dumps(dict(doc, in_training_split=doc["n_series"] - 1)))
        return f

    twin, real = seen_export("twin_model"), seen_export("default_model")

    def said(counts, *argv):
        args = build_parser().parse_args(["study", "--trials", "1", "--counts", str(counts),
                                          "--out", str(tmp_path / "s"), *argv])
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            notes = prepare(args)[-1]
        return ({w.category for w in seen if issubclass(w.category, (
            CountsModelMismatchWarning, CountsTrainingOverlapWarning))},
                [n for n in notes if "exporting model trained on" in n])

    both = {CountsModelMismatchWarning, CountsTrainingOverlapWarning}
    for variants, memory in (("without_memory", False), ("with_memory,without_memory", True),
                             ("bayes_stop", True)):
        categories, notes = said(twin, "--variants", variants)
        assert categories == ({CountsTrainingOverlapWarning} if memory else set()), variants
        assert bool(notes) is memory, variants
        # (the real model's export, for the twin model's strokes: another network's too)
        assert said(real, "--variants", variants)[0] == (both if memory else set()), variants
    categories, notes = said(twin, "--variants", "without_memory", "--perception", "matrix")
    assert categories == {CountsTrainingOverlapWarning}
    assert "the figures computed with the perceptions drawn from it are optimistic" in notes[0]


def test_a_counts_file_that_is_a_fifo_or_a_loop_is_named_by_its_kind(tmp_path, capsys):
    """The study checked --counts and memory.counts_file with is_file(): a FIFO or a symlink
    loop was "file not found", where `reliability analyze` and `simulate` name its kind."""
    import os

    fifo = tmp_path / "f.json"
    os.mkfifo(fifo)
    (tmp_path / "a").symlink_to(tmp_path / "b")
    (tmp_path / "b").symlink_to(tmp_path / "a")
    for path, words in ((fifo, "not a regular file (a FIFO)"),
                        (tmp_path / "a", "Too many levels of symbolic links")):
        rc = main(["study", "--perception", "matrix", "--trials", "2", "--quiet",
                   "--out", str(tmp_path / "s"), "--counts", str(path)])
        err = capsys.readouterr().err
        assert rc == 2 and words in err and "not found" not in err, err
        scen = tmp_path / "sc.yaml"
        scen.write_text(f"Default:\n  memory:\n    counts_file: {path}\n")
        rc = main(["study", "--perception", "matrix", "--trials", "2", "--quiet",
                   "--out", str(tmp_path / "s"), "--scenario", str(scen)])
        err = capsys.readouterr().err
        assert rc == 2 and words in err and "not found" not in err, err
    assert not (tmp_path / "s").exists()
