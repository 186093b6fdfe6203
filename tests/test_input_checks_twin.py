"""Bad inputs of the simulation commands are named (field, path), never misattributed or
ignored in silence."""

import argparse
import warnings

import pytest

pytest.importorskip("pydrake")

from twin.scenario import LoadScenario, ScenarioError  # noqa: E402


def test_an_empty_scenario_path_or_name_is_named():
    with pytest.raises(ScenarioError, match="scenario file: the path is empty"):
        LoadScenario(filename="")
    with pytest.raises(ScenarioError, match="scenario name: empty"):
        LoadScenario(filename=None, data="{}", scenario_name=" ")


def test_zero_pins_blame_the_pins_not_the_width():
    with pytest.raises(ScenarioError, match=r"`ffc\.pins` = 0: must be >= 1"):
        LoadScenario(data="{ffc: {pins: 0}}")


def test_an_empty_output_path_is_refused():
    from twin.cli_common import out_file_type

    with pytest.raises(argparse.ArgumentTypeError, match="the path is empty"):
        out_file_type("")


@pytest.mark.parametrize("kw, text", [
    ({"channels": "abc"}, "TcnConfig.channels = 'abc': must be a list of integers"),
    ({"length": 66.5}, "TcnConfig.length = 66.5: must be an integer"),
    ({"normalize": "yes"}, "TcnConfig.normalize = 'yes': must be true or false"),
    ({"channel_std": [1, "a", 1]}, "must be a list of numbers"),
])
def test_a_model_config_of_the_wrong_type_names_its_field(kw, text):
    from perception.tcn import TcnConfig

    with pytest.raises(ValueError, match=text.replace(".", r"\.").replace("[", r"\[")):
        TcnConfig(**kw)


def test_the_hardware_station_refuses_the_simulated_stations_arguments():
    from twin.station import MakeStation

    with pytest.raises(ValueError, match="offset_mm, seed describe the simulated station"):
        MakeStation(LoadScenario(), hardware=True, offset_mm=0.5, seed=3)


def test_a_missing_model_is_its_own_error_before_any_matrix_warning(tmp_path):
    from perception.model import ModelError
    from perception.selection import MatrixFallbackWarning, perception_for

    s = LoadScenario()
    s.perception.model_dir = str(tmp_path / "nowhere")
    with warnings.catch_warnings():
        warnings.simplefilter("error", MatrixFallbackWarning)
        with pytest.raises(ModelError, match="model folder not found"):
            perception_for(s, False)


def test_a_failing_classifier_is_an_error_not_a_diverged_simulation():
    from perception.system import PerceptionFailed
    from twin.episode import run_episode

    class Broken:
        n = 3

        def predict(self, batch, sessions=None):
            raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")

    with pytest.raises(PerceptionFailed, match="stroke 1: the classifier Broken failed: mat1"):
        run_episode(LoadScenario(), 0.9, 1, "with_memory", classifier=Broken())


def test_an_unconnected_stroke_input_is_drakes_not_connected_error():
    from pydrake.systems.analysis import Simulator

    from perception.system import PerceptionSystem

    class Never:
        n = 3

        def predict(self, batch):
            raise AssertionError("nothing to classify")

    system = PerceptionSystem(Never())
    with pytest.raises(RuntimeError, match="not connected"):
        Simulator(system).AdvanceTo(0.05)


def test_the_controller_validates_a_scenario_edited_after_loading():
    from twin.controller import MakeController

    s = LoadScenario()
    s.regions.width_mm = float("nan")
    with pytest.raises(ScenarioError, match=r"regions\.width_mm"):
        MakeController(s, classifier=object())


def test_a_plant_threshold_drake_demands_is_named_not_an_exit():
    s = LoadScenario()
    s.plant_config.sap_near_rigid_threshold = float("nan")
    from twin.scenario import ValidateScenario

    with pytest.raises(ScenarioError, match=r"plant_config\.sap_near_rigid_threshold"):
        ValidateScenario(s)


@pytest.mark.parametrize("argv, code, text", [
    (["study", "--", "--bank", "/nonexistent_bank"], 2, "--bank /nonexistent_bank: data folder not found"),
    (["study", "--", "--physics-trials", "-3"], 2, "must be an integer >= 0, got -3"),
    (["all", "--help"], 0, "runs perception, reliability, station, study"),
])
def test_bench_options_are_checked_before_work(argv, code, text, capsys):
    from twin.cli import main

    try:
        rc = main(["bench"] + argv)
    except SystemExit as e:
        rc = e.code
    out = capsys.readouterr()
    assert rc == code and text in out.out + out.err


@pytest.mark.parametrize("argv, text", [
    (["--no-bank", "--parallel-tier", "bank"], "--parallel-tier bank needs a bank"),
    (["--no-bank", "--bank", "x"], "--no-bank and --bank name opposite things"),
])
def test_bench_study_bank_options_conflict_before_work(argv, text, capsys):
    from studies.bench.study import main as bench

    with pytest.raises(SystemExit) as e:
        bench(argv)
    assert e.value.code == 2 and text in capsys.readouterr().err


def test_a_gamma_finer_than_the_slider_reads_back_as_the_scenarios():
    from twin.meshcat_viz import OperatorControls, StartMeshcat

    controls = OperatorControls(StartMeshcat(), 0.9999999999)
    try:
        assert controls.gamma_target() == 0.9999999999  # (rounded to 9 digits it was 1.0)
    finally:
        controls.remove()


@pytest.mark.parametrize("argv", [
    ["perception", "evaluate", "--data", "x", "--threads", "100000"],
    ["perception", "train", "--data", "x", "--out", "y", "--threads", "100000"],
    ["bench", "perception", "--", "--threads", "4096"],
    ["perception", "evaluate", "--data", "x", "--threads", "0"],
    ["perception", "evaluate", "--data", "x", "--threads", "abc"],
])
def test_thread_counts_are_bounded_before_torch_sees_them(argv, capsys):
    """--threads 100000 crashed torch's pool (a segmentation fault, exit 139) and 4096 stalled
    the machine: a thread count beyond 256 is refused by name, as one below 1."""
    from twin.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--threads: must be a thread count 1..256" in err, err
