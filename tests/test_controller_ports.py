"""One port contract, two stations: the controller connects to either through the same ports."""

import pytest

from twin import ports
from twin.ports import PUBLIC_PORTS, public_port_names
from twin.scenario import LoadScenario


def test_sim_and_hardware_stations_export_the_same_public_ports():
    from twin.station import MakeStation

    s = LoadScenario()
    sim = MakeStation(s)
    hw = MakeStation(s, hardware=True)  # builds without touching I/O
    assert public_port_names(sim) == public_port_names(hw)
    assert public_port_names(hw) == {"inputs": set(PUBLIC_PORTS["inputs"]),
                                     "outputs": set(PUBLIC_PORTS["outputs"])}
    sim_outputs = {sim.get_output_port(i).get_name() for i in range(sim.num_output_ports())}
    assert all(n.startswith(ports.TRUTH_PREFIX) for n in sim_outputs - set(PUBLIC_PORTS["outputs"]))
    hw_outputs = {hw.get_output_port(i).get_name() for i in range(hw.num_output_ports())}
    assert not any(n.startswith(ports.TRUTH_PREFIX) for n in hw_outputs)
    from pydrake.systems.framework import PortDataType

    for name in PUBLIC_PORTS["outputs"]:
        a, b = sim.GetOutputPort(name), hw.GetOutputPort(name)
        assert a.get_data_type() == b.get_data_type(), name
        assert a.size() == b.size(), name
        if a.get_data_type() == PortDataType.kAbstractValued:  # the same value type too
            va, vb = a.Allocate().get_value(), b.Allocate().get_value()
            assert type(va) is type(vb), (name, type(va), type(vb))


def test_controller_uses_only_public_station_ports():
    import numpy as np

    from twin.controller import MakeController
    from twin.hardware import MakeHardwareStation

    class Zero:
        n = 3

        def predict(self, batch):
            return np.zeros(len(batch), dtype=int), np.full((len(batch), 7), 1 / 7)

    s = LoadScenario()
    c = MakeController(s, classifier=Zero())
    ins = {c.get_input_port(i).get_name() for i in range(c.num_input_ports())}
    assert ins <= set(PUBLIC_PORTS["outputs"])
    hw = MakeHardwareStation(s)
    hw_ins = {hw.get_input_port(i).get_name() for i in range(hw.num_input_ports())}
    assert hw_ins <= {c.get_output_port(i).get_name() for i in range(c.num_output_ports())}


def test_controller_defaults_follow_the_station_it_drives():
    """MakeController(scenario, hardware=...) picks the perception model trained on strokes of
    that kind and the memory's p(z|s) from that model's export (a model reading the other kind
    of strokes, or a memory trusting another model's p(z|s), stops falsely)."""
    from pathlib import Path

    import numpy as np

    from perception.selection import model_dir_for
    from reliability.memory import matrix_from_file
    from twin.controller import MakeController

    s = LoadScenario()
    for hardware, domain in ((False, "twin"), (True, "real")):
        c = MakeController(s, hardware=hardware)
        expected = Path(model_dir_for(s, domain))
        perception = c.GetSubsystemByName("perception")
        assert Path(perception.classifier.model_dir).resolve() == expected.resolve()
        matrix = c.GetSubsystemByName("memory").policy.matrix
        want = matrix_from_file(expected / "perception_matrix.json", s.memory.alpha, 3)
        np.testing.assert_allclose(matrix, want)
    twin_m = MakeController(s).GetSubsystemByName("memory").policy.matrix
    real_m = MakeController(s, hardware=True).GetSubsystemByName("memory").policy.matrix
    assert not np.allclose(twin_m, real_m)  # the two models' p(z|s) differ
    # A scenario naming a counts file keeps it, whatever the station — the real model's export
    # driving the twin model's memory is said (another network's errors).
    from perception.selection import CountsModelMismatchWarning

    real_file = Path(model_dir_for(s, "real")) / "perception_matrix.json"
    named = LoadScenario(data=f"memory: {{counts_file: '{real_file}'}}")
    with pytest.warns(CountsModelMismatchWarning, match="exported from other weights"):
        controller = MakeController(named)
    np.testing.assert_allclose(controller.GetSubsystemByName("memory").policy.matrix, real_m)


