"""The controller subdiagram: Algorithm 1 sequencer + PerceptionSystem + MemorySystem.

`MakeController(scenario, variant, hardware=...)` is built once and connects only to the public
ports of twin/ports.py (input `arm.status`, `tactile.stroke`; output `arm.cycle_command`), so the
same controller runs against the simulated station, the hardware emulator or the real rig;
`hardware` only picks which perception model (and its p(z|s)) reads the strokes.

Algorithm 1 on the port contract, one cycle per iteration i (0-based):
  request cycle seq = i + 1 with lateral move u_i·δ (u_0 = 0) → wait for `arm.status`
  completed_seq = seq (the stroke's series is then on `tactile.stroke`) → PerceptionSystem gives
  z_i for that stroke → MemorySystem shifts its belief by u_i and updates with z_i → the sequencer
  records the iteration and either stops (`memory.stop`), gives up after K =
  scenario.memory.max_iterations strokes ("no stop"), or requests the next cycle with
  u_{i+1} = `memory.next_action`. An arm fault (`arm.status` error_code ≠ 0) ends the episode at
  once, without a further insertion. Its end is on `controller.done`, and the sequencer's event
  returns `EventStatus.ReachedTermination` from the decision that ends it on (the Simulator
  stops there, no per-step monitor needed); the iteration log is in the sequencer's state.
"""

import copy
import dataclasses as dc
import math

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem

from twin import ports
from twin.ports import ErrorCode, describe_error

# Controller-internal port names (between the sequencer and the memory).
PERCEPTION_STATUS = "perception.status"  # [stroke_seq, z]
MEMORY_ACTION_EXECUTED = "memory.action_executed"
MEMORY_ESTIMATE = "memory.estimate"
MEMORY_RELIABILITY = "memory.reliability"
MEMORY_NEXT_ACTION = "memory.next_action"
MEMORY_STOP = "memory.stop"
MEMORY_ITERATION = "memory.iteration"
MEMORY_ZERO_MASS = "memory.zero_mass"
CONTROLLER_DONE = "controller.done"  # vector 2: [done 0/1, ErrorCode of a fault]
CONTROLLER_LOG = "controller.log"  # abstract ControllerLog

# Sequencer steps.
REQUEST, WAIT_CYCLE, WAIT_MEMORY, DONE = range(4)
# Sim seconds the sequencer waits, after a cycle completes, for the perception and memory of its
# stroke before it ends the episode as a sensor-link fault. The perception polls every
# `perception.poll_period` (at most a tenth of this: twin.scenario) and classifies within the
# same event, and the memory updates within 5 ms, so a healthy stroke arrives far sooner.
MEMORY_TIMEOUT_S = 1.0


@dc.dataclass(frozen=True)
class IterationRow:
    """What the controller itself knows of one iteration (no ground truth)."""

    iteration: int
    seq: int
    action: int
    perception: int
    estimate: int
    reliability: float
    zero_mass: bool
    stop: bool
    t_done: float  # s, when the memory had updated


@dc.dataclass(frozen=True)
class ControllerLog:
    step: int = REQUEST
    seq: int = 0  # last requested cycle
    action: int = 0  # u of that cycle (units of δ)
    rows: tuple = ()
    done: bool = False
    stopped: bool = False
    fault_code: int = ErrorCode.OK
    fault: str = ""
    t_wait: float = 0.0

    # The log lives in Drake abstract state, which copies its value (copy.deepcopy) whenever a
    # context or state is copied: twice per 10 ms event, 15-50 us each for a deep copy of the
    # rows. It is immutable all the way down (frozen; ints, floats, bools, a str and a tuple of
    # frozen IterationRows of scalars; next_step makes a new log with dc.replace, never edits
    # one), so a copy can be the object itself.
    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


