"""The Algorithm 1 sequencer: pure decisions, and the LeafSystem in a loop with the real
PerceptionSystem and MemorySystem against a scripted station."""

import math

import numpy as np
import pytest

from twin.controller import (
    DONE,
    REQUEST,
    WAIT_CYCLE,
    WAIT_MEMORY,
    ControllerLog,
    next_step,
)
from twin.ports import ErrorCode, StrokeSeries
from twin.scenario import LoadScenario


def step(log, t=0.0, status=(0, 0, 0, 0), pseq=0, z=0, it=0, stop=False, u=0, est=0, rel=0.5,
         K=10):
    return next_step(log, t=t, arm_status=status, perception_seq=pseq, z=z, memory_iteration=it,
                     memory_stop=stop, next_action=u, estimate=est, reliability=rel,
                     zero_mass_count=0, max_iterations=K, n=3, memory_timeout=1.0)


def test_one_iteration_then_next_request():
    log = step(ControllerLog())
    assert (log.step, log.seq, log.action) == (WAIT_CYCLE, 1, 0)
    assert step(log, status=(0, 2, 1, 0)) is log  # cycle running
    log = step(log, status=(1, 0, 0, 0))
    assert log.step == WAIT_MEMORY
    assert step(log, status=(1, 0, 0, 0), pseq=1, it=0) is log  # memory not updated yet
    log = step(log, status=(1, 0, 0, 0), pseq=1, z=2, it=1, u=-2, est=2, rel=0.98)
    # recorded, and the next cycle requested at once with u = memory.next_action
    assert (log.step, log.seq, log.action) == (WAIT_CYCLE, 2, -2) and len(log.rows) == 1
    row = log.rows[0]
    assert (row.iteration, row.action, row.perception, row.estimate, row.stop) == (0, 0, 2, 2,
                                                                                  False)
    assert step(log, status=(1, 0, 0, 0)) is log  # waits for cycle 2
    assert REQUEST == 0


def test_stop_and_iteration_cap_and_faults():
    base = ControllerLog(step=WAIT_MEMORY, seq=1)
    done = step(base, status=(1, 0, 0, 0), pseq=1, it=1, stop=True)
    assert done.done and done.stopped and done.rows[-1].stop
    capped = step(base, status=(1, 0, 0, 0), pseq=1, it=1, K=1)
    assert capped.done and not capped.stopped and capped.fault_code == ErrorCode.OK
    fault = step(base, status=(0, 9, 0, ErrorCode.MOTION_TIMEOUT))
    assert fault.done and fault.fault_code == ErrorCode.MOTION_TIMEOUT
    assert "MOTION_TIMEOUT" in fault.fault
    # A rejected translation names the move and why an arm rejects one.
    moving = ControllerLog(step=WAIT_CYCLE, seq=2, action=3)
    rejected = step(moving, status=(2, 0, 0, ErrorCode.COMMAND_REJECTED))
    assert "error 1 (COMMAND_REJECTED: " in rejected.fault
    assert "cannot reach) during cycle 2, which translates u = +3 regions" in rejected.fault
    assert "arm.max_lateral_mm" in rejected.fault
    late = step(base, t=5.0, status=(1, 0, 0, 0), pseq=0)
    assert late.done and "no perception/memory update" in late.fault
    wild = step(base, status=(1, 0, 0, 0), pseq=1, it=1, u=5)
    assert wild.done and "beyond ±3" in wild.fault
    assert step(done, status=(0, 9, 0, 3)) is done  # finished logs never change
    assert DONE == 3


class CountsClassifier:
    """Reads the perception straight from the stroke (counts[0, 0] = z): a scripted sensor."""

    n = 3

    def predict(self, batch):
        z = np.array([int(round(np.asarray(s)[0, 0])) for s in batch])
        p = np.zeros((len(z), 7), dtype=np.float32)
        p[np.arange(len(z)), z + 3] = 1.0
        return z, p


