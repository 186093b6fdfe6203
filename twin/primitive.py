"""The InsertionPrimitive: one study cycle (Fig. 6C) per `arm.cycle_command` request.

A cycle, from the poll at which a new request_seq is accepted (times relative to it, s):
  translate  [0, t1)      at the approach height by lateral_move_mm along world x
  settle     [t1, t2)     `motion.settle_time`
  descend    [t2, t3)     to `motion.insert_depth` below the housing top at `insert_speed`
  dwell      [t3, t4)     `settle_time` at the bottom
  ascend     [t4, t5)     back to the approach height at `ascend_speed`
  settle     [t5, t6)     then the cycle completes: arm.status completed_seq = request_seq.
The stroke (`stroke.active` = 1; the sensor zeroes at its rising edge) covers descend + dwell
(+ ascend with `motion.stroke_includes_ascent`). The sensor publishes it at its first sample
after the falling edge, up to a sample period later, which can be after t6 (twin.ports:
readers wait for its seq).

Actuation error: with `memory.actuation_sigma_mm` = σ > 0 (the arm's lateral positioning error
the memory's kernel models, and the matrix and bank tiers simulate) every accepted cycle,
a zero move included, lands ε ~ N(0, σ²) mm off its commanded target. ε is a pure function
of (seed, request_seq), so an episode is the same whatever else ran; the plan and
`arm.pose_commanded` go to the landed target, as the arm's own controller would report it.

Cartesian waypoints of the tool frame T (axes parallel to world) become joint references by
Drake `InverseKinematics`, solved once per cycle when it is accepted (not per step): the
translation's end, and `DESCENT_KNOTS` points along the descent (reused for the ascent). Between
knots the joint reference is linear in time (its velocity the segment's slope), which keeps the
tool within `knot_path_error` of the straight line (well under 1 µm, checked by a test). A
native joint PD (`twin.station`) tracks the references.

State (all in Drake state, one discrete vector, updated by a periodic discrete update every
`motion.poll_period`): [accepted_seq, completed_seq, x_mm (lateral target of the current/last
cycle), error_code, t_accept, then the plan: PLAN_KNOTS knots of (time, q (6), pose (6))], and
the reference velocity v (6) held for one poll period.

The joint reference itself is not a Python output: the native `reference_interpolator` (a
discrete LinearSystem at the plant step h, q_ref[n+1] = q_ref[n] + h·v, built by
`twin.station._add_joint_control`) integrates v, and each poll picks
v so that q_ref meets the plan exactly one poll period later (`chord_velocity`). Between polls
q_ref is a straight chord of the plan: exact along a knot segment, and within
v·poll_period/4 of it at a knot (≤ 6 µm at 2.5 mm/s and 10 ms). Python then runs once per poll,
not once per plant step (a Python callback costs about as much as the plant step itself).
Discrete rather than abstract state: an unrestricted/abstract update copies the whole state at
every poll, which cost more than the plant step.
"""

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from twin import ports
from twin.ports import ErrorCode, Phase

DESCENT_KNOTS = 4  # descent segments (IK solves per cycle: DESCENT_KNOTS + 1)
PLAN_KNOTS = 2 * DESCENT_KNOTS + 5  # 0, t1, t2, descent..., t4, ascent..., t6
_ACCEPTED, _COMPLETED, _X_MM, _ERROR, _T_ACCEPT = range(5)
_HEADER = 5
_KNOT = 13


def cycle_times(scenario, lateral_move_mm: float) -> list:
    """[0, t1, ..., t6] (s) of a cycle moving `lateral_move_mm` (see the module docstring)."""
    m = scenario.motion
    stroke = m.approach_height + m.insert_depth
    t1 = 1e-3 * abs(float(lateral_move_mm)) / m.translate_speed
    t2 = t1 + m.settle_time
    t3 = t2 + stroke / m.insert_speed
    t4 = t3 + m.settle_time
    t5 = t4 + stroke / m.ascend_speed
    t6 = t5 + m.settle_time
    return [0.0, t1, t2, t3, t4, t5, t6]


