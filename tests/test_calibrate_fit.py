"""`ffc-twin calibrate fit`: metrics, the fit on twin-made 'recordings', non-convergence, bad data."""

import dataclasses as dc
import json
import math

import numpy as np
import pytest

from perception.data import RepairWarning, write_folder
from twin import calibrate_sensor as C
from twin import dataset as D
from twin.cli import main
from twin.scenario import LoadScenario


def test_ncc_and_amplitude_ratio():
    t = np.linspace(0, 1, 50)
    a = t**2
    assert C.ncc(a, 3 * a + 5) == pytest.approx(1.0)
    assert C.ncc(a, -a) == pytest.approx(-1.0)
    assert np.isnan(C.ncc(a, np.ones(50)))
    assert C.amplitude_ratio(2 * a, a) == pytest.approx(2.0)
    assert C.amplitude_ratio(-0.5 * a, a) == pytest.approx(0.5)


def test_energy_distance_zero_for_same_distribution_positive_for_shift():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 5))
    Y = rng.normal(size=(200, 5))
    Z = rng.normal(size=(200, 5)) + 1.0
    same = C.energy_distance(X, Y)
    shifted = C.energy_distance(X, Z)
    assert abs(same) < 0.1
    assert shifted > 10 * abs(same)
    # Unbiased: small samples of one distribution average 0 (the zero diagonal of E|X-X'| once
    # added about 2 E|X-X'| / n, here ~0.6).
    small = [C.energy_distance(rng.normal(size=(10, 5)), rng.normal(size=(10, 5)))
             for _ in range(300)]
    assert abs(np.mean(small)) < 0.1


def test_the_real_halves_floor_does_not_depend_on_the_folders_order():
    """`--data A --also B` and `--data B --also A` load the same series in another order: the
    floor's seeded halves were drawn over that order (0.85 against -0.07 for the published
    L3), so the README's figure held for one order only."""
    rng = np.random.default_rng(3)
    n, T = 40, 12
    series = rng.normal(size=(n, C.LOAD_LENGTH, 3))
    labels = np.repeat([-1, 0, 1, 2], n // 4)
    lengths = np.full(n, T)
    twin = rng.normal(size=(n, T, 3))

    def floor(order):
        real = C.RealSet(series[order], labels[order], lengths[order],
                         [f"s{i}" for i in order])
        out = C.compare(real, twin, labels, [-1, 0, 1, 2], T)
        return [out[lab]["energy_real_halves"] for lab in (-1, 0, 1, 2)]

    forward = floor(np.arange(n))
    assert floor(rng.permutation(n)) == pytest.approx(forward, rel=1e-12, abs=1e-12)
    assert floor(np.arange(n)[::-1]) == pytest.approx(forward, rel=1e-12, abs=1e-12)


def test_masked_stats_ignore_padding():
    s = np.zeros((2, 4, 3))
    s[0, :, 0] = [1, 2, 3, 3]  # length 3, padded with its last value
    s[1, :, 0] = [1, 2, 5, 7]
    mean, std = C.masked_stats(s, np.array([3, 4]), 4)
    np.testing.assert_allclose(mean[:, 0], [1, 2, 4, 7])
    assert std[3, 0] == 0.0


def test_parameter_mapping_round_trip():
    v = C.get_params(LoadScenario())
    back = C._from_unit(C._to_unit(v), C.gain_signs(v))
    for name, lo, hi, _ in C.PARAMS:
        sign = math.copysign(1.0, v[name]) if name in C.GAIN_NAMES else 1.0
        expected = sign * min(max(sign * v[name], lo), hi)
        assert back[name] == pytest.approx(expected, rel=1e-9, abs=1e-15), name
    assert v["gain_y"] < 0 and back["gain_y"] == pytest.approx(v["gain_y"])  # polarity kept


def _fake_recordings(folder, scenario, per_region, seed):
    """Twin series written like the published set: the fit's ground truth is known."""
    results = D.generate(scenario, per_region, seed)
    write_folder(folder, [r[3] for r in results], [r[1] for r in results],
                 [f"rec-{i:04d}.txt" for i in range(len(results))])


@pytest.fixture(scope="module")
def truth_scenario():
    s = LoadScenario()
    # A 'rig' that differs from the defaults the fit starts from.
    sensor = dc.replace(s.sensor, gain=[g * 1.3 for g in s.sensor.gain],
                        surrogate=dc.replace(s.sensor.surrogate,
                                             approach_height=s.sensor.surrogate.approach_height
                                             * 0.92))
    return dc.replace(s, sensor=sensor)


@pytest.mark.slow
def test_fit_recovers_twin_made_recordings(tmp_path, truth_scenario, capsys):
    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 12, seed=1)
    out = tmp_path / "cal"
    rc = main(["calibrate", "fit", "--data", str(data), "--out", str(out), "--max-nfev", "60",
               "--offsets-per-region", "3", "--starts", "1", "--tol", "1e-3", "--no-plots",
               "--json"])
    assert rc == 0
    # A written scenario says the perception models were trained on the previous sensor.
    assert "retrain the twin model" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["fit"]["converged"]
    assert report["fit"]["final_cost"] < report["fit"]["start_cost"]
    for lab, m in report["metrics"].items():
        assert m["ncc_x"] > 0.95, (lab, m)
        if lab != "0":
            assert 0.75 < m["amp_x"] < 1.33, (lab, m)
    fitted = LoadScenario(filename=out / "scenario.yaml")
    # The written scenario carries the optimiser's end point, and that point moved (the cost
    # figures alone would pass a scenario written from the start point).
    written, start = C.get_params(fitted), report["fit"]["start_values"]
    for name, value in report["fit"]["values"].items():
        assert written[name] == pytest.approx(value, rel=1e-9, abs=1e-15), name
    moved = {name: abs(value - start[name]) / max(abs(start[name]), 1e-9)
             for name, value in report["fit"]["values"].items()}
    assert max(moved.values()) > 0.01, moved
    # The stroke lands on the recordings' median length, and the physics gets the same stroke.
    sur = fitted.sensor.surrogate
    assert fitted.motion.approach_height == sur.approach_height
    assert fitted.motion.insert_depth == sur.insert_depth
    # The noise is measured from the pre-contact samples: the rig's (randomised ×0.8–1.25).
    assert fitted.sensor.noise_std[0] == pytest.approx(truth_scenario.sensor.noise_std[0],
                                                       rel=0.3)


