"""`visualization` (Drake's VisualizationConfig) is applied to the station's meshcat, or
refused where it has no effect: `publish_contacts: false` once still drew contact arrows."""

import pytest
from pydrake.geometry import MeshcatVisualizer
from pydrake.multibody.meshcat import ContactVisualizer
from pydrake.systems.framework import Diagram

from twin.scenario import LoadScenario, ScenarioError


def _load(text: str = ""):
    data = f"Default:\n  visualization: {{{text}}}\n"
    return LoadScenario(data=data, scenario_name="Default")


def _systems(system, kind) -> list:
    found = [system] if isinstance(system, kind) else []
    if isinstance(system, Diagram):
        for sub in system.GetSystems():
            found.extend(_systems(sub, kind))
    return found


def _station(meshcat, scenario):
    from twin.station import MakeStation

    meshcat.Delete()
    return MakeStation(scenario, meshcat=meshcat)


def test_default_draws_illustration_hidden_proximity_and_contacts(meshcat):
    station = _station(meshcat, _load())
    vis = _systems(station, MeshcatVisualizer)
    assert len(vis) == 2  # illustration + proximity (Drake's defaults publish both)
    assert len(_systems(station, ContactVisualizer)) == 1


def test_publish_contacts_false_draws_no_contact_forces(meshcat):
    station = _station(meshcat, _load("publish_contacts: false"))
    assert _systems(station, ContactVisualizer) == []


def test_publish_illustration_and_proximity_false_draw_neither(meshcat):
    station = _station(meshcat, _load("publish_illustration: false, publish_proximity: false"))
    assert _systems(station, MeshcatVisualizer) == []
    station = _station(meshcat, _load("publish_proximity: false"))
    assert len(_systems(station, MeshcatVisualizer)) == 1


def test_proximity_layer_is_published_hidden_until_switched_on(meshcat):
    """As Drake's ApplyVisualizationConfig does: the proximity geometry is sent, hidden."""
    from pydrake.systems.analysis import Simulator

    from twin import ports

    station = _station(meshcat, _load())
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])
    Simulator(station, ctx).Initialize()  # the visualizers load the geometry

    def visible(path):
        # a msgpack map {type, path, property, value}: the value is its last byte (0xc3 true,
        # 0xc2 false in msgpack)
        packed = meshcat._GetPackedProperty(path, "visible")
        assert packed[-1:] in (b"\xc2", b"\xc3"), packed
        return packed[-1:] == b"\xc3"

    assert meshcat.HasPath("/drake/illustration") and meshcat.HasPath("/drake/proximity")
    assert visible("/drake/illustration") is True and visible("/drake/proximity") is False


@pytest.mark.parametrize("text, field", [
    ("lcm_bus: default", "visualization.lcm_bus"),
    ("enable_meshcat_creation: true", "visualization.enable_meshcat_creation"),
    ("publish_inertia: false", "visualization.publish_inertia"),
    ("initial_proximity_alpha: 2.0", "visualization.initial_proximity_alpha"),
])
def test_fields_without_effect_are_refused_naming_them(text, field):
    with pytest.raises(ScenarioError, match=rf"<scenario text>:2: scenario field `{field}`"):
        _load(text)


def test_the_applied_fields_load():
    s = _load("publish_contacts: false, publish_proximity: false, enable_alpha_sliders: true, "
              "delete_on_initialization_event: false, publish_period: 0.05")
    v = s.visualization
    assert not v.publish_contacts and v.enable_alpha_sliders and v.publish_period == 0.05
