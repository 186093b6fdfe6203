"""`ffc-twin calibrate edges`: which scenario it measures for --write, its notes on edges off the
geometry, a --write file changed during the strokes, the verification step. find_edges is
replaced where the test is about the CLI's wiring (each real probe is a physics stroke)."""

import json

import pytest

from twin.cli import main
from twin.scenario import LoadScenario


def _fake_find_edges(monkeypatch, brackets, seen=None, during=None):
    """find_edges without strokes: the final brackets [inserted, blocked] given; the scenario
    it was given appended to `seen`; `during()` run in place of the strokes."""
    import twin.edges
    from twin.edges import EdgeResult

    def fake(scenario, **kwargs):
        if seen is not None:
            seen.append(scenario)
        if during is not None:
            during()
        return EdgeResult(edges_mm=[b[0] for b in brackets], brackets_mm=brackets, probes=9,
                          geometric_range_mm=0.8)

    monkeypatch.setattr(twin.edges, "find_edges", fake)


SYMMETRIC = [[-0.416, -0.42], [0.416, 0.42]]


def test_write_without_scenario_measures_the_files_own_scenario(tmp_path, monkeypatch, capsys):
    """`--write FILE` without --scenario measured the packaged default and wrote its edges into
    FILE, with no word (FILE's clearance 0.6 mm: ±0.5156 measured, ±0.4305 written)."""
    import hashlib

    from twin.scenario import default_scenario_file

    seen = []
    _fake_find_edges(monkeypatch, SYMMETRIC, seen)
    f = tmp_path / "w.yaml"
    f.write_text("Default:\n  socket:\n    clearance: 0.0006\n    chamfer: 0.0002\n")
    assert main(["calibrate", "edges", "--quiet", "--write", str(f), "--json"]) == 0
    assert seen[-1].socket.clearance == 0.0006  # the packaged one's is 0.0005
    lines = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("wrote regions.edges_mm = [-0.4180, 0.4180]") and
               line.endswith(f"measured on scenario `Default` of {f} itself") for line in lines)
    # the scenario measured, as simulate's and hil run's --json name theirs
    # (twin.provenance.scenario_record): its sha256 that of the file before --write changed it
    before = b"Default:\n  socket:\n    clearance: 0.0006\n    chamfer: 0.0002\n"
    assert json.loads(lines[-1])["scenario"] == {
        "file": str(f.resolve()), "name": "Default",
        "sha256": hashlib.sha256(before).hexdigest()}
    # its --scenario-name picks the scenario in FILE, measured and written
    f.write_text("Default: {}\nWide:\n  socket:\n    clearance: 0.0007\n")
    assert main(["calibrate", "edges", "--quiet", "--write", str(f),
                 "--scenario-name", "Wide"]) == 0
    assert seen[-1].socket.clearance == 0.0007
    assert LoadScenario(filename=f, scenario_name="Wide").regions.edges_mm == [-0.418, 0.418]
    assert "measured on scenario `Wide` of" in capsys.readouterr().out
    # an explicit --scenario is measured, and the output says it was that one
    other = tmp_path / "other.yaml"
    other.write_text("Default:\n  socket:\n    clearance: 0.00055\n")
    assert main(["calibrate", "edges", "--quiet", "--scenario", str(other), "--write",
                 str(f), "--json"]) == 0
    assert seen[-1].socket.clearance == 0.00055
    out = capsys.readouterr().out
    assert f"measured on scenario `Default` of {other} (--scenario)" in out
    assert json.loads(out.strip().splitlines()[-1])["scenario"] == {
        "file": str(other.resolve()), "name": "Default",
        "sha256": hashlib.sha256(other.read_bytes()).hexdigest()}
    # a new file: the packaged default, said so
    fresh = tmp_path / "fresh.yaml"
    assert main(["calibrate", "edges", "--quiet", "--write", str(fresh), "--json"]) == 0
    assert seen[-1].socket.clearance == LoadScenario().socket.clearance
    out = capsys.readouterr().out
    assert "measured on the packaged default scenario `Default`" in out
    assert json.loads(out.strip().splitlines()[-1])["scenario"] == {
        "file": None, "name": "Default",
        "sha256": hashlib.sha256(default_scenario_file().read_bytes()).hexdigest()}