def test_fit_that_does_not_converge_writes_no_scenario(tmp_path, truth_scenario, capsys):
    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 3, seed=2)
    out = tmp_path / "cal"
    # A previous converged fit's files in the folder: they must not stand beside this failure
    # as its results.
    out.mkdir()
    for name in ("scenario.yaml", "report.md", "report.json", "traces.png"):
        (out / name).write_text("from an earlier fit")
    args = ["calibrate", "fit", "--data", str(data), "--out", str(out), "--max-nfev", "1",
            "--offsets-per-region", "2", "--starts", "1", "--no-plots"]
    # Without --force the earlier results are refused, before any fitting, and left in place.
    assert main(args) == 2
    assert "holds an earlier fit's results (scenario.yaml, report.json, report.md, " \
        "traces.png): give another --out, or --force" in capsys.readouterr().err
    assert (out / "scenario.yaml").read_text() == "from an earlier fit"
    rc = main(args + ["--force"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "did not converge" in err and "residuals" in err
    assert sorted(p.name for p in out.iterdir()) == ["fit_failed.json"]

    def no_nan(token):
        raise AssertionError(f"non-standard JSON constant {token}")

    record = json.loads((out / "fit_failed.json").read_text(), parse_constant=no_nan)
    # what was fitted, how, and how far it got
    assert record["data"] == [str(data)] and record["engine"] == "surrogate"
    assert record["start"] == {"scenario": "the packaged default.yaml", "scenario_name": "Default"}
    assert record["options"]["max_nfev"] == 1 and record["options"]["offsets_per_region"] == 2
    assert record["evaluations"] >= record["nfev"] >= 1


def test_a_converged_fit_the_scenario_refuses_is_recorded_as_failed(tmp_path, truth_scenario,
                                                                    capsys, monkeypatch):
    """A fit scipy called converged at a stroke no deeper than motion.inserted_depth once
    ended as exit 2 with --out emptied and no record of the fit."""
    import dataclasses as dc

    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 1, seed=2)
    bad = dc.replace(truth_scenario, motion=dc.replace(truth_scenario.motion,
                                                       inserted_depth=1.0))
    info = {"status": 1, "message": "ftol satisfied", "nfev": 3, "evaluations": 60,
            "start_cost": 2.0, "final_cost": 1.0, "residual_rms": {0: {"x": 0.1}},
            "values": {"gain_x": 1.0}, "labels": [0], "T": 66, "converged": True}
    monkeypatch.setattr(C, "fit", lambda *a, **k: (bad, dict(info)))
    out = tmp_path / "cal"
    rc = main(["calibrate", "fit", "--data", str(data), "--out", str(out), "--no-plots"])
    err = capsys.readouterr().err
    assert rc == 1 and "ended at an invalid scenario" in err and "inserted_depth" in err
    record = json.loads((out / "fit_failed.json").read_text())
    assert record["status"] == "invalid" and "not valid" in record["message"]
    assert sorted(p.name for p in out.iterdir()) == ["fit_failed.json"]


def test_a_sample_rate_leaving_no_stroke_is_named_before_the_fit(tmp_path, truth_scenario,
                                                                 capsys):
    """sensor.sample_rate: 1000 passes validation; the recordings' ~68 samples then span 67 ms,
    less than the approach: the fit once ran and crashed with a TypeError, writing nothing."""
    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 1, seed=2)
    f = tmp_path / "s.yaml"
    f.write_text("Default: {sensor: {sample_rate: 1000.0}}\n")
    rc = main(["calibrate", "fit", "--data", str(data), "--scenario", str(f), "--out",
               str(tmp_path / "cal"), "--max-nfev", "1", "--offsets-per-region", "1",
               "--starts", "1", "--no-plots"])
    err = capsys.readouterr().err
    assert rc == 2 and "at sensor.sample_rate = 1000 Hz" in err and "no insertion depth" in err