@pytest.mark.parametrize("hardware", ["no", 1, None])
def test_controller_hardware_must_be_true_or_false(hardware):
    """As MakeStation: "no" (truthy) once built the real-data model's controller, and
    ConnectController then failed on it with a bare KeyError 'no'."""
    from twin.controller import MakeController

    with pytest.raises(TypeError, match=f"MakeController: hardware must be True or False, got "
                                        f"{hardware!r}"):
        MakeController(LoadScenario(), hardware=hardware)


def test_controller_refuses_perception_and_regions_of_different_sizes():
    # A ModelError naming both: every command that builds a controller (simulate, hil, view)
    # reports one as a line, not a traceback.
    import numpy as np

    from perception.model import ModelError
    from twin.controller import MakeController

    class Five:  # a classifier of statuses -2..2
        n = 2
        model_dir = "my_model"

        def predict(self, batch):
            return np.zeros(len(batch), dtype=int), np.full((len(batch), 5), 0.2)

    with pytest.raises(ModelError, match=r"my_model reports statuses -2\.\.2 \(5 regions\), "
                                         r"the scenario's regions\.n = 3 \(7\)"):
        MakeController(LoadScenario(), classifier=Five())


def test_a_controller_wired_to_the_other_station_kind_is_warned():
    """`hardware` is chosen twice (station and controller): the perception model and p(z|s)
    follow the controller's, so a mismatch is said when they are wired."""
    import warnings

    from pydrake.systems.framework import DiagramBuilder

    from twin.controller import ConnectController, MakeController, StationMismatchWarning
    from twin.station import MakeStation

    scenario = LoadScenario()
    for station_hw, controller_hw in ((False, False), (True, True), (False, True), (True, False)):
        builder = DiagramBuilder()
        station = builder.AddSystem(MakeStation(scenario, hardware=station_hw))
        controller = builder.AddSystem(MakeController(scenario, hardware=controller_hw))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ConnectController(builder, station, controller)
        mismatch = [w for w in caught if issubclass(w.category, StationMismatchWarning)]
        assert len(mismatch) == (station_hw != controller_hw), (station_hw, controller_hw)
        if mismatch:
            kind = "hardware" if controller_hw else "simulated"
            assert f"was made for the {kind} station" in str(mismatch[0].message)



def test_a_model_of_other_regions_is_named_before_its_p_z_s(tmp_path):
    """regions.n = 2 with the shipped twin model (-3..3): the model's statuses are the error, as
    `study` says, not its p(z|s) export's size under memory.counts_file (a field the user never
    set). A refused export of a model that fits is named as the model's own export."""
    import json
    import shutil

    from perception.model import ModelError
    from perception.selection import model_dir_for
    from reliability.filter import FilterError
    from twin.controller import MakeController

    with pytest.raises(ModelError, match=r"twin_model reports statuses -3\.\.3 \(7 regions\), "
                                         r"the scenario's regions\.n = 2 \(5\)"):
        MakeController(LoadScenario(data="regions: {n: 2}"))
    model = tmp_path / "model"
    shutil.copytree(model_dir_for(LoadScenario(), "twin"), model)
    export = model / "perception_matrix.json"
    doc = json.loads(export.read_text())
    doc.pop("model_sha256", None)  # (taken as this model's: `perception.selection.model_matrix`)
    doc["statuses"] = list(range(-2, 3))
    export.write_text(json.dumps(doc))
    scenario = LoadScenario(data=f"perception: {{model_dir: '{model}'}}")
    with pytest.raises(FilterError) as caught:
        MakeController(scenario)
    message = str(caught.value)
    assert message.startswith("the perception model's p(z|s) export (memory.counts_file is "
                              f"empty, so the memory takes the model's own): {export}: ")
    assert "memory.counts_file:" not in message
    # The user's own field is still named as theirs.
    named = LoadScenario(data=f"perception: {{model_dir: '{model}'}}\n"
                              f"memory: {{counts_file: '{export}'}}")
    with pytest.raises(FilterError, match=f"^memory.counts_file: {export}: "):
        MakeController(named)


