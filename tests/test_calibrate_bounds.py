"""`calibrate fit` bounds, Jacobian steps, stall verdict and evaluation counts; the edges and
dataset errors that named an option the user could not use."""

import dataclasses as dc
import json

import numpy as np
import pytest
from scipy.optimize import OptimizeResult

from perception.data import write_folder
from twin import calibrate_sensor as C
from twin import dataset as D
from twin.cli import main
from twin.scenario import LoadScenario, ValidateScenario

T_REAL = 68  # the published recordings' median length


def _valid(scenario) -> bool:
    return scenario.sensor.surrogate.insert_depth > scenario.motion.inserted_depth and \
        C.sensor_placement_ok(scenario)


def test_every_point_of_the_surrogate_box_is_a_valid_scenario():
    """The box once let the chip range ±10 mm on a pad 10 mm high and λ down to 1.5 mm with
    x0 ±1 mm: its Jacobian steps off the pad scored a flat 10 and stalled the fit."""
    s = LoadScenario()
    params = C.surrogate_params(s, T_REAL)
    bounds = {n: (lo, hi) for n, lo, hi, _ in params}
    # the pad's half-sizes, taken from the scenario (pad x = world z, pad y = world x)
    assert bounds["chip_px"] == (-0.5 * s.pad.size[1], 0.5 * s.pad.size[1])
    assert bounds["chip_py"] == (-0.5 * s.pad.size[0], 0.5 * s.pad.size[0])
    wider = dc.replace(s, pad=dc.replace(s.pad, size=[0.03, 0.02, s.pad.size[2]]))
    assert {n: hi for n, _, hi, _ in C.surrogate_params(wider, T_REAL)}["chip_px"] == 0.01
    base = C.set_params(s, C.get_params(s), stroke_samples_target=T_REAL)
    signs = C.gain_signs(C.get_params(s))
    rng = np.random.default_rng(0)
    corners = [np.zeros(len(params)), np.ones(len(params))]
    for u in [*corners, *rng.integers(0, 2, (40, len(params))).astype(float),
              *rng.random((40, len(params)))]:
        sc = C.set_params(base, C._from_unit(u, signs, params), stroke_samples_target=T_REAL)
        assert _valid(sc), C._from_unit(u, signs, params)
    # the physics engine's sensor box too
    pb = C.physics_sensor_params(s)
    for u in [np.zeros(len(pb)), np.ones(len(pb)), *rng.random((40, len(pb)))]:
        v = C._from_unit(u, params=pb)
        sensor = dc.replace(s.sensor, wavelength=v["wavelength"], x0=v["x0"], y0=v["y0"],
                            chip_position=[v["chip_px"], v["chip_py"]])
        assert C.sensor_placement_ok(dc.replace(s, sensor=sensor)), v


def test_the_approach_height_bound_leaves_a_stroke_the_scenario_accepts():
    s = LoadScenario()
    for poll in (s.motion.poll_period, s.motion.settle_time + 0.03):  # beyond settle: a margin
        sc = dc.replace(s, motion=dc.replace(s.motion, poll_period=poll))
        top = C.approach_height_limit(sc, T_REAL)
        v = C.get_params(sc) | {"approach_height": top}
        fitted = C.set_params(sc, v, stroke_samples_target=T_REAL)
        assert fitted.sensor.surrogate.insert_depth > fitted.motion.inserted_depth
        ValidateScenario(fitted)
        # a little deeper into the approach and the poll cuts the stroke's bottom short
        if poll > s.motion.settle_time:
            over = C.set_params(sc, v | {"approach_height": top + 1e-4},
                                stroke_samples_target=T_REAL)
            with pytest.raises(Exception, match="poll_period"):
                ValidateScenario(over)


