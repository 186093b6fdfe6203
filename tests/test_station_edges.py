"""P_L / P_R by bisection: the algorithm on a known step, the YAML writer, and the twin itself."""

import json

import pytest

from twin.scenario import LoadScenario


def test_bisection_finds_a_known_edge_within_tolerance():
    from twin.edges import bisect_edge

    calls = []

    def inserts(e):
        calls.append(e)
        return -0.37 <= e <= 0.4123

    inside, outside, n = bisect_edge(inserts, 0.0, 2.0, 0.001)
    assert inside <= 0.4123 < outside and outside - inside <= 0.001
    assert n == len(calls) == 11
    inside, outside, _ = bisect_edge(inserts, 0.0, -2.0, 0.001)
    assert outside < -0.37 <= inside


def test_find_edges_reports_non_monotonic_outcomes():
    from twin.edges import find_edges

    s = LoadScenario()

    def monotonic(e):
        return -0.4 <= e <= 0.45

    r = find_edges(s, tol_mm=0.005, verify_step_mm=0.05, inserts=monotonic)
    assert r.edges_mm[0] == pytest.approx(-0.4, abs=0.005)
    assert r.edges_mm[1] == pytest.approx(0.45, abs=0.005)
    # the edges are each bracket's inserted end, inside M, never its blocked one
    assert r.edges_mm == [inside for inside, _ in r.brackets_mm]
    assert all(monotonic(e) for e in r.edges_mm)
    assert not any(monotonic(out) for _, out in r.brackets_mm)
    assert r.non_monotonic == [] and r.geometric_range_mm == pytest.approx(0.8)

    def island(e):  # blocked on (0.2, 0.25]: the bisection stops below it
        return monotonic(e) and not 0.2 < e <= 0.25

    r = find_edges(s, tol_mm=0.005, verify_step_mm=0.05, inserts=island)
    assert r.edges_mm[1] == pytest.approx(0.2, abs=0.005)
    assert r.non_monotonic == [0.3, 0.35, 0.4]  # scanned to 0.25 mm past the found edge


def test_find_edges_counts_its_verification_strokes_and_refuses_a_step_beyond_the_scan():
    """A step of 5 mm "verified" with no stroke at all: the scan reaches 0.25 mm past each edge
    (±0.65 mm over the default geometry's ±0.4)."""
    from twin.edges import VerifyStepError, find_edges

    s = LoadScenario()
    calls = []

    def inserts(e):
        calls.append(e)
        return -0.4 <= e <= 0.45

    assert find_edges(s, tol_mm=0.005, inserts=inserts).verify_probes == 0
    bisection = len(calls)
    calls.clear()
    r = find_edges(s, tol_mm=0.005, verify_step_mm=0.05, inserts=inserts)
    assert r.verify_probes == len(calls) - bisection == r.probes - bisection > 20
    calls.clear()
    with pytest.raises(VerifyStepError, match=r"--verify-step-mm 0\.66: .* ±0\.650 mm over the "
                                              r"geometric capture range 0\.800 mm: a longer "
                                              r"step probes nothing"):
        find_edges(s, tol_mm=0.005, verify_step_mm=0.66, inserts=inserts)
    assert calls == []  # before any stroke
    # at the longest step, +0.65 only (the left edge, found a little inside -0.4, leaves the
    # scan short of -0.65): the count says so
    assert find_edges(s, tol_mm=0.005, verify_step_mm=0.65, inserts=inserts).verify_probes == 1


def test_find_edges_rejects_a_station_that_never_inserts():
    from twin.edges import find_edges

    with pytest.raises(RuntimeError, match="offset 0 mm"):
        find_edges(LoadScenario(), inserts=lambda e: False)


def test_bad_tolerance_is_rejected():
    from twin.edges import ToleranceError, bisect_edge, find_edges

    with pytest.raises(ValueError, match="tol_mm"):
        bisect_edge(lambda e: True, 0.0, 1.0, 0.0)
    # finer than 40 strokes reach: refused before the first (it ran ~60 s of strokes, then
    # "bisection did not reach 1e-14 mm in 40 probes")
    strokes = []
    with pytest.raises(ToleranceError, match=r"tol_mm = 1e-14: 40 bisection strokes per side "
                                             r"narrow the 1\.900 mm bracket to 1\.73e-12 mm"):
        find_edges(LoadScenario(), tol_mm=1e-14, inserts=lambda e: strokes.append(e) or True)
    assert strokes == []
    strokes.clear()
    r = find_edges(LoadScenario(), tol_mm=2e-12, inserts=lambda e: strokes.append(e) or
                   -0.4 <= e <= 0.4)
    assert len(strokes) == r.probes == 3 + 2 * 40