def interpolate_plan(plan, s: float):
    """(q, v, pose) of a plan at time s since acceptance: linear in time between knots."""
    times, q, pose = plan["times"], plan["q"], plan["pose"]
    if s <= times[0] or len(times) == 1:
        return q[0], np.zeros(q.shape[1]), pose[0]
    if s >= times[-1]:
        return q[-1], np.zeros(q.shape[1]), pose[-1]
    k = int(np.searchsorted(times, s, side="right")) - 1
    dt = times[k + 1] - times[k]
    if dt <= 0:
        return q[k + 1], np.zeros(q.shape[1]), pose[k + 1]
    a = (s - times[k]) / dt
    v = (q[k + 1] - q[k]) / dt
    return q[k] + a * (q[k + 1] - q[k]), v, pose[k] + a * (pose[k + 1] - pose[k])


def plan_cycle(scenario, kin, q_start, x_start_mm: float, lateral_move_mm: float):
    """Knots {times, q, pose} of one cycle; raises twin.station.StationError if IK fails."""
    from twin.station import tool_height

    m = scenario.motion
    t = cycle_times(scenario, lateral_move_mm)
    x1 = 1e-3 * (x_start_mm + lateral_move_mm)
    z_app = tool_height(scenario)
    stroke = m.approach_height + m.insert_depth
    p_app = np.array([x1, 0.0, z_app])
    q_app = kin.solve(p_app, q_start, what=f"approach pose at x = {x1 * 1e3:.4f} mm")
    q_desc, p_desc = [q_app], [p_app]
    for i in range(1, DESCENT_KNOTS + 1):
        p = np.array([x1, 0.0, z_app - stroke * i / DESCENT_KNOTS])
        q_desc.append(kin.solve(p, q_desc[-1], what=f"stroke waypoint at z = {p[2] * 1e3:.3f} mm"))
        p_desc.append(p)
    p0 = np.array([1e-3 * x_start_mm, 0.0, z_app])
    times = [t[0], t[1], t[2]]
    qs = [np.asarray(q_start), q_app, q_app]
    poses = [p0, p_app, p_app]
    frac = np.arange(1, DESCENT_KNOTS + 1) / DESCENT_KNOTS
    for i, f in enumerate(frac):
        times.append(t[2] + f * (t[3] - t[2]))
        qs.append(q_desc[i + 1])
        poses.append(p_desc[i + 1])
    times.append(t[4])
    qs.append(q_desc[-1])
    poses.append(p_desc[-1])
    for i, f in enumerate(frac):
        times.append(t[4] + f * (t[5] - t[4]))
        qs.append(q_desc[DESCENT_KNOTS - 1 - i])
        poses.append(p_desc[DESCENT_KNOTS - 1 - i])
    times.append(t[6])
    qs.append(q_app)
    poses.append(p_app)
    pose6 = np.hstack([np.array(poses), np.zeros((len(poses), 3))])
    return {"times": np.array(times), "q": np.array(qs), "pose": pose6}


def held_plan(q, pose):
    """A plan that holds q (all knots equal, all times 0) with the tool pose `pose` (6)."""
    return {"times": np.zeros(PLAN_KNOTS), "q": np.tile(np.asarray(q, dtype=float),
                                                        (PLAN_KNOTS, 1)),
            "pose": np.tile(np.asarray(pose, dtype=float), (PLAN_KNOTS, 1))}


def hold_plan(q, x_mm: float, z: float):
    """A plan that holds q with the tool at lateral x_mm, height z, axes parallel to world."""
    return held_plan(q, [1e-3 * x_mm, 0.0, z, 0.0, 0.0, 0.0])


def pack_plan(plan) -> np.ndarray:
    return np.column_stack([plan["times"], plan["q"], plan["pose"]]).ravel()


