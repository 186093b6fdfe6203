"""`ffc-twin view` and its meshcat systems, as the view QA found them: an idle station showed
an estimate "EST L3" (argmax of the uniform bars) with its marker and ghost, the live tactile
trace began with the previous stroke's un-zeroed reading, `--station-only --step` did nothing,
`--step` asked for a click after the stroke that had stopped the episode, without_memory showed
the prior's γ before its first stroke, a no-free-port error said "meshcat" twice, a wildcard
--host printed http://0.0.0.0:PORT, and `study --replay "1:"` was taken for "1"."""

import argparse
import io
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from cli_run import refused as _refused

pytest.importorskip("pydrake")

from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem  # noqa: E402

from twin import meshcat_viz as mv  # noqa: E402
from twin import ports  # noqa: E402
from twin.scenario import LoadScenario  # noqa: E402


@pytest.fixture(scope="module")
def scenario():
    return LoadScenario()


def _visible(meshcat, path) -> bool:
    # a msgpack map {type, path, property, value}: the value is its last byte (0xc3 true,
    # 0xc2 false)
    packed = meshcat._GetPackedProperty(path, "visible")
    assert packed[-1:] in (b"\xc2", b"\xc3"), packed
    return packed[-1:] == b"\xc3"


def _belief_state(diagram, viz, context):
    return diagram.GetSubsystemContext(viz.belief, context).get_abstract_state(0).get_value()


def _view_args(*argv):
    from twin import cmd_view

    parser = argparse.ArgumentParser()
    cmd_view.add_arguments(parser)
    return parser.parse_args(list(argv))


# --- 1. no memory.estimate: no ŝ shown --------------------------------------------------------

def test_ghost_levels_without_an_estimate_give_no_estimate_ghost():
    n = 3
    uniform = np.full(2 * n + 1, 1 / (2 * n + 1))
    assert len(mv.GHOST_ALPHAS) - 1 not in mv.ghost_levels(uniform, None, n)
    assert mv.ghost_levels(uniform, -3, n)[0] == len(mv.GHOST_ALPHAS) - 1


def test_the_idle_station_shows_no_estimate(meshcat, scenario):
    """No memory: '-' for ŝ, the marker hidden, no ghost at ŝ's opacity (before: EST L3, the
    argmax of the uniform bars, with its marker and its near-opaque ghost)."""
    builder = DiagramBuilder()
    viz = mv.AddEpisodeVisualization(builder, scenario, meshcat, sources=[])
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(0.2)
    state = _belief_state(diagram, viz, sim.get_context())
    assert state.text[0] == "ITER -  EST -  GAMMA -"
    assert not _visible(meshcat, f"{mv.BELIEF}/marker")
    assert state.levels and len(mv.GHOST_ALPHAS) - 1 not in state.levels


class _Estimate(LeafSystem):
    def __init__(self, s_hat):
        super().__init__()
        self.DeclareVectorOutputPort(mv.MEMORY_ESTIMATE, 1,
                                     lambda c, o: o.SetAtIndex(0, float(s_hat)))


def test_a_connected_estimate_shows_its_marker_and_ghost(meshcat, scenario):
    builder = DiagramBuilder()
    src = builder.AddSystem(_Estimate(1))
    viz = mv.AddEpisodeVisualization(builder, scenario, meshcat, sources=[src])
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    state = _belief_state(diagram, viz, sim.get_context())
    assert "EST R1" in state.text[0]
    assert _visible(meshcat, f"{mv.BELIEF}/marker")
    assert state.levels[scenario.regions.n + 1] == len(mv.GHOST_ALPHAS) - 1


# --- 1b. a policy without γ: '-' from the start -------------------------------------------------

@pytest.mark.parametrize("variant, gamma", [("without_memory", "-"),
                                            ("with_memory", "0.1429")])
