"""A small scripted scene for the meshcat tests, and tests of the visual systems on it.

The scene is a plant with a socket (two walls on a PCB) and an FFC box in its slot,
plus `ScriptedEpisode`: a LeafSystem exporting the station/memory/perception port names with a
scripted three-stroke episode (tactile counts during each stroke, a belief that sharpens on M).
It exercises the visual systems without the physics twin.
"""

import numpy as np
import pytest

pydrake = pytest.importorskip("pydrake")

from pydrake.common.value import AbstractValue  # noqa: E402
from pydrake.geometry import Box  # noqa: E402
from pydrake.math import RigidTransform  # noqa: E402
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig  # noqa: E402
from pydrake.multibody.tree import PrismaticJoint, SpatialInertia  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder, LeafSystem  # noqa: E402

from twin import meshcat_viz as mv  # noqa: E402
from twin import ports  # noqa: E402
from twin.scenario import LoadScenario  # noqa: E402

STROKE_PERIOD = 1.0  # s per scripted iteration
STROKE_WINDOW = (0.2, 0.8)  # stroke active within each period (s)
BELIEFS = [  # after stroke 1, 2, 3 (n = 3): mass moves onto M
    [0.05, 0.1, 0.5, 0.2, 0.1, 0.03, 0.02],
    [0.01, 0.04, 0.15, 0.7, 0.07, 0.02, 0.01],
    [0.0, 0.0, 0.0005, 0.9991, 0.0004, 0.0, 0.0],
]
PERCEPTIONS = [-1, 0, 0]


def _stroke_counts(k, T=27):
    t = np.linspace(0.0, 1.0, T)
    return np.column_stack([(k + 1) * 40 * np.sin(np.pi * t), -25 * t, 300 * t ** 2])


class ScriptedEpisode(LeafSystem):
    """Outputs named like the real ports, scripted in time: strokes k = 0, 1, 2."""

    def __init__(self, n=3):
        super().__init__()
        self._n = n
        self.DeclareVectorOutputPort(mv.MEMORY_BELIEF, 2 * n + 1, self._CalcBelief)
        self.DeclareVectorOutputPort(mv.MEMORY_ESTIMATE, 1, self._CalcEstimate)
        self.DeclareVectorOutputPort(mv.MEMORY_RELIABILITY, 1, self._CalcReliability)
        self.DeclareVectorOutputPort(mv.MEMORY_ITERATION, 1,
                                     lambda c, o: o.SetAtIndex(0, self._done(c)))
        self.DeclareVectorOutputPort(mv.MEMORY_STOP, 1, lambda c, o: o.SetAtIndex(
            0, 1.0 if self._done(c) == len(BELIEFS) else 0.0))
        self.DeclareVectorOutputPort(mv.PERCEPTION_STATUS, 2, self._CalcPerception)
        self.DeclareVectorOutputPort(ports.STROKE_ACTIVE, 1, self._CalcActive)
        self.DeclareVectorOutputPort(ports.TACTILE_COUNTS, 3, self._CalcCounts)
        self.DeclareAbstractOutputPort(ports.TACTILE_STROKE,
                                       lambda: AbstractValue.Make(ports.StrokeSeries()),
                                       self._CalcStroke)

    def _done(self, context):
        """Strokes completed by now."""
        t = context.get_time()
        k = int(np.floor(t / STROKE_PERIOD))
        done = k + (1 if t - k * STROKE_PERIOD >= STROKE_WINDOW[1] else 0)
        return min(done, len(BELIEFS))

    def _CalcBelief(self, context, output):
        d = self._done(context)
        b = np.full(2 * self._n + 1, 1 / (2 * self._n + 1)) if d == 0 else BELIEFS[d - 1]
        output.SetFromVector(np.asarray(b, float))

    def _CalcEstimate(self, context, output):
        d = self._done(context)
        output.SetAtIndex(0, 0.0 if d == 0 else float(np.argmax(BELIEFS[d - 1]) - self._n))

    def _CalcReliability(self, context, output):
        d = self._done(context)
        output.SetAtIndex(0, 1 / (2 * self._n + 1) if d == 0 else float(max(BELIEFS[d - 1])))

    def _CalcPerception(self, context, output):
        d = self._done(context)
        output.SetFromVector([float(d), float(PERCEPTIONS[d - 1]) if d else 0.0])

    def _phase(self, context):
        t = context.get_time()
        k = int(np.floor(t / STROKE_PERIOD))
        u = (t - k * STROKE_PERIOD - STROKE_WINDOW[0]) / (STROKE_WINDOW[1] - STROKE_WINDOW[0])
        return k, u

    def _CalcActive(self, context, output):
        k, u = self._phase(context)
        output.SetAtIndex(0, 1.0 if 0.0 <= u < 1.0 and k < len(BELIEFS) else 0.0)

    def _CalcCounts(self, context, output):
        k, u = self._phase(context)
        c = _stroke_counts(k)
        i = int(np.clip(u, 0.0, 1.0) * (len(c) - 1))
        output.SetFromVector(c[i] if 0.0 <= u < 1.0 else np.zeros(3))

    def _CalcStroke(self, context, output):
        d = self._done(context)
        if d == 0:
            output.set_value(ports.StrokeSeries())
            return
        k = d - 1
        output.set_value(ports.StrokeSeries(
            seq=d, counts=_stroke_counts(k),
            t_start=k * STROKE_PERIOD + STROKE_WINDOW[0],
            t_end=k * STROKE_PERIOD + STROKE_WINDOW[1]))


