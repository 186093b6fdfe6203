"""Work bounded before it starts: `dataset generate` refuses a dataset that cannot fit in
memory before any series (a 1e9 Hz sensor once asked for 11 GiB and died of MemoryError), the
surrogate keeps the recorder's `sensor.max_samples`, and the calibration's grid sizes are
bounded (`calibrate fit --offsets-per-region`, `calibrate edges --verify-step-mm`)."""

import dataclasses as dc

import pytest

from twin import dataset as D
from twin.cli import main
from twin.scenario import LoadScenario


def _scenario_file(tmp_path, body: str):
    f = tmp_path / "s.yaml"
    f.write_text(f"Default:\n  {body}\n")
    return f


def _no_generation(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("series were generated before the check")

    monkeypatch.setattr(D, "generate", refuse)


def test_a_1e9_hz_sensor_is_refused_at_load(tmp_path, capsys, monkeypatch):
    _no_generation(monkeypatch)
    f = _scenario_file(tmp_path, "sensor: {sample_rate: 1.0e9}")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "d"),
                 "--scenario", str(f)]) == 2
    err = capsys.readouterr().err
    assert "s.yaml:2" in err and "sensor.sample_rate" in err and "Traceback" not in err


@pytest.mark.parametrize("engine", ["surrogate", "physics"])
def test_a_dataset_too_large_for_memory_is_refused_before_any_series(tmp_path, capsys,
                                                                    monkeypatch, engine):
    _no_generation(monkeypatch)
    f = _scenario_file(tmp_path, "sensor: {sample_rate: 10000.0, max_samples: 100000}")
    assert main(["dataset", "generate", "--per-region", "5000", "--out", str(tmp_path / "d"),
                 "--scenario", str(f), "--engine", engine]) == 2
    err = capsys.readouterr().err
    assert "GiB in memory" in err and "--per-region (at most" in err
    assert not (tmp_path / "d").exists()


def test_the_largest_default_dataset_is_not_refused(monkeypatch):
    from twin.cmd_dataset import MAX_PER_REGION, _check_size

    _check_size(LoadScenario(), "surrogate", MAX_PER_REGION)  # 100,000 x 7 x 69 samples


def test_the_surrogate_keeps_the_recorders_first_max_samples(tmp_path, capsys):
    s = LoadScenario()
    long = dc.replace(s, sensor=dc.replace(s.sensor, sample_rate=2000.0, max_samples=500))
    p = D.nominal_params(long)
    assert D.stroke_samples(p, 2000.0) > 500
    full = D.surrogate_deformation(0.8, dc.replace(long, sensor=dc.replace(
        long.sensor, max_samples=100_000)), p)
    cut = D.surrogate_deformation(0.8, long, p)
    assert cut.shape == (500, 6)
    assert (cut == full[:500]).all()  # the first samples, as the recorder keeps them
    f = _scenario_file(tmp_path, "sensor: {sample_rate: 2000.0, max_samples: 500}")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "d"),
                 "--scenario", str(f), "--quiet"]) == 0
    assert "are cut to their first sensor.max_samples = 500" in capsys.readouterr().err
    lengths = {len((tmp_path / "d" / name).read_text().splitlines())
               for name in (tmp_path / "d").iterdir() if name.name.startswith("twin-")}
    assert lengths == {500}


@pytest.mark.parametrize("engine", ["surrogate", "physics"])
def test_expected_lengths_bound_the_generated_ones(engine):
    from twin.scenario_fit import stroke_samples

    s = LoadScenario()
    few, many = D.expected_lengths(s, engine)
    assert few <= many
    if engine == "surrogate":
        n = D.stroke_samples(D.nominal_params(s), s.sensor.sample_rate)
    else:
        n = stroke_samples(s)[0]
    assert few <= n <= many


def test_calibrate_fit_bounds_offsets_per_region(tmp_path, capsys):
    from twin.calibrate_sensor import MAX_OFFSETS_PER_REGION

    for n in (0, MAX_OFFSETS_PER_REGION + 1, 10**9):
        assert main(["calibrate", "fit", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
                     "--offsets-per-region", str(n)]) == 2
        err = capsys.readouterr().err
        assert f"--offsets-per-region must be 1..{MAX_OFFSETS_PER_REGION}" in err
        assert "Traceback" not in err


def test_calibrate_edges_bounds_the_verification_scan_before_any_stroke(capsys, monkeypatch):
    import twin.station

    def no_stroke(*a, **k):
        raise AssertionError("a stroke ran before the check")

    monkeypatch.setattr(twin.station, "run_cycle", no_stroke)
    assert main(["calibrate", "edges", "--verify-step-mm", "1e-9"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ffc-twin: error: --verify-step-mm 1e-09: the verification scan "
                          "would take 1,300,000,002 strokes")
    assert "a step of at least 0.0013 mm" in err


def test_find_edges_bounds_the_scan_on_the_edges_it_found():
    """Edges wider than the geometry's (a station that inserts far out) take longer scans than
    the first check estimated: refused before the scan, not after hours of it."""
    from twin.edges import MAX_VERIFY_PROBES, VerifyStepError, find_edges, verify_probes

    s = LoadScenario()
    step = 0.0014  # accepted on the geometric range (0.8 mm): 928 strokes
    assert verify_probes(step, [0.4, 0.4]) <= MAX_VERIFY_PROBES
    probes = []

    def wide(e):
        probes.append(e)
        return abs(e) <= 1.2

    with pytest.raises(VerifyStepError, match="over the edges found"):
        find_edges(s, tol_mm=0.005, verify_step_mm=step, inserts=wide)
    assert len(probes) < 40  # the bisection only
    assert isinstance(VerifyStepError("x"), RuntimeError)  # the CLI reports RuntimeErrors
