"""Scenario section for hardware-in-the-loop (real I/O or the emulator).

Units: SI (m, s, N, rad) unless the name says otherwise. Poses (`home_pose`, the workspace box,
the poses the arm reports) are the tool (FFC tip) pose in the arm controller's own frame, as it
reports it once its TCP is set to the FFC tip: x along the scenario's world x (+x = "right", the
lateral moves u·δ; home x = the nominal slot centre), z up. Heights count only relative to
`home_pose`: a cycle starts there and descends `motion.approach_height + motion.insert_depth`
below it (twin/hardware.py), so home z is wherever that frame puts the tip approach_height above
the housing top. The defaults are such a frame (home z = 2 mm, the descent ending at -1.722 mm,
the box's z -3..20 mm), not the simulated station's world (origin on the PCB top, housing top at
`socket.housing_height`), where the same tip starts at 5.741 mm and bottoms at 2.019 mm: compare
heights within one binding (twin.ports). No `from __future__ import annotations` here.
"""

import dataclasses as dc

# Faults the emulator injects on request (`hil emulator --fault NAME` or the `inject` command).
FAULTS = (
    "sensor_drop",  # serial link closed mid-stroke
    "sensor_stall",  # stream stops mid-stroke, link stays open
    "garbage",  # non-numeric line mid-stroke
    "partial",  # a line with fewer than 3 numbers mid-stroke
    "nan",  # a NaN sample mid-stroke
    "saturated",  # a saturated sample mid-stroke
    "force_spike",  # counts above the force limit (below saturation) mid-stroke
    "arm_reject",  # the arm rejects the stroke's descent command
    "arm_timeout",  # the arm never reaches the descent target
)
EMULATOR_BACKENDS = ("replay", "twin")
# Highest sample rate (Hz) the emulator streams at (`--rate`, hardware.emulator_sample_rate).
# Each sample costs the emulator's single loop some 10-20 µs (noise, formatting, a write to the
# pty) and the host's driver reads it on its next poll: 10 kHz is 220x the real sensor's 45 Hz
# and still leaves the loop most of its time for the arm's requests; 1e8 Hz kept it writing
# samples for seconds between two looks at its sockets and signals.
MAX_EMULATOR_SAMPLE_RATE = 10_000.0


