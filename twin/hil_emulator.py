"""Hardware emulator: the arm controller (TCP, protocol v1 of twin/hardware.py) and the tactile
sensor (a pseudo-terminal streaming `x y z` lines), served from one process on loopback.

Backends give the tactile series of each stroke from a hidden true lateral offset that follows
the commanded lateral moves:
- `replay`: a recorded series of the true region, drawn (seeded) from a folder in the published
  format (`index.txt` of `<file> <label>`, one `x y z` sample per line);
- `twin`: the simulated station itself (physics + sensor model), one cycle per stroke.

The arm is a kinematic point: a motion runs at the commanded speed (times `speed`), a descent
below the approach height is a stroke, during which the stroke's series streams at `rate` Hz on
top of a constant raw bias (so the host's zeroing at the stroke start matters); otherwise rest
samples stream (bias + noise). Faults (`hardware_config.FAULTS`) hit the `fault_stroke`-th
stroke. A journal (JSON lines) records commands, strokes and faults for the tests.

Sessions: each client that takes the arm (one at a time) is the next session, 0, 1, ..., told
in its hello reply (`session`). The random draws restart per session from (--seed, session):
the idle noise, the replay's series choice, and the twin's station (started again at the FFC's
current offset for every session after the first, with `twin_station_seed`, as a station built
there would start; built once). What carries over
from one client to the next is the rig's physical state: the arm's pose and the hidden offset.
"""

import contextlib
import dataclasses as dc
import json
import math
import os
import select
import signal
import socket
import sys
import time
import tty
from pathlib import Path

import numpy as np

from twin.cli_common import pid_alive, strict_json
from twin.hardware_config import (
    FAULTS,
    MAX_EMULATOR_SAMPLE_RATE,
    is_json_number,
    loopback_problem,
)
from twin.regions import status_of_offset

PROTOCOL_VERSION = 1  # must equal twin.hardware.PROTOCOL_VERSION (a test checks)
RAW_BIAS = np.array([120.0, -80.0, 40.0])  # counts the real sensor shows before zeroing
# Samples written in one pass of the serve loop before it looks at its sockets, its stop flag
# and --max-seconds again: at the highest --rate (10 kHz) and a pass every few ms, a backlog
# (a suspended process, a slow pass) is worked off a few dozen samples at a time, each pass
# a millisecond or so, so `status` replies and SIGTERM never wait for a second of samples.
MAX_SAMPLES_PER_PASS = 32
# Bytes a client may send without a line end: a request is one short JSON line (~150 bytes; a
# move_to with six poses' digits ~300). A client past this is not speaking the protocol (or
# floods): it is answered BAD_REQUEST and dropped. Unbounded, its buffer grew with every recv,
# each concatenated and split again whole (162 -> 392 MB, each chunk slower than the last).
MAX_REQUEST_BYTES = 4096


def _number(v) -> bool:
    """A finite JSON number (not a bool, which Python counts as an int; not NaN/inf, which
    Python's json reads)."""
    return is_json_number(v) and np.isfinite(v)


def _vector(v, size: int) -> bool:
    return isinstance(v, list) and len(v) == size and all(_number(x) for x in v)


