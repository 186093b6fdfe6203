"""The port contract between the controller and a station, sim or hardware.

Both station flavours (`twin.station.MakeStation(scenario, hardware=False|True)`) export exactly
the public ports below; the simulated one adds only ports whose name starts with `truth.`.
The controller subdiagram (sequencer + perception + memory) connects to nothing else, so the
same controller runs against the twin, the hardware emulator or the real rig.

Units are in the comments because they are part of the contract.
"""

import dataclasses as dc

import numpy as np

# --- controller -> station -------------------------------------------------------------------
# [request_seq, lateral_move_mm]: when request_seq exceeds the last accepted one, the arm runs
# one insertion cycle of the study (Fig. 6C): translate laterally by lateral_move_mm (= u·δ,
# + = world +x = "right"), descend (the insertion stroke; the sensor is zeroed at its start),
# ascend. A request_seq of 0 means "no request yet".
ARM_CYCLE_COMMAND = "arm.cycle_command"  # vector, 2

# --- station -> controller -------------------------------------------------------------------
# arm.pose_*: the tool pose in the binding's world frame, x y z (m), r p y (rad). The lateral
# x (world +x = "right") is what both bindings share exactly; the tool frame itself is each
# binding's own: the simulated station's frame T sits on the FFC clamp line (8 mm above the tip
# with the default FFC) with axes parallel to world when the tool points down (r p y = 0), world
# = origin on the PCB top; on hardware it is the arm controller's TCP (set to the FFC tip) in the
# controller's frame, whose height origin is its own: `hardware.home_pose` z is the tip
# motion.approach_height above the housing top there (r p y = (pi, 0, 0) for a TCP whose z
# points down). Compare heights and angles within one binding.
ARM_POSE_COMMANDED = "arm.pose_commanded"  # vector 6: tool pose in world, x y z (m), r p y (rad)
ARM_POSE_MEASURED = "arm.pose_measured"  # vector 6: same layout, measured
ARM_STATE_MEASURED = "arm.state_measured"  # vector 12: joint q (rad) then v (rad/s)
# [completed_seq, phase, busy, error_code]: completed_seq is the request_seq of the last cycle
# that finished; phase is a Phase value. A cycle's stroke series reaches tactile.stroke with
# the cycle's seq: on the twin at the sensor's first sample after the stroke's end, which can
# be up to one sample period (1/sensor.sample_rate) after arm.status reports the cycle complete.
# Readers wait for that seq rather than read the port at completion (the controller waits up
# to MEMORY_TIMEOUT_S; one-cycle readers: twin.station.await_stroke).
ARM_STATUS = "arm.status"  # vector 4
TACTILE_COUNTS = "tactile.counts"  # vector 3: x y z sensor counts, zeroed at stroke start
TACTILE_STROKE = "tactile.stroke"  # abstract StrokeSeries: the last completed stroke's series
STROKE_ACTIVE = "stroke.active"  # vector 1: 1 while the insertion stroke records, else 0

PUBLIC_PORTS = {
    "inputs": (ARM_CYCLE_COMMAND,),
    "outputs": (ARM_POSE_COMMANDED, ARM_POSE_MEASURED, ARM_STATE_MEASURED, ARM_STATUS,
                TACTILE_COUNTS, TACTILE_STROKE, STROKE_ACTIVE),
}

# --- sim-only ground truth -------------------------------------------------------------------
TRUTH_PREFIX = "truth."
TRUTH_OFFSET_MM = "truth.offset_mm"  # vector 1: FFC tip bottom-edge centre - slot centre, world x (mm)
TRUTH_STATUS = "truth.status"  # vector 1: region status s(e) in -n..n
TRUTH_INSERTED = "truth.inserted"  # vector 1: last stroke 1 inserted, 0 blocked, -1 none yet
TRUTH_PAD_DEFORMATION = "truth.pad_deformation"  # vector 6: bushing x y z (m), r p y (rad)
TRUTH_PAD_WRENCH = "truth.pad_wrench"  # vector 6: torque (N·m) then force (N), pad frame
TRUTH_TIP_XZ = "truth.tip_xz"  # vector 2: FFC tip mean x, shallowest corner z (m, world)


class Phase:
    IDLE = 0
    TRANSLATE = 1
    DESCEND = 2
    ASCEND = 3
    FAULT = 9


class ErrorCode:
    OK = 0
    COMMAND_REJECTED = 1  # the arm refused a command (limits, safety)
    MOTION_TIMEOUT = 2  # the arm did not reach a target in time (twin: left its path)
    SENSOR_LINK = 3  # tactile stream dropped, stalled or garbled
    FORCE_LIMIT = 4  # tactile force above the safety limit: stroke aborted, lifted
    ARM_LINK = 5  # arm controller connection lost
    SIM_DIVERGED = 6  # NaN state or penetration beyond bound


ERROR_NAMES = {v: k for k, v in vars(ErrorCode).items() if not k.startswith("_")}
# What an arm error code most likely means, for the messages that report it.
ERROR_HINTS = {
    ErrorCode.COMMAND_REJECTED: "the arm refuses a lateral target beyond arm.max_lateral_mm "
                                "or one its IK cannot reach",
    ErrorCode.MOTION_TIMEOUT: "the arm did not reach its target in time, or, in the twin, "
                              "left its path by more than arm.tracking_tolerance: weak "
                              "arm.kp / arm.kd for the motion.translate_speed / insert_speed "
                              "/ ascend_speed it follows?",
}


def describe_error(code: int) -> str:
    """'2 (MOTION_TIMEOUT: the arm did not reach ...)' for messages naming an arm error."""
    code = int(code)
    hint = ERROR_HINTS.get(code)
    return f"{code} ({ERROR_NAMES.get(code, 'unknown code')}{': ' + hint if hint else ''})"


@dc.dataclass
class StrokeSeries:
    """One insertion stroke's tactile series, as the real sensor delivers it."""

    seq: int = 0  # request_seq of the cycle this stroke belongs to; 0 = none yet
    counts: np.ndarray = dc.field(default_factory=lambda: np.zeros((0, 3)))  # (T, 3) x y z
    t_start: float = 0.0  # s, stroke start (sim or wall clock)
    t_end: float = 0.0


def public_port_names(system) -> dict:
    """{'inputs': set, 'outputs': set} of a system's port names, `truth.*` left out."""
    ins = {system.get_input_port(i).get_name() for i in range(system.num_input_ports())}
    outs = {system.get_output_port(i).get_name() for i in range(system.num_output_ports())}
    return {"inputs": {n for n in ins if not n.startswith(TRUTH_PREFIX)},
            "outputs": {n for n in outs if not n.startswith(TRUTH_PREFIX)}}
