"""The scenario-fit warnings and errors a command's controller raises name the scenario file,
line and scenario, as the commands' own scenario errors do (before, `regions.width_mm = 0.4
differs from ...` named the field alone, while `hardware_fit`'s errors of the same command
said `/path/hw.yaml:4 (scenario `Bad`): ...`)."""

import warnings

import pytest

from twin.scenario import LoadScenario, ScenarioError
from twin.scenario_fit import (
    ScenarioFitWarning,
    check_fit,
    named_fields,
    scenario_source,
    scenario_where,
)

SCENARIOS = """\
Width:
  regions:
    width_mm: 0.4
Cut:
  random_seed: 3
  sensor:
    max_samples: 40
Reach:
  regions: {width_mm: 2.0}
"""


@pytest.fixture
def scenario_file(tmp_path):
    f = tmp_path / "fit.yaml"
    f.write_text(SCENARIOS)
    return f


def _fit_warnings(scenario, **kw):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_fit(scenario, **kw)
    return [str(w.message) for w in seen if issubclass(w.category, ScenarioFitWarning)]


def test_inside_scenario_source_a_warning_names_file_line_and_scenario(scenario_file):
    s = LoadScenario(filename=scenario_file, scenario_name="Width")
    (plain,) = _fit_warnings(s)
    assert plain.startswith("regions.width_mm = 0.4 differs from socket.clearance")
    with scenario_source(str(scenario_file), "Width"):
        (named,) = _fit_warnings(s)
    assert named == f"{scenario_file}:3 (scenario `Width`): {plain}"
    assert _fit_warnings(s) == [plain]  # (the block's end restores the plain form)


def test_the_rigs_reach_warning_is_named_too(scenario_file):
    s = LoadScenario(filename=scenario_file, scenario_name="Reach")
    with scenario_source(str(scenario_file), "Reach"):
        said = _fit_warnings(s, hardware=True)
    # hardware.max_action_regions is named first but left at its default: the line is that
    # of regions.width_mm, the field the file sets
    assert any(m.startswith(f"{scenario_file}:9 (scenario `Reach`): the largest correction")
               for m in said), said


def test_an_error_names_file_line_and_scenario(scenario_file):
    s = LoadScenario(filename=scenario_file, scenario_name="Cut")
    with scenario_source(str(scenario_file), "Cut"), \
            pytest.raises(ScenarioError) as e:
        check_fit(s, 66)
    assert str(e.value).startswith(
        f"{scenario_file}:7 (scenario `Cut`): sensor.max_samples = 40 keeps only")


def test_the_defaults_stay_silent():
    with scenario_source(None, None):
        assert _fit_warnings(LoadScenario(), model_length=66) == []
        assert _fit_warnings(LoadScenario(), model_length=66, hardware=True) == []


def test_where_and_fields():
    assert named_fields("hardware.max_action_regions = 3 × regions.width_mm = 2 mm, e.g. "
                        "twin.primitive, 1.5 m") == ["hardware.max_action_regions",
                                                     "regions.width_mm"]
    assert scenario_where("/no/such.yaml", None, "regions.width_mm") == \
        "/no/such.yaml (scenario `Default`)"


def test_simulate_names_the_scenario_in_its_width_warning(scenario_file, capsys):
    from twin.cli import main

    assert main(["simulate", "--scenario", str(scenario_file), "--scenario-name", "Width",
                 "--offset", "1.1"]) == 0
    err = capsys.readouterr().err
    assert (f"ffc-twin: warning: {scenario_file}:3 (scenario `Width`): regions.width_mm = 0.4 "
            "differs from socket.clearance") in err, err


def test_simulate_names_the_scenario_in_its_fit_error(scenario_file, capsys):
    from twin.cli import main

    assert main(["simulate", "--scenario", str(scenario_file), "--scenario-name", "Cut",
                 "--offset", "1.1"]) == 2
    err = capsys.readouterr().err
    assert f"{scenario_file}:7 (scenario `Cut`): sensor.max_samples = 40" in err, err