def is_json_number(v) -> bool:
    """A JSON number of the arm protocol (both ends: the driver and the emulator): an int or a
    float, not a bool, which Python counts as an int (NaN/inf pass: callers that need a finite
    number say so)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def loopback_problem(host: str, addresses=None) -> str:
    """'' if `host` is a loopback address, else why not: the one rule of both ends, the
    emulator's listening address (`hil_emulator.check_bind_address`) and the address a run
    connects to (hardware.arm_host, ValidateScenario). The host is judged as written (what
    both ends then use): an IP literal as it is (127.0.0.2 and ::1 are loopback, 0.0.0.0 is
    not) and `localhost` (any case) as loopback, without a look-up; blanks around it are
    refused (the socket takes them as part of the name); any other name, `localhost.`
    included, is resolved (getaddrinfo: a DNS query for a name the hosts file does not have)
    and is loopback only where every address it gives is. `addresses`: the getaddrinfo
    results in hand (the emulator has resolved the name already)."""
    import ipaddress
    import socket

    if not host.strip():
        return "an empty host"
    if host != host.strip():
        return f"blanks around the host name {host!r} (the socket would look them up)"
    name = host
    try:
        return "" if ipaddress.ip_address(name).is_loopback else "not a loopback address"
    except ValueError:
        pass
    if name.lower() == "localhost":
        return ""
    if addresses is None:
        try:
            addresses = socket.getaddrinfo(name, None)
        except (OSError, UnicodeError) as e:  # (UnicodeError: a label IDNA cannot encode)
            return f"the name does not resolve ({e})"
    try:
        remote = [a[4][0] for a in addresses if not ipaddress.ip_address(a[4][0]).is_loopback]
    except ValueError:
        return "not a loopback address (it resolves to an address that is no IP address)"
    if remote or not addresses:
        return f"not a loopback address (it resolves to {', '.join(dict.fromkeys(remote))})"
    return ""


# Smallest positive target_realtime_rate (hardware.*, simulator_config.*; 0 = as fast as
# possible): Drake's Simulator paces itself by sleeping in C++, deaf to SIGINT/SIGTERM, so a rate
# of 1e-9 hung a run for good. 0.01 is a hundredth of real time (a 1.5 s stroke in 2.5 min).
MIN_REALTIME_RATE = 0.01


# Baud rates a serial line can be opened at: Linux's termios defines B50 up to B4000000, and
# pyserial passes a larger number to the kernel as a C int (2**31 overflowed inside the open).
SENSOR_BAUD_RANGE = (50, 4_000_000)


@dc.dataclass
class HardwareConfig:
    # Serial device of the tactile sensor. The emulator links a pseudo-terminal here.
    sensor_device: str = ""
    sensor_baud: int = 115200
    # Arm controller TCP endpoint (JSON lines, twin/hardware.py). Loopback only unless
    # allow_remote is set, for the client and for the emulator's listening address alike.
    arm_host: str = "127.0.0.1"
    arm_port: int = 30010
    allow_remote: bool = False
    # Every blocking read is bounded (s); a motion that takes longer than motion_timeout fails.
    read_timeout: float = 2.0
    motion_timeout: float = 10.0
    # No tactile sample for this long (s) = stalled stream. The real sensor streams at 45 Hz.
    stall_timeout: float = 0.5
    # Unparseable / NaN lines tolerated per stroke before the link counts as garbled.
    max_bad_lines: int = 0
    # A stroke that ends with fewer samples than this lost samples on the way (a stream that
    # restarted, a buffer that overflowed): it is a sensor fault, not perceived. The published
    # strokes have 58-75 samples (45 Hz over the descent); 0 = no check. A rig with a faster
    # descent records fewer: lower it there (the perception model reads the first T samples,
    # its TcnConfig.length, pads shorter strokes, which it was not trained on, and refuses
    # strokes under T/2: 33 samples for the shipped models). A slower
    # stroke has more: it also needs min_sample_fraction of its wall-clock duration ×
    # sensor.sample_rate, and at most that expectation / min_sample_fraction (a faster
    # stream); 0 = neither check; the stream's jitter is a sample or two.
    min_stroke_samples: int = 58
    min_sample_fraction: float = 0.8
    # A stroke whose zeroed counts never reach this magnitude (|[x y z]|, counts) saw no contact:
    # a wrong or unplugged sensor device, or a pad off the FFC. Perceived, such rest noise reads
    # as M and the memory stops falsely. Every published stroke peaks at 55.9 counts or more
    # (M strokes at 79.8 or more), the stream's rest noise at about 12; 0 = no check. The
    # simulated station's perception applies it too (a sensor whose lsb or saturation swallows
    # the stroke is the same fault there).
    min_stroke_peak_counts: float = 30.0
    # Poll period of the I/O drivers (s) and the wall-clock pacing of the hardware diagram
    # (MIN_REALTIME_RATE..1: the drivers keep the rig's wall-clock time and every limit counts
    # sim seconds, so a diagram faster than real time, 0 included, runs out of its limits with
    # the arm mid-cycle; slower only polls less often).
    update_period: float = 0.005
    target_realtime_rate: float = 1.0
    # Safety: tool position box in the controller's frame (m; the descent must end inside it,
    # twin.scenario_fit), joint limits (rad), largest action (regions),
    # tactile force limit from calibrated counts (counts per N, per axis x y z).
    workspace_min: list[float] = dc.field(default_factory=lambda: [-0.004, -0.003, -0.003])
    workspace_max: list[float] = dc.field(default_factory=lambda: [0.004, 0.003, 0.02])
    joint_lower: list[float] = dc.field(default_factory=lambda: [-3.0] * 6)
    joint_upper: list[float] = dc.field(default_factory=lambda: [3.0] * 6)
    max_action_regions: int = 3
    counts_per_newton: list[float] = dc.field(default_factory=lambda: [100.0, 100.0, 100.0])
    max_force: float = 15.0
    # Pose of the tool above the slot where an episode starts and each cycle returns (m, rad;
    # the controller's frame): the tip motion.approach_height above the housing top.
    home_pose: list[float] = dc.field(
        default_factory=lambda: [0.0, 0.0, 0.002, 3.141592653589793, 0.0, 0.0])
    # Emulator (`ffc-twin hil emulator`): backend "replay" (published-format folder) or "twin".
    emulator_backend: str = "replay"
    emulator_data_dir: str = ""
    # Hidden true lateral offset (mm) of the FFC at the start.
    emulator_offset_mm: float = 0.0
    # Sample rate (Hz) of the emulated stream; 0 = sensor.sample_rate, at most
    # MAX_EMULATOR_SAMPLE_RATE. Motion speed factor.
    emulator_sample_rate: float = 0.0
    emulator_speed: float = 1.0
    # Fault injection: one of FAULTS ("" = none), at the fault_stroke-th stroke (1-based).
    fault: str = ""
    fault_stroke: int = 1
    # Log of a `hil run` (JSON lines, one per iteration, written as they happen).
    log_file: str = ""


def hardware_problems(h: HardwareConfig):
    """(field, value, why) for each impossible value; `ValidateScenario` raises on the first."""
    import math

    def finite(v):
        return isinstance(v, (int, float)) and math.isfinite(v)

    for name in ("read_timeout", "motion_timeout", "stall_timeout", "update_period", "max_force",
                 "emulator_speed"):
        v = getattr(h, name)
        if not (finite(v) and v > 0):
            yield f"hardware.{name}", v, "must be a finite number > 0"
    if not (finite(h.target_realtime_rate)
            and MIN_REALTIME_RATE <= h.target_realtime_rate <= 1):
        yield ("hardware.target_realtime_rate", h.target_realtime_rate,
               f"must be {MIN_REALTIME_RATE:g}..1 (1 = real time: the drivers keep the rig's "
               "wall-clock time and every episode limit counts sim seconds, so a diagram run "
               "faster, 0 = as fast as possible included, ran out of its limits with the arm "
               "mid-cycle; below 0.01 Drake's pacing sleeps in C++, deaf to signals)")
    if not finite(h.emulator_offset_mm):
        yield "hardware.emulator_offset_mm", h.emulator_offset_mm, "must be a finite number"
    if not (finite(h.emulator_sample_rate)
            and 0 <= h.emulator_sample_rate <= MAX_EMULATOR_SAMPLE_RATE):
        yield ("hardware.emulator_sample_rate", h.emulator_sample_rate,
               f"must lie in [0, {MAX_EMULATOR_SAMPLE_RATE:g}] Hz (0 = sensor.sample_rate; the "
               "real sensor streams at 45 Hz)")
    for name, size in (("workspace_min", 3), ("workspace_max", 3), ("joint_lower", 6),
                       ("joint_upper", 6), ("counts_per_newton", 3), ("home_pose", 6)):
        v = getattr(h, name)
        if len(v) != size or not all(finite(x) for x in v):
            yield f"hardware.{name}", v, f"needs {size} finite values"
    if len(h.workspace_min) == 3 and len(h.workspace_max) == 3 and any(
            lo >= hi for lo, hi in zip(h.workspace_min, h.workspace_max, strict=True)):
        yield "hardware.workspace_max", h.workspace_max, "must exceed workspace_min on every axis"
    if (len(h.home_pose) == 6 and len(h.workspace_min) == 3 and len(h.workspace_max) == 3
            and all(finite(x) for x in (*h.home_pose, *h.workspace_min, *h.workspace_max))):
        # Every cycle starts at home_pose and the safety check refuses any target outside the
        # box: a home outside it was refused only once the arm was connected.
        out = [i for i in range(3)
               if not h.workspace_min[i] <= h.home_pose[i] <= h.workspace_max[i]]
        if out:
            i = out[0]
            yield ("hardware.home_pose", h.home_pose,
                   f"its {'xyz'[i]} = {h.home_pose[i]:g} m lies outside the workspace box "
                   f"[{h.workspace_min[i]:g}, {h.workspace_max[i]:g}] m "
                   "(hardware.workspace_min/max): the arm would refuse to go home")
    if len(h.joint_lower) == 6 and len(h.joint_upper) == 6 and any(
            lo >= hi for lo, hi in zip(h.joint_lower, h.joint_upper, strict=True)):
        yield "hardware.joint_upper", h.joint_upper, "must exceed joint_lower on every joint"
    if any(c <= 0 for c in h.counts_per_newton if finite(c)):
        yield "hardware.counts_per_newton", h.counts_per_newton, "must be > 0"
    if h.max_action_regions < 1:
        yield "hardware.max_action_regions", h.max_action_regions, "must be >= 1"
    if h.max_bad_lines < 0:
        yield "hardware.max_bad_lines", h.max_bad_lines, "must be >= 0"
    if not (finite(h.min_sample_fraction) and 0 <= h.min_sample_fraction <= 1):
        yield "hardware.min_sample_fraction", h.min_sample_fraction, "must lie in [0, 1]"
    if not (finite(h.min_stroke_peak_counts) and h.min_stroke_peak_counts >= 0):
        yield "hardware.min_stroke_peak_counts", h.min_stroke_peak_counts, "must be >= 0"
    if h.min_stroke_samples < 0:
        yield "hardware.min_stroke_samples", h.min_stroke_samples, "must be >= 0 (0 = no check)"
    if not 0 <= h.arm_port <= 65535:
        yield "hardware.arm_port", h.arm_port, "must be a TCP port 0..65535 (0 = any, emulator)"
    lo, hi = SENSOR_BAUD_RANGE
    if isinstance(h.sensor_baud, bool) or not lo <= h.sensor_baud <= hi:
        yield ("hardware.sensor_baud", h.sensor_baud,
               f"must be a serial baud rate {lo}..{hi} (the sensor streams at 115200)")
    if h.emulator_backend not in EMULATOR_BACKENDS:
        yield "hardware.emulator_backend", h.emulator_backend, f"must be one of {EMULATOR_BACKENDS}"
    if h.fault and h.fault not in FAULTS:
        yield "hardware.fault", h.fault, f"must be '' or one of {', '.join(FAULTS)}"
    if h.fault_stroke < 1:
        yield "hardware.fault_stroke", h.fault_stroke, "must be >= 1 (1 = first stroke)"
