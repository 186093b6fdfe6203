"""The arm's joint servo: the native reference interpolator meets the plan at every poll, the
explicit PD tracks it, and gains or poll periods it cannot honour are rejected by name."""

import numpy as np
import pytest

from twin import ports
from twin.scenario import LoadScenario, ScenarioError


def _load(data=""):
    return LoadScenario(data=data or "random_seed: 0")


def test_chord_velocity_lands_on_the_plan_one_period_ahead():
    from twin.primitive import chord_velocity, interpolate_plan

    plan = {"times": np.array([0.0, 0.1, 0.3]),
            "q": np.array([[0.0] * 6, [0.1] * 6, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]]),
            "pose": np.zeros((3, 6))}
    h, period = 1e-3, 1e-2
    q_ref = np.array([0.05, 0.0, 0.01, 0.02, -0.01, 0.0])
    v_old = np.array([1.0, -1.0, 0.5, 0.0, 0.2, 0.3])
    for s in (0.0, 0.095, 0.2, 0.31):  # in a segment, across a knot, past the end
        v = chord_velocity(plan, s, q_ref, v_old, period, h)
        q_next, _, _ = interpolate_plan(plan, s + period + h)
        np.testing.assert_allclose(q_ref + h * v_old + period * v, q_next, atol=1e-15)


@pytest.mark.slow
def test_reference_meets_the_plan_at_each_poll_and_the_arm_follows():
    """During a full cycle the interpolator's q_ref equals the plan one step after every poll,
    and the measured tool position stays within 20 µm of the commanded one."""
    from pydrake.systems.analysis import Simulator

    from twin.primitive import interpolate_plan, unpack_plan
    from twin.station import MakeStation, cycle_duration

    s = _load()
    station = MakeStation(s, offset_mm=0.0, with_sensor=False)
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.3])
    interp = station.GetSubsystemByName("reference_interpolator")
    prim = station.GetSubsystemByName("primitive")
    sim = Simulator(station, ctx)
    sim.Initialize()
    h, period = s.plant_config.time_step, s.motion.poll_period
    worst_ref, worst_tool = 0.0, 0.0
    t_end = cycle_duration(s, 0.3)
    for k in range(1, int(t_end / period)):
        sim.AdvanceTo(k * period + h)
        x = prim.GetMyContextFromRoot(ctx).get_discrete_state(0).get_value()
        plan = unpack_plan(x[5:])
        q_plan, _, _ = interpolate_plan(plan, ctx.get_time() - x[4])
        q_ref = interp.GetMyContextFromRoot(ctx).get_discrete_state_vector().value()
        worst_ref = max(worst_ref, float(np.abs(q_ref - q_plan).max()))
        meas = station.GetOutputPort(ports.ARM_POSE_MEASURED).Eval(ctx)[:3]
        cmd = station.GetOutputPort(ports.ARM_POSE_COMMANDED).Eval(ctx)[:3]
        worst_tool = max(worst_tool, float(np.abs(meas - cmd).max()))
    assert worst_ref < 1e-9
    assert worst_tool < 20e-6
    sim.AdvanceTo(t_end + 2 * period)
    assert station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)[0] == 1.0  # the cycle completed


def test_gains_too_stiff_for_the_explicit_servo_are_rejected_by_name():
    from twin.station import MakeStation

    with pytest.raises(ScenarioError, match=r"arm\.kd\[0\] = 400000\.0: too stiff"):
        MakeStation(_load("arm: {kd: [4.0e5, 400.0, 200.0, 40.0, 40.0, 20.0]}"),
                    with_sensor=False)
    with pytest.raises(ScenarioError, match=r"arm\.kp\[5\]"):
        MakeStation(_load("arm: {kp: [2.0e4, 2.0e4, 1.0e4, 2.0e3, 2.0e3, 1.0e8]}"),
                    with_sensor=False)


def test_poll_period_must_be_whole_plant_steps():
    with pytest.raises(ScenarioError, match=r"motion\.poll_period.*whole number of plant steps"):
        from twin.scenario import ValidateScenario

        ValidateScenario(_load("motion: {poll_period: 0.0025}"))


def test_tiny_lateral_moves_plan_without_ik_rejection():
    """IK from a start a few µm away used to stop 1-1.5 µm outside its 0.1 µm box (the pull
    toward the guess); the polish step makes these plans succeed, on the same IK branch."""
    from twin.primitive import plan_cycle
    from twin.station import Q_GUESS, ArmKinematics, tool_height

    s = _load()
    kin = ArmKinematics(s)
    for x0, move in ((0.693449429103643, -0.0020777307449397764),
                     (-1.6283943134538115, -0.0025915765307662486)):
        q0 = kin.solve(np.array([1e-3 * x0, 0.0, tool_height(s)]), Q_GUESS)
        plan = plan_cycle(s, kin, q0, x0, move)
        assert np.abs(plan["q"][1] - q0).max() < 1e-4  # a 2 µm move: a tiny joint change
        p = kin.fk(plan["q"][1]).translation()
        assert abs(p[0] - 1e-3 * (x0 + move)) < 1e-6


def test_a_built_station_keeps_its_scenario_when_the_caller_edits_the_object():
    """A notebook's "edit, build again, compare": the primitive, the monitor and the sensor
    read their scenario at run time, so an edit after building changed the station already
    built, unvalidated (here a lateral limit that refuses the move it was built to make)."""
    from pydrake.systems.analysis import Simulator

    from twin.station import MakeStation

    s = _load()
    station = MakeStation(s, offset_mm=0.0, with_sensor=False)
    s.arm.max_lateral_mm = 0.1  # after the build: for the next station only
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.3])
    sim = Simulator(station, ctx)
    sim.Initialize()
    sim.AdvanceTo(5 * s.motion.poll_period)
    status = station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)
    assert status[3] == ports.ErrorCode.OK and status[2] == 1.0, status  # accepted, running
    edited = MakeStation(s, offset_mm=0.0, with_sensor=False)  # the edit holds for a new one
    ctx = edited.CreateDefaultContext()
    edited.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.3])
    sim = Simulator(edited, ctx)
    sim.Initialize()
    sim.AdvanceTo(5 * s.motion.poll_period)
    assert edited.GetOutputPort(ports.ARM_STATUS).Eval(ctx)[3] == ports.ErrorCode.COMMAND_REJECTED


def test_the_hardware_switch_takes_a_bool_only():
    """A truthy "no" built the rig's station (and tried to reach its arm)."""
    from twin.station import MakeStation

    with pytest.raises(TypeError, match=r"hardware must be True or False, got 'no'"):
        MakeStation(_load(), hardware="no")
