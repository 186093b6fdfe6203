"""One closed-loop episode of Algorithm 1 in one Drake diagram (sim), or on the hardware ports.

`BuildEpisodeDiagram(scenario, offset_mm, seed, variant, meshcat=None)`: station (with its
MagneticTactileSensor) + the controller subdiagram of twin/controller.py + a truth recorder
(sim-only `truth.*` ports, sampled at each stroke). `run_episode(...)` simulates it until the
controller is done (the sequencer's event returns `EventStatus.ReachedTermination`) and returns a
`reliability.records.EpisodeRecord`. `run_hardware_episode(scenario, variant)` binds the same
controller to `twin.hardware.MakeHardwareStation`, paced to wall clock, writing the episode log
(JSON lines, made when the episode starts and locked for it: one episode per log at a time) as
iterations happen; it returns a `HardwareEpisodeRecord` (the emulator's session with its seed).
`HardwareEpisodes(scenario, variant)` builds that diagram once and `run()`s episodes on it, each
from a fresh context: pydrake never frees a diagram holding Python systems (Drake #22515), so
each call of either function keeps its diagram (~0.6 MB hardware, ~2.8 MB simulated) for the
rest of the process.

Outcomes: a stop with the FFC truly in M is `correct_stop`, elsewhere `false_stop`; K =
`memory.max_iterations` strokes without a stop is `no_stop`; an arm/sensor/simulation fault is
`fault` (with the message naming it); a stop on hardware that reports no ground truth (a real
rig) is `unverified_stop`: the belief always says M at a stop, so it cannot tell.
"""

import contextlib
import dataclasses as dc
import json
import math
import signal
import sys
import threading
import time

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from perception.system import StrokeNotPerceived
from reliability.records import (
    UNKNOWN_STATUS,
    UNVERIFIED_STOP,
    EpisodeRecord,
    IterationRecord,
    classify_outcome,
)
from twin import ports
from twin.controller import (
    CONTROLLER_DONE,
    ConnectController,
    MakeController,
    sequencer_of,
)
from twin.ports import ERROR_NAMES, ErrorCode

VARIANTS = ("with_memory", "without_memory")


class TruthRecorder(LeafSystem):
    """Samples the sim-only truth at each stroke: offset and status at its start, inserted at
    the cycle's completion. Discrete state (cheap to copy every 5 ms):
    [was_active, pending_offset_mm, pending_status, completed, count, (seq, offset_mm, status,
    inserted) × max_strokes]."""

    _HEAD = 5

    def __init__(self, max_strokes: int, period: float = 0.005):
        super().__init__()
        self._max = int(max_strokes)
        x0 = np.zeros(self._HEAD + 4 * self._max)
        x0[1] = math.nan
        self._state = self.DeclareDiscreteState(x0)
        self._status = self.DeclareVectorInputPort(ports.ARM_STATUS, 4)
        self._active = self.DeclareVectorInputPort(ports.STROKE_ACTIVE, 1)
        self._offset = self.DeclareVectorInputPort(ports.TRUTH_OFFSET_MM, 1)
        self._truth_status = self.DeclareVectorInputPort(ports.TRUTH_STATUS, 1)
        self._inserted = self.DeclareVectorInputPort(ports.TRUTH_INSERTED, 1)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._DoSample)

    def strokes(self, context) -> dict:
        """{seq: (offset_mm, status, inserted)}."""
        x = context.get_discrete_state(self._state).get_value()
        rows = x[self._HEAD:].reshape(-1, 4)[: int(x[4])]
        return {int(r[0]): (float(r[1]), int(r[2]), int(r[3])) for r in rows}

    def _DoSample(self, context, discrete):
        x = context.get_discrete_state(self._state).get_value()
        active = self._active.Eval(context)[0] > 0.5
        completed = int(round(self._status.Eval(context)[0]))
        was_active = x[0] > 0.5
        if active == was_active and completed <= x[3]:
            return EventStatus.DidNothing()
        new = x.copy()
        new[0] = 1.0 if active else 0.0
        if active and not was_active:
            new[1] = self._offset.Eval(context)[0]
            new[2] = round(self._truth_status.Eval(context)[0])
        if completed > x[3]:
            new[3] = completed
            k = int(x[4])
            if k < self._max:
                row = self._HEAD + 4 * k
                new[row:row + 4] = [completed, new[1], new[2],
                                    round(self._inserted.Eval(context)[0])]
                new[4] = k + 1
        discrete.get_mutable_vector(self._state).SetFromVector(new)
        return EventStatus.Succeeded()