def test_the_approach_height_floor_clears_the_lip_and_the_pads_sag():
    """The box's 0.3 mm floor lay below the housing lip (0.646 mm): a fit of series with an
    early onset ended "the fit ended at an invalid scenario ... socket.lip_height = 0.000646:
    must be below motion.approach_height = 0.000536". The fit's lower bound on the approach
    height's unit map is now above the lip plus the pad's rest sag (station_problems' checks);
    the map itself, and every other bound, as they were."""
    s = LoadScenario()
    params = C.surrogate_params(s, T_REAL)
    bounds = {n: (lo, hi) for n, lo, hi, _ in params}
    lb = C.unit_lower_bounds(s, params)
    names = [p[0] for p in params]
    i = names.index("approach_height")
    assert np.count_nonzero(lb) == 1 and 0 < lb[i] < 1
    floor = C._from_unit(lb, params=params)["approach_height"]
    assert floor == pytest.approx(C.approach_height_floor(s), rel=1e-12)
    assert floor > s.socket.lip_height
    # every corner of the box, the approach height on its floor, is a scenario it accepts
    signs = C.gain_signs(C.get_params(s))
    for u in (lb, np.maximum(np.ones(len(params)) * 0.5, lb)):
        ValidateScenario(C.set_params(s, C._from_unit(u, signs, params),
                                      stroke_samples_target=T_REAL))
    below = C.set_params(s, C.get_params(s) | {"approach_height": floor - 2e-6},
                         stroke_samples_target=T_REAL)
    with pytest.raises(Exception, match="sag"):
        ValidateScenario(below)
    # the map as it was: PARAMS' bounds (the chip's from the pad, the top from the stroke)
    for n, lo, hi, _ in C.PARAMS:
        if n not in ("chip_px", "chip_py"):
            assert bounds[n] == (lo, hi if n != "approach_height"
                                 else C.approach_height_limit(s, T_REAL)), n
    # no lip and a stiff pad: the floor stays below 0.3 mm, no bound inside the map
    flat = dc.replace(s, socket=dc.replace(s.socket, lip_height=0.0),
                      pad=dc.replace(s.pad, force_stiffness=[2e5, *s.pad.force_stiffness[1:]]))
    assert not C.unit_lower_bounds(flat, C.surrogate_params(flat, T_REAL)).any()


def test_jacobian_steps_are_absolute_and_stay_in_the_cube():
    """scipy's diff_step is relative to |x|: a coordinate on its lower bound (the packaged y0)
    got a step of 1.5e-8 of its range."""
    seen = []

    def residuals(u):
        seen.append(np.array(u))
        return np.array([u[0] ** 2, 3.0 * u[1], u[2]])

    fun, jac = C._unit_cube_jacobian(residuals, 0.01)
    u = np.array([0.0, 0.9995, 0.5])
    fun(u)
    J = jac(u)
    steps = [x - u for x in seen[1:]]
    assert len(seen) == 4  # the point's residuals reused, one evaluation per coordinate
    assert all(np.all((x >= 0) & (x <= 1)) for x in seen)
    np.testing.assert_allclose([np.abs(d).max() for d in steps], 0.01)
    assert steps[1][1] == pytest.approx(-0.01)  # backwards from the upper bound
    np.testing.assert_allclose(np.diag(J), [0.01, 3.0, 1.0], rtol=1e-9)


def _result(cost, optimality, status=3, nfev=5):
    return OptimizeResult(cost=cost, optimality=optimality, status=status, nfev=nfev,
                          message="`xtol` termination condition is satisfied.")


def test_a_tolerance_stop_with_a_large_gradient_is_a_stall():
    # measured on offset_sweep: the unbounded start, the bounded fit, a rerun from its end
    stalled = C._stop_record(_result(94.74, 11831.0), 97.57, C.FIT_JAC_STEP)
    assert stalled["stalled"] and "stalled" in stalled["verdict"]
    assert stalled["cost_drop"] == pytest.approx(0.029, abs=1e-3)
    for cost, opt in ((54.05, 1.35), (53.88, 1.49)):
        assert not C._stop_record(_result(cost, opt), 97.57, C.FIT_JAC_STEP)["stalled"]
    # a gradient stop (gtol) or the --max-nfev cap is not called a stall
    assert not C._stop_record(_result(94.74, 11831.0, status=1), 97.57, 0.01)["stalled"]
    assert not C.converged_fit({"status": 0, "final_cost": 1.0, "start_cost": 2.0})
    assert not C.converged_fit({"status": 3, "stalled": True, "final_cost": 1.0,
                                "start_cost": 2.0})
    assert C.converged_fit({"status": 3, "stalled": False, "final_cost": 1.0,
                            "start_cost": 2.0})


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rec")
    results = D.generate(LoadScenario(), 2, 5)
    write_folder(folder, [r[3] for r in results], [r[1] for r in results],
                 [f"rec-{i:04d}.txt" for i in range(len(results))])
    return folder