def scripted_station(script):
    """A station stand-in on the public ports: each request completes after 0.2 s with a stroke
    whose counts carry the scripted perception of that stroke."""
    from pydrake.common.value import AbstractValue
    from pydrake.systems.framework import LeafSystem

    from twin import ports

    class Scripted(LeafSystem):
        def __init__(self):
            super().__init__()
            self.cmd = self.DeclareVectorInputPort(ports.ARM_CYCLE_COMMAND, 2)
            self.st = self.DeclareDiscreteState(3)  # accepted, completed, t_accept
            self.DeclareVectorOutputPort(
                ports.ARM_STATUS, 4,
                lambda c, o: o.SetFromVector([c.get_discrete_state(0).value()[1], 0, 0, 0]),
                prerequisites_of_calc={self.all_state_ticket()})
            self.DeclareAbstractOutputPort(
                ports.TACTILE_STROKE, lambda: AbstractValue.Make(StrokeSeries()), self._Stroke,
                prerequisites_of_calc={self.all_state_ticket()})
            self.DeclarePeriodicDiscreteUpdateEvent(0.01, 0.0, self._Step)

        def _Step(self, context, discrete):
            acc, done, t0 = context.get_discrete_state(0).value()
            seq, _ = self.cmd.Eval(context)
            t = context.get_time()
            if seq > acc:
                discrete.get_mutable_vector(0).SetFromVector([seq, done, t])
            elif acc > done and t - t0 >= 0.2:
                discrete.get_mutable_vector(0).SetFromVector([acc, acc, t0])

        def _Stroke(self, context, output):
            done = int(context.get_discrete_state(0).value()[1])
            counts = np.zeros((10, 3))
            if done:
                counts[0, 0] = script[done - 1]
            output.set_value(StrokeSeries(seq=done, counts=counts))

    return Scripted()


@pytest.mark.parametrize("variant", ["with_memory", "without_memory"])
@pytest.mark.parametrize("script", [[2, 1, 0, 0, 0, 0, 0, 0, 0, 0],
                                    # z = -3 where the belief puts s = 0 (p = 0 in Table 2):
                                    # one zero-mass stroke, then ordinary ones
                                    [3, -3, 0, 0, 0, 0, 0, 0, 0, 0]])
def test_controller_loop_matches_the_policy(variant, script):
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from reliability.memory import policy_from_scenario
    from twin.controller import CONTROLLER_DONE, ConnectController, MakeController, sequencer_of

    s = LoadScenario()
    s.hardware.min_stroke_peak_counts = 0.0  # (the scripted strokes carry a status, no contact)
    b = DiagramBuilder()
    station = b.AddSystem(scripted_station(script))
    controller = b.AddSystem(MakeController(s, variant, classifier=CountsClassifier()))
    ConnectController(b, station, controller)
    sim = Simulator(b.Build())
    root = sim.get_mutable_context()
    sim.AdvanceTo(10.0)
    done = controller.GetOutputPort(CONTROLLER_DONE).Eval(controller.GetMyContextFromRoot(root))
    assert done[0] == 1.0
    seq = sequencer_of(controller)
    log = seq.get_log(seq.GetMyContextFromRoot(root))
    # the same perceptions through the policy directly
    policy = policy_from_scenario(variant, s)
    b_, u, expected = policy.initial_belief(), 0, []
    for i, z in enumerate(script):
        b_, s_hat, gamma, zero = policy.step(b_, u, z)
        stop = policy.should_stop(s_hat, gamma, belief=b_, iteration=i)
        expected.append((i, u, z, int(s_hat), gamma, stop, bool(zero)))
        if stop:
            break
        u = int(policy.next_action(s_hat, belief=b_))
    got = [(r.iteration, r.action, r.perception, r.estimate, r.reliability, r.stop,
            r.zero_mass) for r in log.rows]
    assert len(got) == len(expected)
    # (the memory's zero_mass output is a running count; each row flags its own stroke)
    assert variant == "without_memory" or script[0] != 3 or \
        [e[6] for e in expected][:3] == [False, True, False]
    for g, e in zip(got, expected, strict=True):
        assert g[:4] == e[:4] and g[5:] == e[5:]
        assert (math.isnan(g[4]) and math.isnan(e[4])) or g[4] == pytest.approx(e[4])
    assert log.stopped
    if variant == "without_memory":
        assert len(got) == 3  # stops at the first z = 0


