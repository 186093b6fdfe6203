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