def _fake_least_squares(optimality, calls_per_start, cost):
    """least_squares stand-in: `calls_per_start[k]` evaluations (one `jac` among them) for
    start k (from 1), ending at its start point x0 with the cost `cost(k, residuals at x0)`."""
    k = [0]

    def fake(fun, x0, jac=None, bounds=None, **kw):
        lb, ub = np.asarray(bounds[0]), bounds[1]  # (the approach height's floor: lb > 0)
        assert ub == 1.0 and ((0 <= lb) & (lb < 1)).all() and (np.asarray(x0) >= lb).all()
        r = fun(x0)
        for _ in range(calls_per_start[k[0]] - 1 - len(x0)):
            fun(x0)
        jac(x0)  # len(x0) evaluations, the point's residuals reused
        k[0] += 1
        return OptimizeResult(x=x0, cost=cost(k[0], r), status=3, optimality=optimality,
                              nfev=10 * k[0], njev=1,
                              message="`xtol` termination condition is satisfied.")

    return fake


def test_a_stalled_fit_writes_no_scenario_and_says_so(tmp_path, recordings, capsys,
                                                      monkeypatch):
    import scipy.optimize

    monkeypatch.setattr(scipy.optimize, "least_squares", _fake_least_squares(
        1e4, [40], lambda k, r: 0.99 * 0.5 * float(r @ r)))
    out = tmp_path / "cal"
    rc = main(["calibrate", "fit", "--data", str(recordings), "--out", str(out),
               "--offsets-per-region", "1", "--starts", "1", "--no-plots", "--json"])
    cap = capsys.readouterr()
    assert rc == 1
    assert "did not converge (stalled: it stopped on a tolerance with the cost down 1.0 %" \
        in cap.err and "No scenario written" in cap.err
    # A stall is a stop on --tol short of a minimum: a smaller one cures it (measured: --tol
    # 0.1 stalled, 1e-3 converged); the advice said "a looser --tol".
    assert "other --starts or a smaller --tol than 1e-08: the stop on it came before a " \
        "minimum" in cap.err and "looser" not in cap.err
    assert sorted(p.name for p in out.iterdir()) == ["fit_failed.json"]
    record = json.loads((out / "fit_failed.json").read_text())
    assert record["stalled"] and not record["converged"] and record["optimality"] == 1e4
    line = json.loads(cap.out.strip().splitlines()[-1])
    assert line["converged"] is False and line["stalled"] is True


def test_quiet_silences_the_fits_progress_not_its_report(tmp_path, recordings, capsys,
                                                        monkeypatch):
    """--quiet did nothing: "calibrate: ...", "start 1/1: ..." still printed."""
    import scipy.optimize

    monkeypatch.setattr(scipy.optimize, "least_squares", _fake_least_squares(
        0.0, [30, 30], lambda k, r: 1e-3))
    for extra in ([], ["--quiet"]):
        out = tmp_path / f"cal{len(extra)}"
        assert main(["calibrate", "fit", "--data", str(recordings), "--out", str(out),
                     "--offsets-per-region", "1", "--starts", "1", "--no-plots", *extra]) == 0
        text = capsys.readouterr().out
        progress = [line for line in text.splitlines()
                    if line.startswith(("calibrate:", "  start 1/1:"))]
        assert len(progress) == (0 if extra else 2), progress
        assert "| region |" in text and f"wrote {out / 'scenario.yaml'}" in text  # the report


def test_a_second_fit_into_a_locked_out_is_refused_naming_the_first(tmp_path, recordings,
                                                                      capsys, monkeypatch):
    """Two `calibrate fit` into one --out both exited 0, the second replacing the first's
    finished fit without --force: it checked for earlier results only before its fit."""
    from lock_holder import held_lock

    from twin.calibrate_sensor import LOCK_NAME

    out = tmp_path / "cal"
    with held_lock(out, f"output_lock(out, {LOCK_NAME!r}, '`calibrate fit`')") as pid:
        assert main(["calibrate", "fit", "--data", str(recordings), "--out", str(out),
                     "--offsets-per-region", "1", "--starts", "1", "--no-plots"]) == 2
        assert f"another `calibrate fit` (pid {pid}) is writing {out}: wait for it to " \
            "end, or choose another --out" in capsys.readouterr().err
    assert not out.exists()  # the holder made it, and removed it empty
    # An earlier fit's outcome that appears during the fit (a process that took no lock) is
    # not replaced without --force; the fitted scenario is printed, not lost.
    s = LoadScenario()
    info = {"status": 1, "message": "`gtol` termination condition is satisfied.", "nfev": 3,
            "evaluations": 60, "start_cost": 2.0, "final_cost": 1.0, "residual_rms": {},
            "values": {"gain_x": 1.0}, "labels": list(range(-3, 4)),
            "T": int(np.median(C.load_real([recordings], 3).lengths)), "converged": True}

    def meanwhile(*a, **k):
        (out / "report.json").write_text("the other run's\n")
        return s, dict(info)

    monkeypatch.setattr(C, "fit", meanwhile)
    args = ["calibrate", "fit", "--data", str(recordings), "--out", str(out), "--no-plots"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"ffc-twin: error: {out / 'report.json'}: an earlier fit's result appeared there " \
        "during this run" in err and "The fitted scenario follows" in err
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]
    assert (out / "report.json").read_text() == "the other run's\n"
    (out / "report.json").unlink()
    monkeypatch.setattr(C, "fit", meanwhile)
    assert main([*args, "--force"]) == 0  # with --force: replaced
    assert sorted(p.name for p in out.iterdir()) == ["report.json", "report.md", "scenario.yaml"]