@dc.dataclass
class EpisodeDiagram:
    diagram: object
    station: object
    controller: object
    truth: object  # TruthRecorder or None (hardware)


def _check_variant(variant):
    if variant not in VARIANTS:
        from reliability.memory import POLICIES

        if variant not in POLICIES:
            raise ValueError(f"variant {variant!r}: must be one of {', '.join(POLICIES)}")


def BuildEpisodeDiagram(scenario, offset_mm: float, seed: int, variant: str, meshcat=None,
                        classifier=None) -> EpisodeDiagram:
    """Station at `offset_mm` (sensor noise seeded by `seed`) + controller + truth recorder.
    `classifier` defaults to the twin model and its p(z|s) (`MakeController`, cached per
    process)."""
    from pydrake.systems.framework import DiagramBuilder

    from twin.station import MakeStation

    _check_variant(variant)
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeStation(
        scenario, offset_mm=offset_mm, seed=seed, meshcat=meshcat))
    controller = builder.AddNamedSystem(
        "controller", MakeController(scenario, variant, classifier=classifier))
    ConnectController(builder, station, controller)
    truth = builder.AddNamedSystem("truth", TruthRecorder(scenario.memory.max_iterations))
    for port in (ports.ARM_STATUS, ports.STROKE_ACTIVE, ports.TRUTH_OFFSET_MM,
                 ports.TRUTH_STATUS, ports.TRUTH_INSERTED):
        builder.Connect(station.GetOutputPort(port), truth.GetInputPort(port))
    if meshcat is not None:  # belief bars, ghosts, overlay text, tactile traces
        from twin.meshcat_viz import AddEpisodeVisualization

        AddEpisodeVisualization(builder, scenario, meshcat, sources=[controller, station])
    diagram = builder.Build()
    diagram.set_name("episode")
    return EpisodeDiagram(diagram, station, controller, truth)


def episode_time_limit(scenario, hardware: bool = False) -> float:
    """Sim seconds that K cycles with the largest actions cannot exceed (with margin): a
    duration, counted from the clock's start (`simulator_config.start_time`, which
    ApplySimulatorConfig puts on the context).

    `hardware`: the limit for the hardware station (`run_hardware_episode`'s), from the rig's
    own timeouts: per cycle three motions (`hardware.motion_timeout` each) and three replies
    (`hardware.read_timeout`), plus 10 s to connect and home. It is in sim seconds too, so it
    bounds the rig's wall-clock cycles only with the diagram paced to the wall clock
    (`simulator.set_target_realtime_rate(scenario.hardware.target_realtime_rate)`; at Drake's
    default rate 0 the clock runs ahead, and the limit can pass with the arm mid-cycle)."""
    if not isinstance(hardware, bool):  # ("no", a non-empty string, would pick the rig's)
        raise TypeError(f"episode_time_limit: hardware must be True or False, got {hardware!r}")
    if hardware:
        h = scenario.hardware
        per_cycle = 3 * h.motion_timeout + 3 * h.read_timeout
        return scenario.memory.max_iterations * per_cycle + 10.0
    from twin.station import cycle_duration

    n, width = scenario.regions.n, scenario.regions.width_mm
    per_cycle = cycle_duration(scenario, n * width) + 0.5
    return scenario.memory.max_iterations * per_cycle + 2.0