def test_bad_recordings_are_named(tmp_path, capsys):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "a.txt").write_text("0 0 0\n1 2\n")
    (folder / "index.txt").write_text("a.txt 1\n")
    rc = main(["calibrate", "fit", "--data", str(folder), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "a.txt:2" in capsys.readouterr().err
    assert main(["calibrate", "fit", "--data", str(tmp_path / "missing"), "--out",
                 str(tmp_path / "o")]) == 2
    assert "data folder not found" in capsys.readouterr().err
    # The index file given for its folder: said so, not "not found".
    assert main(["calibrate", "fit", "--data", str(folder / "index.txt"), "--out",
                 str(tmp_path / "o")]) == 2
    assert "a file, not a data folder (give the folder that holds index.txt)" in \
        capsys.readouterr().err


def test_a_twin_dataset_is_refused_as_recordings(tmp_path, capsys):
    """`calibrate fit` took a `dataset generate` folder for recordings (the twin fitted to its
    own series), as `perception train --data` refuses it."""
    twin = tmp_path / "twin"
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(twin), "--quiet"]) == 0
    rec = tmp_path / "rec"
    write_folder(rec, [np.zeros((70, 3))], [0])
    for argv, option in ((["--data", str(twin)], "--data"),
                         (["--data", str(rec), "--also", str(twin)], "--also")):
        assert main(["calibrate", "fit", *argv, "--out", str(tmp_path / "o"), "--no-plots"]) == 2
        err = capsys.readouterr().err
        assert f"{option} {twin} is a twin dataset (its offsets.csv was written by `ffc-twin " \
               "dataset generate`)" in err and "real recordings" in err
    assert not (tmp_path / "o").exists()