def test_fix_sensor_keeps_the_scenarios_noise_std(recordings, monkeypatch):
    """--fix-sensor ("keep the scenario's sensor") re-measured sensor.noise_std from --data;
    the insertion depth still follows from the recordings' median length (its help says so)."""
    import scipy.optimize

    s = LoadScenario()
    start = dc.replace(s, sensor=dc.replace(s.sensor, noise_std=[7.0, 8.0, 9.0]))
    real = C.load_real([recordings], 3)
    monkeypatch.setattr(scipy.optimize, "least_squares", _fake_least_squares(
        0.0, [30], lambda k, r: 1e-3))
    fitted, info = C.fit(start, real, per_region=1, starts=1, fix_sensor=True,
                         log=lambda *a: None)
    assert fitted.sensor.noise_std == [7.0, 8.0, 9.0] and info["noise_std"] == [7.0, 8.0, 9.0]
    assert fitted.sensor.drift == start.sensor.drift
    T = int(np.median(real.lengths))
    g = fitted.sensor.surrogate
    assert fitted.motion.insert_depth == g.insert_depth == pytest.approx(
        (T - 1) * g.insert_speed / fitted.sensor.sample_rate - g.approach_height)
    # without it the noise is measured from the pre-contact samples
    monkeypatch.setattr(scipy.optimize, "least_squares", _fake_least_squares(
        0.0, [40], lambda k, r: 1e-3))
    fitted, _ = C.fit(start, real, per_region=1, starts=1, log=lambda *a: None)
    assert fitted.sensor.noise_std == pytest.approx(list(C.noise_estimate(real)))


def test_several_starts_report_the_winners_counts_and_the_totals(recordings, monkeypatch):
    """The report once printed the winning start's nfev beside all starts' evaluations as one
    fit's ("13 optimiser evaluations (724 objective evaluations ...)")."""
    import scipy.optimize

    monkeypatch.setattr(scipy.optimize, "least_squares", _fake_least_squares(
        0.0, [40, 50, 60], lambda k, r: 1e-3 / k))
    real = C.load_real([recordings], 3)
    _, info = C.fit(LoadScenario(), real, per_region=1, starts=3, log=lambda *a: None)
    assert info["converged"] and info["best_start"] == 3  # the lowest cost
    assert (info["nfev"], info["evaluations"]) == (30, 60)  # the winner's pair
    assert (info["nfev_total"], info["evaluations_total"]) == (60, 40 + 50 + 60 + 1)
    assert [r["evaluations"] for r in info["starts"]] == [40, 50, 60]
    text = "\n".join(C.fit_summary(info))
    assert "start 3 of 3, the lowest cost: 30 optimiser evaluations (60 objective " \
        "evaluations with the finite-difference Jacobians)" in text
    assert "whole run (3 starts): 60 optimiser evaluations, 151 objective evaluations" in text
    # each start's step_distance, 0.9..1.4 mm
    assert [round(1e3 * r["step_distance"], 3) for r in info["starts"]] == [0.9, 1.15, 1.4]


def test_the_json_warning_does_not_point_at_a_table_it_did_not_print(
        tmp_path, recordings, capsys, monkeypatch):
    s = LoadScenario()
    info = {"status": 1, "message": "`gtol` termination condition is satisfied.", "nfev": 3,
            "evaluations": 60, "start_cost": 2.0, "final_cost": 1.0, "residual_rms": {},
            "values": {"gain_x": 1.0}, "labels": list(range(-3, 4)),
            "T": int(np.median(C.load_real([recordings], 3).lengths)), "converged": True}
    monkeypatch.setattr(C, "fit", lambda *a, **k: (s, dict(info)))
    monkeypatch.setattr(C, "targets_met", lambda m: {
        "ncc_xy_min": 0.5, "ncc_xy_ok": False, "amp_xy_min": 0.5, "amp_xy_max": 1.0,
        "amp_xy_ok": False})
    for extra, where in ((["--json"], "targets (report.md; `targets` in the JSON line)"),
                         ([], "targets above")):
        out = tmp_path / f"cal{len(extra)}"
        assert main(["calibrate", "fit", "--data", str(recordings), "--out", str(out),
                     "--no-plots", *extra]) == 0
        cap = capsys.readouterr()
        assert f"misses the shape/amplitude {where}" in cap.err
        assert ("| region |" in cap.out) == (not extra)