def _records(log, truth: dict, scenario):
    rows = []
    for r in log.rows:
        off, st, ins = truth.get(r.seq, (math.nan, UNKNOWN_STATUS, -1))
        rows.append(IterationRecord(
            iteration=r.iteration, action=r.action, true_status=int(st), true_offset_mm=off,
            perception=r.perception, estimate=r.estimate, reliability=r.reliability,
            inserted=int(ins), zero_mass=r.zero_mass, stop=r.stop))
    return rows


def _outcome(log, rows, extra_fault: str = ""):
    if log.fault_code != ErrorCode.OK or extra_fault:
        return "fault", (extra_fault or log.fault)
    if log.stopped:
        final = rows[-1].true_status if rows else 0
        if final == UNKNOWN_STATUS:
            # No ground truth (a real rig): a stop's estimate is always M, so the belief cannot
            # tell a correct stop from a false one.
            return UNVERIFIED_STOP, ""
        return classify_outcome(True, final), ""
    return classify_outcome(False, 0), ""


# What ends a simulated episode as a fault rather than an error: a stroke the perception must
# not read (the rig's sensor fault: no contact, too short) or a simulation that failed.
SIM_FAULTS = (StrokeNotPerceived, RuntimeError)


def sim_fault(e: Exception, t: float) -> str:
    """The fault text of a SIM_FAULTS exception raised at sim time `t` (s)."""
    if isinstance(e, StrokeNotPerceived):
        return f"stroke not perceived at t = {t:.3f} s: {e}"
    return f"simulation failed at t = {t:.3f} s (SIM_DIVERGED): {e}"


