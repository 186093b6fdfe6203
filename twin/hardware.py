"""The hardware station: the public ports of twin/ports.py bound to real I/O.

`MakeHardwareStation(scenario)` returns a Diagram with exactly `ports.PUBLIC_PORTS` (no `truth.*`),
so the controller subdiagram of twin/controller.py connects to it as to the simulated station.
Two drivers, both polled by periodic unrestricted updates (every `hardware.update_period` s) and
opened in an initialization event, so building the diagram touches no I/O:

- `SerialTactileSensor`: the tactile sensor on a serial line (pyserial), one sample per line,
  `x y z` counts as in the published recordings (CRLF or LF). The bytes up to the first line end
  after opening are dropped (the port's input flushed, a streaming device's next bytes are the
  tail of a line). It keeps the latest raw sample, zeroes the counts at the start of a stroke on
  the mean of the latest `sensor.zero_samples` rest samples received since the port was opened
  (as the recordings were zeroed; fewer where fewer have arrived; rest = the arm says the pad is
  unloaded, not the samples of the ascent after a stroke, when the pad still presses on the
  FFC), records the stroke's series and publishes it when the stroke ends. Stalled stream (no sample for `stall_timeout` s), dropped link, unparseable/NaN lines,
  a stroke with fewer than `min_stroke_samples` samples or than `min_sample_fraction` of its
  duration × `sensor.sample_rate` (or more than that expectation / `min_sample_fraction`: a
  faster stream), or one that saw no contact (counts below
  `min_stroke_peak_counts`; neither is published) and saturated samples
  are reported on the driver's `hw.tactile_health` port (and as the station's
  fault, `arm.status` error code). The device is opened exclusively (flock): one held by another
  process (a second `hil run`) is a SENSOR_LINK error at connection, and so is one an earlier
  station of this process still holds (never closed: the error says so, and how to free it,
  `close_hardware(station)` or `close_open_hardware()`).
- `ArmCycleDriver`: a TCP client of the arm controller speaking the JSON-lines protocol below. It
  turns each `arm.cycle_command` request into the study's cycle (Fig. 6C) with the simulated
  primitive's timing (twin.primitive): translate by the lateral move, settle `motion.settle_time`,
  descend, dwell `settle_time` at the bottom, ascend, settle; the stroke (tactile recording on)
  is the descent and the dwell (+ the ascent with `motion.stroke_includes_ascent`), and the
  zero's rest samples are those from the end of the ascent to the stroke's start. Every command passes the safety checks
  (workspace box, joint limits, largest action) first; a fault (rejected command, motion timeout,
  sensor fault, force limit, lost link) stops the cycle, lifts the tool where the arm still answers
  and latches `arm.status` = FAULT with an ErrorCode. The message naming the fault is in the
  driver's state (`ArmCycleDriver.fault_message(context)`). On connecting it homes from the
  measured pose: straight up to the home z at `motion.ascend_speed` first where the tool is below
  it (a run killed mid-stroke left it in the slot), then across to `hardware.home_pose`.

The serial port and the arm link are the drivers' (one each per station), not a context's:
one live context per hardware station. Each context holds, in its state, the token of the open
that gave it the links (`link`); a context whose links another context's initialization has
since replaced is refused (HardwareError naming the driver) at its next use of them, not run
over the other context's connection. A reset + re-Initialize of a context opens them anew.

The drivers time the rig by the wall clock; the controller's and the episode's limits count sim
seconds, so the diagram is simulated paced to the wall clock
(`simulator.set_target_realtime_rate(hardware.target_realtime_rate)`, as `run_hardware_episode`
does). The arm driver warns once (`PacingWarning`) when the sim clock runs far ahead of it.

Arm protocol, version 1 (PROTOCOL_VERSION)
------------------------------------------
TCP, UTF-8, one JSON object per line (`\\n`-terminated). The client sends requests
`{"v": 1, "id": <int>, "cmd": <name>, ...}`; the server answers each with exactly one line carrying
the same id: `{"v": 1, "id": <int>, "ok": true, ...}` or
`{"v": 1, "id": <int>, "ok": false, "error": {"code": <CODE>, "message": <text>}}`; `ok` is a JSON
boolean (a reply without one is a garbled reply, an ARM_LINK fault).
Codes: BAD_REQUEST, UNSUPPORTED_VERSION, UNKNOWN_COMMAND, REJECTED (limits, safety, busy),
IN_USE (another client commands the arm: one controller at a time; to every request, hello too).

| cmd | request fields | reply fields |
|---|---|---|
| hello | client (str) | protocol (int), server (str), truth (bool: `truth` available), session (int >= 0, emulators only: this client's number, 0 for its first; absent or null elsewhere) |
| move_to | pose [x y z (m), r p y (rad)], speed (m/s) | motion_id (int); motion starts |
| move_joints | q [6] (rad), speed (rad/s) | motion_id (int) |
| status | - | status: {motion_id, moving, reached, pose_commanded [6], pose_measured [6], q [6], v [6], error (str)} |
| stop | - | halts at the measured pose (reached becomes true) |
| truth | - (emulators only) | offset_mm, status, strokes |
| inject | fault (str), stroke (int) (emulators only) | - |

A motion is complete when `status.reached` is true for the current motion_id. Poses are the tool
(FFC tip) pose in the scenario world frame, as the controller's TCP gives it; the simulated
station reports its clamp-line frame T instead (`twin.ports`: the lateral x is common to both).
"""

import copy
import dataclasses as dc
import errno
import json
import math
import os
import re
import socket
import time
import weakref

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem

from perception.data import parse_number
from perception.system import no_contact
from twin import ports
from twin.hardware_config import is_json_number
from twin.ports import ErrorCode, Phase, StrokeSeries

PROTOCOL_VERSION = 1
ERROR_CODES = ("BAD_REQUEST", "UNSUPPORTED_VERSION", "UNKNOWN_COMMAND", "REJECTED", "IN_USE")

# Internal ports between the two drivers (not exported).
# [stroke_seq, active, aborted, at_rest]: at_rest = the pad is unloaded (the tool at the approach
# height, not just back from a stroke), so the samples then are the ones a zero may average.
STROKE_CONTROL = "hw.stroke_control"
TACTILE_HEALTH = "hw.tactile_health"  # vector 3: [error_code, force_N, samples_this_stroke]


_SENSOR_FAULT = "tactile sensor fault"


class PacingWarning(UserWarning):
    """The hardware diagram's sim clock runs far ahead of the wall clock (not paced to it)."""


class HardwareError(RuntimeError):
    """A hardware fault, with the ports.ErrorCode it maps to. `link_down`: the arm's
    connection itself is gone (closed, reset), so no command can reach it; an ARM_LINK fault
    on a live connection (a late, malformed or non-JSON reply) still has one to stop and lift
    the tool with."""

    def __init__(self, code: int, message: str, *, link_down: bool = False):
        super().__init__(message)
        self.code = code
        self.link_down = link_down


def _link_taken(system, code: int, mine: int, current: int) -> HardwareError:
    """The error for a context whose link (open number `mine`; 0: it opened none) is not the
    open one (`current`): another context of the station opened it since."""
    return HardwareError(code, f"{system.get_name()}: another context opened this link; one "
                               "live context per hardware station (this context's open "
                               f"{mine or 'none'}, the link's {current}: re-Initialize this "
                               "context to take it back)")