def test_write_edges_round_trips_through_load_scenario(tmp_path):
    from twin.edges import write_edges

    f = tmp_path / "s.yaml"
    f.write_text("Default:\n  random_seed: 5\n  socket:\n    clearance: 0.0005\nOther: {}\n")
    assert write_edges(f, None, [-0.41, 0.42]) == "updated"
    s = LoadScenario(filename=f)
    assert s.regions.edges_mm == [-0.41, 0.42] and s.random_seed == 5
    assert LoadScenario(filename=f, scenario_name="Other").regions.edges_mm != [-0.41, 0.42]
    write_edges(f, "Other", [-0.3, 0.3])
    assert LoadScenario(filename=f, scenario_name="Other").regions.edges_mm == [-0.3, 0.3]
    # A name the file lacks, or a file that is not there, is said so (the CLI prints it).
    assert write_edges(f, "Third", [-0.2, 0.2]) == "new scenario"
    assert write_edges(tmp_path / "fresh.yaml", None, [-0.2, 0.2]) == "new file"


@pytest.mark.parametrize("text, message", [("not: [valid\n", "not a scenario YAML file"),
                                           ("Default:\n  regions: [1, 2]\n",
                                            "`Default.regions` is not a mapping"),
                                           ("- 1\n- 2\n", "not a map of named scenarios"),
                                           ("Default:\n  random_sed: 5\n",
                                            "scenario `Default` there does not load (")])