def test_a_non_finite_input_is_named_by_its_port():
    """int(round(nan)) said only "cannot convert float NaN to integer"."""
    from twin.controller import PERCEPTION_STATUS, SequencerSystem

    seq = SequencerSystem(LoadScenario())
    for bad in ("arm.status", PERCEPTION_STATUS, "memory.zero_mass"):
        ctx = seq.CreateDefaultContext()
        for i in range(seq.num_input_ports()):
            port = seq.get_input_port(i)
            value = np.zeros(port.size())
            if port.get_name() == bad:
                value[0] = np.nan
            port.FixValue(ctx, value)
        from pydrake.systems.analysis import Simulator

        sim = Simulator(seq, ctx)
        with pytest.raises(ValueError, match=f"sequencer: input {bad} = .*nan.* is not finite"):
            sim.Initialize()
            sim.AdvanceTo(0.02)


def test_a_controller_whose_memory_cannot_reach_gamma_target_warns():
    import dataclasses as dc
    import warnings

    from reliability.analysis import GammaCeilingWarning
    from reliability.memory import MemoryModule
    from twin.controller import MakeController

    s = LoadScenario()
    s.memory = dc.replace(s.memory, actuation_sigma_mm=0.1)  # the study's counts: γ ≤ 0.99899
    with pytest.warns(GammaCeilingWarning, match="below γ_target = 0.999"):
        MakeController(s, policy=MemoryModule.from_scenario(s))
    s.memory = dc.replace(s.memory, actuation_sigma_mm=0.05)  # γ settles at 0.99952
    with warnings.catch_warnings():
        warnings.simplefilter("error", GammaCeilingWarning)
        MakeController(s, policy=MemoryModule.from_scenario(s))


def test_a_policy_with_another_iteration_cap_is_refused():
    # The sequencer gives up after memory.max_iterations strokes; bayes_stop planning for 3
    # would stop by another rule than the episode it runs in.
    from reliability import filter as bf
    from reliability.memory import BayesStopPolicy
    from twin.controller import MakeController

    s = LoadScenario()
    matrix = bf.matrix_from_counts(bf.STUDY_COUNTS)
    with pytest.raises(ValueError, match=r"iteration caps disagree: memory.max_iterations = 10 "
                                         r".*memory policy max_iterations = 3"):
        MakeController(s, "bayes_stop", policy=BayesStopPolicy(matrix, max_iterations=3))
    memory = MakeController(s, "bayes_stop", policy=BayesStopPolicy(
        matrix, max_iterations=s.memory.max_iterations)).GetSubsystemByName("memory")
    assert memory.policy.max_iterations == 10


def test_the_memory_timeout_runs_from_the_cycles_completion():
    """A cycle that takes longer than the memory timeout (2 s against 1 s) is no fault: the wait
    for perception/memory starts when the cycle completes, and only past that plus the timeout
    is it a SENSOR_LINK fault."""
    log = step(ControllerLog(), t=0.0)  # cycle 1 requested at t = 0
    assert log.step == WAIT_CYCLE
    log = step(log, t=2.0, status=(1, 0, 0, 0))  # ... completed at t = 2
    assert log.step == WAIT_MEMORY
    waiting = step(log, t=2.01, status=(1, 0, 0, 0))  # perception not there yet
    assert waiting is log and not waiting.done and waiting.fault_code == ErrorCode.OK
    assert step(log, t=2.9, status=(1, 0, 0, 0)) is log
    late = step(log, t=3.05, status=(1, 0, 0, 0))
    assert late.done and late.fault_code == ErrorCode.SENSOR_LINK
    assert "no perception/memory update" in late.fault