def _require_own_link(driver, code: int, mine: int, current: int):
    """Raise unless `driver`'s open link is this context's (`mine`, its latest open, is the
    driver's `current` one); a driver with no open link passes."""
    if driver.is_open() and mine != current:
        raise _link_taken(driver, code, mine, current)


# The drivers of this process that hold a link open (weak: a driver goes with its station; the
# registry keeps none alive). A second open of a sensor this process holds fails as one another
# process holds does (flock is per open file): a notebook cell run again after a Ctrl-C, whose
# station was never closed, was told "another `ffc-twin hil run`" of its own process.
_OPEN_DRIVERS = weakref.WeakSet()

# How to free a link an earlier station of this process holds (in the in-use errors).
_HOLDER_HERE = ("an earlier hardware station in this process holds it (its links never closed: "
                "an episode interrupted before `twin.hardware.close_hardware(station)`, e.g. a "
                "notebook cell run again after Ctrl-C): lift and close that station "
                "(`arm.abort(...)`, then `close_hardware(station)`), or close every link this "
                "process holds with `twin.hardware.close_open_hardware()` (a tool left in the "
                "slot is lifted straight up by the next run's homing)")


def _held_here(driver, holds) -> bool:
    """Whether another open driver of this process, of `driver`'s kind, holds the link
    `holds(other)` says (the same device, the same arm address)."""
    return any(isinstance(d, type(driver)) and d is not driver and d.is_open() and holds(d)
               for d in list(_OPEN_DRIVERS))


def _same_device(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, TypeError, ValueError):
        return False


def close_open_hardware() -> int:
    """Close every hardware link (tactile sensor, arm connection) this process holds open, of
    whatever station; the number closed. For a link an unreachable earlier station still holds
    (a notebook cell re-run after an interrupted episode: its `station` gone with the cell):
    nothing is lifted (that needs the station's context: `ArmCycleDriver.abort`); a tool left
    in the slot is lifted straight up by the next connection's homing."""
    drivers = [d for d in list(_OPEN_DRIVERS) if d.is_open()]
    for driver in drivers:
        driver.close()
    return len(drivers)


# --- pure pieces -----------------------------------------------------------------------------

def parse_sample_line(line: bytes):
    """(counts (3,), "") for a good `x y z` line, else (None, why)."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        return None, f"non-ASCII line {line[:40]!r}"
    fields = text.split()
    if len(fields) != 3:
        return None, f"expected 3 numbers, got {len(fields)} in line {text[:40]!r}"
    try:
        values = np.array([parse_number(f) for f in fields])
    except ValueError:
        return None, f"non-numeric line {text[:40]!r}"
    if not np.all(np.isfinite(values)):
        return None, f"NaN/inf sample {text[:40]!r}"
    return values, ""


def force_from_counts(counts, counts_per_newton) -> float:
    """Magnitude (N) of the tactile force from zeroed counts and the per-axis calibration."""
    f = np.asarray(counts, dtype=float) / np.asarray(counts_per_newton, dtype=float)
    return float(np.linalg.norm(f))


def check_pose_command(pose, hw) -> str:
    """'' if the tool target lies in the workspace box, else why not."""
    p = np.asarray(pose[:3], dtype=float)
    lo, hi = np.asarray(hw.workspace_min), np.asarray(hw.workspace_max)
    if not np.all(np.isfinite(pose)):
        return f"non-finite pose {list(pose)}"
    bad = [i for i in range(3) if not lo[i] <= p[i] <= hi[i]]
    if bad:
        axis = "xyz"[bad[0]]
        return (f"target {axis} = {p[bad[0]]:.6g} m outside the workspace "
                f"[{lo[bad[0]]:.6g}, {hi[bad[0]]:.6g}] (hardware.workspace_min/max)")
    return ""


def check_joints(q, hw) -> str:
    """'' if every joint lies within hardware.joint_lower/upper, else which one does not."""
    for i, (qi, lo, hi) in enumerate(zip(q, hw.joint_lower, hw.joint_upper, strict=True)):
        if not lo <= qi <= hi:
            return f"joint {i} = {qi:.4g} rad outside [{lo}, {hi}] (hardware.joint_lower/upper)"
    return ""


def check_action(lateral_move_mm: float, scenario) -> str:
    """'' if the move is within ±hardware.max_action_regions regions of width δ."""
    limit = scenario.hardware.max_action_regions * scenario.regions.width_mm
    if not math.isfinite(lateral_move_mm) or abs(lateral_move_mm) > limit + 1e-9:
        return (f"lateral move {lateral_move_mm} mm beyond ±{scenario.hardware.max_action_regions}"
                f" regions (±{limit} mm, hardware.max_action_regions)")
    return ""


def _reply_vector(reply: dict, key: str, size: int) -> tuple:
    """reply[key] as a tuple of `size` finite floats; KeyError / TypeError / ValueError naming
    the field otherwise. A NaN pose would make every motion deadline NaN (never passed) and
    the retreat's target NaN."""
    value = reply[key]
    if not isinstance(value, list) or len(value) != size:
        raise ValueError(f"`{key}` must be a list of {size} numbers, got {str(value)[:80]}")
    if not all(is_json_number(v) for v in value):
        raise TypeError(f"`{key}` must hold numbers only, got {str(value)[:80]}")
    if not all(math.isfinite(v) for v in value):
        raise ValueError(f"non-finite {key} {value}")
    return tuple(float(v) for v in value)


# --- the arm client --------------------------------------------------------------------------