def test_gamma_before_the_first_stroke(meshcat, scenario, variant, gamma):
    """without_memory's γ is nan after a stroke; before one its output holds the prior's max,
    which was shown as GAMMA 0.1429 and then '-'. with_memory's prior γ is shown as it is."""
    from pydrake.systems.primitives import ConstantVectorSource

    from reliability.memory import policy_from_scenario
    from reliability.system import ACTION_EXECUTED, PERCEPTION_STATUS, MemorySystem

    builder = DiagramBuilder()
    memory = builder.AddSystem(MemorySystem(policy_from_scenario(variant, scenario)))
    for name, value in ((PERCEPTION_STATUS, [0.0, 0.0]), (ACTION_EXECUTED, [0.0])):
        builder.Connect(builder.AddSystem(ConstantVectorSource(value)).get_output_port(),
                        memory.GetInputPort(name))
    viz = mv.AddEpisodeVisualization(builder, scenario, meshcat, sources=[memory])
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    state = _belief_state(diagram, viz, sim.get_context())
    assert state.text[0] == f"ITER -  EST M  GAMMA {gamma}"


# --- 2. the live tactile trace: the stroke's own (zeroed) samples -----------------------------

class _TwoCycles(LeafSystem):
    """arm.cycle_command asking for cycles 1 and 2, the second once the first completed."""

    def __init__(self):
        super().__init__()
        self._status = self.DeclareVectorInputPort(ports.ARM_STATUS, 4)
        self._seq = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(0.01, 0.0, self._Update)
        self.DeclareVectorOutputPort(
            ports.ARM_CYCLE_COMMAND, BasicVector(2),
            lambda c, o: o.SetFromVector([c.get_discrete_state(self._seq)[0], 0.0]),
            {self.xd_ticket()})

    def _Update(self, context, state):
        completed = self._status.Eval(context)[0]
        state.get_mutable_vector(self._seq).SetAtIndex(0, min(completed + 1.0, 2.0))


@pytest.mark.slow
def test_the_live_trace_holds_the_strokes_series(meshcat, scenario):
    """The trace read `tactile.counts` one sensor tick late and appended it from the rising
    edge: its first sample was the previous stroke's last, un-zeroed reading (-13 counts on x
    against the stroke's first ~1), and the stroke's last sample was missing."""
    from twin.station import MakeStation

    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeStation(scenario, offset_mm=-1.3, seed=4))
    cycles = builder.AddSystem(_TwoCycles())
    builder.Connect(cycles.get_output_port(), station.GetInputPort(ports.ARM_CYCLE_COMMAND))
    builder.Connect(station.GetOutputPort(ports.ARM_STATUS), cycles.get_input_port())
    viz = mv.AddEpisodeVisualization(builder, scenario, meshcat, sources=[station])
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    root = sim.get_mutable_context()
    stroke = station.GetOutputPort(ports.TACTILE_STROKE)
    series = stroke.Eval(station.GetMyContextFromRoot(root))
    while series.seq < 2 and root.get_time() < 20.0:
        sim.AdvanceTo(root.get_time() + 0.1)
        series = stroke.Eval(station.GetMyContextFromRoot(root))
    assert series.seq == 2
    trace = diagram.GetSubsystemContext(viz.tactile, root).get_abstract_state(0).get_value()
    live = np.asarray(trace.samples)[:, 1:]
    assert len(series.counts) < scenario.sensor.max_samples  # (a cut stroke would differ)
    np.testing.assert_array_equal(live, series.counts)


# --- 3. --station-only --step --------------------------------------------------------------------

def test_view_station_only_step_is_refused(monkeypatch, capsys):
    def no_meshcat(*a, **k):
        raise AssertionError("meshcat started")

    monkeypatch.setattr(mv, "StartMeshcat", no_meshcat)
    err = _refused(capsys, ["view", "--station-only", "--step", "--duration", "1"])
    assert "--step: --station-only serves the idle station" in err


# --- 4. --step: no click asked for after the episode's last stroke ----------------------------

def test_step_waits_after_a_stroke_but_not_after_the_last():
    from twin.cmd_view import _wait_after_stroke

    assert _wait_after_stroke(True, 1, 0, last=False)
    assert not _wait_after_stroke(True, 2, 1, last=True)  # it stopped: only the ascent is left
    assert not _wait_after_stroke(True, 1, 1, last=False)  # no new stroke
    assert not _wait_after_stroke(False, 1, 0, last=False)


def _browser_message(fields: dict) -> bytes:
    out = bytes([0x80 | len(fields)])
    for k, v in fields.items():
        for x in (k, v):
            b = x.encode()
            out += bytes([0xA0 | len(b)]) + b
    return out