def build_scene(meshcat, scenario, controls=False):
    """(diagram, viz) of the socket + sliding FFC + scripted episode, drawn into `meshcat`."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    world = plant.world_body()
    k, f = scenario.socket, scenario.ffc
    slot = f.width + k.clearance
    wall = 0.5 * (k.housing_width - slot)
    for side in (-1, 1):
        plant.RegisterVisualGeometry(
            world, RigidTransform([side * 0.5 * (slot + wall), 0.0, 0.5 * k.housing_height]),
            Box(wall, k.housing_depth, k.housing_height), f"socket_wall{side:+d}",
            np.array([0.25, 0.25, 0.3, 1.0]))
    plant.RegisterVisualGeometry(world, RigidTransform([0, 0, -0.0008]), Box(0.06, 0.04, 0.0016),
                                 "pcb", np.array([0.1, 0.45, 0.15, 1.0]))
    ffc = plant.AddRigidBody("ffc_link0", SpatialInertia.SolidBoxWithMass(
        1e-3, f.width, f.thickness, f.free_length))
    plant.RegisterVisualGeometry(ffc, RigidTransform(), Box(f.width, f.thickness, f.free_length),
                                 "ffc_link0", np.array([0.85, 0.75, 0.3, 1.0]))
    joint = plant.AddJoint(PrismaticJoint("slide", world.body_frame(), ffc.body_frame(),
                                          [0.0, 0.0, 1.0]))
    plant.set_gravity_enabled(ffc.model_instance(), False)
    plant.Finalize()
    # Its tip 1 mm into the slot (the body frame is the box centre).
    joint.set_default_translation(k.housing_height + 0.5 * f.free_length - 1.0e-3)
    mv.AddStationVisualization(builder, meshcat, scenario, plant, scene_graph)
    script = builder.AddSystem(ScriptedEpisode(scenario.regions.n))
    script.set_name("script")
    viz = mv.AddEpisodeVisualization(builder, scenario, meshcat, sources=[script])
    ctl = None
    if controls:
        ctl = builder.AddSystem(mv.OperatorControls(meshcat, scenario.memory.gamma_target))
    diagram = builder.Build()
    return diagram, viz, ctl


@pytest.fixture(scope="module")
def scenario():
    return LoadScenario()


def test_all_inputs_connected_by_name(meshcat, scenario):
    _, viz, _ = build_scene(meshcat, scenario)
    assert set(viz.connected) == {
        mv.MEMORY_BELIEF, mv.MEMORY_ESTIMATE, mv.MEMORY_RELIABILITY, mv.MEMORY_ITERATION,
        mv.MEMORY_STOP, mv.PERCEPTION_STATUS, ports.TACTILE_COUNTS, ports.STROKE_ACTIVE,
        ports.TACTILE_STROKE}
    assert viz.connected[mv.MEMORY_BELIEF] == "script.memory.belief"


def test_scene_objects_follow_the_episode(meshcat, scenario):
    diagram, viz, _ = build_scene(meshcat, scenario)
    sim = Simulator(diagram)
    sim.Initialize()
    n = scenario.regions.n
    for k in range(2 * n + 1):
        assert meshcat.HasPath(f"{mv.BELIEF}/bar_{k}")
    assert meshcat.HasPath(f"{mv.GHOSTS}/s0/a{len(mv.GHOST_ALPHAS) - 1}")
    assert meshcat.HasPath(f"{mv.OVERLAY}/text0")
    assert not meshcat.HasPath(f"{mv.OVERLAY}/text1")
    assert meshcat.HasPath(f"{mv.TACTILE}/axes/frame")
    sim.AdvanceTo(0.5)  # mid stroke 1: the live trace grows
    assert meshcat.HasPath(f"{mv.TACTILE}/live/x")
    assert not meshcat.HasPath(f"{mv.TACTILE}/stroke1")
    sim.AdvanceTo(2.5)  # strokes 1 and 2 complete, each with a new overlay text
    assert meshcat.HasPath(f"{mv.TACTILE}/stroke1/z")
    assert meshcat.HasPath(f"{mv.TACTILE}/stroke2/z")
    assert meshcat.HasPath(f"{mv.OVERLAY}/text2")
    state = diagram.GetSubsystemContext(
        viz.belief, sim.get_context()).get_abstract_state(0).get_value()
    assert state.text[0].startswith("ITER 1  EST M  GAMMA 0.7000")
    assert state.text[1] == "PERCEPTION M"
    # ghosts: M (the estimate) near-opaque, L3 (belief 0.01) hidden
    assert state.levels[n] == len(mv.GHOST_ALPHAS) - 1
    assert state.levels[0] == -1
    bar_M = meshcat._GetPackedProperty(f"{mv.BELIEF}/bar_{n}", "scale")
    assert bar_M  # the bar's scale was sent


def test_reinitialising_clears_previous_episode(meshcat, scenario):
    diagram, _, _ = build_scene(meshcat, scenario)
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(1.9)
    assert meshcat.HasPath(f"{mv.OVERLAY}/text1")
    sim2 = Simulator(build_scene(meshcat, scenario)[0])
    sim2.Initialize()
    assert not meshcat.HasPath(f"{mv.OVERLAY}/text1")
    assert not meshcat.HasPath(f"{mv.TACTILE}/stroke1")


def test_operator_controls_read_the_browser(meshcat, scenario):
    diagram, _, ctl = build_scene(meshcat, scenario, controls=True)
    ctx = diagram.CreateDefaultContext()
    c = ctl.GetMyContextFromRoot(ctx)
    assert ctl.next_output.Eval(c)[0] == 0
    assert ctl.stop_output.Eval(c)[0] == 0
    assert ctl.gamma_output.Eval(c)[0] == pytest.approx(scenario.memory.gamma_target)
    meshcat.SetSliderValue(mv.GAMMA_SLIDER, 0.95)
    assert ctl.gamma_target() == pytest.approx(0.95)
    assert ctl.gamma_output.Eval(c)[0] == pytest.approx(0.95)
    ctl.remove()
    assert mv.GAMMA_SLIDER not in meshcat.GetSliderNames()
    with pytest.raises(ValueError, match="gamma_target"):
        mv.OperatorControls(meshcat, 1.5)
    # A scenario's γ_target outside the slider's usual 0.5..0.9999, or finer than its step, is
    # held exactly (the view's episodes start at the scenario's stop threshold).
    for g in (0.99999, 0.3, 0.99995):
        controls = mv.OperatorControls(meshcat, g)
        assert controls.gamma_target() == g
        controls.remove()