def unpack_plan(flat) -> dict:
    a = np.asarray(flat).reshape(PLAN_KNOTS, _KNOT)
    return {"times": a[:, 0], "q": a[:, 1:7], "pose": a[:, 7:13]}


def knot_path_error(scenario, kin, plan, samples: int = 200) -> float:
    """Largest distance (m) of the tool from its commanded straight path along a plan."""
    times = plan["times"]
    worst = 0.0
    for s in np.linspace(times[0], times[-1], samples):
        q, _, pose = interpolate_plan(plan, s)
        worst = max(worst, float(np.linalg.norm(kin.fk(q).translation() - pose[:3])))
    return worst


def chord_velocity(plan, s: float, q_ref, v_old, period: float, step: float):
    """Reference velocity for the coming poll period (rad/s, (6,)).

    At a poll (time s since acceptance) the interpolator still applies `v_old` for one plant
    step (simultaneous discrete updates read the pre-update state), then the new v for the
    rest: q_ref(s + period + step) = q_ref + step·v_old + period·v, which is set equal to the
    plan there, so the reference meets the plan at every poll instant (+ one step).
    """
    q_target, _, _ = interpolate_plan(plan, s + period + step)
    return (q_target - np.asarray(q_ref) - step * np.asarray(v_old)) / period


def actuation_error_mm(seed: int, request_seq: float, sigma_mm: float) -> float:
    """The arm's lateral error (mm) for the cycle `request_seq` of a station seeded `seed`."""
    rng = np.random.default_rng([int(seed), 0xAC7, int(round(request_seq))])
    return float(rng.normal(0.0, sigma_mm))