class ArmClient:
    """Blocking JSON-lines client of the arm protocol; every read bounded by `timeout` s, and
    every reply line by MAX_REPLY_BYTES."""

    # A reply line is a few hundred bytes (a status: ~600): this many without a line end is
    # no reply of the protocol (another service on the port, a stream that ends no line). Read
    # on until read_timeout, the buffer grew without bound and each recv rescanned all of it.
    MAX_REPLY_BYTES = 65536

    def __init__(self, host: str, port: int, timeout: float):
        self.timeout = timeout
        self._next_id = 1
        self._buf = b""
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as e:
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link: cannot connect to {host}:{port}: {e}",
                                link_down=True) from e
        self._sock.settimeout(timeout)
        self.where = f"{host}:{port}"

    def close(self):
        try:
            self._sock.close()
        except OSError:
            pass

    def request(self, cmd: str, **fields) -> dict:
        """Send one request and wait (bounded) for its reply; raise HardwareError on failure."""
        rid = self._next_id
        self._next_id += 1
        msg = {"v": PROTOCOL_VERSION, "id": rid, "cmd": cmd, **fields}
        try:
            self._sock.sendall((json.dumps(msg) + "\n").encode())
            deadline = time.monotonic() + self.timeout
            while True:
                while b"\n" not in self._buf:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise TimeoutError
                    self._sock.settimeout(left)
                    chunk = self._sock.recv(65536)
                    if not chunk:
                        raise ConnectionError("connection closed by the arm controller")
                    self._buf += chunk
                    if b"\n" not in chunk and len(self._buf) > self.MAX_REPLY_BYTES:
                        head, self._buf = self._buf[:40], b""  # (bounded: dropped)
                        raise ValueError(
                            f"over {self.MAX_REPLY_BYTES} bytes without a line end "
                            f"(ArmClient.MAX_REPLY_BYTES; {head!r}...): not the arm protocol "
                            "(another service on hardware.arm_port?)")
                line, self._buf = self._buf.split(b"\n", 1)
                reply = json.loads(line)
                if not isinstance(reply, dict):
                    raise ValueError(f"reply is not a JSON object: {line[:80]!r}")
                if reply.get("id") == rid:
                    # Only a JSON true is an acceptance: a missing or non-boolean `ok`
                    # ("false", 1) is no reply of the protocol, never taken as done.
                    if not isinstance(reply.get("ok"), bool):
                        raise ValueError(f"reply has no boolean `ok`: {line[:80]!r}")
                    break
        except TimeoutError as e:  # (the late reply, if it comes, is skipped by its id)
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link: no reply to `{cmd}` within {self.timeout} s "
                                f"(hardware.read_timeout) from {self.where}") from e
        except ValueError as e:  # a line that is no JSON object: the connection still stands
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link: garbled reply to `{cmd}` ({self.where}): {e}") from e
        except (OSError, ConnectionError) as e:
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link lost during `{cmd}` ({self.where}): {e}",
                                link_down=True) from e
        if not reply["ok"]:
            err = reply.get("error") or {}
            raise HardwareError(ErrorCode.COMMAND_REJECTED,
                                f"arm rejected `{cmd}`: {err.get('code', '?')}: "
                                f"{err.get('message', '')}")
        return reply


# --- the tactile sensor ----------------------------------------------------------------------

_NO_SAMPLES = np.zeros((0, 3))
_NO_SAMPLES.setflags(write=False)


@dc.dataclass(frozen=True, eq=False)
class TactileState:
    raw: tuple = (0.0, 0.0, 0.0)  # latest raw sample (counts)
    # The current stroke's zero: the mean of `rest_raw` at its start, or, when no rest sample
    # has arrived since the port was opened, the stroke's own first sample (taken at the
    # approach height).
    zero: tuple = (0.0, 0.0, 0.0)
    # The latest `sensor.zero_samples` rest samples (50 by default, as the recordings': their
    # values are whole 1/50 counts; rest = while the arm driver's control says at_rest, so
    # never the unloading ascent), raw counts, read-only (k, 3), k <= zero_samples: fewer only
    # while fewer have arrived. A rolling window across strokes, not restarted at a stroke's
    # start (the ~0.2-0.3 s of rest between two strokes gave 2-14 samples, not 50); emptied
    # only with the whole state when the port is opened (a new connection: the pad's rest
    # may have changed). A fault latches and reads no more samples, so none is averaged after.
    rest_raw: np.ndarray = dc.field(default_factory=lambda: _NO_SAMPLES)
    # The zero is to be the stroke's first sample (no rest sample to average, or none at all:
    # not the (0, 0, 0) placeholder, which would leave the sensor's raw bias in the series).
    zero_pending: bool = False
    # A line end has been seen since the port was opened: before it, the bytes are the tail of
    # a line the device was sending when the input was flushed ("0.10 -80.20 40.30" of
    # "120.10 -80.20 40.30" read as a rest sample gave a zero 120 counts off on x).
    synced: bool = False
    last_sample_wall: float = 0.0  # time.monotonic() of the latest sample
    recording: bool = False
    seq: int = 0  # stroke_seq being recorded
    # Zeroed samples of the current stroke, (k, 3) counts, read-only. An array, not a tuple of
    # tuples: Drake copies abstract state on every update (deepcopy), and a stroke that never
    # ends (an arm that never reports reached) made each copy, hence each poll, O(k) Python
    # objects — 395 polls took 60 s at k ~ 600, the episode's time limit never came.
    samples: np.ndarray = dc.field(default_factory=lambda: _NO_SAMPLES)
    t_start: float = 0.0
    wall_start: float = 0.0  # time.monotonic() at the stroke's start
    bad_lines: int = 0
    error_code: int = ErrorCode.OK
    error: str = ""
    force: float = 0.0
    stroke: StrokeSeries = dc.field(default_factory=StrokeSeries)
    pending: bytes = b""  # bytes after the last newline
    # The driver's open count when this context opened the port (0: never): its token for the
    # handle, which is the driver's (`SerialTactileSensor._check_link`).
    link: int = 0


