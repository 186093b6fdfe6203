"""Station physics: insertion outcomes, forces, lateral accuracy, the cycle protocol, divergence."""

import numpy as np
import pytest

from twin import ports
from twin.ports import ErrorCode, Phase
from twin.scenario import LoadScenario, ScenarioError

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scenario():
    return LoadScenario()


@pytest.fixture(scope="module")
def aligned(scenario):
    from twin.station import run_cycle

    return run_cycle(scenario, 0.0, seed=3)


@pytest.fixture(scope="module")
def misaligned(scenario):
    from twin.station import run_cycle

    return {side: run_cycle(scenario, side * 1.0) for side in (-1.0, 1.0)}


def test_defaults_scenario_simulates_a_tenth_of_a_second(repo_root):
    from pydrake.systems.analysis import Simulator

    from twin.station import MakeStation

    s = LoadScenario(filename=repo_root / "studies/scenarios/test_scenarios.yaml",
                     scenario_name="Defaults")
    station = MakeStation(s)
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])
    Simulator(station, ctx).AdvanceTo(0.1)
    assert ctx.get_time() == pytest.approx(0.1)
    meas = station.GetOutputPort(ports.ARM_POSE_MEASURED).Eval(ctx)
    cmd = station.GetOutputPort(ports.ARM_POSE_COMMANDED).Eval(ctx)
    # Held by the PD actuators against the hanging pad: within 5 µm (0.005 mm).
    assert np.all(np.isfinite(meas)) and np.allclose(meas[:3], cmd[:3], atol=5e-6)
    assert station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)[1] == Phase.IDLE


def test_aligned_insertion_inserts(scenario, aligned):
    assert aligned["inserted"] is True
    assert aligned["truth"]["status"] == 0
    assert aligned["truth"]["tip_depth_mm"] > 1e3 * scenario.motion.inserted_depth
    assert abs(aligned["truth"]["offset_mm"]) < 0.01
    # The sensor's series of the stroke: the recorded rig's stroke gives 66-70 samples at 45 Hz
    # like the published ones (perception uses T = 66).
    series = aligned["series"]
    assert series is not None and series.seq == 1
    assert 66 <= series.counts.shape[0] <= 70 and series.counts.shape[1] == 3


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_one_mm_misaligned_is_blocked_and_the_lateral_force_has_the_side_sign(
        scenario, misaligned, side):
    r = misaligned[side]
    assert r["inserted"] is False
    assert r["truth"]["status"] == int(side) * 2
    assert r["truth"]["tip_depth_mm"] < 1e3 * scenario.socket.chamfer_depth
    # Blocked: the pad is pushed back up (axial deformation > 0) with a force of newtons.
    assert r["deformation"][:, 0].max() > 5e-4
    assert r["truth"]["max_force_n"] > 1.0
    # The elastomer's lateral force on the pad points to the side of the offset.
    assert np.sign(r["truth"]["lateral_force_n"]) == side
    assert abs(r["truth"]["lateral_force_n"]) > 0.05


def test_a_stroke_far_beyond_the_edge_stands_on_the_raised_lip(scenario, misaligned):
    """Beyond socket.lip_distance the tip lands on the lip: it stops higher and pushes harder."""
    from twin.station import geometric_capture_range_mm, run_cycle

    k = scenario.socket
    e = 0.5 * geometric_capture_range_mm(scenario) + 1e3 * k.lip_distance + 0.2
    r = run_cycle(scenario, e)
    assert r["inserted"] is False
    # The shallowest corner stays about lip_height above the housing top (tip_depth < 0).
    assert r["truth"]["tip_depth_mm"] == pytest.approx(-1e3 * k.lip_height, abs=0.05)
    flat = misaligned[1.0]  # blocked on the flat housing top, 1 mm right
    assert r["truth"]["max_force_n"] > flat["truth"]["max_force_n"] + 0.5
    assert r["deformation"][:, 0].max() > flat["deformation"][:, 0].max() + 0.2e-3


def test_blocked_and_inserted_strokes_differ_in_the_tactile_series(aligned, misaligned):
    a = np.abs(aligned["series"].counts).max(axis=0)
    b = np.abs(misaligned[1.0]["series"].counts).max(axis=0)
    assert b.max() > 3 * a.max()