class InsertionPrimitive(LeafSystem):
    """Executes one insertion cycle per new `arm.cycle_command` [request_seq, lateral_move_mm].

    Input `arm.reference_state` (12: the interpolator's [q_ref, v]). Outputs:
    `arm.reference_velocity` (6, rad/s: the interpolator's input), `arm.status`
    [completed_seq, phase, busy, error_code], `stroke.active` (1),
    `stroke.state` [active, request_seq] (the sensor's input), `arm.pose_commanded` (6).
    A request beyond `arm.max_lateral_mm` or an IK failure is rejected: completed at once with
    error_code COMMAND_REJECTED and no motion. A tool that falls more than
    `arm.tracking_tolerance` behind its plan (input `arm.pose_measured`, read at each poll)
    ends the cycle there with error_code MOTION_TIMEOUT, holding its reference; the fault is
    latched (every later request completes at once with it, no motion).
    """

    def __init__(self, scenario, kin, q0, x0_mm: float, step: float, seed: int = 0):
        super().__init__()
        from twin.station import tool_height

        self._scenario = scenario
        self._sigma_mm = float(scenario.memory.actuation_sigma_mm)
        self._seed = int(seed)
        self._kin = kin
        x0 = np.concatenate([[0.0, 0.0, float(x0_mm), 0.0, 0.0],
                             pack_plan(hold_plan(q0, x0_mm, tool_height(scenario)))])
        self._state = self.DeclareDiscreteState(x0)
        # The reference velocity (rad/s) the interpolator integrates until the next poll.
        self._ref = self.DeclareDiscreteState(np.zeros(len(q0)))
        self._period = scenario.motion.poll_period
        self._step = float(step)  # the interpolator's (= the plant's) step (s)
        self.command_input = self.DeclareVectorInputPort(ports.ARM_CYCLE_COMMAND, 2)
        self.reference_input = self.DeclareVectorInputPort("arm.reference_state", 12)
        # The tool's measured pose (the monitor's, from the plant's body poses: no feedthrough),
        # read at each poll of a cycle against the plan (arm.tracking_tolerance).
        self.pose_measured_input = self.DeclareVectorInputPort("arm.pose_measured", 6)
        self._tolerance = float(scenario.arm.tracking_tolerance)
        # Depends on the state only (no feedthrough): the interpolator's output feeds back in.
        self.reference_velocity_output = self.DeclareVectorOutputPort(
            "arm.reference_velocity", len(q0), self._CalcReferenceVelocity,
            prerequisites_of_calc={self.discrete_state_ticket(self._ref)})
        # The plan and the time since it was accepted: no feedthrough from the command (which
        # the poll reads), so a controller that reads these and commands back builds no
        # algebraic loop, as against the hardware station's drivers.
        plan_and_time = {self.discrete_state_ticket(self._state), self.time_ticket()}
        self.status_output = self.DeclareVectorOutputPort(
            ports.ARM_STATUS, 4, self._CalcStatus, prerequisites_of_calc=plan_and_time)
        self.stroke_active_output = self.DeclareVectorOutputPort(
            ports.STROKE_ACTIVE, 1, self._CalcStrokeActive, prerequisites_of_calc=plan_and_time)
        self.stroke_state_output = self.DeclareVectorOutputPort(
            "stroke.state", 2, self._CalcStrokeState, prerequisites_of_calc=plan_and_time)
        self.pose_commanded_output = self.DeclareVectorOutputPort(
            ports.ARM_POSE_COMMANDED, 6, self._CalcPose, prerequisites_of_calc=plan_and_time)
        self.DeclarePeriodicDiscreteUpdateEvent(
            scenario.motion.poll_period, 0.0, self._DoPoll)

    # -- helpers ---------------------------------------------------------------------------
    def _since(self, context):
        x = context.get_discrete_state(self._state).get_value()
        return context.get_time() - x[_T_ACCEPT], x

    @staticmethod
    def _plan_of(x):
        return unpack_plan(x[_HEADER:])

    def _phase(self, context):
        s, x = self._since(context)
        if x[_ACCEPTED] <= x[_COMPLETED]:
            return Phase.IDLE, s, x
        t = self._plan_of(x)["times"]
        # Knot layout of plan_cycle: 0, t1, t2, descent..., t4, ascent..., t6.
        t2, t4 = t[2], t[3 + DESCENT_KNOTS]
        if s < t2:
            return Phase.TRANSLATE, s, x
        if s < t4:
            return Phase.DESCEND, s, x
        return Phase.ASCEND, s, x

    def _active(self, context) -> float:
        phase, s, x = self._phase(context)
        if phase == Phase.DESCEND:
            return 1.0
        if phase == Phase.ASCEND and self._scenario.motion.stroke_includes_ascent:
            return 1.0 if s < self._plan_of(x)["times"][-2] else 0.0
        return 0.0

    # -- outputs ---------------------------------------------------------------------------
    def _CalcReferenceVelocity(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._ref).get_value())

    def _CalcPose(self, context, output):
        s, x = self._since(context)
        _, _, pose = interpolate_plan(self._plan_of(x), s)
        output.SetFromVector(pose)

    def _CalcStatus(self, context, output):
        phase, _, x = self._phase(context)
        busy = 1.0 if x[_ACCEPTED] > x[_COMPLETED] else 0.0
        output.SetFromVector([x[_COMPLETED], float(phase), busy, x[_ERROR]])

    def _CalcStrokeActive(self, context, output):
        output.SetFromVector([self._active(context)])

    def _CalcStrokeState(self, context, output):
        x = context.get_discrete_state(self._state).get_value()
        output.SetFromVector([self._active(context), x[_ACCEPTED]])

    # -- the poll --------------------------------------------------------------------------
    def _DoPoll(self, context, discrete_state):
        # `discrete_state` arrives holding the current values (Drake copies them in). This runs
        # every poll period, so the idle path returns early (a busy poll unpacks the plan for the
        # tracking check and again for the chord: ~10 µs).
        x = discrete_state.get_mutable_value(self._state)
        v = discrete_state.get_mutable_value(self._ref)
        was_busy = x[_ACCEPTED] > x[_COMPLETED]
        if was_busy and self._Untracked(context, x, v):
            return
        changed = self._Accept(context, x)
        if not (was_busy or changed or v.any()):
            return  # idle and at rest: the interpolator holds q_ref
        q_ref = self.reference_input.Eval(context)[:len(v)]
        s = context.get_time() - x[_T_ACCEPT]
        v_new = chord_velocity(self._plan_of(x), s, q_ref, v, self._period, self._step)
        if not (was_busy or changed) and np.abs(v_new).max() < 1e-12:
            v_new[:] = 0.0  # the hold is reached: stop the (rounding-level) corrections
        v[:] = v_new

    def _Untracked(self, context, x, v) -> bool:
        """Ends the cycle with MOTION_TIMEOUT when the tool is more than arm.tracking_tolerance
        from the plan's pose now; the reference then holds where it is (v = 0) and
        `arm.pose_commanded` stays at the pose the arm failed to follow."""
        s = context.get_time() - x[_T_ACCEPT]
        _, _, pose = interpolate_plan(self._plan_of(x), s)
        measured = np.asarray(self.pose_measured_input.Eval(context))
        miss = float(np.linalg.norm(measured[:3] - pose[:3]))
        if not miss > self._tolerance:  # (NaN is the monitor's to report: it fails the run)
            return False
        q_ref = self.reference_input.Eval(context)[:len(v)]
        x[_COMPLETED] = x[_ACCEPTED]
        x[_ERROR] = ErrorCode.MOTION_TIMEOUT
        x[_T_ACCEPT] = context.get_time()
        x[_HEADER:] = pack_plan(held_plan(q_ref, pose))
        v[:] = 0.0
        return True

    def _Accept(self, context, x):
        """Completes a finished cycle or accepts/rejects a new request (IK here, once per
        cycle); True when a request was accepted or rejected."""
        from twin.station import StationError, tool_height

        now = context.get_time()
        if x[_ACCEPTED] > x[_COMPLETED]:
            t_last = x[_HEADER + (PLAN_KNOTS - 1) * _KNOT]
            if now - x[_T_ACCEPT] >= t_last - 1e-9:
                x[_COMPLETED] = x[_ACCEPTED]
            return False
        seq, move = self.command_input.Eval(context)
        if not (math.isfinite(seq) and seq > x[_ACCEPTED]):
            return False
        if x[_ERROR] == ErrorCode.MOTION_TIMEOUT:
            # Latched, as a real arm's controller latches a motion fault: the held reference is
            # mid-path, and a new plan from the approach height would jump it (and fault again).
            x[_ACCEPTED] = x[_COMPLETED] = seq
            x[_T_ACCEPT] = now
            return True
        old = self._plan_of(x)
        if self._sigma_mm > 0 and math.isfinite(move):
            move = move + actuation_error_mm(self._seed, seq, self._sigma_mm)
        target = x[_X_MM] + move
        error = ErrorCode.OK
        if not math.isfinite(move) or abs(target) > self._scenario.arm.max_lateral_mm:
            error = ErrorCode.COMMAND_REJECTED
        else:
            try:
                plan = plan_cycle(self._scenario, self._kin, old["q"][-1], x[_X_MM], move)
            except StationError:
                error = ErrorCode.COMMAND_REJECTED
        x[_T_ACCEPT] = now
        if error != ErrorCode.OK:
            x[_ACCEPTED] = x[_COMPLETED] = seq
            x[_ERROR] = error
            x[_HEADER:] = pack_plan(hold_plan(old["q"][-1], x[_X_MM], tool_height(self._scenario)))
            return True
        x[_ACCEPTED] = seq
        x[_ERROR] = ErrorCode.OK
        x[_X_MM] = target
        x[_HEADER:] = pack_plan(plan)
        return True