def test_edges_name_search_mm_when_the_far_probe_still_inserts(capsys, monkeypatch):
    import twin.station
    from twin.edges import SearchRangeError, find_edges

    with pytest.raises(SearchRangeError, match="still inserts, so the edge lies beyond it: "
                                               "a larger value is needed"):
        find_edges(LoadScenario(), inserts=lambda e: True)
    monkeypatch.setattr(twin.station, "run_cycle", lambda s, e, **k: {"inserted": True})
    assert main(["calibrate", "edges", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--search-mm: search_mm = 1.5: the probe at -" in err and "still inserts" in err


def test_dataset_does_not_offer_force_where_it_refuses_it(tmp_path, capsys):
    real = tmp_path / "recordings"
    real.mkdir()
    (real / "240623-1.txt").write_text("0 0 0\n" * 70)
    (real / "index.txt").write_text("240623-1.txt 2\n")
    for extra in ([], ["--force"]):
        assert main(["dataset", "generate", "--per-region", "1", "--out", str(real),
                     "--quiet", *extra]) == 2
        err = capsys.readouterr().err
        assert "did not write" in err and "choose another --out" in err
        assert "pass --force" not in err
    assert (real / "index.txt").read_text() == "240623-1.txt 2\n"


def test_the_fit_keeps_the_readings_inside_the_adc_rail(recordings, monkeypatch):
    """A bounded fit reached gains x150 (axial_ratio 100 -> 0.016): its rest reading lay beyond
    the ±saturation rail, so every generated stroke was flat (report NCC nan, amplitude 0)
    while the objective, blind to the rail, saw full traces."""
    import scipy.optimize

    from twin.sensor import analog_counts

    s = LoadScenario()
    loud = dc.replace(s, sensor=dc.replace(s.sensor, gain=[1e3 * g for g in s.sensor.gain]))
    rest = analog_counts(np.zeros((1, 6)), loud.sensor)[0]
    assert np.all(np.abs(rest) > loud.sensor.saturation)
    peak = np.zeros(3)
    C.twin_mean_traces(loud, [-2, 2], T_REAL, 1, peak=peak)
    assert np.all(peak >= np.abs(rest))
    # the start cost (the gains kept: --fix-sensor) holds the hinge on the rail
    real = C.load_real([recordings], 3)
    costs = {}
    for name, sc in (("quiet", s), ("loud", loud)):
        monkeypatch.setattr(scipy.optimize, "least_squares", _fake_least_squares(
            0.0, [30], lambda k, r: 1.0))
        _, info = C.fit(sc, real, per_region=1, starts=1, fix_sensor=True, log=lambda *a: None)
        costs[name] = info["start_cost"]
        frac = np.asarray(info["peak_reading_of_saturation"])
        assert np.all(frac > 1) == (name == "loud"), (name, frac)
    n = 7 * int(np.median(real.lengths)) * 3  # the mean-trace samples: regions x T x axes
    excess = np.abs(rest) / loud.sensor.saturation - 1
    assert costs["loud"] > 0.5 * (10 * np.sqrt(n)) ** 2 * float(excess @ excess)
    assert costs["quiet"] < 1e3


def test_calibrate_reads_recordings_with_the_other_readers_length_floor(tmp_path):
    """`calibrate fit` took series down to 8 samples, in silence, that perception and the bank
    refuse (under 33): the same floor, named."""
    from twin.calibrate_sensor import load_real
    from twin.cli_common import CliError

    folder = tmp_path / "short"
    folder.mkdir()
    for z in range(-3, 4):
        (folder / f"s{z + 3}.txt").write_text("".join(f"{k} 0 0\n" for k in range(20)))
    (folder / "index.txt").write_text("".join(f"s{z + 3}.txt {z}\n" for z in range(-3, 4)))
    with pytest.raises(CliError, match=r"s0.txt: 20 samples, need at least 33 \(the floor the "
                                       r"perception and bank readers apply"):
        load_real([folder], 3)