@pytest.mark.slow
def test_step_asks_no_click_after_the_stopping_stroke(scenario):
    """An episode that stops after 2 strokes waits once, after stroke 0 (before: also after
    stroke 1, whose click ran only the ascent)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_meshcat_browser import ConstantClassifier

    from twin import cmd_view

    meshcat = mv.StartMeshcat()
    controls = mv.OperatorControls(meshcat, scenario.memory.gamma_target)
    args = _view_args("--step", "--realtime", "0", "--offset", "0.9", "--duration", "120")
    out = io.StringIO()
    clicks = []

    def operator():
        text = out.getvalue()
        if "  episode 1:" in text or len(clicks) > 5:
            meshcat._InjectWebsocketMessage(
                _browser_message({"type": "button", "name": mv.STOP_BUTTON}))
        elif text.count("click 'Run next iteration'") > len(clicks):
            clicks.append(text)
            meshcat._InjectWebsocketMessage(
                _browser_message({"type": "button", "name": mv.NEXT_BUTTON}))

    try:
        episodes, session, _ = cmd_view.serve(scenario, args, meshcat, controls,
                                              classifier=ConstantClassifier(), out=out,
                                              on_wait=operator)
    finally:
        controls.remove()
    text = out.getvalue()
    (episode,) = episodes
    assert episode["finished"] and episode["iterations"] == 2, text
    assert "iteration 0 done; click 'Run next iteration'" in text
    assert "iteration 1 done" not in text
    assert len(clicks) == 1 and session.reason == "Stop clicked"
    assert episode["sim_time"] == round(episode["sim_time"], 9)


# --- lesser: messages and URLs ------------------------------------------------------------------

def test_no_free_port_says_meshcat_once(monkeypatch, capsys):
    def busy(params):
        raise RuntimeError("address in use")

    monkeypatch.setattr(mv, "Meshcat", busy)
    err = _refused(capsys, ["view", "--station-only", "--port", "7050", "--duration", "1"])
    assert "meshcat: no free port in 7050..7099 on 127.0.0.1: address in use" in err
    assert err.count("meshcat") == 1, err


@pytest.mark.parametrize("host, url", [("0.0.0.0", "http://127.0.0.1:7000"),
                                       ("::", "http://[::1]:7000"),
                                       ("192.168.1.5", "http://192.168.1.5:7000")])
def test_a_wildcard_host_gets_a_loopback_url(host, url):
    pattern = mv.web_url_pattern(host)
    assert pattern.replace("{host}", host).replace("{port}", "7000") == url
    assert mv.listens_on_all_interfaces(host) == (url != f"http://{host}:7000")


def test_view_on_all_interfaces_says_so(monkeypatch, capsys, meshcat):
    from twin import cmd_view

    monkeypatch.setattr(mv, "StartMeshcat", lambda host, port, stream: meshcat)
    monkeypatch.setattr(cmd_view, "serve", lambda scenario, args, meshcat, controls: (
        [], types.SimpleNamespace(reason="Ctrl-C"), None))
    assert cmd_view.run(_view_args("--host", "0.0.0.0", "--allow-remote")) == 0
    out = capsys.readouterr().out
    assert f"serving the twin at {meshcat.web_url()}" in out
    assert (f"listening on all interfaces (--host 0.0.0.0): from another machine, open port "
            f"{meshcat.port()} at this machine's address") in out


@pytest.mark.parametrize("value", ["1:", " 1", "1_0", "x:with_memory", ":with_memory"])
def test_study_replay_malformed_is_refused(tmp_path, capsys, value):
    err = _refused(capsys, ["study", "--trials", "3", "--replay", value,
                            "--out", str(tmp_path / "never")])
    assert f"--replay {value!r}: expected auto or TRIAL[:VARIANT]" in err
    assert not (tmp_path / "never").exists()


def test_a_tiny_positive_realtime_rate_is_refused(monkeypatch, capsys):
    """Drake's pacing at --realtime 1e-9 slept in C++ for hours, deaf to SIGTERM: 0 (as fast
    as possible) or at least hardware_config.MIN_REALTIME_RATE, as the scenario's rates."""
    def no_meshcat(*a, **k):
        raise AssertionError("meshcat started")

    monkeypatch.setattr(mv, "StartMeshcat", no_meshcat)
    for rate in ("1e-9", "0.0099"):
        err = _refused(capsys, ["view", "--realtime", rate, "--duration", "1"])
        assert f"--realtime {float(rate)}" in err and "at least 0.01" in err