def next_step(log: ControllerLog, *, t: float, arm_status, perception_seq: int, z: int,
              memory_iteration: int, memory_stop: bool, next_action: int, estimate: int,
              reliability: float, zero_mass_count: int, max_iterations: int, n: int,
              memory_timeout: float) -> ControllerLog:
    """One decision of the sequencer (pure; the LeafSystem is a thin wrapper).

    `zero_mass_count`: memory.zero_mass, the strokes so far whose perception was impossible
    under the belief (a running count); a row is flagged when it rose with that row's stroke."""
    if log.done:
        return log
    completed, _phase, _busy, error = (int(round(v)) for v in arm_status)
    if error != ErrorCode.OK:
        return dc.replace(log, done=True, fault_code=error,
                          fault=f"arm.status error {describe_error(error)} during cycle "
                                f"{log.seq}, which translates u = {log.action:+d} regions")
    if log.step == REQUEST:
        if completed < log.seq:
            return log  # the previous cycle has not finished (cannot happen after WAIT_CYCLE)
        return dc.replace(log, step=WAIT_CYCLE, seq=log.seq + 1, t_wait=t)
    if log.step == WAIT_CYCLE:
        if completed >= log.seq:
            return dc.replace(log, step=WAIT_MEMORY, t_wait=t)
        return log
    if log.step == WAIT_MEMORY:
        i = len(log.rows)
        if perception_seq == log.seq and memory_iteration >= i + 1:
            stop = bool(memory_stop)
            row = IterationRow(iteration=i, seq=log.seq, action=log.action, perception=int(z),
                               estimate=int(estimate), reliability=float(reliability),
                               zero_mass=zero_mass_count > sum(r.zero_mass for r in log.rows),
                               stop=stop, t_done=t)
            rows = log.rows + (row,)
            if stop:
                return dc.replace(log, rows=rows, done=True, stopped=True)
            if len(rows) >= max_iterations:
                return dc.replace(log, rows=rows, done=True, stopped=False)
            u = int(next_action)
            if abs(u) > n:
                return dc.replace(log, rows=rows, done=True, fault_code=ErrorCode.COMMAND_REJECTED,
                                  fault=f"memory.next_action {u} beyond ±{n} regions")
            # the next cycle is requested in the same decision (no idle period of physics)
            return dc.replace(log, rows=rows, step=WAIT_CYCLE, seq=log.seq + 1, action=u, t_wait=t)
        if t - log.t_wait > memory_timeout:
            return dc.replace(log, done=True, fault_code=ErrorCode.SENSOR_LINK,
                              fault=f"no perception/memory update for stroke {log.seq} within "
                                    f"{memory_timeout} s (perception seq {perception_seq}, "
                                    f"memory iteration {memory_iteration})")
    return log


