"""`MemorySystem`: the memory module as a Drake LeafSystem, a thin shell around a Policy.

Inputs
- `perception.status` (vector 2): [stroke_seq, z]. A stroke is processed once, when stroke_seq
  exceeds the last processed one (stroke_seq 0 = no stroke yet); z is the perceived status -n..n.
- `memory.action_executed` (vector 1): the action u (units of δ) that preceded that stroke.

Outputs (all vectors; the latest processed stroke's values)
- `memory.estimate` (1): ŝ, status -n..n (0 before any stroke);
- `memory.reliability` (1): γ (nan for the no-memory policy, 1/(2n+1) before any stroke);
- `memory.belief` (2n+1): the belief over -n..n;
- `memory.next_action` (1): the action u (units of δ) the policy asks for next (0 before any
  stroke: u_0 = 0);
- `memory.stop` (1): 1 when the policy stops after the latest stroke, else 0;
- `memory.iteration` (1): strokes processed so far;
- `memory.zero_mass` (1): strokes so far whose perception was impossible under the belief.

The state lives in one discrete group: belief, then [ŝ, γ, last_seq, iteration, next_action, stop,
zero_mass_count]. A periodic discrete update (default every 5 ms, so at most one plant step or a
few of latency against a stroke of ~1 s) checks stroke_seq and otherwise reports DidNothing, so the
per-step cost is one input read; the filter itself runs once per stroke.
"""

import math

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

PERCEPTION_STATUS = "perception.status"
ACTION_EXECUTED = "memory.action_executed"
ESTIMATE = "memory.estimate"
RELIABILITY = "memory.reliability"
BELIEF = "memory.belief"
NEXT_ACTION = "memory.next_action"
STOP = "memory.stop"
ITERATION = "memory.iteration"
ZERO_MASS = "memory.zero_mass"


class MemorySystem(LeafSystem):
    def __init__(self, policy, period_s: float = 0.005):
        super().__init__()
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"MemorySystem period_s = {period_s!r} must be > 0 s")
        self._policy = policy
        self._n = policy.n
        size = 2 * policy.n + 1
        self._size = size
        b0 = np.asarray(policy.initial_belief(), dtype=float)
        g0 = float(np.max(b0))
        # [belief..., s_hat, gamma, last_seq, iteration, next_action, stop, zero_mass_count]
        initial = np.concatenate([b0, [0.0, g0, 0.0, 0.0, 0.0, 0.0, 0.0]])
        self._i_shat, self._i_gamma, self._i_seq, self._i_iter = size, size + 1, size + 2, size + 3
        self._i_u, self._i_stop, self._i_zero = size + 4, size + 5, size + 6
        self._state = self.DeclareDiscreteState(initial)
        self.perception_port = self.DeclareVectorInputPort(PERCEPTION_STATUS, 2)
        self.action_port = self.DeclareVectorInputPort(ACTION_EXECUTED, 1)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._DoStrokeUpdate)
        # Outputs depend only on the state (no direct feedthrough): safe in a feedback loop.
        deps = {self.xd_ticket()}
        self.estimate_port = self.DeclareVectorOutputPort(
            ESTIMATE, 1, lambda c, o: self._CalcSlice(c, o, self._i_shat), deps)
        self.reliability_port = self.DeclareVectorOutputPort(
            RELIABILITY, 1, lambda c, o: self._CalcSlice(c, o, self._i_gamma), deps)
        self.belief_port = self.DeclareVectorOutputPort(
            BELIEF, BasicVector(size), self._CalcBelief, deps)
        self.next_action_port = self.DeclareVectorOutputPort(
            NEXT_ACTION, 1, lambda c, o: self._CalcSlice(c, o, self._i_u), deps)
        self.stop_port = self.DeclareVectorOutputPort(
            STOP, 1, lambda c, o: self._CalcSlice(c, o, self._i_stop), deps)
        self.iteration_port = self.DeclareVectorOutputPort(
            ITERATION, 1, lambda c, o: self._CalcSlice(c, o, self._i_iter), deps)
        self.zero_mass_port = self.DeclareVectorOutputPort(
            ZERO_MASS, 1, lambda c, o: self._CalcSlice(c, o, self._i_zero), deps)

    @property
    def policy(self):
        return self._policy

    def _CalcSlice(self, context, output, index):
        output.SetAtIndex(0, context.get_discrete_state(self._state).GetAtIndex(index))

    def _CalcBelief(self, context, output):
        x = context.get_discrete_state(self._state).get_value()
        output.SetFromVector(x[: self._size])

    def _DoStrokeUpdate(self, context, discrete_state):
        seq, z = (float(v) for v in self.perception_port.Eval(context))
        x = context.get_discrete_state(self._state).get_value()
        if not math.isfinite(seq):  # NaN compares false: every stroke would pass unseen
            raise ValueError(f"{PERCEPTION_STATUS}: stroke sequence number {seq:g} is not finite")
        if not seq > x[self._i_seq]:
            return EventStatus.DidNothing()
        if not (math.isfinite(z) and z == round(z) and abs(z) <= self._n):
            raise ValueError(f"{PERCEPTION_STATUS}: perception z = {z:g} (stroke {seq:g}) is "
                             f"outside the statuses -{self._n}..{self._n}")
        u = float(self.action_port.Eval(context)[0])
        if not (math.isfinite(u) and u == round(u) and abs(u) <= 2 * self._n):
            raise ValueError(f"{ACTION_EXECUTED}: action u = {u:g} (stroke {seq:g}) must be an "
                             f"integer within ±2n = ±{2 * self._n}")
        iteration = int(x[self._i_iter])
        belief, s_hat, gamma, zero = self._policy.step(x[: self._size], int(u), int(z))
        stop = self._policy.should_stop(s_hat, gamma, belief=belief, iteration=iteration)
        next_u = self._policy.next_action(s_hat, belief=belief)
        new = x.copy()
        new[: self._size] = belief
        new[self._i_shat] = s_hat
        new[self._i_gamma] = gamma
        new[self._i_seq] = seq
        new[self._i_iter] = iteration + 1
        new[self._i_u] = next_u
        new[self._i_stop] = 1.0 if stop else 0.0
        new[self._i_zero] = x[self._i_zero] + (1.0 if zero else 0.0)
        discrete_state.get_mutable_vector(self._state).SetFromVector(new)
        return EventStatus.Succeeded()