def test_a_classifier_given_is_held_to_its_own_training_strokes(tmp_path, repo_root):
    """MakeController(classifier=...) checked the strokes against the scenario's model's
    training range, not the given model's: a model trained on 90 Hz strokes (133-137 samples)
    in the 45 Hz default scenario, whose strokes are 69-70 samples, passed without a word."""
    import json
    import shutil

    from perception.model import load_model
    from twin.controller import MakeController
    from twin.scenario_fit import ScenarioFitWarning

    model = tmp_path / "m90"
    shutil.copytree(repo_root / "perception" / "twin_model", model)
    doc = json.loads((model / "training.json").read_text())
    (model / "training.json").write_text(json.dumps(dict(doc, stroke_samples={"min": 133,
                                                                               "max": 137})))
    with pytest.warns(ScenarioFitWarning, match="133-137 samples, its training data's"):
        MakeController(LoadScenario(), classifier=load_model(model))


def _overlapping_export(tmp_path, domain="twin"):
    """The shipped model's own p(z|s), as if exported over series it trained on."""
    import json
    from pathlib import Path

    from perception.selection import model_dir_for

    doc = json.loads((Path(model_dir_for(LoadScenario(), domain))
                      / "perception_matrix.json").read_text())
    f = tmp_path / "seen.json"
    f.write_text(json.dumps(dict(doc, in_training_split=doc["n_series"] - 1)))
    return f


def test_the_p_z_s_warnings_come_only_where_a_memory_reads_it(tmp_path):
    """A counts file counted on training series (`in_training_split` > 0), or another model's,
    is warned of where a memory reads it; the no-memory baseline (u = -z) reads none, and
    `MakeController(scenario, "without_memory")` (simulate --no-memory, a study's baseline
    trials) warned of it all the same. The warning names the file; the baseline's controller
    is built in silence, given as a variant or as a policy."""
    import warnings

    from perception.selection import (
        CountsModelMismatchWarning,
        CountsTrainingOverlapWarning,
        model_dir_for,
        reads_counts,
    )
    from reliability.memory import NoMemoryPolicy, policy_from_scenario
    from twin.controller import MakeController

    seen = _overlapping_export(tmp_path)
    named = LoadScenario(data=f"memory: {{counts_file: '{seen}'}}")
    for variant in ("with_memory", "bayes_stop"):
        assert reads_counts(variant)
        with pytest.warns(CountsTrainingOverlapWarning, match=f"{seen.name}: the p\\(z\\|s\\) "
                                                             "counted 559 of its 560 series"):
            MakeController(named, variant)
    assert not reads_counts("without_memory") and reads_counts("no_such_policy")
    other = tmp_path / "other"
    other.mkdir()
    real = _overlapping_export(other, "real")  # another network's, counted on its training
    baseline = policy_from_scenario("without_memory", named)
    assert isinstance(baseline, NoMemoryPolicy) and not reads_counts(baseline)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MakeController(named, "without_memory")
        MakeController(named, policy=baseline)
        MakeController(LoadScenario(data=f"memory: {{counts_file: '{real}'}}"),
                       "without_memory")
    with pytest.warns(CountsModelMismatchWarning), pytest.warns(CountsTrainingOverlapWarning):
        MakeController(LoadScenario(data=f"memory: {{counts_file: '{real}'}}"))
    assert model_dir_for(named, "twin")  # (the packaged twin model perceived throughout)