def test_nan_samples_follow_the_loader_policy(tmp_path):
    results = D.generate(LoadScenario(), 2, 3)
    folder = tmp_path / "nan"
    folder.mkdir()
    lines = []
    for i, r in enumerate(results):
        a = r[3].copy()
        if i == 0:
            a[10] = np.nan  # one glitch: repaired by interpolation, as the loader documents
        name = f"s{i:03d}.txt"
        (folder / name).write_text("\r\n".join(" ".join(f"{v:g}" for v in row) for row in a))
        lines.append(f"{name} {r[1]}")
    (folder / "index.txt").write_text("\r\n".join(lines))
    # The repair is said (it was once silenced inside calibrate).
    with pytest.warns(RepairWarning, match=r"s000\.txt: repaired 1 NaN/inf sample"):
        real = C.load_real([folder], 3)
    assert real.repaired_nan == 1
    assert np.all(np.isfinite(real.series))
    assert len(real.labels) == 14


@pytest.mark.slow
def test_physics_engine_recovers_the_sensor_gains(tmp_path):
    # The physics runs the recorded rig's stroke (sensor.surrogate → motion), as the fit does.
    s = LoadScenario()
    s = C.set_params(s, C.get_params(s))
    truth = dc.replace(s, sensor=dc.replace(s.sensor, gain=[g * 1.5 for g in s.sensor.gain]))
    labels = list(range(-3, 4))
    defs = C.physics_deformations(truth, labels, 1, log=lambda *a: None)
    series, labs = C.physics_report_set(truth, defs, labels, {lab: 6 for lab in labels}, 1)
    write_folder(tmp_path / "rec", list(series), [int(x) for x in labs])
    real = C.load_real([tmp_path / "rec"], 3)
    fitted, info = C.fit_physics(s, real, per_region=1, max_nfev=200, tol=1e-6,
                                 log=lambda *a: None)
    assert info["converged"], info["message"]
    assert info["final_cost"] < info["start_cost"]
    # Gain, λ and the chip's place trade off (only counts per deformation are observable), so
    # compare what the sensor reads on the simulated strokes: the truth's traces come back.
    from twin.sensor import analog_counts

    for lab in (-3, 2):
        q = defs[lab][0][1]
        want = analog_counts(q, truth.sensor) - analog_counts(q[:1], truth.sensor)
        got = analog_counts(q, fitted.sensor) - analog_counts(q[:1], fitted.sensor)
        for k in range(2):  # x and y, the channels the targets are about
            assert C.ncc(got[:, k], want[:, k]) > 0.98, (lab, k)
            assert C.amplitude_ratio(got[:, k], want[:, k]) == pytest.approx(1.0, abs=0.2)


def test_fix_sensor_fits_the_contact_only_and_keeps_signed_gains(tmp_path, truth_scenario):
    """The surrogate refit after a physics fit: sensor and stroke are kept exactly, a mirrored
    (negative) gain included; only the contact surrogate moves."""
    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 4, seed=5)
    real = C.load_real([data], 3)
    s = LoadScenario()
    g = s.sensor.gain
    start = dc.replace(s, sensor=dc.replace(s.sensor, gain=[g[0], -g[1], g[2]]))
    _, info = C.fit(start, real, per_region=2, max_nfev=25, starts=1, tol=1e-3,
                    log=lambda *a: None, fix_sensor=True)
    v = info["values"]
    assert [v["gain_x"], v["gain_y"], v["gain_z"]] == [g[0], -g[1], g[2]]
    for name in ("wavelength", "x0", "y0"):
        assert v[name] == getattr(s.sensor, name), name
    assert [v["chip_px"], v["chip_py"]] == list(s.sensor.chip_position)
    assert v["approach_height"] == s.sensor.surrogate.approach_height
    # The start keeps the scenario's drift too (a sensor property the physics fit measured).
    means = np.zeros((7, 20, 3))
    assert C._initial_guess(start, means, list(range(-3, 4)), 20, 68, keep_sensor=True) \
        == C.get_params(start)
    moved = [n for n, *_ in C.PARAMS if n not in (*C.SENSOR_NAMES, "approach_height")
             and v[n] != C.get_params(s)[n]]
    assert moved and info["final_cost"] < info["start_cost"]