def test_write_measures_a_scenario_whose_only_fault_is_its_edges(tmp_path, monkeypatch):
    seen = []
    _fake_find_edges(monkeypatch, SYMMETRIC, seen)
    f = tmp_path / "w.yaml"
    f.write_text("Default:\n  random_seed: 4\n  socket:\n    clearance: 0.0006\n"
                 "  regions:\n    edges_mm: [0.5, -0.5]\n")
    assert main(["calibrate", "edges", "--quiet", "--write", str(f)]) == 0
    assert seen[-1].socket.clearance == 0.0006 and seen[-1].random_seed == 4
    assert LoadScenario(filename=f).regions.edges_mm == [-0.418, 0.418]


def test_edges_off_the_geometry_are_noted_and_the_warning_does_not_blame_the_geometry(
        tmp_path, monkeypatch, capsys):
    """Edges calibrate edges had just measured (test_scenarios.yaml's OneOfEverything: [-0.4045,
    0.4713] against ±0.400) drew "measured for another geometry ... measure them with calibrate
    edges --write", which the user had just done."""
    from twin.scenario_fit import edges_fit

    _fake_find_edges(monkeypatch, [[-0.404, -0.405], [0.4708, 0.4718]])
    f = tmp_path / "w.yaml"
    f.write_text("Default: {}\n")
    assert main(["calibrate", "edges", "--quiet", "--write", str(f), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    note = next(line for line in lines if line.startswith("note:"))
    assert "these edges lie 17.8 % of the half-width off ±0.400 mm" in note
    assert "more than the 10 %" in note
    assert json.loads(lines[-1])["off_geometry_share"] == pytest.approx(0.178, abs=1e-3)
    (warning,) = edges_fit(LoadScenario(filename=f))
    assert "lies 17.8 % of the half-width off the ±0.400 mm this socket and FFC can capture" \
        in warning
    assert "another geometry" not in warning
    assert "`ffc-twin calibrate edges --scenario FILE --write FILE`" in warning
    # edges within the tolerance: no note
    _fake_find_edges(monkeypatch, SYMMETRIC)
    assert main(["calibrate", "edges", "--quiet"]) == 0
    assert "note:" not in capsys.readouterr().out


def test_a_write_file_made_invalid_during_the_strokes_is_one_error_line(tmp_path, monkeypatch,
                                                                         capsys):
    """It was a traceback (ValueError from write_edges); the edges are printed before it."""
    f = tmp_path / "w.yaml"
    f.write_text("Default:\n  random_seed: 2\n")
    _fake_find_edges(monkeypatch, SYMMETRIC, during=lambda: f.write_text("not: [valid\n"))
    assert main(["calibrate", "edges", "--quiet", "--write", str(f)]) == 2
    cap = capsys.readouterr()
    assert cap.out.startswith("P_L = -0.4180 mm, P_R = +0.4180 mm")
    assert cap.err.strip().splitlines() == [
        next(line for line in cap.err.splitlines() if line.startswith("ffc-twin: error:"))]
    assert f"ffc-twin: error: --write: {f}: not a scenario YAML file" in cap.err
    assert "Traceback" not in cap.err


def test_a_write_file_that_is_no_regular_file_is_refused_unopened_before_any_stroke(
        tmp_path, monkeypatch, capsys):
    """`calibrate edges --write FIFO` blocked for ever in the YAML reader's open: refused by its
    kind before it is opened, and before any stroke (`twin.edges.edges_target`, which names a
    symlink loop as the system says it). (First in a process of its own, with a timeout:
    Drake's YAML reader opens the file in C++, where no Python signal handler ends a blocked
    open.)"""
    import os
    import subprocess
    import sys

    from twin.edges import edges_target, target_scenario

    fifo = tmp_path / "w.yaml"
    os.mkfifo(fifo)
    r = subprocess.run([sys.executable, "-m", "twin.cli", "calibrate", "edges", "--quiet",
                        "--write", str(fifo)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert (f"ffc-twin: error: --write: {fifo}: not a regular file (a FIFO): not a scenario "
            "YAML file") in r.stderr
    seen = []
    _fake_find_edges(monkeypatch, SYMMETRIC, seen)
    assert main(["calibrate", "edges", "--quiet", "--write", str(fifo)]) == 2
    assert "not a regular file (a FIFO)" in capsys.readouterr().err and seen == []
    for read in (edges_target, target_scenario):
        with pytest.raises(ValueError, match=r"w\.yaml: not a regular file \(a FIFO\)"):
            read(fifo, None)
    loop = tmp_path / "loop.yaml"
    loop.symlink_to(loop)
    with pytest.raises(ValueError, match=r"loop\.yaml: cannot read it: Too many levels of "
                                         "symbolic links"):
        edges_target(loop, None)


def test_a_verify_step_longer_than_the_scan_is_refused_before_any_stroke(monkeypatch, capsys):
    """--verify-step-mm 5 "verified" with no probe at all (19 strokes, non_monotonic [])."""
    import twin.station

    strokes = []
    monkeypatch.setattr(twin.station, "run_cycle",
                        lambda s, e, **k: strokes.append(e) or {"inserted": abs(e) <= 0.4})
    assert main(["calibrate", "edges", "--quiet", "--verify-step-mm", "5"]) == 2
    err = capsys.readouterr().err
    assert "--verify-step-mm 5: the verification scan runs from the centre to 0.25 mm past " \
           "each edge, ±0.650 mm" in err and "at most 0.650 mm" in err
    assert strokes == []
    # a step it can take: the number of verification strokes is said
    assert main(["calibrate", "edges", "--quiet", "--tol-mm", "0.05", "--verify-step-mm", "0.2",
                 "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    # ±0.2, ±0.6 (±0.4 lies inside each edge's final bracket: skipped)
    assert lines[1] == "verified at 4 offsets (every 0.2 mm to 0.25 mm past each edge): monotonic"
    assert json.loads(lines[-1])["verify_probes"] == 4


def test_a_verify_step_longer_than_the_scan_past_the_edges_found_is_not_called_monotonic(
        monkeypatch, capsys):
    """Edges found inside the geometric ones (±0.32 against ±0.40) shorten the scan to ±0.57
    mm: a step of 0.6 mm passed the check against the geometry, probed nothing and printed
    'verified at 0 offsets …: monotonic'."""
    import twin.station

    monkeypatch.setattr(twin.station, "run_cycle",
                        lambda s, e, **k: {"inserted": abs(e) <= 0.32})
    assert main(["calibrate", "edges", "--quiet", "--verify-step-mm", "0.6", "--json"]) == 0
    out, err = capsys.readouterr()
    assert ": monotonic" not in out and "verified at" not in out, out
    # a warning on stderr, as the other commands' are (it was a `warning:` line on stdout)
    assert "ffc-twin: warning: nothing verified: --verify-step-mm 0.6 is longer than the scan " \
        "to 0.25 mm past the edges found (±0.57" in err, err
    assert "warning" not in out
    assert json.loads(out.strip().splitlines()[-1])["verify_probes"] == 0


def test_a_non_monotonic_outcome_is_a_warning_on_stderr(monkeypatch, capsys):
    """`warning: blocked inside M at ...` was a line on stdout, among the edges (the other
    commands' warnings are `ffc-twin: warning:` lines on stderr)."""
    import twin.edges
    from twin.edges import EdgeResult

    monkeypatch.setattr(twin.edges, "find_edges", lambda scenario, **k: EdgeResult(
        edges_mm=[-0.416, 0.2], brackets_mm=[[-0.416, -0.42], [0.2, 0.205]], probes=19,
        geometric_range_mm=0.8, non_monotonic=[0.3, 0.35], verify_probes=8))
    assert main(["calibrate", "edges", "--quiet", "--verify-step-mm", "0.05", "--json"]) == 0
    out, err = capsys.readouterr()
    assert "ffc-twin: warning: blocked inside M at [0.3, 0.35] mm (non-monotonic outcome)" \
        in err, err
    assert "warning:" not in out and "see the warning on stderr" in out
    assert json.loads(out.strip().splitlines()[-1])["non_monotonic"] == [0.3, 0.35]


def test_the_edges_help_says_what_is_measured_and_how_far_the_scan_goes(capsys):
    from twin.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["calibrate", "edges", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "Without --scenario the scenario measured is FILE's own" in text
    assert "re-probe offsets from 0 to 0.25 mm past each edge found" in text
    assert "from 0 to each edge at" not in text