def test_calibrate_edges_checks_its_write_file_before_any_stroke(tmp_path, capsys, text,
                                                                 message):
    """A --write file that cannot take the edges was read only after every stroke ran (a
    traceback then); now it fails first, named."""
    from twin.cli import main

    f = tmp_path / "target.yaml"
    f.write_text(text)
    assert main(["calibrate", "edges", "--write", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"--write: {f}: {message}" in err and "probe" not in err


def test_calibrate_edges_writes_over_edges_that_were_the_scenarios_only_fault(tmp_path):
    # (the load check refused the very scenario the command repairs)
    from twin.edges import edges_target, write_edges

    f = tmp_path / "w.yaml"
    f.write_text("Default:\n  random_seed: 4\n  regions:\n    edges_mm: [0.5, -0.5]\n")
    assert edges_target(f, "Default")[1] == "updated"
    write_edges(f, "Default", [-0.41, 0.42])
    s = LoadScenario(filename=f)
    assert s.regions.edges_mm == [-0.41, 0.42] and s.random_seed == 4
    # any other fault beside them is still refused
    f.write_text("Default:\n  random_sed: 4\n  regions:\n    edges_mm: [0.5, -0.5]\n")
    with pytest.raises(ValueError, match="there does not load .*unknown scenario key"):
        edges_target(f, "Default")
    f.write_text("Default:\n  regions:\n    edges_mm: [0.5, -0.5]\n    width_mm: -1.0\n")
    with pytest.raises(ValueError, match="there does not load .*width_mm"):
        edges_target(f, "Default")


def test_region_labels_at_the_boundaries():
    """|s| = k for errors in ((k-1)δ, kδ] beyond the nearer edge; the edges belong to M."""
    from twin.regions import status_of_offset

    edges, d = [-0.4, 0.42], 0.5
    eps = 1e-9
    cases = [(0.42, 0), (0.42 + eps, 1), (0.92, 1), (0.92 + 1e-6, 2), (1.42, 2), (1.42 + 1e-6, 3),
             (-0.4, 0), (-0.4 - eps, -1), (-0.9, -1), (-0.9 - 1e-6, -2), (-1.9 - 1e-6, -3),
             (5.0, 3), (-5.0, -3), (0.0, 0)]
    for e, s in cases:
        assert status_of_offset(e, edges, d, 3) == s, e


def test_region_boundaries_written_as_decimals_and_degenerate_edges():
    """An offset on a boundary written as a decimal belongs to the inner region whatever the
    float rounding: P_R + δ = 0.35 + 0.1 -> 0.45 is R1 ((0, δ] beyond P_R), though
    (0.45 - 0.35) / 0.1 is 1.0000000000000002; likewise on the left. P_L = P_R (an M of one
    point, allowed: P_L <= P_R) still gives M there and R1/L1 either side; a NaN offset
    has no status (ValueError)."""
    from twin.regions import status_of_offset

    assert status_of_offset(0.45, [-0.35, 0.35], 0.1, 3) == 1
    assert status_of_offset(-0.45, [-0.35, 0.35], 0.1, 3) == -1
    assert status_of_offset(0.55, [-0.3, 0.3], 0.25, 3) == 1
    assert status_of_offset(0.4500001, [-0.35, 0.35], 0.1, 3) == 2
    assert [status_of_offset(e, [0.2, 0.2], 0.5, 3) for e in (0.2, 0.3, 0.1)] == [0, 1, -1]
    with pytest.raises(ValueError, match="P_L <= P_R"):
        status_of_offset(0.0, [0.3, 0.2], 0.5, 3)
    for bad in (float("nan"), [0.0, float("nan")], float("inf")):
        with pytest.raises(ValueError, match="offset must be finite"):
            status_of_offset(bad, [-0.4, 0.42], 0.5, 3)


@pytest.mark.slow
def test_bisection_in_the_twin_matches_the_geometric_capture_range(capsys):
    """P_R - P_L by bisection agrees with clearance + chamfer lead-ins within 0.05 mm."""
    from twin.cli import main

    assert main(["calibrate", "edges", "--tol-mm", "0.02", "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["geometric_range_mm"] == pytest.approx(0.8)
    assert abs(out["width_mm"] - out["geometric_range_mm"]) <= 0.05
    p_l, p_r = out["edges_mm"]
    assert p_l < 0 < p_r and abs(p_l + p_r) <= 0.04  # the geometry is symmetric
    assert out["non_monotonic"] == []


def test_calibrate_cli_rejects_bad_options(capsys):
    from twin.cli import main

    assert main(["calibrate", "edges", "--tol-mm", "0"]) == 2
    assert "--tol-mm" in capsys.readouterr().err
    assert main(["calibrate", "edges", "--scenario", "/nonexistent.yaml"]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["calibrate", "edges", "--verify-step-mm", "-1"]) == 2
    assert "--verify-step-mm must be >= 0" in capsys.readouterr().err
    # A bracket of 1 mm places each edge only within ±0.5 mm (its inserted ends were [0, 0]):
    # refused before any stroke.
    assert main(["calibrate", "edges", "--tol-mm", "1"]) == 2
    assert "at most 0.05 mm (a tenth of regions.width_mm)" in capsys.readouterr().err
    # A blocked probe the arm cannot reach: named as --search-mm, before any stroke.
    assert main(["calibrate", "edges", "--search-mm", "10"]) == 2
    assert "--search-mm: search_mm = 10: the blocked probe" in capsys.readouterr().err


def _fake_find_edges(monkeypatch, brackets):
    """find_edges without strokes: the final brackets [inserted, blocked] given."""
    import twin.edges
    from twin.edges import EdgeResult

    def fake(scenario, **kwargs):
        return EdgeResult(edges_mm=[b[0] for b in brackets], brackets_mm=brackets, probes=9,
                          geometric_range_mm=0.8)

    monkeypatch.setattr(twin.edges, "find_edges", fake)


def test_calibrate_edges_writes_and_reports_the_brackets_midpoints(tmp_path, monkeypatch,
                                                                    capsys):
    """The packaged edges are bracket midpoints; --write wrote the inserted ends (up to a
    bracket inside the edge)."""
    from twin.cli import main

    _fake_find_edges(monkeypatch, [[-0.412, -0.42], [0.418, 0.426]])
    f = tmp_path / "s.yaml"
    f.write_text("Default:\n  random_seed: 2\n")
    assert main(["calibrate", "edges", "--write", str(f), "--json", "--quiet"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert LoadScenario(filename=f).regions.edges_mm == pytest.approx([-0.416, 0.422])
    out = json.loads(lines[-1])
    assert out["edges_mm"] == pytest.approx([-0.416, 0.422])
    assert out["width_mm"] == pytest.approx(0.838)
    assert out["brackets_mm"] == [[-0.412, -0.42], [0.418, 0.426]]
    assert lines[0].startswith("P_L = -0.4160 mm, P_R = +0.4220 mm, width 0.8380 mm")
    assert "wrote regions.edges_mm = [-0.4160, 0.4220]" in lines[1]


def test_calibrate_help_states_its_defaults(capsys):
    from twin.cli import build_parser

    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["calibrate", "edges", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(mm, default 1.5)" in text and "(mm, default 0.01)" in text
    with pytest.raises(SystemExit):
        parser.parse_args(["calibrate", "fit", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--seed SEED seed of the report's twin series (default: the scenario's " \
           "random_seed)" in text


def test_calibrate_fit_seed_defaults_to_the_scenario_random_seed(tmp_path, monkeypatch):
    """It was a silent 0 whatever the scenario's random_seed."""
    from twin import calibrate_sensor
    from twin.cli import main

    seen = []
    monkeypatch.setattr(calibrate_sensor, "run", lambda args: seen.append(args.seed) or 0)
    f = tmp_path / "s.yaml"
    f.write_text("Default:\n  random_seed: 7\n")
    data = tmp_path / "rec"
    data.mkdir()
    base = ["calibrate", "fit", "--data", str(data), "--out", str(tmp_path / "o"),
            "--scenario", str(f)]
    assert main(base) == 0 and main([*base, "--seed", "3"]) == 0
    assert seen == [7, 3]