def test_physics_fit_keeps_the_chip_on_the_pad():
    s = LoadScenario()
    bounds = {n: (lo, hi) for n, lo, hi, _ in C.physics_sensor_params(s)}
    assert bounds["chip_px"] == (-0.5 * s.pad.size[1], 0.5 * s.pad.size[1])  # axial: world z
    assert bounds["chip_py"] == (-0.5 * s.pad.size[0], 0.5 * s.pad.size[0])  # lateral: world x
    assert bounds["gain_y"][0] < 0 < bounds["gain_y"][1]  # the mounting polarity is fitted


def test_fix_sensor_is_for_the_surrogate_engine(tmp_path, capsys):
    rc = main(["calibrate", "fit", "--engine", "physics", "--fix-sensor", "--data",
               str(tmp_path), "--out", str(tmp_path / "o")])
    assert rc == 2 and "--fix-sensor is for --engine surrogate" in capsys.readouterr().err


def test_the_fit_treats_a_chip_placement_the_scenario_refuses_as_infeasible():
    """The surrogate's unit cube reaches x0/y0 beyond λ/2 (λ down to 1.5 mm, x0 ±1 mm) and the
    chip ±10 mm on a 10 mm-wide pad: such points are infeasible for the optimiser (else a fit
    could end where ValidateScenario refuses the scenario and waste the run)."""
    import dataclasses as dc

    from twin.calibrate_sensor import sensor_placement_ok
    from twin.scenario import LoadScenario

    s = LoadScenario()
    assert sensor_placement_ok(s)
    narrow = dc.replace(s, sensor=dc.replace(s.sensor, wavelength=1.5e-3, x0=0.9e-3))
    assert not sensor_placement_ok(narrow)
    off = dc.replace(s, sensor=dc.replace(s.sensor, chip_position=[6e-3, 0.0]))  # pad x: 5 mm half
    assert not sensor_placement_ok(off)