def test_lateral_move_lands_at_the_commanded_offset(scenario):
    """Regions are 0.5 mm wide and studied at 0.05 mm: the tip must land within 0.005 mm."""
    from twin.station import run_cycle

    r = run_cycle(scenario, -0.3, lateral_move_mm=0.65)
    assert r["truth"]["offset_mm"] == pytest.approx(0.35, abs=5e-3)
    assert r["inserted"] is True


def test_cycle_protocol_and_rejection(scenario):
    from pydrake.systems.analysis import Simulator

    from twin.primitive import cycle_times
    from twin.station import MakeStation

    station = MakeStation(scenario, offset_mm=0.0, with_sensor=False)
    ctx = station.CreateDefaultContext()
    cmd = station.GetInputPort(ports.ARM_CYCLE_COMMAND)
    status = station.GetOutputPort(ports.ARM_STATUS)
    active = station.GetOutputPort(ports.STROKE_ACTIVE)
    cmd.FixValue(ctx, [1.0, 0.0])
    sim = Simulator(station, ctx)
    t = cycle_times(scenario, 0.0)
    sim.AdvanceTo(0.5 * (t[2] + t[3]))
    s = status.Eval(ctx)
    assert list(s) == [0.0, Phase.DESCEND, 1.0, ErrorCode.OK]
    assert active.Eval(ctx)[0] == 1.0
    sim.AdvanceTo(0.5 * (t[4] + t[5]))
    assert status.Eval(ctx)[1] == Phase.ASCEND and active.Eval(ctx)[0] == 0.0
    sim.AdvanceTo(t[6] + 0.02)
    assert list(status.Eval(ctx)) == [1.0, Phase.IDLE, 0.0, ErrorCode.OK]
    assert station.GetOutputPort(ports.TRUTH_INSERTED).Eval(ctx)[0] == 1.0
    # A move beyond the lateral workspace is rejected without motion.
    cmd.FixValue(ctx, [2.0, 50.0])
    sim.AdvanceTo(ctx.get_time() + 0.05)
    assert list(status.Eval(ctx)) == [2.0, Phase.IDLE, 0.0, ErrorCode.COMMAND_REJECTED]
    assert station.GetOutputPort(ports.TRUTH_OFFSET_MM).Eval(ctx)[0] == pytest.approx(0.0,
                                                                                      abs=0.01)


