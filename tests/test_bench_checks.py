"""The benchmarks time what they say they time, with the options and scenario they were given
(behaviour only: no timing is asserted)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pydrake")

REPO = Path(__file__).resolve().parents[1]


def _simulators(monkeypatch):
    """Every Simulator `studies.bench.*` makes from now on (they import it when called)."""
    import pydrake.systems.analysis as analysis

    real, made = analysis.Simulator, []

    def make(*a):
        made.append(real(*a))
        return made[-1]

    monkeypatch.setattr(analysis, "Simulator", make)
    return made


def test_bench_station_applies_the_scenarios_simulator_config(monkeypatch):
    from studies.bench.station import _one
    from twin.scenario import LoadScenario
    from twin.station import cycle_duration

    # A rate above what the machine reaches paces nothing (no timing is asserted).
    s = LoadScenario(data="ffc: {model: chain}\n"
                          "simulator_config: {start_time: 1.0, target_realtime_rate: 1000.0}")
    made = _simulators(monkeypatch)
    *_, inserted = _one(s, 0.0)
    assert inserted == 1
    (sim,) = made
    assert sim.get_target_realtime_rate() == 1000.0
    m = s.motion
    # Timed from the clock's start, as run_cycle times the cycle.
    assert sim.get_context().get_time() == pytest.approx(
        1.0 + cycle_duration(s, 0.0) + 2 * max(m.poll_period, m.monitor_period))


def _scenarios(monkeypatch):
    import studies.bench.station as station

    seen = []
    monkeypatch.setattr(station, "_one", lambda sc, off: seen.append(sc) or (1.0, 1.0, 0.0, 1))
    return seen


def test_bench_station_reads_the_packaged_default_and_takes_a_scenario_name(monkeypatch,
                                                                            tmp_path):
    import twin.scenario
    from studies.bench.station import main

    default = tmp_path / "default.yaml"
    default.write_text("Default:\n  random_seed: 7\nOther:\n  random_seed: 9\n")
    monkeypatch.setattr(twin.scenario, "default_scenario_file", lambda: default)
    seen = _scenarios(monkeypatch)
    main(["--repeats", "1"])
    assert {sc.random_seed for sc in seen} == {7}  # default.yaml, not the dataclass defaults
    assert [sc.ffc.model for sc in seen] == ["chain", "chain", "strip", "strip"]
    seen.clear()
    main(["--repeats", "1", "--scenario-name", "Other"])
    assert {sc.random_seed for sc in seen} == {9}


def test_bench_station_names_an_unknown_scenario_of_the_default_file():
    from studies.bench.station import main
    from twin.scenario import ScenarioError, default_scenario_file

    with pytest.raises(ScenarioError, match=r"no scenario named `Nope` \(has: Default\)") as e:
        main(["--scenario-name", "Nope"])
    assert str(default_scenario_file()) in str(e.value)


def test_python_m_studies_bench_station_runs_the_bench():
    r = subprocess.run([sys.executable, "-m", "studies.bench.station", "--scenario-name",
                        "Nope"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "no scenario named `Nope`" in r.stderr
    r = subprocess.run([sys.executable, "-m", "studies.bench.station", "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "--scenario-name" in r.stdout
    assert r.stdout.startswith("usage: python -m studies.bench.station [-h] [--json]")


@pytest.mark.parametrize("name", ["perception", "reliability", "station", "study"])
def test_bench_help_names_the_command_and_says_what_every_option_is(name, capsys, monkeypatch):
    import argparse
    import importlib

    from twin.cli import main

    with pytest.raises(SystemExit) as e:
        main(["bench", name, "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    # (`bench perception`'s usage lacked `ffc-twin`)
    assert out.startswith(f"usage: ffc-twin bench {name} [-h] [--json]"), out
    assert "(python -m)" not in out
    # Every option has a help text (bench reliability's had none).
    parsers = []

    def capture(self, *a, **kw):
        parsers.append(self)
        raise SystemExit(0)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    with pytest.raises(SystemExit):
        importlib.import_module(f"studies.bench.{name}").main([])
    (parser,) = parsers
    assert [a.option_strings for a in parser._actions if not a.help] == []


@pytest.mark.parametrize("argv, text", [
    (["--no-bank", "--physics-trials", "0"], "--model {m}: no enabled tier takes a model"),
    (["--no-bank", "--physics-trials", "0", "--parallel-tier", "matrix"],
     "--model {m}: no enabled tier takes a model"),
])
def test_bench_study_refuses_a_model_no_tier_takes_before_work(argv, text, capsys, monkeypatch,
                                                                tmp_path):
    import studies.bench.study as study

    monkeypatch.setattr(study, "_tier_eps", lambda spec: pytest.fail("timed before the check"))
    from perception.model import default_model_dir

    m = str(default_model_dir())
    with pytest.raises(SystemExit) as e:
        study.main(["--model", m] + argv)
    assert e.value.code == 2 and text.format(m=m) in capsys.readouterr().err


def test_bench_study_checks_a_given_model_before_work(capsys, monkeypatch, tmp_path):
    import studies.bench.study as study

    monkeypatch.setattr(study, "_tier_eps", lambda spec: pytest.fail("timed before the check"))
    empty = tmp_path / "empty_model"
    empty.mkdir()
    # The physics timing takes --model, so it is loaded first.
    with pytest.raises(SystemExit) as e:
        study.main(["--no-bank", "--physics-trials", "1", "--parallel-tier", "physics",
                    "--model", str(empty)])
    assert e.value.code == 2
    assert f"--model {empty}: {empty}/model.safetensors: weights not found" in \
        capsys.readouterr().err


def test_bench_reliability_says_and_takes_its_repeats(monkeypatch, capsys):
    import reliability.system
    from studies.bench.reliability import main

    real, built = reliability.system.MemorySystem, []

    def make(*a, **kw):
        built.append(real(*a, **kw))
        return built[-1]

    monkeypatch.setattr(reliability.system, "MemorySystem", make)
    main(["--beliefs", "100", "--episodes", "100", "--repeats", "3"])
    assert len(built) == 1 + 3  # a warm-up run, then best of --repeats
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln and not ln.startswith("  CPU time")]
    assert all("best of" in ln for ln in lines), out
    assert "(best of 1)" in next(ln for ln in lines if ln.startswith("exact analysis bayes"))
    assert "best of 3" in next(ln for ln in lines if ln.startswith("MemorySystem"))


def test_bench_perception_says_its_rounds_and_times_a_session(capsys):
    from perception.model import load_model
    from studies.bench.perception import main as bench

    clf = load_model()
    mapped = {s for t in clf.transitions if t is not None for s in t["transitions"]}
    assert mapped, "the shipped model lost its session maps (perception/default_model)"
    figures = bench(["--repeats", "12", "--batches", "1", "--json"])
    out = capsys.readouterr().out
    assert figures["session"] in mapped
    assert figures["batch1_session_latency_ms"] > 0
    assert figures["batch1_calls_per_round"] == 2 and figures["rounds"] == 5
    assert figures["batch1_latency_median_ms"] >= figures["batch1_latency_ms"]
    assert f"predict, batch 1, session {figures['session']}:" in out
    assert out.count("best of 5 rounds of 2 calls") == 2  # batch 1, with and without a session
    assert "best of 5 rounds of 1 call," in out and "median" in out


def test_bench_perception_and_study_leave_the_callers_torch_threads(monkeypatch, tmp_path):
    """Run in process, both left torch on their own thread count (--threads; the study's 1),
    a run refused or failing included: every later computation of the process ran on it."""
    import torch

    import studies.bench.study as study
    from perception.model import ModelError
    from studies.bench.perception import main as bench

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # (the study sets it for its workers, if unset)
    before = torch.get_num_threads()
    torch.set_num_threads(3)  # (a count neither sets)
    try:
        with pytest.raises(ModelError, match="model folder not found"):
            bench(["--model", str(tmp_path / "none")])
        assert torch.get_num_threads() == 3

        def failing(spec):
            raise RuntimeError("the matrix tier failed")

        monkeypatch.setattr(study, "_tier_eps", failing)
        with pytest.raises(RuntimeError, match="the matrix tier failed"):
            study.main(["--no-bank", "--physics-trials", "0", "--parallel-tier", "matrix"])
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_bench_study_leaves_the_callers_omp_num_threads(monkeypatch):
    """The study set OMP_NUM_THREADS=1 for its workers and left it in the caller's environment
    for good (every later subprocess of a notebook ran on one OpenMP thread); a value the caller
    set is used and kept."""
    import studies.bench.study as study

    seen = []

    def failing(spec):
        seen.append(os.environ.get("OMP_NUM_THREADS"))
        raise RuntimeError("the matrix tier failed")

    monkeypatch.setattr(study, "_tier_eps", failing)
    argv = ["--no-bank", "--physics-trials", "0", "--parallel-tier", "matrix"]
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with pytest.raises(RuntimeError, match="the matrix tier failed"):
        study.main(argv)
    assert "OMP_NUM_THREADS" not in os.environ
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    with pytest.raises(RuntimeError, match="the matrix tier failed"):
        study.main(argv)
    assert os.environ["OMP_NUM_THREADS"] == "2"
    assert seen == ["1", "2"]  # (the timings ran on one thread, or on the caller's)


def test_bench_studys_default_bank_is_found_as_the_tests_find_the_data(monkeypatch, tmp_path):
    """The default bank was taken beside the module's checkout: installed (site-packages) it
    was never found and the bank tier was skipped, other figures than the same command gave
    from the repository."""
    from studies.bench.study import default_bank

    monkeypatch.delenv("FFC_TWIN_PUBLISHED", raising=False)
    monkeypatch.chdir(tmp_path)
    assert default_bank() == Path("../shared/data/published/offset_sweep")
    assert default_bank().resolve() == tmp_path.parent / "shared/data/published/offset_sweep"
    monkeypatch.setenv("FFC_TWIN_PUBLISHED", str(tmp_path / "pub"))
    assert default_bank() == tmp_path / "pub" / "offset_sweep"


@pytest.mark.parametrize("step, field", [("nan", "plant_config.time_step"),
                                         ("1e9", "perception.poll_period")])
def test_bench_stations_step_is_named_when_the_scenario_refuses_it(step, field, capsys):
    """--step nan was reported as a field of `<scenario text>`, --step 1e9 as
    perception.poll_period: the option the user gave is named first."""
    from studies.bench.station import main as bench

    with pytest.raises(SystemExit) as e:
        bench(["--step", step])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"--step {float(step):g}: the scenario refuses it" in err, err
    assert field in err


def test_bench_studys_missing_bank_folder_is_said_so(tmp_path, capsys):
    from studies.bench.study import main as bench

    (tmp_path / "afile").write_text("x\n")
    for folder, text in ((tmp_path / "nope", "data folder not found"),
                         (tmp_path / "afile", "a file, not a data folder"),
                         (tmp_path, "no index.txt there (a labelled folder)")):
        with pytest.raises(SystemExit) as e:
            bench(["--bank", str(folder)])
        assert e.value.code == 2 and f"--bank {folder}: {text}" in capsys.readouterr().err


def test_bench_station_refuses_a_cycle_the_arm_faulted(tmp_path, capsys):
    """Gains too weak to hold the tracking bound faulted the cycle (MOTION_TIMEOUT: the arm
    stops where it is) and the bench printed its rtf ~18x, `inserted -1`, exit 0; run_cycle
    raises StationError on the same scenario. (A tracking bound of 2e-6 m now is refused at
    load: the motion speeds must stay within the servo's lag, `station_problems`.)"""
    from studies.bench.station import _one
    from twin.cli import main as cli
    from twin.scenario import LoadScenario
    from twin.station import StationError

    tight = tmp_path / "tight.yaml"
    tight.write_text("Tight:\n  arm: {kp: [20.0, 20.0, 10.0, 2.0, 2.0, 1.0], "
                     "kd: [4.0, 4.0, 2.0, 0.4, 0.4, 0.2]}\n")
    s = LoadScenario(filename=tight, scenario_name="Tight", data="ffc: {model: chain}")
    with pytest.raises(StationError, match=r"error code 2 \(MOTION_TIMEOUT"):
        _one(s, 0.0)
    rc = cli(["bench", "station", "--json", "--", "--repeats", "1", "--scenario", str(tight),
              "--scenario-name", "Tight"])
    out, err = capsys.readouterr()
    assert rc == 2 and "rtf" not in out, out
    (line,) = err.splitlines()  # one error line, no traceback
    assert line.startswith("ffc-twin: error: bench station: the chain FFC's aligned cycle")
    assert "MOTION_TIMEOUT" in line and "arm.tracking_tolerance = 0.0001 m" in line


def test_python_m_studies_bench_prints_a_cli_error_as_one_line(monkeypatch, capsys):
    """`python -m studies.bench.station` showed a bench's CliError (a faulted cycle) or a
    missing file as a traceback, where `ffc-twin bench station` prints one line and exits 2."""
    from studies.bench import run_as_script
    from twin.cli_common import CliError

    def main(argv, prog=None):
        raise CliError("bench station: the chain FFC's aligned cycle: faulted")

    monkeypatch.setattr(sys, "argv", ["station", "--json"])
    with pytest.raises(SystemExit) as e:
        run_as_script("station", main)
    assert e.value.code == 2
    out, err = capsys.readouterr()
    assert out == "" and err == ("ffc-twin: error: bench station: the chain FFC's aligned "
                                 "cycle: faulted\n")
    # a missing scenario file: one line too, as `ffc-twin bench station` says it
    r = subprocess.run([sys.executable, "-m", "studies.bench.station", "--scenario",
                        "/nonexistent.yaml"], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "ffc-twin: error: scenario file not found: /nonexistent.yaml"], r.stderr


def test_bench_station_warns_before_timing_cycles_that_would_run_for_hours(monkeypatch):
    """--step 1e-9 ran silently for hours (~540 h), where `simulate` warns with an estimate."""
    import warnings

    import studies.bench.station as station
    from twin.scenario_fit import ScenarioFitWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        timed = []

        def one(sc, off):
            # the warning came first, before any cycle was timed
            timed.append([w for w in caught if issubclass(w.category, ScenarioFitWarning)])
            return 1.0, 1.0, 0.0, 1

        monkeypatch.setattr(station, "_one", one)
        station.main(["--repeats", "3", "--step", "1e-9"])
    (note,) = timed[0]
    text = str(note.message)
    assert "12 cycles (2 FFC models × 2 offsets × --repeats 3)" in text, text
    assert "(--step) in steps of plant_config.time_step = 1e-09 s" in text and "h of wall time" in text
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        station.main(["--repeats", "1"])  # the default step: seconds, no warning
    assert not [w for w in caught if issubclass(w.category, ScenarioFitWarning)]


def test_bench_study_loads_the_bank_before_work(tmp_path, capsys, monkeypatch):
    """A bank whose index.txt lists nothing was refused only after the matrix timings ran."""
    import studies.bench.study as study

    monkeypatch.setattr(study, "_tier_eps", lambda spec: pytest.fail("timed before the check"))
    (tmp_path / "index.txt").write_text("")
    with pytest.raises(SystemExit) as e:
        study.main(["--trials", "1", "--bank-trials", "1", "--parallel-trials", "1",
                    "--physics-trials", "0", "--bank", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"--bank {tmp_path}: {tmp_path}/index.txt: lists no series" \
        in err, err


def test_bench_reliability_keeps_the_cpu_time_of_the_best_wall_run(monkeypatch):
    """_best kept min(cpus) over all runs, another run's CPU time than its best wall time."""
    import types

    import studies.bench.reliability as rel

    # run 1: 1 s wall, 0.5 s CPU; run 2: 2 s wall, 0.1 s CPU
    walls, cpus = iter([0.0, 1.0, 10.0, 12.0]), iter([0.0, 0.5, 5.0, 5.1])
    monkeypatch.setattr(rel, "time", types.SimpleNamespace(perf_counter=lambda: next(walls),
                                                           process_time=lambda: next(cpus)))
    monkeypatch.setattr(rel, "_CPU", {})
    t, out = rel._best(lambda: "x", 2, "f")
    assert (t, out) == (1.0, "x")
    assert rel._CPU["f"] == pytest.approx(0.5)