def _json_default(v):
    """numpy numbers as JSON numbers in the journal; anything else as its text."""
    return float(v) if isinstance(v, (np.integer, np.floating)) else str(v)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not JSON (a request's numbers are finite)")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:40]} is beyond a double's range (a request's numbers are "
                         "finite)")
    return value


def parse_request(line: bytes):
    """Request line `line` as JSON, strictly: NaN, Infinity and -Infinity (which Python's json
    reads, and which no other JSON reader takes) and a number beyond a double's range (read
    as inf) are a ValueError. Read leniently, an `id` of NaN came back in the reply and went
    into the journal as bare NaN, neither of them JSON."""
    return json.loads(line, parse_constant=_refuse_constant, parse_float=_finite_float)


def reply_line(reply: dict) -> bytes:
    """A reply as the strict JSON line sent (a non-finite number, were one there, as null)."""
    return (strict_json(reply) + "\n").encode()


class EmulatorError(RuntimeError):
    pass


# Spawn tags of the emulator's own streams. numpy's SeedSequence drops trailing zeros of its
# entropy, so default_rng(seed) is the stream of default_rng([seed, 0, 0, 0]): the twin
# sensor's first noise block (twin/sensor.py, entropy [seed, block, 0, 0]), and a plain
# default_rng(seed) for both streams here once made the idle noise and the replay's series
# choice one bit stream, and the twin backend's idle noise a copy of its own sensor's noise.
# The tags go in the SeedSequence's spawn key, which no entropy list reaches (an entropy
# [seed, TAG] was the sensor's block TAG, 7454 samples·1024 in). Each stream restarts for
# every arm client (session 0, 1, ... of this emulator) from (seed; TAG, session): a run's
# draws are a function of the (seed, session) it records, not of the runs served before it.
IDLE_NOISE_TAG = 0x1D1E
REPLAY_CHOICE_TAG = 0x5E1EC7
TWIN_SESSION_TAG = 0x7A1135


def idle_noise_rng(seed: int, session: int = 0) -> np.random.Generator:
    """The stream of the rest samples' noise (unit normals, scaled by sensor.noise_std)."""
    return np.random.default_rng(
        np.random.SeedSequence(int(seed), spawn_key=(IDLE_NOISE_TAG, int(session))))


def replay_choice_rng(seed: int, session: int = 0) -> np.random.Generator:
    """The stream of the replay backend's choice of a recorded series per stroke."""
    return np.random.default_rng(
        np.random.SeedSequence(int(seed), spawn_key=(REPLAY_CHOICE_TAG, int(session))))


def twin_station_seed(seed: int, session: int = 0) -> int:
    """The seed of the twin backend's station (its sensor noise and actuation error, pure
    functions of that seed and the station's sample / cycle counters) for `session`: the
    emulator's seed for session 0, a 32-bit draw of [seed, TWIN_SESSION_TAG, session] after
    (MakeStation takes one integer)."""
    if not session:
        return int(seed)
    state = np.random.SeedSequence([int(seed), TWIN_SESSION_TAG, int(session)]).generate_state(1)
    return int(state[0])


def check_bind_address(host: str, allow_remote: bool) -> None:
    """Refuse a listening address that does not resolve, and a non-loopback one unless
    explicitly allowed. Resolved with allow_remote too: an unresolvable host went on to
    Meshcat, whose server retried the name for minutes, deaf to SIGTERM. Loopback is
    `hardware_config.loopback_problem`'s rule, the one `hil run`'s hardware.arm_host check
    applies (an address served here is one a run may connect to)."""
    if not host.strip():
        raise EmulatorError(f"cannot listen on {host!r}: an empty host (give a name or "
                            "address, e.g. 127.0.0.1)")
    try:
        infos = socket.getaddrinfo(host, None)
    except (OSError, UnicodeError) as e:  # (UnicodeError: a label IDNA cannot encode)
        raise EmulatorError(f"cannot listen on {host!r}: the name does not resolve ({e})") \
            from None
    if allow_remote:
        return
    problem = loopback_problem(host, infos)
    if problem:
        raise EmulatorError(
            f"refusing to listen on {host!r}: {problem} (use 127.0.0.1, or set "
            f"hardware.allow_remote / --allow-remote to serve other addresses)")


def read_published_folder(folder, n: int = 3, min_length: int = 1,
                          min_length_why: str = "", max_length: int | None = None,
                          max_length_why: str = "") -> dict:
    """{label: [series (L, 3)]} of a published-format folder, read by the project's loader and
    its policy (`perception.data`: CRLF, blank lines, isolated NaN samples repaired by
    interpolation with a RepairWarning naming the file and lines, errors naming file and line).
    A series shorter than `min_length` is refused (`min_length_why`: where it comes from): it
    would stream a stroke the host faults; one longer than `max_length` (None: no ceiling) too,
    named here rather than as the host's fault of the stroke that drew it. (A glitched
    recording was once left out in silence: a label whose every file had one was then "no
    series for status".)"""
    from perception import data as D

    folder = Path(folder)
    bank: dict = {}
    try:
        if not folder.is_dir():
            raise D.DataError(D.folder_not_found(folder))
        # (refused where a `dataset generate --force` swaps the folder meanwhile)
        for sf, label in D.read_labelled_folder(folder, n=n, min_length=min_length,
                                                min_length_why=min_length_why,
                                                max_length=max_length,
                                                max_length_why=max_length_why):
            D.warn_repaired(sf)
            bank.setdefault(label, []).append(sf.values)
    except D.DataError as e:
        raise EmulatorError(f"replay folder: {e}") from None
    if not bank:
        raise EmulatorError(f"replay folder {folder}: no usable series")
    return bank


def host_model_length(scenario) -> tuple[int, str]:
    """(T, where it comes from) of the model the host perceives real strokes with
    (`perception.selection.model_dir_for(scenario, "real")`: perception.model_dir, else the
    packaged recordings' model), read from its saved config without its weights. Not
    perception.length: that is the training setting, and the host's model reads at its own T
    (the shipped model's 66 under a scenario's perception.length: 30 or 100). Where the folder
    cannot be read, perception.length (the host cannot load that model either)."""
    from perception.model import model_length
    from perception.selection import model_dir_for

    model_dir = None
    try:
        model_dir = model_dir_for(scenario, "real")
        return model_length(model_dir), f"the host's model {model_dir}"
    except (OSError, ValueError) as e:  # (ModelError is a ValueError)
        t = scenario.perception.length
        where = f"model {model_dir}" if model_dir else "the host's model"
        return t, f"perception.length ({where} could not be read: {e})"


class ReplayBackend:
    """Each stroke streams a recorded series of the true region of the hidden offset."""

    has_truth = True

    def __init__(self, scenario, folder, offset_mm: float, rng):
        self._r = scenario.regions
        h = scenario.hardware
        # The ceiling is the loaders' (`perception.data.load_dataset`): a recording longer
        # than 2T streams a stroke whose duration fits its sample count, so the host's rate
        # checks pass it and its model reads the first T samples, under half of it.
        t, source = host_model_length(scenario)
        self._bank = read_published_folder(
            folder, self._r.n, min_length=h.min_stroke_samples,
            min_length_why="hardware.min_stroke_samples: the host faults a shorter stroke",
            max_length=2 * t,
            max_length_why=f"the ceiling is twice the series length T = {t} of {source}: the "
                           f"host's model reads only the first {t} samples, under half of "
                           "this series; recorded at a higher sample rate?")
        self.folder = str(Path(folder).resolve())
        missing = [s for s in range(-self._r.n, self._r.n + 1) if s not in self._bank]
        if missing:
            raise EmulatorError(f"replay folder {folder}: no series for status {missing}")
        self._rng = rng
        self.offset_mm = float(offset_mm)
        self.last_choice = None  # (status, index into its series) of the last stroke

    def begin_session(self, seed: int, session: int) -> dict:
        """A new arm client: the series choice restarts from (seed, session)."""
        self._rng = replay_choice_rng(seed, session)
        return {}

    def status(self) -> int:
        return int(status_of_offset(self.offset_mm, self._r.edges_mm, self._r.width_mm,
                                    self._r.n))

    def stroke(self, lateral_move_mm: float) -> np.ndarray:
        self.offset_mm += lateral_move_mm
        choices = self._bank[self.status()]
        i = int(self._rng.integers(len(choices)))
        self.last_choice = (self.status(), i)
        return choices[i]

    def close(self):
        pass


class TwinBackend:
    """Sim-as-hardware: each stroke runs one cycle of the simulated station (physics + sensor
    model) in a worker thread (AdvanceTo releases the GIL, so the stream keeps flowing). A
    stroke is the cycle's own series: the sensor publishes it up to a sample period after
    arm.status completes the cycle, and the backend runs on until its seq is there
    (`twin.station.await_stroke`; EmulatorError, never the previous stroke's counts again)."""

    has_truth = True

    def __init__(self, scenario, offset_mm: float, seed: int):
        from twin import ports

        self._ports = ports
        self._scenario = scenario
        self._kin = None  # twin.station.ArmKinematics, for a restart's start pose
        self._build(offset_mm, seed)
        self._restart_seed = None  # a new session's station seed, restarted at its first stroke

    def _build(self, offset_mm: float, seed: int):
        """The station (physics + sensor, seeded `seed`) with the FFC at `offset_mm`, its
        simulator initialized, its sample and cycle counters at 0. Built once: pydrake never
        frees a diagram holding Python systems (Drake issue #22515), and a station built per
        session kept ~2.7 MB each for the emulator's life; later sessions `_restart` it."""
        from twin.station import MakeStation

        self._station = MakeStation(self._scenario, offset_mm=offset_mm, seed=seed)
        self._start()

    def _start(self, at=None):
        """A new simulator on the station from its defaults (`at(context)` edits the state
        first), initialized, the command fixed at [0, 0] and the cycle count at 0: a session
        starts as a fresh station's first cycle would."""
        from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

        self._sim = Simulator(self._station)
        ApplySimulatorConfig(self._scenario.simulator_config, self._sim)
        self._ctx = self._sim.get_mutable_context()
        if at is not None:
            at(self._ctx)
        self._cmd = self._station.GetInputPort(self._ports.ARM_CYCLE_COMMAND)
        self._cmd.FixValue(self._ctx, [0.0, 0.0])
        self._sim.Initialize()
        self._seq = 0

    def _restart(self, offset_mm: float, seed: int):
        """The station started again as `MakeStation(offset_mm=offset_mm, seed=seed)` starts
        one, without building one: the start pose's IK and the pad's rest pose on the finger
        as the default state of the plant and the joint reference, the primitive's hold at
        the offset in the new context, and the seed of the sensor's noise and the arm's
        actuation error (pure functions of it and the station's sample / cycle counters,
        which restart at 0). A test checks the strokes against a fresh build's."""
        from pydrake.math import RigidTransform

        from twin.primitive import hold_plan, pack_plan
        from twin.scenario import ScenarioError
        from twin.station import Q_GUESS, ArmKinematics, pad_rest_deformation, tool_height

        sc, station = self._scenario, self._station
        offset_mm = float(offset_mm)
        if not np.isfinite(offset_mm) or abs(offset_mm) > sc.arm.max_lateral_mm:
            raise ScenarioError(f"offset_mm = {offset_mm!r}: outside the lateral workspace "
                                f"±arm.max_lateral_mm = ±{sc.arm.max_lateral_mm} mm")
        if self._kin is None:
            self._kin = ArmKinematics(sc)
        z = tool_height(sc)
        q0 = self._kin.solve(np.array([1e-3 * offset_mm, 0.0, z]), Q_GUESS,
                             what="start pose (offset_mm)")
        # MakeStation's defaults, set as it sets them (the same calls, the same state)
        plant = station.GetSubsystemByName("plant")
        plant.SetDefaultPositions(plant.GetFrameByName("tool0").model_instance(), q0)
        X_GP = plant.GetFrameByName("pad_mount").GetFixedPoseInBodyFrame()
        sag = pad_rest_deformation(sc)[0]
        plant.SetDefaultFloatingBaseBodyPose(plant.GetBodyByName("pad"), self._kin.fk_gripper(
            q0).multiply(RigidTransform(X_GP.translation() + [0.0, 0.0, sag])))
        station.GetSubsystemByName("reference_interpolator").configure_default_state(
            np.asarray(q0, dtype=float))
        primitive = station.GetSubsystemByName("primitive")
        # (seeds held by the systems, not their state: InsertionPrimitive, MagneticTactileSensor)
        primitive._seed = int(seed)
        station.GetSubsystemByName("sensor")._seed = int(seed)
        # InsertionPrimitive's initial state: no cycle, x at the offset, holding q0 at z
        hold = np.concatenate([[0.0, 0.0, offset_mm, 0.0, 0.0],
                               pack_plan(hold_plan(q0, offset_mm, z))])

        def at(ctx):
            primitive.GetMyMutableContextFromRoot(ctx).SetDiscreteState(primitive._state, hold)

        self._start(at)

    def begin_session(self, seed: int, session: int) -> dict:
        """A new arm client: after the first, the station starts again (at the FFC's current
        offset, in the worker before the session's first stroke) with
        `twin_station_seed(seed, session)`, its noise and actuation error restarting from
        their first sample and cycle, as a station built there with that seed would. Its
        first client uses the station as built."""
        if session:
            self._restart_seed = twin_station_seed(seed, session)
        return {"station_seed": twin_station_seed(seed, session)}

    @property
    def offset_mm(self) -> float:
        return float(self._station.GetOutputPort(self._ports.TRUTH_OFFSET_MM).Eval(self._ctx)[0])

    def status(self) -> int:
        return int(round(self._station.GetOutputPort(self._ports.TRUTH_STATUS).Eval(self._ctx)[0]))

    def stroke(self, lateral_move_mm: float) -> np.ndarray:
        from twin.station import StationError, await_stroke, cycle_duration

        if self._restart_seed is not None:  # (in the worker thread, as the stroke is)
            seed, self._restart_seed = self._restart_seed, None
            self._restart(self.offset_mm, seed)
        self._seq += 1
        self._cmd.FixValue(self._ctx, [float(self._seq), float(lateral_move_mm)])
        status_port = self._station.GetOutputPort(self._ports.ARM_STATUS)
        t_end = self._ctx.get_time() + cycle_duration(self._scenario, lateral_move_mm) + 1.0
        while self._ctx.get_time() < t_end:
            self._sim.AdvanceTo(min(t_end, self._ctx.get_time() + 0.05))
            status = status_port.Eval(self._ctx)
            if int(status[3]) != 0:
                raise EmulatorError(f"twin backend: station error code "
                                    f"{self._ports.describe_error(status[3])}")
            if int(status[0]) >= self._seq:
                break
        else:
            raise EmulatorError(f"twin backend: cycle {self._seq} did not complete")
        try:  # (published up to a sample period after the completion; never the previous
            # stroke's counts, streamed again as this one's)
            series = await_stroke(self._sim, self._station, self._ctx, self._seq,
                                  self._scenario)
        except StationError as e:
            raise EmulatorError(f"twin backend: {e}") from None
        return np.asarray(series.counts, dtype=float)

    def close(self):
        pass


@dc.dataclass
class Motion:
    motion_id: int
    start: np.ndarray  # pose (6)
    target: np.ndarray
    t0: float
    duration: float
    stuck: bool = False  # injected arm_timeout: never reaches


def _owner_file(link: Path) -> Path:
    """The record of which emulator made `link` ({"pid", "serial"}), beside it."""
    return link.with_name(link.name + ".owner")


def _link_in_use(link: Path, own_pty: str) -> str:
    """Why the existing symlink `link` belongs to a running emulator ("" = a stale link, to
    replace). A dead emulator's link cannot be told by its target alone: Linux hands the freed
    /dev/pts number to the next process that opens a pseudo-terminal (often this emulator, or
    a terminal), so the link's owner record names the process that made it."""
    target = os.readlink(link)
    try:
        owner = json.loads(_owner_file(link).read_text())
        pid, serial = int(owner["pid"]), str(owner["serial"])
    except (OSError, ValueError, KeyError, TypeError):
        owner = None
    if owner is not None and serial == target:
        return f"the sensor of the emulator with pid {pid}" if pid_alive(pid) else ""
    # No record of this link (made by hand, by an older ffc-twin, or after the record's
    # emulator was gone): live only if it leads to a pty that is open and not our own.
    if not link.exists() or os.path.realpath(link) == os.path.realpath(own_pty):
        return ""
    return ("a live device, and no record of an emulator that made it: if no emulator runs, "
            f"remove {link}")


class Emulator:
    def __init__(self, scenario, backend, *, host="127.0.0.1", port=0, serial_link="",
                 rate=0.0, speed=1.0, fault="", fault_stroke=1, journal="", seed=0,
                 allow_remote=False):
        if fault and fault not in FAULTS:
            raise EmulatorError(f"unknown fault {fault!r}; known: {', '.join(FAULTS)}")
        if not (_number(rate) and 0 <= rate <= MAX_EMULATOR_SAMPLE_RATE):
            raise EmulatorError(f"--rate / hardware.emulator_sample_rate = {rate!r}: must lie in "
                                f"[0, {MAX_EMULATOR_SAMPLE_RATE:g}] Hz (0 = sensor.sample_rate)")
        if not (_number(speed) and speed > 0):
            raise EmulatorError(f"--speed / hardware.emulator_speed = {speed!r}: must be a "
                                "finite number > 0")
        if not rate and scenario.sensor.sample_rate > MAX_EMULATOR_SAMPLE_RATE:
            raise EmulatorError(f"sensor.sample_rate = {scenario.sensor.sample_rate:g} Hz, the "
                                "emulator's rate with --rate / hardware.emulator_sample_rate 0, "
                                f"is above the {MAX_EMULATOR_SAMPLE_RATE:g} Hz it streams at: "
                                "give a --rate")
        check_bind_address(host, allow_remote)
        self.s = scenario
        self.backend = backend
        self.rate = rate or scenario.sensor.sample_rate
        self.speed = speed
        self.fault, self.fault_stroke = fault, fault_stroke
        self.seed = int(seed)
        self.rng = idle_noise_rng(seed)
        # Arm clients served (`_begin_session`): the current one's number is `session` (None
        # before the first), told in its hello reply and journalled.
        self.sessions = 0
        self.session = None
        self.home = np.array(scenario.hardware.home_pose, dtype=float)
        self.pose = self.home.copy()
        self.q = np.zeros(6)
        self.motion = None
        self.next_motion_id = 1
        self.strokes = 0
        self.x_at_last_stroke = self.pose[0]
        self.series = None  # the stroke's series being streamed
        self.series_i = 0
        # Samples at the series' end that follow the descent: the twin's stroke holds its dwell
        # at the bottom (and its ascent with motion.stroke_includes_ascent), streamed while the
        # driver dwells (and ascends); a replayed recording ends at the stroke's bottom (0).
        self.series_tail = 0
        self.stalled = False
        self.sensor_dead = False
        self.sensor_gone = ""  # why the sensor is gone (`_drop_sensor`)
        self._ready = None  # serve's ready callback, told again when the sensor is gone
        self._pool = None  # worker thread of the twin backend
        self.motion_error = ""
        self._pending = None  # the twin's stroke being simulated
        self._pending_kind = ""
        self._prepared = None  # a twin stroke simulated ahead, for a descent at _prepared_x
        self._prepared_x = 0.0
        self._x_twin = float(self.home[0])  # where the twin's FFC currently is (commanded x)
        self.stop_flag = False
        self.stop_signal = 0  # the signal that set stop_flag (0: none, or max_seconds)
        # Arm: a TCP server on loopback, bound first: a taken port fails before the serial link
        # is made (a link left behind would point at a closed pseudo-terminal).
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.server = socket.socket(family, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.server.bind((host, port))
            self.server.listen(4)
        except OSError as e:
            self.server.close()
            raise EmulatorError(f"cannot listen on {host}:{port} (--port / hardware.arm_port): "
                                f"{e.strerror or e}") from None
        self.host, self.port = host, self.server.getsockname()[1]
        # Sensor: a pseudo-terminal in raw mode; we keep the slave open so writes never EIO.
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.serial_path = os.ttyname(self.slave)
        self.serial_link = ""
        self._journal = None
        self.journal_path = journal  # (--journal: named in a write's error, `log`)
        made_journal = False  # whether this run created it (removed again, empty, on a failure)
        self.clients: dict = {}  # socket -> receive buffer
        # The client that commands the arm: the first to send while no other holds it. A second
        # controller's moves would interleave with the first's (one arm, two cycles).
        self._arm_owner = None
        try:
            if serial_link:
                link = Path(serial_link)
                if link.is_symlink() or link.exists():
                    if not link.is_symlink():
                        raise EmulatorError(f"--serial-link {link} exists and is not a symlink")
                    if why := _link_in_use(link, self.serial_path):
                        raise EmulatorError(
                            f"--serial-link / hardware.sensor_device {link} is in use (it "
                            f"leads to {os.readlink(link)}, {why}): stop that emulator or give "
                            "another --serial-link")
                    link.unlink()  # a dead emulator's link
                try:
                    link.symlink_to(self.serial_path)
                    try:
                        _owner_file(link).write_text(json.dumps({"pid": os.getpid(),
                                                                 "serial": self.serial_path}))
                    except OSError:
                        link.unlink()  # no link without its record (it would look foreign)
                        raise
                except OSError as e:
                    raise EmulatorError(f"--serial-link / hardware.sensor_device {link}: cannot "
                                        f"make the link ({e.strerror})") from None
                self.serial_link = serial_link
            try:
                if journal:
                    try:
                        self._journal = open(journal, "x")  # noqa: SIM115
                        made_journal = True
                    except FileExistsError:  # appended to
                        self._journal = open(journal, "a")  # noqa: SIM115
            except OSError as e:
                raise EmulatorError(f"--journal {journal}: cannot write ({e.strerror})") from None
            try:
                self._log_line("start", {"backend": type(backend).__name__, "fault": fault,
                                         "fault_stroke": fault_stroke,
                                         "offset_mm": getattr(backend, "offset_mm", None)})
            except OSError as e:  # (a full disk: the open succeeds, the first write fails)
                raise EmulatorError(f"--journal {journal}: cannot write ({e.strerror or e})") \
                    from None
        except BaseException:
            self.close()
            if made_journal:  # an empty journal this run made goes with it (one it appended
                with contextlib.suppress(OSError):  # to stays as it was)
                    if os.path.getsize(journal) == 0:
                        os.unlink(journal)
            raise

    # --- bookkeeping
    def log(self, event, /, **fields):
        """One journal line. `event` is positional-only and the line's own `t` and `event`
        come last: a request's fields are journalled as given, and one named `event` (or `t`)
        once raised a TypeError that ended the emulator; here it is kept as `req_event`. A
        line the journal cannot take (a full disk, a file-size limit) stops the journal, with
        one warning on stderr naming the --journal, and the emulator serves on: it once raised,
        and `handle` (which journals each command first) answered every later request, `stop`
        and `hello` included, BAD_REQUEST, its stderr silent."""
        try:
            self._log_line(event, fields)
        except OSError as e:
            self._stop_journal(e)

    def _stop_journal(self, e: OSError):
        """The journal could not take a line: warn once (a write's error names no file: this
        one is about --journal) and journal no more (a later line would fail the same way, and
        one with a hole before it would mislead the tests that read it)."""
        journal, self._journal = self._journal, None
        if journal is not None:
            with contextlib.suppress(OSError):  # (close's flush of the line it could not take)
                journal.close()
        with contextlib.suppress(OSError, ValueError):  # (a stderr gone too: serve on)
            print(f"ffc-twin hil emulator: warning: --journal {self.journal_path}: cannot "
                  f"write ({e.strerror or e}); journalling stopped, serving on",
                  file=sys.stderr, flush=True)

    def _log_line(self, event, fields):
        """`log`'s work; its OSError as the system raised it."""
        if self._journal is not None:
            fields = {(f"req_{k}" if k in ("t", "event") else k): v for k, v in fields.items()}
            # strict JSON, as every reader of JSON lines takes it (a NaN of the emulator's
            # own as null; a request's were refused by `parse_request`)
            self._journal.write(strict_json({**fields, "t": time.monotonic(), "event": event},
                                            default=_json_default) + "\n")
            self._journal.flush()

    def info(self) -> dict:
        """What `serve`'s ready callback is given. `serial` is None (and `serial_link` "") once
        the sensor is gone (`_drop_sensor`): the pty closed, its number free for another
        process's terminal. `seed` is the emulator's (--seed): its idle noise, the replay's
        series choice and the twin backend's sensor noise; `hil run --emulator-info` records
        it as the episode's `emulator_seed`; each arm client's hello reply tells its
        `session` (0, 1, ...), which the run records as `emulator_session`. `replay_data`: the
        replay backend's folder (absolute; None for the twin), which `hil run` checks against
        its model's training split (a replay of training series is no accuracy test)."""
        return {"pid": os.getpid(), "host": self.host, "arm_port": self.port,
                "serial": None if self.sensor_dead else self.serial_path,
                "serial_link": self.serial_link,
                "protocol": PROTOCOL_VERSION, "backend": type(self.backend).__name__,
                "seed": self.seed, "replay_data": getattr(self.backend, "folder", None)}

    def _drop_sensor(self, why: str):
        """The sensor is gone (an injected sensor_drop, or its pty failing): close the pty,
        remove our --serial-link and tell `serve`'s ready callback (the ready file then says
        `serial`: null). A closed pty's number is handed to the next process that opens one:
        a link or a ready file still naming it led a later `hil run` into a stranger's
        terminal."""
        if self.sensor_dead:
            return
        self.sensor_dead, self.sensor_gone = True, why
        self._close_pty()
        self.serial_link = ""
        self.log("sensor_gone", why=why)
        if self._ready is not None:
            self._ready(self.info())

    def _close_pty(self):
        for fd in (self.master, self.slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        # (-1: a second close must not close the numbers again, which a later socket may hold)
        self.master = self.slave = -1
        self._remove_link()

    def _remove_link(self):
        link = Path(self.serial_link) if self.serial_link else None
        # Only our own link: one another emulator has made since is not ours to remove.
        if link is not None and link.is_symlink() and os.readlink(link) == self.serial_path:
            link.unlink()
            _owner_file(link).unlink(missing_ok=True)

    def close(self):
        for c in list(self.clients):
            c.close()
        self.server.close()
        self._close_pty()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self.backend.close()
        if self._journal is not None:
            # (a line the disk could not take stays in the buffer, and close's flush would
            # raise it again, hiding the error `log` named the journal in)
            with contextlib.suppress(OSError):
                self._journal.close()
            self._journal = None

    def _fault_now(self, name) -> bool:
        return self.fault == name and self.strokes == self.fault_stroke

    # --- arm motion
    def measured_pose(self, now) -> np.ndarray:
        m = self.motion
        if m is None:
            return self.pose
        frac = 1.0 if m.duration <= 0 else min(1.0, (now - m.t0) / m.duration)
        if m.stuck:
            frac = min(frac, 0.5)
        return m.start + frac * (m.target - m.start)

    def reached(self, now) -> bool:
        self._collect_pending()
        m = self.motion
        if m is None:
            return True
        return (not m.stuck and now - m.t0 >= m.duration and self._pending is None
                and (self.series is None
                     or self.series_i >= len(self.series) - self.series_tail))

    def _twin_tail(self) -> int:
        """Samples of a twin stroke after its descent (see `series_tail`), at the sensor's
        rate as the twin recorded them."""
        m, rate = self.s.motion, self.s.sensor.sample_rate
        tail = round(m.settle_time * rate)
        if m.stroke_includes_ascent:
            tail += round((m.approach_height + m.insert_depth) / m.ascend_speed * rate)
        return tail

    def _start_motion(self, target, speed, now) -> int:
        start = self.measured_pose(now)
        dist = float(np.linalg.norm(target[:3] - start[:3]))
        duration = dist / max(speed * self.speed, 1e-9)
        mid = self.next_motion_id
        self.next_motion_id += 1
        self.pose = start
        descend = target[2] < self.home[2] - 0.5 * self.s.motion.approach_height
        stuck = False
        if descend and self.sensor_dead:
            # (the stroke's series would never stream: the descent never reached, and the
            # host saw a MOTION_TIMEOUT naming the arm)
            raise _Reject(f"descent refused: the tactile sensor is gone ({self.sensor_gone}: "
                          "its pseudo-terminal is closed), no stroke can be recorded; start the "
                          "emulator again")
        if descend:
            self.strokes += 1
            move_mm = (start[0] - self.x_at_last_stroke) * 1e3
            self.x_at_last_stroke = start[0]
            if self._fault_now("arm_reject"):
                self.strokes -= 1
                self.log("fault", fault="arm_reject", stroke=self.strokes + 1)
                raise _Reject("injected fault arm_reject: descent refused by the controller")
            stuck = self._fault_now("arm_timeout")
            if isinstance(self.backend, TwinBackend):
                if self._prepared is not None and self._prepared_x == start[0]:
                    # simulated during the translation (see _prepare_twin_stroke)
                    self.series, self.series_i, self._prepared = self._prepared, 0, None
                    self.series_tail = min(self._twin_tail(), len(self.series))
                    duration = max(duration, (len(self.series) - self.series_tail) / self.rate)
                else:  # no translation before: simulate now, rest samples stream meanwhile
                    self._submit_twin(start[0], "stroke")
                    self.series, self.series_i = None, 0
                self.log("stroke_start", stroke=self.strokes, move_mm=move_mm,
                         offset_mm=None if self._pending else self.backend.offset_mm,
                         status=None if self._pending else self.backend.status())
            else:
                self.series = np.asarray(self.backend.stroke(move_mm), dtype=float)
                self.series_i, self.series_tail = 0, 0
                duration = max(duration, len(self.series) / self.rate)
                self.log("stroke_start", stroke=self.strokes, offset_mm=self.backend.offset_mm,
                         status=self.backend.status(), samples=len(self.series),
                         move_mm=move_mm, session=self.session,
                         series=getattr(self.backend, "last_choice", None))
            if stuck:
                self.log("fault", fault="arm_timeout", stroke=self.strokes)
        elif isinstance(self.backend, TwinBackend) and abs(target[2] - start[2]) < 1e-9:
            self._prepare_twin_stroke(float(target[0]))
        self.motion = Motion(mid, start, np.asarray(target, dtype=float), now, duration, stuck)
        return mid

    def _submit_twin(self, x, kind):
        from concurrent.futures import ThreadPoolExecutor

        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1)
        move_mm = (x - self._x_twin) * 1e3
        self._x_twin = x
        self._pending_kind = kind
        self._pending = self._pool.submit(self.backend.stroke, move_mm)

    def _prepare_twin_stroke(self, x):
        """The twin simulates the next stroke (one whole cycle) while the arm translates to x;
        the translation reports `reached` only once that series is ready, so the stroke's
        series streams from the start of the descent, as on the rig. A translation not
        followed by a descent costs the twin one extra insertion at that position."""
        if self._pending is not None:
            return
        if self._prepared is not None and self._prepared_x == x:
            return
        self._prepared, self._prepared_x = None, x
        self._submit_twin(x, "prepare")

    # --- protocol
    def handle(self, req: dict, now) -> dict:
        rid = req.get("id")
        base = {"v": PROTOCOL_VERSION, "id": rid}

        def err(code, message):
            return {**base, "ok": False, "error": {"code": code, "message": message}}

        v = req.get("v")
        if v != PROTOCOL_VERSION or isinstance(v, bool):
            return err("UNSUPPORTED_VERSION", f"protocol {v!r}, server speaks 1")
        cmd = req.get("cmd")
        if not isinstance(cmd, str):
            return err("BAD_REQUEST", f"`cmd` must be a command name (text), got {cmd!r}")
        if cmd != "status":  # status is polled at 200 Hz: not journalled
            self.log("cmd", cmd=cmd, **{k: v for k, v in req.items() if k not in ("v", "id", "cmd")})
        if cmd == "hello":
            # `session` (an added field; protocol 1 clients that do not know it ignore it):
            # with the ready file's seed, what identifies this client's random draws.
            return {**base, "ok": True, "protocol": PROTOCOL_VERSION,
                    "server": "ffc-twin-emulator", "truth": self.backend.has_truth,
                    "session": self.session}
        if cmd == "status":
            reached = self.reached(now)
            pose = self.measured_pose(now)
            if reached and self.motion is not None:
                self.pose = self.motion.target.copy()
                pose = self.pose
            q = self.q + np.concatenate([(pose[:3] - self.home[:3]) * 10.0, np.zeros(3)])
            return {**base, "ok": True, "status": {
                "motion_id": self.motion.motion_id if self.motion else 0,
                "moving": not reached, "reached": reached,
                "pose_commanded": (self.motion.target if self.motion else self.pose).tolist(),
                "pose_measured": pose.tolist(), "q": q.tolist(), "v": [0.0] * 6,
                "error": self.motion_error}}
        if cmd == "move_to":
            pose, speed = req.get("pose"), req.get("speed")
            # (NaN passed `speed <= 0` and gave a NaN duration: the motion never reached)
            if not _vector(pose, 6) or not _number(speed) or speed <= 0:
                return err("BAD_REQUEST", "move_to needs pose [6 finite numbers] and a finite "
                                          f"speed > 0 (m/s), got pose {str(pose)[:80]}, speed "
                                          f"{speed!r}")
            if self.motion is not None and not self.reached(now):
                return err("REJECTED", "busy: a motion is running (send stop first)")
            try:
                mid = self._start_motion(np.asarray(pose, dtype=float), float(speed), now)
            except _Reject as e:
                return err("REJECTED", str(e))
            return {**base, "ok": True, "motion_id": mid}
        if cmd == "move_joints":
            q, speed = req.get("q"), req.get("speed")
            if not _vector(q, 6) or not _number(speed) or speed <= 0:
                return err("BAD_REQUEST", "move_joints needs q [6 finite numbers] (rad) and a "
                                          f"finite speed > 0 (rad/s), got q {str(q)[:80]}, "
                                          f"speed {speed!r}")
            self.q = np.asarray(q, dtype=float)
            mid = self.next_motion_id
            self.next_motion_id += 1
            self.motion = Motion(mid, self.pose.copy(), self.pose.copy(), now, 0.0)
            return {**base, "ok": True, "motion_id": mid}
        if cmd == "stop":
            self.pose = self.measured_pose(now).copy()
            if self.motion is not None:
                self.motion = Motion(self.motion.motion_id, self.pose, self.pose.copy(), now, 0.0)
            self.series = None
            return {**base, "ok": True}
        if cmd == "truth":
            if self._pending is not None:
                return err("REJECTED", "busy: the twin is simulating a stroke")
            return {**base, "ok": True, "offset_mm": self.backend.offset_mm,
                    "status": self.backend.status(), "strokes": self.strokes}
        if cmd == "inject":
            fault, stroke = req.get("fault", ""), req.get("stroke", self.strokes + 1)
            if not isinstance(fault, str) or (fault and fault not in FAULTS):
                return err("BAD_REQUEST", f"unknown fault {fault!r}; known: {', '.join(FAULTS)}"
                                          " ('' = none)")
            if not isinstance(stroke, int) or isinstance(stroke, bool) or stroke < 1:
                return err("BAD_REQUEST", f"inject needs stroke: an integer >= 1 (1-based), got "
                                          f"{str(stroke)[:80]}")
            self.fault, self.fault_stroke = fault, stroke
            return {**base, "ok": True}
        return err("UNKNOWN_COMMAND", f"unknown command {cmd!r}")

    # --- sensor stream
    def _collect_pending(self):
        if self._pending is None or not self._pending.done():
            return
        fut, self._pending = self._pending, None
        try:
            series = np.asarray(fut.result(), dtype=float)
        except Exception as e:  # noqa: BLE001 - reported as the controller's error
            self.motion_error = f"twin backend failed: {e}"
            series = np.zeros((0, 3))
        if self._pending_kind == "stale":
            pass
        elif self._pending_kind == "prepare":
            self._prepared = series
        else:
            self.series, self.series_i = series, 0
            self.series_tail = min(self._twin_tail(), len(series))
        self.log("twin_series", kind=self._pending_kind, offset_mm=self.backend.offset_mm,
                 status=self.backend.status(), samples=len(series))

    def sample_line(self, now) -> bytes | None:
        self._collect_pending()
        noise = self.rng.normal(0.0, 1.0, 3) * np.asarray(self.s.sensor.noise_std)
        if self.series is None or self.series_i >= len(self.series):
            last = self.series[-1] if self.series is not None and len(self.series) else np.zeros(3)
            # The pad stays loaded while the tip is below the housing top: through the dwell
            # at the bottom and the start of the ascent (a driver that zeroed on those samples
            # biased the next stroke), then back to rest.
            below = self.measured_pose(now)[2] < self.home[2] - self.s.motion.approach_height
            held = last if self.motion is not None and below else np.zeros(3)
            value = RAW_BIAS + held + noise
            return ("{:.2f} {:.2f} {:.2f}\r\n".format(*value)).encode()
        i = self.series_i
        self.series_i += 1
        value = RAW_BIAS + self.series[i]
        if self.strokes == self.fault_stroke and i == len(self.series) // 2 and self.fault:
            f = self.fault
            if f in ("sensor_drop", "sensor_stall", "garbage", "partial", "nan", "saturated",
                     "force_spike"):
                self.log("fault", fault=f, stroke=self.strokes, sample=i)
            if f == "sensor_drop":
                self._drop_sensor(f"injected fault sensor_drop at stroke {self.strokes}")
                return None
            if f == "sensor_stall":
                self.stalled = True
                return None
            if f == "garbage":
                return b"#$ ?? garbage\r\n"
            if f == "partial":
                return ("{:.2f} {:.2f}\r\n".format(*value[:2])).encode()
            if f == "nan":
                return b"NaN NaN NaN\r\n"
            if f == "saturated":
                sat = self.s.sensor.saturation
                return f"{sat:.0f} {sat:.0f} {sat:.0f}\r\n".encode()
            if f == "force_spike":
                limit = self.s.hardware.max_force * max(self.s.hardware.counts_per_newton)
                value = RAW_BIAS + np.array([3.0 * limit, 0.0, 0.0])
        return ("{:.2f} {:.2f} {:.2f}\r\n".format(*value)).encode()

    def write_sample(self, now):
        if self.sensor_dead or self.stalled:
            return
        line = self.sample_line(now)
        if line is None:
            return
        try:
            os.write(self.master, line)
        except BlockingIOError:
            pass  # nobody reads: a serial line without flow control drops the sample
        except OSError as e:
            self._drop_sensor(f"pseudo-terminal write failed: {e}")

    # --- main loop
    def serve(self, max_seconds: float = 0.0, ready=None):
        """Serve until the stop flag or `max_seconds`. `ready(info)` is called once serving,
        and again whenever `info()` changes (the sensor gone: `serial` None)."""
        self._ready = ready
        if ready is not None:
            ready(self.info())
        t_end = time.monotonic() + max_seconds if max_seconds > 0 else float("inf")
        period = 1.0 / self.rate
        next_sample = time.monotonic()
        while not self.stop_flag:
            now = time.monotonic()
            if now >= t_end:
                self.log("exit", why="max_seconds")
                break
            # At most MAX_SAMPLES_PER_PASS samples, then the sockets (select's timeout is 0
            # while samples are due); the stop flag and the deadline are looked at per sample.
            for _ in range(MAX_SAMPLES_PER_PASS):
                if now < next_sample or self.stop_flag or time.monotonic() >= t_end:
                    break
                self.write_sample(now)
                next_sample += period
                if now - next_sample > 1.0:  # fell far behind (suspended): resynchronise
                    next_sample = now + period
            socks = [self.server, *self.clients]
            timeout = max(0.0, min(next_sample, t_end) - time.monotonic())
            try:
                readable, _, _ = select.select(socks, [], [], timeout)
            except InterruptedError:
                continue
            for sock in readable:
                if sock is self.server:
                    conn, _ = self.server.accept()
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self.clients[conn] = b""
                    continue
                try:
                    chunk = sock.recv(65536)
                except OSError:
                    chunk = b""
                if not chunk:
                    self._drop_client(sock)
                    continue
                buf = self.clients[sock] + chunk  # (bounded: MAX_REQUEST_BYTES + a recv)
                *lines, buf = buf.split(b"\n")
                self.clients[sock] = buf
                for line in lines:
                    if not line.strip():
                        continue
                    reply = self._reply(line) if self._holds_arm(sock) else self._in_use(line)
                    try:
                        sock.sendall(reply_line(reply))
                    except OSError:
                        break
                if len(buf) > MAX_REQUEST_BYTES:
                    self._drop_flooding_client(sock, buf)

    def _drop_flooding_client(self, sock, buf: bytes):
        """Answer a client that sent more than MAX_REQUEST_BYTES without a line end
        BAD_REQUEST (id null: no request was read) and hang up on it; journalled. Its arm, if
        it held it, is free for the next client."""
        message = (f"over {MAX_REQUEST_BYTES} bytes without a line end (MAX_REQUEST_BYTES): "
                   "a request is one JSON object per line; connection closed")
        reply = self._error_reply(buf[:200], None, "dropped_client", "BAD_REQUEST", message,
                                  pending_bytes=len(buf))
        with contextlib.suppress(OSError):  # (best effort: a flood need not read replies)
            sock.send(reply_line(reply), socket.MSG_DONTWAIT)
        self._drop_client(sock)

    def _drop_client(self, sock):
        del self.clients[sock]
        sock.close()
        if sock is self._arm_owner:
            self._arm_owner = None

    def _holds_arm(self, sock) -> bool:
        """Whether `sock` may command the arm: it holds it, or no connected client does. An
        owner that has hung up (its end-of-file not yet read in this pass) is let go first, so
        a run that starts right after another ended is not refused."""
        owner = self._arm_owner
        if owner is not None and owner is not sock:
            try:
                gone = owner.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
            except BlockingIOError:
                gone = False
            except OSError:
                gone = True
            if gone:
                self._drop_client(owner)
                owner = None
        if owner is None:
            self._arm_owner = owner = sock
            self._begin_session()
        return owner is sock

    def _begin_session(self):
        """A new client holds the arm: the next session. The idle noise and the backend's
        draws restart from (seed, session) (see IDLE_NOISE_TAG): a run against an emulator
        that served others before draws what a run of that session always draws."""
        self.session, self.sessions = self.sessions, self.sessions + 1
        self.rng = idle_noise_rng(self.seed, self.session)
        # A twin stroke simulated for the last client (ahead, or still in the worker) is of
        # its session's station: not streamed to this one.
        self._prepared = None
        if self._pending is not None:
            self._pending_kind = "stale"
        extra = self.backend.begin_session(self.seed, self.session)
        self.log("session", session=self.session, seed=self.seed, **extra)

    def _in_use(self, line: bytes) -> dict:
        """The reply to a client while another holds the arm (every command, hello too: such
        a client fails at connection, before it moves anything)."""
        try:
            req = parse_request(line)
        except (ValueError, RecursionError):  # (RecursionError: nesting beyond the parser's)
            req = None
        try:
            host, port = self._arm_owner.getpeername()[:2]
            holder = f"another client ({host}:{port})"
        except (AttributeError, OSError):
            holder = "another client"
        return self._error_reply(line, req, "refused_client", "IN_USE",
                                 f"{holder} holds the arm: one controller at a time (end the "
                                 "other run first)")

    def _error_reply(self, line: bytes, req, event: str, code: str, message: str, **fields):
        """An error reply to the request `line` (parsed: `req`, None if it is no JSON),
        journalled as `event` with `fields`; it carries the request's id where that is
        JSON-able, else null. A journal that cannot take the line does not stop the reply."""
        rid = req.get("id") if isinstance(req, dict) else None
        try:
            json.dumps(rid, allow_nan=False)
        except (TypeError, ValueError):
            rid = None
        with contextlib.suppress(OSError, ValueError):
            self.log(event, line=line[:200].decode("utf-8", "replace"), **fields)
        return {"v": PROTOCOL_VERSION, "id": rid, "ok": False,
                "error": {"code": code, "message": message}}

    def _reply(self, line: bytes) -> dict:
        """The reply to one request line. Whatever the request holds, the answer is a reply
        (BAD_REQUEST for a line or fields it cannot serve) and the emulator keeps serving: a
        TypeError from a field of the wrong type once ended it with a traceback."""
        req = None
        try:
            req = parse_request(line)
            if not isinstance(req, dict):
                raise ValueError(f"a request is a JSON object, got {type(req).__name__}")
            return self.handle(req, time.monotonic())
        except Exception as e:  # noqa: BLE001 - a bad request must not end the server
            message = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
            return self._error_reply(line, req, "bad_request", "BAD_REQUEST", message[:500],
                                     error=message)


class _Reject(Exception):
    pass


def make_backend(scenario, backend: str, *, data_dir: str, offset_mm: float, seed: int):
    if backend == "replay":
        if not data_dir:
            raise EmulatorError("replay backend needs a data folder (--data or "
                                "hardware.emulator_data_dir)")
        return ReplayBackend(scenario, data_dir, offset_mm, replay_choice_rng(seed))
    if backend == "twin":
        return TwinBackend(scenario, offset_mm, seed)
    raise EmulatorError(f"unknown emulator backend {backend!r} (replay, twin)")


def write_ready_file(path, info: dict):
    """`info` as JSON in `path`, in one piece (`twin.cli_common.write_atomic`): a reader never
    sees a cut file, and a full disk leaves the previous file (or none) and no temporary one
    behind (a fixed `PATH.tmp` once stayed, empty); the OSError names `path`."""
    from twin.cli_common import write_atomic

    write_atomic(path, json.dumps(info) + "\n")


def install_signal_handlers(emulator: Emulator):
    def stop(signum, frame):
        # The command exits as every ffc-twin command does once it has cleaned up: 130 for
        # Ctrl-C, 143 for SIGTERM, 129 for SIGHUP (cmd_hil reads stop_signal).
        emulator.stop_flag = True
        emulator.stop_signal = emulator.stop_signal or signum

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    # The terminal it runs in closed: end as on Ctrl-C (the link and its owner record removed);
    # not under nohup, which runs it with SIGHUP ignored to outlive the terminal.
    if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
        signal.signal(signal.SIGHUP, stop)


class EmulatorProcess:
    """A `ffc-twin hil emulator` child process (context manager): started, waited for (bounded)
    until its ready file appears, and terminated (then killed) on exit. For tests and scripts."""

    def __init__(self, args, workdir, ready_timeout: float = 30.0, max_seconds: float = 120.0):
        import subprocess
        import sys

        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.ready_file = self.workdir / "emulator_ready.json"
        self.journal = self.workdir / "emulator_journal.jsonl"
        if self.ready_file.exists():
            self.ready_file.unlink()
        cmd = [sys.executable, "-m", "twin.cli", "hil", "emulator", "--ready-file",
               str(self.ready_file), "--journal", str(self.journal), "--max-seconds",
               str(max_seconds), *[str(a) for a in args]]
        self._stderr = open(self.workdir / "emulator_stderr.txt", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._stderr)
        deadline = time.monotonic() + ready_timeout
        while not self.ready_file.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                err = (self.workdir / "emulator_stderr.txt").read_text()
                raise EmulatorError(f"emulator did not come up (rc {self.proc.returncode}): "
                                    f"{err[-2000:]}")
            time.sleep(0.05)
        self.info = json.loads(self.ready_file.read_text())

    def events(self, name=None) -> list:
        if not self.journal.exists():
            return []
        rows = [json.loads(line) for line in self.journal.read_text().splitlines() if line]
        return [r for r in rows if name is None or r["event"] == name]

    def kill(self):
        """SIGKILL, as a crash would."""
        self.proc.kill()
        self.proc.wait(10)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except Exception:  # noqa: BLE001 - escalate to SIGKILL whatever went wrong
                self.proc.kill()
                self.proc.wait(5)
        self._stderr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