def _max_tracking_miss(scenario, offset_mm: float) -> float:
    """Largest |measured - commanded| tool position (m) over one zero-move cycle, at 100 Hz."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

    from twin.primitive import cycle_times
    from twin.station import MakeStation

    builder = DiagramBuilder()
    station = builder.AddSystem(MakeStation(scenario, offset_mm=offset_mm, with_sensor=False))
    command = builder.AddSystem(ConstantVectorSource([1.0, 0.0]))
    builder.Connect(command.get_output_port(), station.GetInputPort(ports.ARM_CYCLE_COMMAND))
    logs = [LogVectorOutput(station.GetOutputPort(name), builder, 0.01)
            for name in (ports.ARM_POSE_COMMANDED, ports.ARM_POSE_MEASURED)]
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.AdvanceTo(cycle_times(scenario, 0.0)[-1])
    commanded, measured = (log.FindLog(sim.get_context()).data()[:3] for log in logs)
    assert list(station.GetOutputPort(ports.ARM_STATUS).Eval(
        station.GetMyContextFromRoot(sim.get_context())))[3] == ErrorCode.OK
    return float(np.linalg.norm(measured - commanded, axis=0).max())


def test_the_bench_waits_for_a_stroke_published_after_its_cycle_completes(monkeypatch):
    """At 10 Hz with the ascent in the stroke and settle_time 0.005 s the cycle's span ends
    before the sensor's next sample publishes its stroke: the bench's cycle waits for it
    (untimed, twin.station.await_stroke) instead of refusing the cycle as unpublished; at
    0.5 Hz no sample falls within the stroke, and the bench says so."""
    import twin.station
    from studies.bench.station import _one

    waited = []
    real = twin.station.await_stroke

    def spy(*args, **kwargs):
        waited.append(real(*args, **kwargs))
        return waited[-1]

    monkeypatch.setattr(twin.station, "await_stroke", spy)
    s = LoadScenario(data="motion: {stroke_includes_ascent: true, settle_time: 0.005}\n"
                          "sensor: {sample_rate: 10.0}")
    rtf, cpu_rtf, build, inserted = _one(s, 0.0)
    assert rtf > 0 and inserted == 1
    assert [w.seq for w in waited] == [1] and len(waited[0].counts) > 0
    slow = LoadScenario(data="motion: {stroke_includes_ascent: true, settle_time: 0.005}\n"
                             "sensor: {sample_rate: 0.5}")
    with pytest.raises(twin.station.StationError, match="holds no stroke yet"):
        _one(slow, 0.0)


def test_an_arm_that_cannot_follow_its_path_faults_motion_timeout(scenario):
    """Gains 1000x weaker than the defaults left the tool millimetres off its path while
    arm.status reported the cycle completed, OK (the FFC never reached the housing)."""
    from pydrake.systems.analysis import Simulator

    from twin.station import MakeStation, StationError, run_cycle

    weak = LoadScenario(data="arm: {kp: [20.0, 20.0, 10.0, 2.0, 2.0, 1.0], "
                             "kd: [4.0, 4.0, 2.0, 0.4, 0.4, 0.2]}")
    with pytest.raises(StationError, match=r"error code 2 \(MOTION_TIMEOUT: .*left its path by "
                                           r"more than arm\.tracking_tolerance.*= 0\.0001 m"):
        run_cycle(weak, 0.0)
    station = MakeStation(weak, offset_mm=0.0, with_sensor=False)
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.0])
    sim = Simulator(station, ctx)
    sim.AdvanceTo(1.0)
    completed, phase, busy, error = station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)
    assert (completed, phase, busy, error) == (1.0, Phase.IDLE, 0.0, ErrorCode.MOTION_TIMEOUT)
    # It stopped where it was: the reference holds, the tool settles onto it.
    q = station.GetSubsystemByName("plant").GetPositions(
        station.GetSubsystemByName("plant").GetMyContextFromRoot(ctx))
    sim.AdvanceTo(1.5)
    q2 = station.GetSubsystemByName("plant").GetPositions(
        station.GetSubsystemByName("plant").GetMyContextFromRoot(ctx))
    assert np.all(np.isfinite(q2)) and np.abs(q2 - q).max() < 0.05
    # Latched: a further request completes at once with the fault, and nothing moves.
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [2.0, 0.0])
    sim.AdvanceTo(1.6)
    assert list(station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)) == [
        2.0, Phase.IDLE, 0.0, ErrorCode.MOTION_TIMEOUT]
    # The defaults follow the path within the bound with a margin, the worst stroke included
    # (a blocked L3 one at the range's end: 0.046 mm of 0.1).
    assert _max_tracking_miss(scenario, -1.92) < 0.6 * scenario.arm.tracking_tolerance
    with pytest.raises(ScenarioError, match=r"`arm\.tracking_tolerance` = 0\.0: must be a finite"):
        LoadScenario(data="arm: {tracking_tolerance: 0.0}")


def test_penetration_beyond_the_bound_stops_with_a_clear_error():
    from twin.station import StationError, run_cycle

    # (a bound this tight needs a monitor tick per 0.4 µm of travel at 2.5 mm/s: the guard
    # catches a tip within twice its bound)
    s = LoadScenario(data="motion: {max_penetration: 1.0e-6, monitor_period: 4.0e-4}")
    with pytest.raises(StationError, match="inside the housing"):
        run_cycle(s, 1.0)
    with pytest.raises(ScenarioError, match=r"`motion\.monitor_period` = 0\.01: must be at "
                                            r"most 0\.0004 s: the divergence guard"):
        LoadScenario(data="motion: {max_penetration: 1.0e-6}")


def test_strip_model_inserts_and_blocks():
    from twin.station import run_cycle

    s = LoadScenario(data="ffc: {model: strip}")
    assert run_cycle(s, 0.0)["inserted"] is True
    assert run_cycle(s, -1.0)["inserted"] is False


def test_truth_status_matches_the_region_labels(scenario):
    from twin.regions import status_of_offset
    from twin.station import MakeStation

    r = scenario.regions
    p_l, p_r = r.edges_mm
    for e, expected in ((p_r - 0.01, 0), (p_l + 0.01, 0), (p_r + 0.01, 1), (p_l - 0.01, -1), (p_r + r.width_mm + 0.01, 2),
                        (p_l - 3 * r.width_mm - 0.2, -3)):
        station = MakeStation(scenario, offset_mm=e, with_sensor=False)
        ctx = station.CreateDefaultContext()
        station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])
        e_true = station.GetOutputPort(ports.TRUTH_OFFSET_MM).Eval(ctx)[0]
        got = station.GetOutputPort(ports.TRUTH_STATUS).Eval(ctx)[0]
        assert got == status_of_offset(e_true, r.edges_mm, r.width_mm, r.n)
        assert got == expected


def test_consecutive_cycles_blocked_then_corrected(scenario):
    """Algorithm 1's use: a blocked stroke at +1 mm, then a -1 mm move inserts."""
    from pydrake.systems.analysis import Simulator

    from twin.station import MakeStation, cycle_duration

    station = MakeStation(scenario, offset_mm=1.0, seed=2)
    ctx = station.CreateDefaultContext()
    cmd = station.GetInputPort(ports.ARM_CYCLE_COMMAND)
    sim = Simulator(station, ctx)
    outcomes, offsets, seqs = [], [], []
    for seq, move in ((1, 0.0), (2, -1.0)):
        cmd.FixValue(ctx, [float(seq), move])
        sim.AdvanceTo(ctx.get_time() + cycle_duration(scenario, move) + 0.03)
        status = station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)
        assert int(status[0]) == seq and status[2] == 0.0
        outcomes.append(station.GetOutputPort(ports.TRUTH_INSERTED).Eval(ctx)[0])
        offsets.append(station.GetOutputPort(ports.TRUTH_OFFSET_MM).Eval(ctx)[0])
        seqs.append(station.GetOutputPort(ports.TACTILE_STROKE).Eval(ctx).seq)
    assert outcomes == [0.0, 1.0]
    assert seqs == [1, 2]
    assert offsets[1] == pytest.approx(0.0, abs=0.01)