def run_episode(scenario, offset_mm: float, seed: int, variant: str, *, meshcat=None,
                classifier=None) -> EpisodeRecord:
    """One simulated episode of Algorithm 1 from `offset_mm`; an EpisodeRecord.

    Memory: each call builds the episode's diagram (its station at `offset_mm`, seeded `seed`),
    and pydrake never frees a diagram holding Python systems (Drake issue #22515): about 2.8 MB
    per call stays for the rest of the process. For many episodes, run them in worker processes
    that are replaced every few dozen episodes, as `ffc-twin study` does
    (`twin.parallel.imap_unordered`, whose workers are recycled every `TASKS_PER_WORKER`
    tasks); a diagram reused for another episode (its context reset to the defaults,
    Initialize, AdvanceTo) grows nothing but reruns the same offset and seed, which the
    station was built with."""
    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

    ep = BuildEpisodeDiagram(scenario, offset_mm, seed, variant, meshcat=meshcat,
                             classifier=classifier)
    simulator = Simulator(ep.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    # No monitor: the sequencer's own event ends the run (ReachedTermination) once the
    # controller is done; a monitor would be a Python call after every 1 ms plant step.
    root = simulator.get_mutable_context()
    # The limit is a duration from the start time: an absolute one shortened the episode by
    # start_time, and Drake aborts when asked to advance to a time already past.
    t_max = root.get_time() + episode_time_limit(scenario)
    fault = ""
    recorder = None
    if meshcat is not None:
        from twin.meshcat_replay import Recorder

        recorder = Recorder(meshcat, ep.diagram)
        recorder.start()
    try:
        simulator.Initialize()
        simulator.AdvanceTo(t_max)
    except SIM_FAULTS as e:
        fault = sim_fault(e, root.get_time())
    if recorder is not None:
        recorder.publish()
    seq = sequencer_of(ep.controller)
    if not fault and not seq.get_log(seq.GetMyContextFromRoot(root)).done:
        fault = f"episode not finished by t = {t_max:.2f} s (sim time limit)"
    return episode_record(ep, root, scenario, offset_mm, seed, variant, fault=fault)


def episode_record(ep: EpisodeDiagram, root, scenario, offset_mm: float, seed: int,
                   variant: str, *, fault: str = "") -> EpisodeRecord:
    """The EpisodeRecord of `ep` (a BuildEpisodeDiagram result) as its root context `root`
    stands: the controller's iterations joined with the ground truth of each stroke, and the
    outcome (`fault` marks a run stopped from outside, e.g. a diverged simulation)."""
    seq = sequencer_of(ep.controller)
    log = seq.get_log(seq.GetMyContextFromRoot(root))
    truth = ep.truth.strokes(ep.truth.GetMyContextFromRoot(root))
    rows = _records(log, truth, scenario)
    outcome, why = _outcome(log, rows, fault)
    return EpisodeRecord(variant=variant, initial_offset_mm=float(offset_mm), seed=int(seed),
                         outcome=outcome, insertions=len(rows), iterations=rows, fault=why)


class LogLockedError(OSError):
    """Another process (a second `hil run`) holds the hil log's lock."""


def lock_log(f) -> None:
    """Take a non-blocking exclusive flock on the open hil log `f` (held until it is closed);
    LogLockedError when another process holds it: two episodes interleaved in one log made it
    one that `reliability replay` refuses."""
    import fcntl

    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise LogLockedError("locked by another process (another `ffc-twin hil run` writing "
                             "its episode to it: one episode per log at a time)") from None


def log_stream_problem(path) -> str | None:
    """Why `path` cannot be a hil log, where it is this process's standard output or error
    (`twin.cli_common.output_stream_fd`: /dev/stdout, /dev/fd/1, /dev/stderr, the file that
    `> file` sent stdout to), else None. A hil log is JSON lines that `reliability replay`
    reads (a line of other text is an error there), appended to across runs and locked for
    one episode; among the command's table and --json line, or its notes, it is none of these
    (opened as a file it kept a position of its own: under `> file` the table and the --json
    line overwrote its head, the `start` line lost; through a pipe it failed at the start)."""
    from twin.cli_common import output_stream_fd

    fd = output_stream_fd(path)
    if fd not in (1, 2):
        return None
    stream, text = (("standard output", "iteration table and --json line") if fd == 1 else
                    ("standard error", "notes and errors"))
    return (f"is this command's {stream}: a hil log is JSON lines that `reliability replay` "
            f"reads, and the command's {text} would be mixed into it; give a file (`tail -f` "
            f"it to watch the iterations as they happen)")


class _LogWriter:
    """Appends one JSON line per iteration as soon as the controller records it. Its folders
    and the file are made here, when the episode starts (a run refused before leaves none),
    and the file is locked (flock) for the episode. Standard output or error is refused
    (`log_stream_problem`, EpisodeLogError); a pipe or FIFO is written as it comes."""

    def __init__(self, path):
        from pathlib import Path

        self.path = path
        self.written = 0
        self._f = None
        if not path:
            return
        why = log_stream_problem(path)
        if why:
            raise EpisodeLogError(f"hardware.log_file {path}: {why}")
        made = [q for q in Path(path).parents if not q.exists()]  # deepest first
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._f = open(path, "a")  # noqa: SIM115
            try:
                lock_log(self._f)
            except OSError:  # (the file is the other run's: left as it is)
                f, self._f = self._f, None
                f.close()
                raise
        except OSError:
            for q in made:  # the folders this call made, emptied of nothing it wrote
                try:
                    q.rmdir()
                except OSError:
                    break
            raise
        if self._f.seekable() and self._f.tell() > 0:  # (a pipe or FIFO has no last line)
            with open(path, "rb") as f:
                f.seek(-1, 2)
                cut = f.read(1) not in (b"\n", b"\r")
            if cut:  # the last episode was cut off mid-line: end that line, keep this one whole
                self._f.write("\n")

    def write(self, obj):
        if self._f is not None:
            self._f.write(json.dumps(obj, default=_json_default) + "\n")
            self._f.flush()

    def close(self):
        if self._f is not None:
            f, self._f = self._f, None
            f.close()


def _json_default(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    raise TypeError(type(v))


def _nan_to_none(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in d.items()}


HIL_SCENARIO_NAME = "Hil"  # top-level name of the scenario stored in a hil log's start event


@dc.dataclass
class HardwareEpisodeRecord(EpisodeRecord):
    """The EpisodeRecord of a hardware episode, with the emulator's `session` for this run
    (its hello; None on a real rig or where the link never came up): `seed` alone does not tell
    the draws of an emulator that served other runs before (twin.hil_emulator), and the
    `model_sha256` its log's start line names (None for a classifier given as an object)."""

    emulator_session: int | None = None
    model_sha256: str | None = None


def start_event(scenario, variant: str, model: str, model_sha256: str | None = None) -> dict:
    """A hil log's `start` line: what `reliability replay` needs to rerun the memory exactly —
    the policy (variant), the whole scenario (memory settings) and the p(z|s) text in use
    (None = the study's built-in counts), as a study keeps them in its store — and what made
    the episode: the model folder and its weights' fingerprint (`model_sha256`,
    `perception.model.weights_fingerprint`: a folder path names no weights once retrained;
    None for a classifier given as an object) and `twin.provenance.versions()`. (Logs written
    before the last two lack them: their readers take them as absent.)"""
    from pathlib import Path

    from twin.provenance import versions
    from twin.scenario import DumpScenario

    h = scenario.hardware
    counts = scenario.memory.counts_file
    return {"event": "start", "variant": variant, "arm": f"{h.arm_host}:{h.arm_port}",
            "sensor": h.sensor_device, "wall": time.time(), "model": model,
            "model_sha256": model_sha256,
            "memory_counts_file": counts,
            "memory_counts_text": Path(counts).read_text() if counts else None,
            "scenario_yaml": DumpScenario(scenario, HIL_SCENARIO_NAME), **versions()}


def run_hardware_episode(scenario, variant: str, *, classifier=None,
                         emulator_seed: int | None = None) -> HardwareEpisodeRecord:
    """One episode on the hardware station (real rig or emulator), paced to wall clock.

    The host draws no random numbers: the record's `seed` is `emulator_seed`, the seed the
    emulator served with (its ready file's `seed`, which `hil run --emulator-info` passes),
    and None on a real rig or where it is not known; `emulator_session` is the session the
    emulator's hello gave this run's connection. The log's `start` and `end` lines say both
    (`emulator_seed`, `emulator_session`); the `start` line is written once the arm link is up
    (the session is known then; the log is opened and locked before), or at the end where it
    never came up. (It once said the scenario's random_seed, whatever the emulator used.)

    Memory: each call builds the episode's diagram, and pydrake never frees a diagram holding
    Python systems (Drake issue #22515): about 0.6 MB per call stays for the rest of the
    process. For many episodes in one process build a `HardwareEpisodes` once and call its
    `run()` per episode (the same records, nothing built again)."""
    return HardwareEpisodes(scenario, variant, classifier=classifier).run(
        emulator_seed=emulator_seed)


class HardwareEpisodes:
    """The hardware episode's diagram (hardware station + controller) built once, for many
    episodes in one process: `run()` is one `run_hardware_episode` on it, from a fresh
    context (the diagram's defaults: the controller's memory and log empty), its links opened
    by that run's initialization (the sensor reopened, the arm connected and homed) and closed
    at its end. A run_hardware_episode call builds a diagram each time, and pydrake never
    frees one (Drake issue #22515, ~0.6 MB a call); runs here build none. One run at a time;
    the model, its p(z|s) and the scenario are read once, here."""

    def __init__(self, scenario, variant: str, *, classifier=None):
        from pydrake.systems.analysis import Simulator
        from pydrake.systems.framework import DiagramBuilder

        from twin.hardware import MakeHardwareStation, hardware_drivers

        _check_variant(variant)
        model, fingerprint = f"a given {type(classifier).__name__}", None
        if classifier is None:
            from perception.model import weights_fingerprint
            from perception.selection import model_dir_for, perception_for, reads_counts

            # Resolved here, not inside MakeController, so the log can name the p(z|s) in use
            # (its warnings only where the variant's memory reads it).
            scenario, classifier = perception_for(scenario, True,
                                                  memory=reads_counts(variant))
            model = model_dir_for(scenario, "real")
            fingerprint = weights_fingerprint(model)
        self.scenario, self.variant = scenario, variant
        builder = DiagramBuilder()
        self.station = builder.AddNamedSystem("station", MakeHardwareStation(scenario))
        self.controller = builder.AddNamedSystem(
            "controller", MakeController(scenario, variant, hardware=True,
                                         classifier=classifier))
        ConnectController(builder, self.station, self.controller)
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.simulator.set_target_realtime_rate(scenario.hardware.target_realtime_rate)
        self._default = self.diagram.CreateDefaultContext()
        _, self._arm = hardware_drivers(self.station)
        # (reads memory.counts_file, as the controller just did: its own error)
        self._start = start_event(scenario, variant, model, model_sha256=fingerprint)

    def run(self, *, emulator_seed: int | None = None) -> HardwareEpisodeRecord:
        """One episode (see `run_hardware_episode`) on a fresh context of the built diagram."""
        from twin.hardware import HardwareError, close_hardware, hardware_fault

        scenario, variant, station, controller = (self.scenario, self.variant, self.station,
                                                  self.controller)
        simulator, arm = self.simulator, self._arm
        h = scenario.hardware
        seq = sequencer_of(controller)
        # (the links are opened by Initialize's events: a run's state starts as a fresh build's)
        simulator.get_mutable_context().SetTimeStateAndParametersFrom(self._default)
        start = dict(self._start, wall=time.time())
        start["emulator_seed"] = emulator_seed
        writer = None
        try:  # before the links open: nothing has moved
            writer = _LogWriter(h.log_file)
        except OSError as e:
            if writer is not None:
                writer.close()
            why = str(e) if isinstance(e, LogLockedError) else f"cannot write ({e})"
            raise EpisodeLogError(f"hardware.log_file {h.log_file}: {why}") from None
        done_port = controller.GetOutputPort(CONTROLLER_DONE)

        def session_now(root):
            return arm.emulator_session(arm.GetMyContextFromRoot(root))

        def write_start(root):
            """The `start` line, once: at the first monitor call (the end of Initialize: the arm
            connected, its hello read), else before the `end` line."""
            if "emulator_session" not in start:
                start["emulator_session"] = session_now(root)
                writer.write(start)

        def truth_now(root):
            return {k: (off, st, 1 if st == 0 else 0)
                    for k, (off, st) in arm.truth(arm.GetMyContextFromRoot(root)).items()}

        def monitor(root):
            write_start(root)
            log = seq.get_log(seq.GetMyContextFromRoot(root))
            if len(log.rows) > writer.written:
                truth = truth_now(root)
                for rec in _records(dc.replace(log, rows=log.rows[writer.written:]), truth,
                                    scenario):
                    writer.write({"event": "iteration", **_nan_to_none(dc.asdict(rec))})
                    writer.written += 1  # per row: an interrupt between rows loses or repeats none
            if done_port.Eval(controller.GetMyContextFromRoot(root))[0] > 0.5:
                return EventStatus.ReachedTermination(controller, "controller done")
            return EventStatus.DidNothing()

        simulator.set_monitor(monitor)
        root = simulator.get_mutable_context()
        # (from 0: the hardware diagram applies no simulator_config)
        t_max = root.get_time() + episode_time_limit(scenario, hardware=True)
        fault = ""
        code = ErrorCode.OK  # the fault's ports.ErrorCode, named in its text (README: exit 1)
        interrupted = None  # the KeyboardInterrupt (Ctrl-C, or SIGTERM) that ended it
        lift = False  # a failure mid-episode that the drivers did not see (they lift on their own)
        # The first SIGINT/SIGTERM interrupts the run; any later one, and any during the retreat,
        # the log's end and closing the links, is only recorded: a second Ctrl-C during the
        # retreat once left the tool in the slot with the log unfinished.
        with episode_signals() as guard:
            # record_only() in an inner finally, however the run ends: a signal that lands before
            # it is still this try's KeyboardInterrupt (the retreat follows), and none can raise
            # once an except clause below has begun (one there would escape the retreat).
            try:
                try:
                    simulator.Initialize()
                    simulator.AdvanceTo(t_max)
                finally:
                    guard.record_only()
            # Raised only while connecting (nothing has moved yet): the link-owner check
            # (twin.hardware) cannot fire with this function's one context.
            except HardwareError as e:
                fault, code = str(e), e.code
            except RuntimeError as e:
                fault, lift = f"hardware episode failed: {e}", True
            except KeyboardInterrupt as e:  # (raised by the guard, which records from now on)
                interrupted = e
            except Exception as e:  # anything else (a log write on a full disk, a driver bug)
                fault, lift = f"hardware episode failed: {type(e).__name__}: {e}", True
            rows, outcome, why = [], "fault", fault
            try:
                if interrupted is not None:
                    # Ctrl-C mid-cycle: the arm may be descending. Retreat as a fault does, log the
                    # end, then let the interrupt through.
                    fault = (f"{_interruption(interrupted)}; "
                             f"{arm.abort(arm.GetMyContextFromRoot(root))}")
                elif lift:
                    fault = f"{fault}; {arm.abort(arm.GetMyContextFromRoot(root))}"
                why = fault
                log = seq.get_log(seq.GetMyContextFromRoot(root))
                latched, message = hardware_fault(station, root)
                if not fault and latched != ErrorCode.OK:
                    fault = message
                if code == ErrorCode.OK:
                    code = latched if latched != ErrorCode.OK else log.fault_code
                if not fault and not log.done:
                    # No driver saw a fault, yet the cycle never ended (an arm that never reports
                    # reached, a stalled controller): the tool may be in the slot.
                    fault = (f"episode not finished within {t_max:.0f} s; "
                             f"{arm.abort(arm.GetMyContextFromRoot(root))}")
                rows = _records(log, truth_now(root), scenario)
                monitor(root)  # rows recorded on the last step
                outcome, why = _outcome(log, rows, fault)
            except OSError as e:  # the log cannot take the last rows: the episode still ends
                why = fault or f"hil log {h.log_file}: cannot write ({e})"
            finally:
                close_hardware(station)
            # A rig script branches on the cause: the code's name leads the text (the sequencer's
            # own "arm.status error 3 (SENSOR_LINK) ..." names it already).
            name = ERROR_NAMES.get(int(code)) if code != ErrorCode.OK else None
            if why and name and name not in why:
                why = f"{name}: {why}"
            # the initial offset is known only where the hardware reports ground truth (emulator)
            initial = rows[0].true_offset_mm if rows else math.nan
            session = session_now(root)
            record = HardwareEpisodeRecord(variant=variant, initial_offset_mm=initial,
                                           seed=emulator_seed, outcome=outcome,
                                           insertions=len(rows), iterations=rows, fault=why,
                                           emulator_session=session,
                                           model_sha256=start["model_sha256"])
            said = False
            try:
                write_start(root)  # (where the link never came up)
                writer.write({"event": "end", "outcome": record.outcome,
                              "insertions": record.insertions, "fault": record.fault,
                              "emulator_seed": emulator_seed, "emulator_session": session,
                              "wall": time.time()})
            except OSError as e:
                said = True
                print(f"ffc-twin: error: hil log {h.log_file}: cannot write its end ({e}); the "
                      "episode's rows up to here are in it", file=sys.stderr)
            finally:
                try:  # (a full disk fails the close's flush again: the record is still returned)
                    writer.close()
                except OSError as e:
                    if not said:
                        print(f"ffc-twin: error: hil log {h.log_file}: cannot close it ({e}); the "
                              "episode's rows up to here are in it", file=sys.stderr)
        late = guard.late
        if interrupted is not None or late:
            raise EpisodeInterrupted(record, terminated=_is_termination(interrupted, late))
        return record


def _interruption(e) -> str:
    return ("terminated (SIGTERM)" if getattr(e, "signum", None) == signal.SIGTERM
            else "interrupted by the user")


def _is_termination(interrupted, late) -> bool:
    return getattr(interrupted, "signum", None) == signal.SIGTERM or signal.SIGTERM in late


class _EpisodeSignals:
    """SIGINT/SIGTERM handler of a hardware episode: the first one raises (KeyboardInterrupt,
    or twin.cli's Terminated for SIGTERM) to end the run; after that, or once `record_only()`
    is called, each is appended to `late` instead."""

    def __init__(self):
        self.late = []
        self._raised = False

    def record_only(self):
        self._raised = True

    def __call__(self, signum, frame):
        if self._raised:
            self.late.append(signum)
            return
        self._raised = True
        if signum == signal.SIGTERM:
            from twin.cli import Terminated

            raise Terminated()
        raise KeyboardInterrupt


@contextlib.contextmanager
def episode_signals():
    """`_EpisodeSignals` installed for the block, in the main thread (elsewhere it only
    collects nothing: signals reach the main thread alone). The handlers are swapped with both
    signals blocked, so none lands between two swaps; one arriving then is delivered after
    (during the block) or consumed into `late` (at its end). A signal the process inherited
    as ignored (`nohup`, `cmd &` for SIGINT) stays ignored."""
    from twin.cli_common import INTERRUPTS, signals_blocked

    guard = _EpisodeSignals()
    if threading.current_thread() is not threading.main_thread():
        yield guard
        return
    previous = {}
    with signals_blocked():
        for signum in sorted(INTERRUPTS):
            if signal.getsignal(signum) is not signal.SIG_IGN:
                previous[signum] = signal.signal(signum, guard)
    try:
        yield guard
    finally:
        with signals_blocked():
            while (info := signal.sigtimedwait(INTERRUPTS, 0)) is not None:
                if info.si_signo in previous:
                    guard.late.append(info.si_signo)
            for signum, handler in previous.items():
                signal.signal(signum, handler)


class EpisodeLogError(RuntimeError):
    """The hil log cannot be written before the episode starts (nothing has moved)."""


class EpisodeInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM: `.terminated`) during a hardware episode, after the tool was lifted
    and the log closed; `.record` is the episode so far (outcome "fault" when the signal ended
    the run; a signal that came only while the episode was ending leaves its real outcome)."""

    def __init__(self, record: EpisodeRecord, terminated: bool = False):
        super().__init__(record.fault)
        self.record = record
        self.terminated = terminated


OUTCOME_TEXT = {"correct_stop": "correct stop", "false_stop": "FALSE STOP",
                "no_stop": "no stop within K", "fault": "FAULT",
                UNVERIFIED_STOP: "stop, unverified (no ground truth: correct or false unknown)"}


def format_iteration_table(record: EpisodeRecord) -> str:
    """The study's per-test table (Tables S2-S5): one line per iteration, then the outcome."""
    head = ("iter", "action", "true s", "true e (mm)", "perception", "estimate", "reliability",
            "inserted")
    lines = ["{:>4} {:>6} {:>6} {:>11} {:>10} {:>8} {:>11} {:>8}".format(*head)]
    for r in record.iterations:
        st = "?" if r.true_status == UNKNOWN_STATUS else f"{r.true_status:+d}"
        off = "?" if not math.isfinite(r.true_offset_mm) else f"{r.true_offset_mm:+.3f}"
        rel = "-" if not math.isfinite(r.reliability) else f"{r.reliability:.6f}"
        ins = {1: "yes", 0: "no"}.get(r.inserted, "?")
        lines.append(f"{r.iteration:>4} {r.action:>+6d} {st:>6} {off:>11} {r.perception:>+10d} "
                     f"{r.estimate:>+8d} {rel:>11} {ins:>8}" + ("  stop" if r.stop else ""))
    start = ("" if not math.isfinite(record.initial_offset_mm)
             else f" from {record.initial_offset_mm:+.3f} mm")
    lines.append(f"outcome: {OUTCOME_TEXT[record.outcome]} after {record.insertions} "
                 f"insertion(s){start} ({record.variant})"
                 + (f": {record.fault}" if record.fault else ""))
    return "\n".join(lines)