class SequencerSystem(LeafSystem):
    """Algorithm 1's loop on the port contract; decisions in `next_step`."""

    def __init__(self, scenario, period: float = 0.01, memory_timeout: float = MEMORY_TIMEOUT_S,
                 *, hardware: bool | None = None):
        super().__init__()
        # Configuration, not state: the station kind MakeController chose the perception for
        # (None: a classifier given, or not said), which ConnectController compares with the
        # station it wires.
        self.for_hardware = hardware
        self._width = scenario.regions.width_mm
        self._n = scenario.regions.n
        self._K = scenario.memory.max_iterations
        self._memory_timeout = memory_timeout
        self._log = self.DeclareAbstractState(AbstractValue.Make(ControllerLog()))
        self._status = self.DeclareVectorInputPort(ports.ARM_STATUS, 4)
        self._perception = self.DeclareVectorInputPort(PERCEPTION_STATUS, 2)
        self._iteration = self.DeclareVectorInputPort(MEMORY_ITERATION, 1)
        self._stop = self.DeclareVectorInputPort(MEMORY_STOP, 1)
        self._next = self.DeclareVectorInputPort(MEMORY_NEXT_ACTION, 1)
        self._estimate = self.DeclareVectorInputPort(MEMORY_ESTIMATE, 1)
        self._reliability = self.DeclareVectorInputPort(MEMORY_RELIABILITY, 1)
        self._zero_mass = self.DeclareVectorInputPort(MEMORY_ZERO_MASS, 1)
        state = {self.all_state_ticket()}
        self.DeclareVectorOutputPort(ports.ARM_CYCLE_COMMAND, 2, self._CalcCommand,
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort(MEMORY_ACTION_EXECUTED, 1, self._CalcAction,
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort(CONTROLLER_DONE, 2, self._CalcDone,
                                     prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort(CONTROLLER_LOG, lambda: AbstractValue.Make(ControllerLog()),
                                       self._CalcLog, prerequisites_of_calc=state)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._DoStep)

    def get_log(self, context) -> ControllerLog:
        return context.get_abstract_state(self._log).get_value()

    def _DoStep(self, context, state):
        log = self.get_log(context)
        if log.done:  # (a simulation advanced again after the end: it ends here again)
            return EventStatus.ReachedTermination(self, "controller done")
        # Whole-number inputs read as integers: a NaN is named by its port, not by int().
        for port in (self._status, self._perception, self._iteration, self._next,
                     self._estimate):
            if not all(math.isfinite(v) for v in port.Eval(context)):
                raise ValueError(f"sequencer: input {port.get_name()} = "
                                 f"{list(port.Eval(context))} is not finite")
        seq, z = self._perception.Eval(context)
        zero = self._zero_mass.Eval(context)[0] if self._zero_mass.HasValue(context) else 0.0
        if not math.isfinite(zero):
            raise ValueError(f"sequencer: input {MEMORY_ZERO_MASS} = {zero} is not finite")
        rel = float(self._reliability.Eval(context)[0])
        new = next_step(
            log, t=context.get_time(), arm_status=self._status.Eval(context),
            perception_seq=int(round(seq)), z=int(round(z)),
            memory_iteration=int(round(self._iteration.Eval(context)[0])),
            memory_stop=bool(self._stop.Eval(context)[0] > 0.5),
            next_action=int(round(self._next.Eval(context)[0])),
            estimate=int(round(self._estimate.Eval(context)[0])),
            reliability=rel if math.isfinite(rel) else math.nan,
            zero_mass_count=int(round(zero)),
            max_iterations=self._K, n=self._n,
            memory_timeout=self._memory_timeout)
        if new is not log:
            state.get_mutable_abstract_state(self._log).set_value(new)
        if new.done:
            # Drake applies this update, then stops the simulation after this step.
            return EventStatus.ReachedTermination(self, "controller done")
        return EventStatus.Succeeded()

    def _CalcCommand(self, context, output):
        log = self.get_log(context)
        output.SetFromVector([float(log.seq), log.action * self._width])

    def _CalcAction(self, context, output):
        log = self.get_log(context)
        output.SetFromVector([float(log.action)])

    def _CalcDone(self, context, output):
        log = self.get_log(context)
        output.SetFromVector([1.0 if log.done else 0.0, float(log.fault_code)])

    def _CalcLog(self, context, output):
        output.set_value(self.get_log(context))


def make_policy(scenario, variant: str):
    """The memory policy of a variant (`with_memory`, `without_memory`, ...) from the scenario."""
    from reliability.memory import policy_from_scenario

    return policy_from_scenario(variant, scenario)


def MakeController(scenario, variant: str = "with_memory", *, hardware: bool = False,
                   classifier=None, policy=None, name: str = "controller"):
    """The controller Diagram. Inputs `arm.status`, `tactile.stroke`; outputs
    `arm.cycle_command`, `controller.done`, `controller.log` and the perception/memory signals.

    `hardware`: the station it will drive, True or False (a TypeError otherwise), as in
    `MakeStation(scenario, hardware=...)`. It picks the default perception: for the simulated
    station the model trained on the twin's own strokes, for hardware the model trained on the real recordings (`perception.model_dir`
    overrides both), and the memory's p(z|s) is that model's export unless
    `memory.counts_file` names one (`perception.selection.perception_for`; what it warns of
    that p(z|s) only where the policy reads it: not for `without_memory`). A perception model
    reading strokes of the other kind misreads them, and a memory trusting another model's
    p(z|s) stops falsely. For the simulated station `perception.session` is ignored.
    `classifier`: a perception.model.Classifier used as given (the memory's p(z|s) is then
    `memory.counts_file`, or the study's counts); `policy`: a reliability.memory policy
    (default: `variant` with the scenario's memory settings); its n and max_iterations, where
    it has them, must be the scenario's regions.n and memory.max_iterations (a ValueError).
    """
    from perception.selection import perception_for, reads_counts
    from perception.system import PerceptionSystem
    from reliability.system import MemorySystem
    from twin.scenario import ValidateScenario
    from twin.scenario_fit import SCENARIO_MODEL, check_fit

    if not isinstance(hardware, bool):  # ("no", a non-empty string, would pick the rig's model)
        raise TypeError(f"MakeController: hardware must be True or False, got {hardware!r}")
    ValidateScenario(scenario)  # (a caller may have edited the object since it was loaded)
    scenario = copy.deepcopy(scenario)  # and may edit it again: the diagram keeps this one
    if not hardware and scenario.perception.session:
        # perception.session names a real recording setup; the simulated station's strokes are
        # the twin's own, read on the model's anchor scale.
        scenario = dc.replace(scenario, perception=dc.replace(scenario.perception, session=""))
    chosen_for = None  # the station kind the perception was chosen for (None: given)
    counts_named = bool(scenario.memory.counts_file)  # (else perception_for sets the model's)
    if classifier is None:
        # (what is said of the p(z|s), a model's own or named, only where a memory reads it:
        # not for the no-memory baseline)
        scenario, classifier = perception_for(
            scenario, hardware, memory=reads_counts(variant if policy is None else policy))
        chosen_for = hardware
    # Perception, memory and regions must agree on n when built, not at the first z = ±n.
    # A model trained for other regions is the user's model choice (ModelError: every command
    # that builds a controller reports it as one line, as `study` does). Checked before the
    # memory is built: its p(z|s) is that model's export, of the model's -n..n too, which the
    # memory's loader refused naming memory.counts_file, a field the user never set.
    from perception.model import ModelError, regions_mismatch

    model_n = getattr(classifier, "n", None)
    why = None if model_n is None else regions_mismatch(
        model_n, scenario.regions.n, getattr(classifier, "model_dir", None) or "(in memory)")
    if why:
        raise ModelError(why)
    if policy is None:
        try:
            policy = make_policy(scenario, variant)
        except (OSError, ValueError) as e:
            from reliability.memory import COUNTS_FIELD_PREFIX

            if counts_named or not str(e).startswith(COUNTS_FIELD_PREFIX):
                raise
            # memory.counts_file is empty: the file refused is the perception model's own
            # p(z|s) export (`perception.selection.with_model_matrix`), not the user's field.
            raise type(e)("the perception model's p(z|s) export (memory.counts_file is empty, "
                          "so the memory takes the model's own): "
                          + str(e)[len(COUNTS_FIELD_PREFIX):]) from None
    policy_n = getattr(policy, "n", None)  # (the model agrees with the regions by now)
    if policy_n is not None and policy_n != scenario.regions.n:
        raise ValueError(f"controller: statuses disagree: regions.n = {scenario.regions.n}, "
                         f"memory policy n = {policy_n}")
    # The sequencer gives up after memory.max_iterations strokes; a policy planning for another
    # cap (bayes_stop's stopping rule counts the strokes left) would decide for an episode of
    # another length. (Policies of the user's own may carry no cap: then nothing to compare.)
    policy_k = getattr(policy, "max_iterations", None)
    if policy_k is not None and policy_k != scenario.memory.max_iterations:
        raise ValueError(f"controller: iteration caps disagree: memory.max_iterations = "
                         f"{scenario.memory.max_iterations} (the sequencer's), memory policy "
                         f"max_iterations = {policy_k}")
    if getattr(policy, "kernel", None) is not None:
        from reliability.analysis import warn_gamma_ceiling

        # With the p(z|s) this memory really uses (the perceiving model's own export, where
        # chosen): a σ that caps γ below γ_target makes most episodes end without a stop.
        warn_gamma_ceiling(policy, scenario.memory.actuation_sigma_mm)
    # (duck-typed classifier stand-ins name no T; the real rig's edges are measured on it.
    # The δ its labels mean: a loaded model's, else the scenario's model's.)
    # The stroke lengths it was trained on: a loaded model's own (its training.json), else
    # those of the scenario's model.
    trained = SCENARIO_MODEL
    if getattr(classifier, "model_dir", None) is not None:
        from perception.train import training_stroke_samples

        trained = training_stroke_samples(classifier.model_dir)
    check_fit(scenario, getattr(getattr(classifier, "config", None), "length", None),
              hardware=hardware, model_width_mm=getattr(classifier, "label_width_mm", None),
              trained_samples=trained)
    builder = DiagramBuilder()
    perception = builder.AddNamedSystem(
        "perception", PerceptionSystem.from_scenario(scenario, classifier))
    memory = builder.AddNamedSystem("memory", MemorySystem(policy))
    sequencer = builder.AddNamedSystem("sequencer", SequencerSystem(scenario, hardware=chosen_for))
    status = perception.GetOutputPort(PERCEPTION_STATUS)
    builder.Connect(status, memory.GetInputPort(PERCEPTION_STATUS))
    builder.Connect(status, sequencer.GetInputPort(PERCEPTION_STATUS))
    builder.Connect(sequencer.GetOutputPort(MEMORY_ACTION_EXECUTED),
                    memory.GetInputPort(MEMORY_ACTION_EXECUTED))
    for port in (MEMORY_ITERATION, MEMORY_STOP, MEMORY_NEXT_ACTION, MEMORY_ESTIMATE,
                 MEMORY_RELIABILITY, MEMORY_ZERO_MASS):
        builder.Connect(memory.GetOutputPort(port), sequencer.GetInputPort(port))
    builder.ExportInput(sequencer.GetInputPort(ports.ARM_STATUS), ports.ARM_STATUS)
    builder.ExportInput(perception.GetInputPort(ports.TACTILE_STROKE), ports.TACTILE_STROKE)
    builder.ExportOutput(sequencer.GetOutputPort(ports.ARM_CYCLE_COMMAND),
                         ports.ARM_CYCLE_COMMAND)
    builder.ExportOutput(sequencer.GetOutputPort(CONTROLLER_DONE), CONTROLLER_DONE)
    builder.ExportOutput(sequencer.GetOutputPort(CONTROLLER_LOG), CONTROLLER_LOG)
    builder.ExportOutput(status, PERCEPTION_STATUS)
    for port in (MEMORY_ESTIMATE, MEMORY_RELIABILITY, MEMORY_ITERATION, MEMORY_STOP,
                 "memory.belief"):  # belief: for twin.meshcat_viz's bars
        builder.ExportOutput(memory.GetOutputPort(port), port)
    diagram = builder.Build()
    diagram.set_name(name)
    return diagram


class StationMismatchWarning(UserWarning):
    """A controller built for one station kind is wired to the other: its perception model
    and p(z|s) describe strokes of the other kind."""


def ConnectController(builder, station, controller):
    """Wire a controller to a station (sim or hardware) through the public ports only. A
    controller whose perception `MakeController(hardware=...)` chose for the other kind (a
    station without `truth.*` ports counts as hardware) is wired as asked, with a
    `StationMismatchWarning`: the twin model reads real strokes poorly and the real-data model
    twin strokes (README), and its memory trusts that model's p(z|s)."""
    station_is_hardware = not any(
        station.get_output_port(i).get_name().startswith(ports.TRUTH_PREFIX)
        for i in range(station.num_output_ports()))
    try:
        made_for = sequencer_of(controller).for_hardware
    except (RuntimeError, AttributeError):  # (a controller of the user's own: no sequencer)
        made_for = None
    if made_for is not None and made_for != station_is_hardware:
        import warnings

        kind = {True: "the hardware station", False: "the simulated station"}
        warnings.warn(f"controller {controller.get_name()!r} was made for {kind[made_for]} "
                      f"(MakeController(hardware={made_for})) and is wired to "
                      f"{kind[station_is_hardware]}: its perception model and p(z|s) describe "
                      "the other kind of strokes", StationMismatchWarning, stacklevel=2)
    builder.Connect(station.GetOutputPort(ports.ARM_STATUS),
                    controller.GetInputPort(ports.ARM_STATUS))
    builder.Connect(station.GetOutputPort(ports.TACTILE_STROKE),
                    controller.GetInputPort(ports.TACTILE_STROKE))
    builder.Connect(controller.GetOutputPort(ports.ARM_CYCLE_COMMAND),
                    station.GetInputPort(ports.ARM_CYCLE_COMMAND))


def sequencer_of(controller) -> SequencerSystem:
    return controller.GetSubsystemByName("sequencer")