def test_nan_state_fails_the_monitor_with_a_clear_message(scenario):
    from pydrake.math import RigidTransform
    from pydrake.multibody.math import SpatialVelocity

    from twin.station import MakeStation

    station = MakeStation(scenario, with_sensor=False)
    monitor = station.GetSubsystemByName("monitor")
    n = station.GetSubsystemByName("plant").num_bodies()
    ctx = monitor.CreateDefaultContext()
    monitor.velocities_input.FixValue(ctx, [SpatialVelocity.Zero()] * n)
    monitor.active_input.FixValue(ctx, [0.0])
    monitor.poses_input.FixValue(ctx, [RigidTransform()] * n)
    monitor.EvalUniquePeriodicDiscreteUpdate(ctx)  # a finite state passes
    monitor.poses_input.FixValue(ctx, [RigidTransform([float("nan"), 0.0, 0.0])] * n)
    with pytest.raises(RuntimeError, match="diverged.*NaN"):
        monitor.EvalUniquePeriodicDiscreteUpdate(ctx)


def test_sensor_noise_follows_the_scenario_seed_unless_given():
    import dataclasses as dc

    import numpy as np

    from twin.scenario import LoadScenario
    from twin.sensor import _noise_block
    from twin.station import run_cycle

    s = LoadScenario()
    s7 = dc.replace(s, random_seed=7)
    a = run_cycle(s7, 0.9)["series"].counts  # seed None: scenario.random_seed = 7
    _noise_block.cache_clear()  # drawn again from the seed, not the memoised blocks
    assert np.array_equal(a, run_cycle(s, 0.9, seed=7)["series"].counts)
    assert not np.array_equal(a, run_cycle(s7, 0.9, seed=0)["series"].counts)


def test_actuation_noise_moves_the_physics_arm_off_target():
    """memory.actuation_sigma_mm is the arm's lateral positioning error: the physics station
    lands each cycle ε off its commanded target, ε a pure function of (seed, request)."""
    from twin.primitive import actuation_error_mm
    from twin.station import run_cycle

    noisy = LoadScenario(data="memory: {actuation_sigma_mm: 0.3}")
    eps = actuation_error_mm(5, 1, 0.3)
    assert eps != 0.0 and actuation_error_mm(5, 1, 0.3) == eps != actuation_error_mm(6, 1, 0.3)
    got = run_cycle(noisy, 0.0, 0.2, seed=5)["truth"]["offset_end_mm"]
    assert got == pytest.approx(0.2 + eps, abs=0.01)