def test_a_folder_missing_regions_is_refused_before_the_fit(tmp_path, truth_scenario, capsys):
    """An M-only folder was fitted (26 parameters to 3 series, no blocked stroke to place the
    contact by) and written as a usable scenario, exit 0."""
    data = tmp_path / "rec"
    results = [r for r in D.generate(truth_scenario, 2, 4) if r[1] in (0, 1)]
    write_folder(data, [r[3] for r in results], [r[1] for r in results],
                 [f"rec-{i:04d}.txt" for i in range(len(results))])
    out = tmp_path / "cal"
    assert main(["calibrate", "fit", "--data", str(data), "--out", str(out), "--max-nfev", "1",
                 "--offsets-per-region", "1", "--starts", "1", "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert f"{data}: no recording of region(s) -3, -2, -1, +2, +3; the fit needs every " \
           "region -3..3" in err, err
    assert not out.exists()


def test_an_interrupt_while_the_outputs_are_written_keeps_the_earlier_fit(
        tmp_path, truth_scenario, capsys, monkeypatch):
    """--force deleted the earlier fit first, then wrote the new one: a Ctrl-C while its plots
    were drawn left nothing (or a scenario.yaml without its report)."""
    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 2, seed=5)
    out = tmp_path / "cal"
    out.mkdir()
    earlier = {name: f"earlier {name}" for name in ("scenario.yaml", "report.json",
                                                    "report.md")}
    for name, text in earlier.items():
        (out / name).write_text(text)
    info = {"status": 1, "message": "ftol satisfied", "nfev": 3, "evaluations": 60,
            "start_cost": 2.0, "final_cost": 1.0, "residual_rms": {},
            "values": {"gain_x": 1.0}, "labels": list(range(-3, 4)),
            "T": int(np.median(C.load_real([data], 3).lengths)), "converged": True}
    monkeypatch.setattr(C, "fit", lambda *a, **k: (truth_scenario, dict(info)))

    def ctrl_c(path, *a):
        path.write_bytes(b"half a png")
        raise KeyboardInterrupt

    monkeypatch.setattr(C, "plot_trajectories", ctrl_c)
    args = ["calibrate", "fit", "--data", str(data), "--out", str(out), "--force"]
    assert main(args) == 130
    assert {p.name: p.read_text() for p in out.iterdir()} == earlier  # whole, no staging left
    # uninterrupted, the new fit replaces the earlier one whole
    monkeypatch.setattr(C, "plot_trajectories", lambda path, *a: path.write_bytes(b"png"))
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(C._FIT_OUTPUTS)
    assert (out / "scenario.yaml").read_text().startswith("# Fitted by `ffc-twin calibrate`")


@pytest.mark.parametrize("failing", ["report.json", "traces.png"])
def test_a_full_disk_while_the_outputs_are_written_names_the_file_and_keeps_the_fit(
        tmp_path, truth_scenario, capsys, monkeypatch, failing):
    """A write's ENOSPC names no file: the fit ran to its end, then `cannot write an output: No
    space left on device`, no path, the fitted values printed nowhere and --out left empty."""
    import errno
    from pathlib import Path

    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 2, seed=5)
    info = {"status": 1, "message": "ftol satisfied", "nfev": 3, "evaluations": 60,
            "start_cost": 2.0, "final_cost": 1.0, "residual_rms": {},
            "values": {"gain_x": 1.0}, "labels": list(range(-3, 4)),
            "T": int(np.median(C.load_real([data], 3).lengths)), "converged": True}
    monkeypatch.setattr(C, "fit", lambda *a, **k: (truth_scenario, dict(info)))
    full = OSError(errno.ENOSPC, "No space left on device")  # as write() raises it: no file
    monkeypatch.setattr(C, "plot_trajectories", lambda path, *a: path.write_bytes(b"png"))
    if failing == "traces.png":
        def plot(path, *a):
            path.write_bytes(b"half a p")
            raise full

        monkeypatch.setattr(C, "plot_traces", plot)
    else:
        monkeypatch.setattr(C, "plot_traces", lambda path, *a: path.write_bytes(b"png"))
        real_write_text = Path.write_text

        def write_text(self, text, *a, **k):
            if self.name == failing:
                raise full
            return real_write_text(self, text, *a, **k)

        monkeypatch.setattr(Path, "write_text", write_text)
    out = tmp_path / "cal"
    rc = main(["calibrate", "fit", "--data", str(data), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"ffc-twin: error: {out / failing}: No space left on device" in err
    # the fitted scenario on stderr, whole: it loads and carries the fit
    assert "nothing there was replaced. The fitted scenario follows" in err
    yaml_text = err.split("(save it to a file to keep it):\n", 1)[1].split("\nffc-twin: ")[0]
    (tmp_path / "kept.yaml").write_text(yaml_text)
    kept = LoadScenario(filename=tmp_path / "kept.yaml")
    assert kept.sensor.gain == truth_scenario.sensor.gain
    assert not out.exists()  # made by this run, nothing moved in: no staging left either


def test_a_failed_fits_record_that_cannot_be_written_is_printed(tmp_path, truth_scenario,
                                                                capsys, monkeypatch):
    import errno
    from pathlib import Path

    data = tmp_path / "rec"
    _fake_recordings(data, truth_scenario, 1, seed=2)
    info = {"status": 0, "message": "max_nfev", "nfev": 3, "evaluations": 60,
            "start_cost": 2.0, "final_cost": 1.0, "residual_rms": {0: {"x": 0.1}},
            "values": {"gain_x": 1.25}, "labels": [0], "T": 66, "converged": False}
    monkeypatch.setattr(C, "fit", lambda *a, **k: (None, dict(info)))

    def write_text(self, text, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", write_text)
    out = tmp_path / "cal"
    out.mkdir()
    rc = main(["calibrate", "fit", "--data", str(data), "--out", str(out), "--no-plots"])
    err = capsys.readouterr().err
    assert rc == 2 and f"ffc-twin: error: {out / 'fit_failed.json'}: No space left" in err
    record = json.loads(err.split("(save it to a file to keep it):\n", 1)[1]
                        .split("\nffc-twin: ")[0])
    assert record["values"] == {"gain_x": 1.25} and record["status"] == 0
    assert list(out.iterdir()) == []  # its own folder (not made by this run) stays