class SerialTactileSensor(LeafSystem):
    """Tactile sensor on a serial line (or the emulator's pseudo-terminal)."""

    def __init__(self, scenario):
        super().__init__()
        self._hw = scenario.hardware
        self._saturation = scenario.sensor.saturation
        self._zero_samples = int(scenario.sensor.zero_samples)
        self._sample_rate = scenario.sensor.sample_rate  # Hz, the rate the sensor streams at
        self._serial = None  # the open port: an I/O handle, not state
        # Opens so far, the open port's token: the context whose state holds it owns the port
        # (I/O bookkeeping, as the handle: every context shares both).
        self._opens = 0
        # time.monotonic() as the latest open began (I/O bookkeeping, as the handle): the
        # station's first initialization event, where Drake's pacing clock already runs
        # (`ArmCycleDriver`'s pacing check counts from it).
        self.open_started = 0.0
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(TactileState()))
        self._control = self.DeclareVectorInputPort(STROKE_CONTROL, 4)
        self.DeclareVectorOutputPort(ports.TACTILE_COUNTS, 3, self._CalcCounts,
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareAbstractOutputPort(
            ports.TACTILE_STROKE, lambda: AbstractValue.Make(StrokeSeries()), self._CalcStroke,
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort(ports.STROKE_ACTIVE, 1, self._CalcActive,
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort(TACTILE_HEALTH, 3, self._CalcHealth,
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareInitializationUnrestrictedUpdateEvent(self._DoOpen)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._hw.update_period, 0.0, self._DoPoll)

    def _get(self, context) -> TactileState:
        return context.get_abstract_state(self._state_index).get_value()

    def _set(self, state, value: TactileState):
        state.get_mutable_abstract_state(self._state_index).set_value(value)

    def is_open(self) -> bool:
        return self._serial is not None

    def close(self):
        _OPEN_DRIVERS.discard(self)
        if self._serial is not None:
            try:
                self._serial.close()
            except Exception:  # noqa: BLE001 - closing a dead port must not mask the fault
                pass
            self._serial = None

    def _DoOpen(self, context, state):
        import serial

        self.open_started = time.monotonic()
        self.close()
        self._opens += 1
        dev = self._hw.sensor_device
        if not dev:
            raise HardwareError(ErrorCode.SENSOR_LINK,
                                "tactile sensor: hardware.sensor_device is empty")
        try:
            # Exclusive (flock): a second `hil run` on the same sensor split its samples with the
            # first and both failed later with misleading arm faults.
            self._serial = serial.Serial(dev, baudrate=self._hw.sensor_baud, timeout=0,
                                         exclusive=True)
            self._serial.reset_input_buffer()
        except (serial.SerialException, OSError) as e:
            if getattr(e, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK):
                here = _held_here(self, lambda d: _same_device(dev, d._serial.port))
                holder = (_HOLDER_HERE if here else
                          "another process holds it open exclusively (likely another "
                          "`ffc-twin hil run` on this sensor; one episode at a time)")
                raise HardwareError(ErrorCode.SENSOR_LINK,
                                    f"tactile sensor: {dev} is in use: {holder}") from e
            raise HardwareError(ErrorCode.SENSOR_LINK,
                                f"tactile sensor: cannot open {dev}: {e}") from e
        except (ValueError, OverflowError) as e:
            # pyserial refuses a baud rate it cannot give the kernel (ValueError) or one that
            # does not fit a C int (OverflowError); the scenario's check bounds it, a driver
            # built from an edited scenario object may still bring one. The arm is not
            # connected yet: the sensor's own fault, not a lost arm link.
            raise HardwareError(ErrorCode.SENSOR_LINK,
                                f"tactile sensor: cannot open {dev} at hardware.sensor_baud = "
                                f"{self._hw.sensor_baud!r}: {type(e).__name__}: {e}") from e
        _OPEN_DRIVERS.add(self)
        self._set(state, TactileState(last_sample_wall=time.monotonic(), link=self._opens))
        return EventStatus.Succeeded()

    def _check_link(self, s: TactileState):
        """Raise unless the open port is this context's (the latest open was its own)."""
        _require_own_link(self, ErrorCode.SENSOR_LINK, s.link, self._opens)

    def _fail(self, s: TactileState, code: int, why: str) -> TactileState:
        if s.error_code != ErrorCode.OK:
            return s
        return dc.replace(s, error_code=code, error=f"tactile sensor: {why}")

    def _DoPoll(self, context, state):
        import serial

        s = self._get(context)
        # (the control is the arm's step over the interval the samples read now arrived in)
        seq, active, aborted, at_rest = (int(round(v)) for v in self._control.Eval(context))
        now = time.monotonic()
        t = context.get_time()
        # The samples that arrived since the last poll belong to the state before this poll's
        # edge: read them first, so a stroke's last samples are in it and its zero is the
        # latest rest sample (read after the edge, they were dropped or mis-assigned).
        data = b""
        if self._serial is not None and s.error_code == ErrorCode.OK:
            self._check_link(s)
            try:
                data = self._serial.read(65536)
            except (serial.SerialException, OSError) as e:
                self.close()
                s = self._fail(s, ErrorCode.SENSOR_LINK,
                               f"link dropped on {self._hw.sensor_device} ({e})")
        if data:
            s = self._consume(s, s.pending + data, now, bool(at_rest))
        # Stroke edges come from the arm driver; zero at the start, publish at the end.
        if active and not s.recording:
            zero = tuple(s.rest_raw.mean(axis=0).tolist()) if len(s.rest_raw) else s.zero
            s = dc.replace(s, recording=True, seq=seq, samples=_NO_SAMPLES, zero=zero,
                           zero_pending=not len(s.rest_raw), t_start=t, wall_start=now,
                           bad_lines=0, force=0.0)
        elif not active and s.recording and aborted:
            s = dc.replace(s, recording=False, samples=_NO_SAMPLES)  # an aborted stroke is not published
        elif not active and s.recording and (why := self._unfit_stroke(s, now)):
            # Perceived, a stroke with samples missing or rest noise only (read as M) would be
            # a silent wrong answer.
            s = self._fail(dc.replace(s, recording=False), ErrorCode.SENSOR_LINK, why)
        elif not active and s.recording:
            counts = np.array(s.samples, dtype=float)
            s = dc.replace(s, recording=False,
                           stroke=StrokeSeries(seq=s.seq, counts=counts, t_start=s.t_start,
                                               t_end=t))
        if (s.error_code == ErrorCode.OK
                and now - s.last_sample_wall > self._hw.stall_timeout):
            s = self._fail(s, ErrorCode.SENSOR_LINK,
                           f"stream stalled: no sample for {now - s.last_sample_wall:.2f} s "
                           f"(hardware.stall_timeout = {self._hw.stall_timeout} s)")
        self._set(state, s)
        return EventStatus.Succeeded()

    def _unfit_stroke(self, s: TactileState, now: float) -> str:
        """Why the ending stroke must not be perceived ("" = it may): fewer samples than
        hardware.min_stroke_samples, or than min_sample_fraction of what sensor.sample_rate
        gives over its wall-clock duration (samples lost); none at all; or zeroed counts that
        stay below hardware.min_stroke_peak_counts (no contact)."""
        k, h = len(s.samples), self._hw
        expected = (now - s.wall_start) * self._sample_rate
        lost = ""
        if k < h.min_stroke_samples:
            lost = f"fewer than hardware.min_stroke_samples = {h.min_stroke_samples}"
        elif k < h.min_sample_fraction * expected:
            lost = (f"{k / expected:.0%} of the {expected:.0f} that sensor.sample_rate = "
                    f"{self._sample_rate:g} Hz gives (hardware.min_sample_fraction = "
                    f"{h.min_sample_fraction:g})")
        if lost:
            return (f"stroke {s.seq} recorded {k} samples in {now - s.wall_start:.2f} s, {lost}: "
                    f"samples were lost on {h.sensor_device or 'the serial link'}; not perceived")
        # The mirror check: a sensor streaming faster than sensor.sample_rate (another firmware
        # rate, each sample sent twice) puts only the stroke's start in the T samples the model
        # reads, a silent misreading. The same tolerance, inverted, plus the stream's jitter.
        if h.min_sample_fraction > 0 and k > expected / h.min_sample_fraction + 2:
            return (f"stroke {s.seq} recorded {k} samples in {now - s.wall_start:.2f} s, "
                    f"{k / expected:.0%} of the {expected:.0f} that sensor.sample_rate = "
                    f"{self._sample_rate:g} Hz gives: the sensor streams faster than "
                    "sensor.sample_rate (set it to the device's rate; the model reads the first "
                    "samples at that rate); not perceived")
        device = h.sensor_device or "hardware.sensor_device"
        if not k:
            return (f"stroke {s.seq} recorded no samples ({device} sent none during it); "
                    "not perceived")
        if why := no_contact(s.seq, s.samples, h.min_stroke_peak_counts):
            return (f"{why}: a wrong or unplugged sensor device ({device}) or a pad off the "
                    "FFC; not perceived")
        return ""

    # A sample line is about 20 bytes: this many without a line end is not a slow line but a
    # stream the driver cannot split (wrong baud rate, another device, no terminator at all).
    MAX_PENDING = 1024

    def _consume(self, s: TactileState, data: bytes, now: float,
                 at_rest: bool = True) -> TactileState:
        if not s.synced:
            # Dropped up to the first line end after opening: the tail of a line (`synced`).
            # Without one yet, all of it stays pending (no line to split off), bounded below.
            end = re.search(rb"[\r\n]", data)
            if end is not None:
                data, s = data[end.end():], dc.replace(s, synced=True)
        # LF, CRLF or CR-only devices alike; the empty pieces between CR and LF are skipped.
        *lines, rest = re.split(rb"[\r\n]", data)
        if len(rest) > self.MAX_PENDING:
            return self._fail(s, ErrorCode.SENSOR_LINK,
                              f"garbled stream: {len(rest)} bytes without a line end (a wrong "
                              f"baud rate, or a device that ends no line: "
                              f"{bytes(rest[:24])!r}...)")
        new, resting = [], []
        raw, last, bad, force = s.raw, s.last_sample_wall, s.bad_lines, s.force
        zero, zero_pending = s.zero, s.zero_pending
        for line in lines:
            if not line.strip():
                continue
            values, why = parse_sample_line(line)
            if values is None:
                bad += 1
                if bad > self._hw.max_bad_lines:
                    s = self._fail(s, ErrorCode.SENSOR_LINK, f"garbled stream: {why}")
                    break
                if s.recording:
                    # A tolerated bad line is a sample lost at its place: kept as NaN, so
                    # perception repairs it there (perception.data's policy, as for a file);
                    # dropped, every later sample would move one step earlier.
                    new.append(np.full(3, np.nan))
                continue
            last = now
            if np.any(np.abs(values) >= self._saturation):
                s = self._fail(s, ErrorCode.FORCE_LIMIT,
                               f"saturated sample {values.tolist()} (±{self._saturation} counts)")
                break
            raw = tuple(values.tolist())
            if not s.recording:
                if at_rest:
                    resting.append(values)
            else:
                if zero_pending:
                    zero, zero_pending = raw, False
                zeroed = values - np.asarray(zero)
                new.append(zeroed)
                force = max(force, force_from_counts(zeroed, self._hw.counts_per_newton))
        samples, rest_raw = s.samples, s.rest_raw
        if new:
            samples = np.concatenate([samples, np.asarray(new, dtype=float).reshape(-1, 3)])
            samples.setflags(write=False)
        if resting:
            rest_raw = np.concatenate([rest_raw, np.asarray(resting, dtype=float)])[
                -self._zero_samples:]
            rest_raw.setflags(write=False)
        return dc.replace(s, raw=raw, last_sample_wall=last, bad_lines=bad,
                          samples=samples, force=force, pending=rest, zero=zero,
                          zero_pending=zero_pending, rest_raw=rest_raw)

    def _CalcCounts(self, context, output):
        s = self._get(context)
        output.SetFromVector(np.asarray(s.raw) - np.asarray(s.zero))

    def _CalcStroke(self, context, output):
        # A read-only view, not the state's own array: a reader editing its input in place
        # would have edited this driver's state (the simulated sensor builds a fresh one).
        stroke = self._get(context).stroke
        counts = stroke.counts.view()
        counts.setflags(write=False)
        output.set_value(dc.replace(stroke, counts=counts))

    def _CalcActive(self, context, output):
        output.SetFromVector([1.0 if self._get(context).recording else 0.0])

    def _CalcHealth(self, context, output):
        s = self._get(context)
        output.SetFromVector([float(s.error_code), s.force, float(len(s.samples))])

    def fault_message(self, context) -> str:
        return self._get(context).error


# --- the arm cycle driver --------------------------------------------------------------------

# Cycle steps of the driver (finer than ports.Phase, which arm.status reports).
HOMING, IDLE, TRANSLATE, SETTLE, DESCEND_START, DESCEND, DWELL, ASCEND, SETTLE_AFTER, FAULT = \
    range(10)
# Homing from below the home height (a crashed run left the tool in the slot): the vertical
# retreat to the home z that comes before the translation home (HOMING).
HOME_LIFT = 10
# (the simulated primitive reports its settle as TRANSLATE, the dwell as DESCEND and the last
# settle as ASCEND: the same phases at the same times)
_STEP_PHASE = {HOMING: Phase.IDLE, IDLE: Phase.IDLE, TRANSLATE: Phase.TRANSLATE,
               SETTLE: Phase.TRANSLATE, DESCEND_START: Phase.DESCEND, DESCEND: Phase.DESCEND,
               DWELL: Phase.DESCEND, ASCEND: Phase.ASCEND, SETTLE_AFTER: Phase.ASCEND,
               FAULT: Phase.FAULT, HOME_LIFT: Phase.ASCEND}
# The pad is unloaded: at the approach height, the ascent over (HOMING may start anywhere,
# HOME_LIFT starts in the slot).
_AT_REST = (IDLE, TRANSLATE, SETTLE, DESCEND_START, SETTLE_AFTER)


@dc.dataclass(frozen=True)
class ArmState:
    step: int = HOMING
    request_seq: int = 0  # the cycle being run (0 = none)
    completed_seq: int = 0
    motion_id: int = -1
    deadline: float = 0.0  # time.monotonic() by which the current motion must be done
    hold_until: float = 0.0  # time.monotonic() at which a SETTLE / DWELL / SETTLE_AFTER ends
    target: tuple = (0.0,) * 6
    pose_commanded: tuple = (0.0,) * 6
    pose_measured: tuple = (0.0,) * 6
    q: tuple = (0.0,) * 6
    v: tuple = (0.0,) * 6
    error_code: int = ErrorCode.OK
    error: str = ""
    last_poll: float = 0.0
    reached: bool = False  # the current motion_id is complete
    truth: tuple = ()  # (seq, offset_mm, status) per completed stroke, where the server tells
    reports_truth: bool = False  # the server said (hello) it answers `truth` (an emulator)
    # The emulator's number for this client (hello `session`): with its seed, what identifies
    # the run's random draws; None from a real controller.
    emulator_session: int | None = None
    # The driver's connection count when this context connected (0: never): its token for the
    # client, which is the driver's (`ArmCycleDriver._check_link`).
    link: int = 0
    # Sim time and time.monotonic() as the connection began (wall 0: not connected), and
    # whether the sim clock was found running ahead of the wall clock (warned once:
    # `_check_pace`).
    t_connected: float = 0.0
    wall_connected: float = 0.0
    pace_warned: bool = False


class ArmCycleDriver(LeafSystem):
    """Runs each requested insertion cycle on the arm controller over TCP (protocol v1)."""

    IDLE_POLL = 0.1  # s between heartbeat status polls while idle

    def __init__(self, scenario, io_started=None):
        """`io_started`: a callable giving the time.monotonic() at which the station's
        initialization began, if it began before this driver's (the sensor's open: a slow one
        let the paced sim clock catch up at once after it, read as running ahead)."""
        super().__init__()
        self._s = scenario
        self._hw = scenario.hardware
        self._io_started = io_started
        self._client = None  # ArmClient: an I/O handle, not state
        # Connections so far, the open client's token: the context whose state holds it owns
        # the link (I/O bookkeeping, as the handle: every context shares both).
        self._connects = 0
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(ArmState()))
        self._command = self.DeclareVectorInputPort(ports.ARM_CYCLE_COMMAND, 2)
        self._health = self.DeclareVectorInputPort(TACTILE_HEALTH, 3)
        self.DeclareVectorOutputPort(ports.ARM_POSE_COMMANDED, 6,
                                     lambda c, o: o.SetFromVector(self._get(c).pose_commanded),
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort(ports.ARM_POSE_MEASURED, 6,
                                     lambda c, o: o.SetFromVector(self._get(c).pose_measured),
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort(ports.ARM_STATE_MEASURED, 12, self._CalcState,
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort(ports.ARM_STATUS, 4, self._CalcStatus,
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort(STROKE_CONTROL, 4, self._CalcStrokeControl,
            prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareInitializationUnrestrictedUpdateEvent(self._DoConnect)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._hw.update_period, 0.0, self._DoStep)

    def _get(self, context) -> ArmState:
        return context.get_abstract_state(self._state_index).get_value()

    def _set(self, state, value: ArmState):
        state.get_mutable_abstract_state(self._state_index).set_value(value)

    def fault_message(self, context) -> str:
        return self._get(context).error

    def emulator_session(self, context) -> int | None:
        """The session the emulator gave this connection (its hello); None on a real rig or
        before connecting."""
        return self._get(context).emulator_session

    def truth(self, context) -> dict:
        """{seq: (offset_mm, status)} reported by an emulator; empty on real hardware."""
        return {seq: (off, st) for seq, off, st in self._get(context).truth}

    def is_open(self) -> bool:
        return self._client is not None

    def close(self):
        _OPEN_DRIVERS.discard(self)
        if self._client is not None:
            self._client.close()
            self._client = None

    def abort(self, context) -> str:
        """Stop the arm and retreat to the approach height (the user interrupted the episode);
        'tool lifted', or why not."""
        s = self._get(context)
        if self._client is not None and s.link and s.link != self._connects:
            # Its own connection was replaced: the link, and the arm's motion, are another
            # context's. (A context with none, link 0, is the one whose connect was cut short,
            # below: its homing may be under way.)
            return f"no retreat: {_link_taken(self, ErrorCode.ARM_LINK, s.link, self._connects)}"
        if self._client is not None and not s.last_poll:
            # Interrupted inside the connection (its homing move maybe sent, the state still
            # the default): the default pose (zeros) would make the "vertical" retreat a
            # diagonal move with another orientation. Measured first.
            try:
                s = self._poll(s, retreating=True)
            except HardwareError as e:
                return f"retreat failed: {e}"
        return self._lift(s) or "tool lifted"

    def _check_link(self, s: ArmState):
        """Raise unless the open link is this context's (the latest connection was its own)."""
        _require_own_link(self, ErrorCode.ARM_LINK, s.link, self._connects)

    # ports
    def _CalcState(self, context, output):
        s = self._get(context)
        output.SetFromVector(np.concatenate([s.q, s.v]))

    def _CalcStatus(self, context, output):
        s = self._get(context)
        busy = 0.0 if s.step in (IDLE, FAULT) else 1.0
        output.SetFromVector([float(s.completed_seq), float(_STEP_PHASE[s.step]), busy,
                              float(s.error_code)])

    def _stroke_active(self, step: int) -> bool:
        return step in (DESCEND_START, DESCEND, DWELL) or (
            step == ASCEND and self._s.motion.stroke_includes_ascent)

    def _CalcStrokeControl(self, context, output):
        s = self._get(context)
        output.SetFromVector([float(s.request_seq), 1.0 if self._stroke_active(s.step) else 0.0,
                              1.0 if s.step == FAULT else 0.0,
                              1.0 if s.step in _AT_REST else 0.0])

    # I/O
    def _DoConnect(self, context, state):
        # (before connecting, and before the sensor's open where that came first: Drake's
        # pacing counts from Initialize, before the initialization events, and lets the sim
        # clock catch up on a slow open or connection at once)
        wall0 = time.monotonic()
        if self._io_started is not None and 0 < (started := self._io_started()) <= wall0:
            wall0 = started
        self.close()
        self._connects += 1
        self._client = ArmClient(self._hw.arm_host, self._hw.arm_port, self._hw.read_timeout)
        _OPEN_DRIVERS.add(self)
        try:
            hello = self._client.request("hello", client="ffc-twin")
        except HardwareError as e:
            # (an emulator answers a second client IN_USE: where the first is this process's)
            where = (self._hw.arm_host, self._hw.arm_port)
            if "IN_USE" in str(e) and _held_here(
                    self, lambda d: (d._hw.arm_host, d._hw.arm_port) == where):
                raise HardwareError(e.code, f"{e}: {_HOLDER_HERE}") from e
            raise
        if hello.get("protocol") != PROTOCOL_VERSION:
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm speaks protocol {hello.get('protocol')!r}, "
                                f"this client {PROTOCOL_VERSION}")
        truth = hello.get("truth", False)
        if not isinstance(truth, bool):  # ("false", a string, would read as true)
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link: malformed hello reply {str(hello)[:200]}: `truth` "
                                f"must be true or false, got {truth!r}")
        session = hello.get("session")
        if session is not None and (not isinstance(session, int) or isinstance(session, bool)
                                    or session < 0):
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link: malformed hello reply {str(hello)[:200]}: `session` "
                                f"must be an integer >= 0 or null, got {session!r}")
        s = ArmState(reports_truth=truth, emulator_session=session,
                     t_connected=context.get_time(), wall_connected=wall0, link=self._connects)
        try:
            s = self._poll(s)
            s = self._start_homing(s)
        except HardwareError as e:  # connected, but unsafe or failing: latch it, no cycle runs
            s = dc.replace(s, step=FAULT, error_code=e.code, error=f"{e} (at connection)")
        self._set(state, s)
        return EventStatus.Succeeded()

    # m below the home z that counts as "below" (the emulator reports a reached pose exactly;
    # a rig's measured z jitters by a few µm at the home height)
    HOME_Z_TOLERANCE = 5e-5

    def _start_homing(self, s: ArmState) -> ArmState:
        """The first motion after connecting, from the measured pose: with the tool below the
        home z (a run killed mid-stroke left it in the slot), a vertical retreat to the home z
        at motion.ascend_speed (HOME_LIFT; `_step` translates home once it is reached), else
        the move home (HOMING). A straight move home from the slot dragged the FFC sideways
        through the housing."""
        home = tuple(float(v) for v in self._hw.home_pose)
        if s.pose_measured[2] < home[2] - self.HOME_Z_TOLERANCE:
            lift = list(s.pose_measured)
            lift[2] = home[2]
            return self._move(s, lift, self._s.motion.ascend_speed, HOME_LIFT)
        return self._move(s, home, self._s.motion.translate_speed, HOMING)

    def _poll(self, s: ArmState, *, retreating: bool = False) -> ArmState:
        """The arm's status; a malformed reply is an ARM_LINK fault, a controller error or a
        measured joint outside its limits a fault too, except while `retreating` (the retreat
        after a fault only waits for `reached`)."""
        reply = self._client.request("status")
        try:
            st = reply["status"]
            if not isinstance(st, dict):
                raise TypeError(f"`status` must be an object, got {type(st).__name__}")
            # Every field used is checked, not only converted: pose_commanded is the next
            # translation's start (a 5-value one was taken), and float() takes "1" and true.
            s = dc.replace(s, pose_commanded=_reply_vector(st, "pose_commanded", 6),
                           pose_measured=_reply_vector(st, "pose_measured", 6),
                           q=_reply_vector(st, "q", 6), v=_reply_vector(st, "v", 6),
                           last_poll=time.monotonic())
            if not isinstance(st.get("reached"), bool):
                raise TypeError(f"`reached` must be true or false, got {st.get('reached')!r}")
            motion_id = st.get("motion_id")
            if not isinstance(motion_id, int) or isinstance(motion_id, bool):
                raise TypeError(f"`motion_id` must be an integer, got {motion_id!r}")
            error = st.get("error")
            if error is not None and not isinstance(error, str):
                raise TypeError(f"`error` must be text, got {error!r}")
            # A motion is done when the controller reports `reached` for the motion we started.
            reached = st["reached"] and motion_id == s.motion_id
        except (KeyError, TypeError, ValueError) as e:
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link: malformed status reply {str(reply)[:200]}: {e}") from e
        if not retreating:
            why = check_joints(s.q, self._hw)
            if why:
                raise HardwareError(ErrorCode.COMMAND_REJECTED, f"arm: measured {why}")
            if error:
                raise HardwareError(ErrorCode.MOTION_TIMEOUT,
                                    f"arm controller error: {error}")
        return dc.replace(s, reached=reached)

    def _truth(self) -> tuple:
        """(offset_mm, status) of the emulator's `truth` reply, checked: a reply without them
        is a malformed reply (an ARM_LINK fault over a link that still stands), not a
        KeyError that ends the episode as a driver failure."""
        reply = self._client.request("truth")
        offset, status = reply.get("offset_mm"), reply.get("status")
        n = self._s.regions.n
        why = ""
        if not is_json_number(offset) or not math.isfinite(offset):
            why = f"`offset_mm` must be a finite number (mm), got {offset!r}"
        elif (not isinstance(status, int) or isinstance(status, bool)
              or not -n <= status <= n):
            why = f"`status` must be an integer -{n}..{n} (regions.n), got {status!r}"
        if why:
            raise HardwareError(ErrorCode.ARM_LINK,
                                f"arm link: malformed truth reply {str(reply)[:200]}: {why}")
        return float(offset), int(status)

    def _move(self, s: ArmState, pose, speed: float, step: int) -> ArmState:
        why = check_pose_command(pose, self._hw)
        if why:
            raise HardwareError(ErrorCode.COMMAND_REJECTED, f"safety: {why}")
        reply = self._client.request("move_to", pose=[float(v) for v in pose], speed=speed)
        if not isinstance(reply.get("motion_id"), int) or isinstance(reply["motion_id"], bool):
            raise HardwareError(ErrorCode.ARM_LINK, f"arm link: move_to reply without motion_id: "
                                                    f"{str(reply)[:200]}")
        dist = float(np.linalg.norm(np.asarray(pose[:3]) - np.asarray(s.pose_measured[:3])))
        # Bounded wait: the nominal duration plus the configured motion timeout (finite: a
        # NaN deadline is never passed; `_poll` refuses a non-finite pose in the first place).
        nominal = dist / max(speed, 1e-9) if math.isfinite(dist) else 0.0
        deadline = time.monotonic() + nominal + self._hw.motion_timeout
        return dc.replace(s, step=step, motion_id=int(reply["motion_id"]), deadline=deadline,
                          target=tuple(float(v) for v in pose), reached=False)

    LIFT_POLL = 0.02  # s between status polls while waiting for the retreat to be reached

    def _lift(self, s: ArmState) -> str:
        """Stop and retreat to the approach height, waiting (bounded: the nominal duration plus
        hardware.motion_timeout) for the controller to report it reached; '' when it did, else
        why not. A controller that halts when its client disconnects would otherwise leave the
        tool in the slot after a "lifted" that was only commanded."""
        if self._client is None:
            return "arm link down, no retreat"
        try:
            self._client.request("stop")
            pose = list(s.pose_measured)
            pose[2] = float(self._hw.home_pose[2])
            why = check_pose_command(pose, self._hw)
            if why:
                return f"retreat refused by safety: {why}"
            speed = self._s.motion.ascend_speed
            s = self._move(s, pose, speed, ASCEND)
            wait = s.deadline - time.monotonic()
            while True:
                s = self._poll(s, retreating=True)
                if s.reached:
                    return ""
                if time.monotonic() > s.deadline:
                    return (f"retreat commanded but not confirmed within {wait:.1f} s (the arm "
                            "never reported it reached): check the tool is out of the slot")
                time.sleep(self.LIFT_POLL)
        except HardwareError as e:
            return f"retreat failed: {e}"
        except Exception as e:  # noqa: BLE001 - the retreat runs on fault paths: say, not raise
            return f"retreat failed: {type(e).__name__}: {e}"

    # The sim clock may run ahead of the wall clock by this factor, plus PACE_SLACK_S, before
    # `_check_pace` warns: paced (Drake's target realtime rate 1), it never gets ahead.
    PACE_FACTOR = 2.0
    PACE_SLACK_S = 1.0

    def _check_pace(self, context, s: ArmState) -> ArmState:
        """`s`, marked pace_warned after a PacingWarning the first time the sim clock has run
        far ahead of the wall clock since the station began opening its links (the sensor's
        open, else the arm's connect) while the arm is busy. The drivers time
        the rig by the wall clock, every episode limit counts sim seconds (the sequencer's
        wait for a perception, `episode_time_limit`): an unpaced diagram (Drake's default
        target realtime rate 0) can reach its limit with the arm still mid-cycle."""
        if s.pace_warned or not s.wall_connected or s.step in (IDLE, FAULT):
            return s
        sim = context.get_time() - s.t_connected
        wall = time.monotonic() - s.wall_connected
        if sim <= self.PACE_FACTOR * wall + self.PACE_SLACK_S:
            return s
        import warnings

        warnings.warn(f"hardware station: the simulation runs faster than real time ({sim:.1f} "
                      f"sim s in {wall:.1f} s since the station opened its links): the episode's "
                      "time limits, "
                      "in sim seconds, can run out with the arm still mid-cycle. Pace it: "
                      "simulator.set_target_realtime_rate(scenario.hardware"
                      ".target_realtime_rate)", PacingWarning,
                      stacklevel=3)  # (_DoStep, then the caller's AdvanceTo: no C++ frames)
        return dc.replace(s, pace_warned=True)

    def _DoStep(self, context, state):
        s = self._get(context)
        if s.step == FAULT:
            return EventStatus.Succeeded()
        # Raised, not latched as this context's fault: `_on_fault` would stop and lift the arm
        # over the other context's link, from this context's stale pose.
        self._check_link(s)
        s = self._check_pace(context, s)
        try:
            s = self._step(context, s)
        except HardwareError as e:
            s = self._on_fault(s, e)
        self._set(state, s)
        return EventStatus.Succeeded()

    def _on_fault(self, s: ArmState, e: HardwareError) -> ArmState:
        """The latched FAULT state after `e`: the tool stopped and lifted over any connection
        that still stands (a late or garbled reply mid-descent must not leave "descend" the
        arm's last command), the link closed after an ARM_LINK fault."""
        retreat = "arm link down, no retreat" if e.link_down else self._lift(s)
        msg = str(e) + ("; tool lifted" if not retreat else f"; {retreat}")
        if e.code == ErrorCode.ARM_LINK:
            self.close()
        return dc.replace(s, step=FAULT, error_code=e.code, error=msg)

    def _step(self, context, s: ArmState) -> ArmState:
        code, force, _ = self._health.Eval(context)
        if int(code) != ErrorCode.OK:
            raise HardwareError(int(code), self._tactile_message(context))
        if self._stroke_active(s.step) and force > self._hw.max_force:
            raise HardwareError(ErrorCode.FORCE_LIMIT,
                                f"safety: tactile force {force:.3g} N above hardware.max_force "
                                f"= {self._hw.max_force} N; stroke aborted")
        now = time.monotonic()
        moving = s.step in (HOME_LIFT, HOMING, TRANSLATE, DESCEND, ASCEND)
        if moving or now - s.last_poll >= self.IDLE_POLL:
            s = self._poll(s)
        done = moving and s.reached
        if moving and not done and now > s.deadline:
            raise HardwareError(ErrorCode.MOTION_TIMEOUT,
                                f"arm did not reach {[round(v, 6) for v in s.target[:3]]} in time "
                                f"(hardware.motion_timeout = {self._hw.motion_timeout} s)")
        m = self._s.motion
        if s.step == HOME_LIFT and done:  # out of the slot: now across to the home x, y
            home = tuple(float(v) for v in self._hw.home_pose)
            return self._move(s, home, m.translate_speed, HOMING)
        if s.step == HOMING and done:
            return dc.replace(s, step=IDLE)
        if s.step == IDLE:
            seq, move_mm = self._command.Eval(context)
            seq = int(round(seq))
            if seq > max(s.completed_seq, s.request_seq):
                why = check_action(float(move_mm), self._s)
                if why:
                    raise HardwareError(ErrorCode.COMMAND_REJECTED, f"safety: {why}")
                target = list(self._hw.home_pose)
                target[0] = s.pose_commanded[0] + move_mm * 1e-3
                target[1] = s.pose_commanded[1]
                s = dc.replace(s, request_seq=seq)
                return self._move(s, target, m.translate_speed, TRANSLATE)
            return s
        if s.step == TRANSLATE and done:
            return dc.replace(s, step=SETTLE, hold_until=now + m.settle_time)
        if s.step == SETTLE and now >= s.hold_until:
            # Recording starts one update before the descent command, so the zero is taken
            # at rest and the stroke's first sample is not missed.
            return dc.replace(s, step=DESCEND_START)
        if s.step == DESCEND_START:
            target = list(s.target)
            target[2] = float(self._hw.home_pose[2]) - m.approach_height - m.insert_depth
            return self._move(s, target, m.insert_speed, DESCEND)
        if s.step == DESCEND and done:
            return dc.replace(s, step=DWELL, hold_until=now + m.settle_time)
        if s.step == DWELL and now >= s.hold_until:
            target = list(s.target)
            target[2] = float(self._hw.home_pose[2])
            return self._move(s, target, m.ascend_speed, ASCEND)
        if s.step == ASCEND and done:
            truth = s.truth
            if s.reports_truth:
                truth = truth + ((s.request_seq, *self._truth()),)
            return dc.replace(s, step=SETTLE_AFTER, hold_until=now + m.settle_time, truth=truth)
        if s.step == SETTLE_AFTER and now >= s.hold_until:
            return dc.replace(s, step=IDLE, completed_seq=s.request_seq)
        return s

    @staticmethod
    def _tactile_message(context) -> str:
        return _SENSOR_FAULT + " (details from the tactile driver)"


def MakeHardwareStation(scenario, *, name: str = "hardware_station"):
    """The hardware station Diagram: public ports only, drivers opened at initialization.
    The scenario is validated first (ScenarioError naming the field), as by `MakeStation`: a
    NaN `hardware.max_force` made the force check never true. Simulate it paced to the wall
    clock (`simulator.set_target_realtime_rate(scenario.hardware.target_realtime_rate)`):
    the arm driver warns once (PacingWarning) when the sim clock runs far ahead."""
    from twin.scenario import ValidateScenario

    ValidateScenario(scenario)  # (~1.5 ms: MakeStation's check before it is no cost to speak of)
    scenario = copy.deepcopy(scenario)  # (its own: later edits of the caller's object stay out)
    builder = DiagramBuilder()
    sensor = builder.AddNamedSystem("tactile_driver", SerialTactileSensor(scenario))
    # (the sensor first: its open is the station's first initialization event)
    arm = builder.AddNamedSystem(
        "arm_driver", ArmCycleDriver(scenario, io_started=lambda: sensor.open_started))
    builder.Connect(arm.GetOutputPort(STROKE_CONTROL), sensor.GetInputPort(STROKE_CONTROL))
    builder.Connect(sensor.GetOutputPort(TACTILE_HEALTH), arm.GetInputPort(TACTILE_HEALTH))
    builder.ExportInput(arm.GetInputPort(ports.ARM_CYCLE_COMMAND), ports.ARM_CYCLE_COMMAND)
    for port in (ports.ARM_POSE_COMMANDED, ports.ARM_POSE_MEASURED, ports.ARM_STATE_MEASURED,
                 ports.ARM_STATUS):
        builder.ExportOutput(arm.GetOutputPort(port), port)
    for port in (ports.TACTILE_COUNTS, ports.TACTILE_STROKE, ports.STROKE_ACTIVE):
        builder.ExportOutput(sensor.GetOutputPort(port), port)
    diagram = builder.Build()
    diagram.set_name(name)
    return diagram


def hardware_drivers(station):
    """(tactile_driver, arm_driver) of a hardware station, for fault messages and closing."""
    return station.GetSubsystemByName("tactile_driver"), station.GetSubsystemByName("arm_driver")


def hardware_fault(station, root_context):
    """(ErrorCode, message) of a hardware station's latched fault; (OK, '') if none."""
    tactile, arm = hardware_drivers(station)
    a = arm._get(arm.GetMyContextFromRoot(root_context))
    t = tactile._get(tactile.GetMyContextFromRoot(root_context))
    if a.error_code == ErrorCode.OK and t.error_code == ErrorCode.OK:
        return ErrorCode.OK, ""
    # The first fault wins: the arm latches the sensor's fault under a generic message, and a
    # sensor error after an arm fault (e.g. the emulator gone) is a consequence, not the cause.
    from_sensor = a.error_code == ErrorCode.OK or a.error.startswith(_SENSOR_FAULT)
    if t.error_code != ErrorCode.OK and from_sensor:
        retreat = a.error.split("; ", 1)[1] if "; " in a.error else ""
        return t.error_code, t.error + (f"; {retreat}" if retreat else "")
    return a.error_code, a.error


def close_hardware(station):
    """Close both drivers' I/O handles (safe to call twice). Call it however the episode ends
    (`try: ... finally: close_hardware(station)`, after `arm.abort(...)` where it did not end):
    links left open hold the sensor (exclusive) and the arm for the rest of the process, and a
    second station's open then fails as "in use" (`close_open_hardware` frees them)."""
    for driver in hardware_drivers(station):
        driver.close()
