"""Scenario sections of the physical station (arm, gripper, pad, FFC, socket, motion).

Units: SI (m, kg, s, N, rad) unless a field name says otherwise (`_mm`, `_deg`).
World frame: socket slot centre at the origin on the PCB top face, z up, the FFC is inserted
along -z; the FFC's width (and the lateral alignment error) runs along world x, its thickness
along world y. A positive lateral offset means the FFC sits at +x of the slot centre ("right",
positive status R1..Rn, as in the published labels L3..R3 = -3..3).

`station_problems(scenario)` lists the impossible combinations (field, value, why);
`twin.scenario.ValidateScenario` raises on the first one.
"""

import dataclasses as dc
import itertools
import math

# The grip's in-plane roll misalignment (rad): ffc.roll, and the contact surrogate's
# counterpart sensor.surrogate.tilt (twin.sensor_config), each within ±this.
MAX_GRIP_ROLL = 0.1
# Explicit bushing damping (SAP applies the pad's LinearBushingRollPitchYaw at the previous
# state): per axis, b = c·dt/m (c·dt/I for a rotation) removes b of the relative velocity in one
# step. Past 1 the step reverses the velocity (the damper rings instead of damping), and the
# explicit step diverges at b = 2 − k·dt²/(2m) (measured on the default pad: force damping 39
# N·s/m, b = 1.95, diverged; 30 (1.5) ran to a correct stop; torque damping 0.0039 N·m·s/rad,
# 1.95, diverged, 0.003, 1.5, ran). With k·dt²/m <= 1 as well, b <= 1.5 keeps the step's
# stability condition k·dt²/m + 2b <= 4. The defaults: c·dt/m = 0.25, 0.25, 0.5 (force damping
# 5, 5, 10 N·s/m on the 20 g pad at 1 ms) and c·dt/I = 1.0 on each axis (0.002 N·m·s/rad on
# 2e-6 kg·m²): room for a 1.5 ms step (a bound of 1 refused any step over 1 ms, the default
# torque damping exactly on it).
MAX_DAMPING_RATIO = 1.5
# Front/back walls of the housing across the FFC thickness (twin.station._socket_boxes): each
# (housing_depth − slot_gap)/2 thick, at least this (m), as the side walls' 0.5 mm beside the
# slot and chamfers (socket.housing_width).
MIN_SOCKET_WALL = 0.5e-3
# Accepted IK miss: twin.station.ArmKinematics.solve takes a solution up to 10 × the position
# tolerance from its target, and the tracking check (arm.tracking_tolerance) counts that miss
# against the tool; at most half of that bound goes to the IK, the rest is the servo's lag (the
# default gains use up to 0.046 mm of the 0.1 mm), which bounds the motion speeds: the servo
# lags one plant step's travel (`servo_problems`).
IK_ACCEPTED_MISS = 10.0
IK_TRACKING_SHARE = 0.5
# The station monitor's ticks per plant step at most (motion.monitor_period >= time_step / this).
MAX_MONITOR_TICKS_PER_STEP = 10
GRAVITY = 9.81  # m/s² (twin.station.pad_rest_deformation)


@dc.dataclass
class ArmConfig:
    # Drake package URL of the 6-DoF arm model (package `ffc_twin_models`).
    model_url: str = "package://ffc_twin_models/arm/arm6.urdf"
    # Arm base position in world (m); the socket sits in front of the arm.
    base_xyz: list[float] = dc.field(default_factory=lambda: [-0.30, 0.0, -0.10])
    # Joint-level PD tracking gains (per joint, N·m/rad and N·m·s/rad), applied explicitly at the
    # plant step by a native servo (twin.station._add_joint_control): MakeStation rejects gains
    # with kd·h/M_ii ≥ 1.5 or kp·h²/M_ii ≥ 0.5 (M = the arm's mass matrix with the reflected
    # rotor inertias, h = plant_config.time_step), where an explicit PD rings or diverges.
    # The arm's own controller compensates gravity (the arm and gripper model instances have
    # gravity off), as an industrial position-controlled arm does; the pad and FFC (gravity on,
    # 0.2 N) still deflect the PD servo by ~1.4 µm laterally at the tool (no integral term), so
    # an episode starts ~1 µm left of the commanded offset — 0.2 % of δ.
    kp: list[float] = dc.field(
        default_factory=lambda: [2.0e4, 2.0e4, 1.0e4, 2.0e3, 2.0e3, 1.0e3])
    kd: list[float] = dc.field(default_factory=lambda: [400.0, 400.0, 200.0, 40.0, 40.0, 20.0])
    # Inverse kinematics tolerances for the Cartesian waypoints (m, rad): the position's at
    # most tracking_tolerance/20 (the IK accepts 10× it, half the tracking bound), the
    # orientation's at most tracking_tolerance/2 / ffc.free_length (the tip's swing) and 0.1 rad.
    ik_position_tolerance: float = 1.0e-7
    ik_orientation_tolerance: float = 1.0e-6
    # Lateral workspace the primitive accepts around the slot centre (mm).
    max_lateral_mm: float = 6.0
    # The simulated arm's path-following bound (m): a tool farther than this from its commanded
    # position at a poll ends the cycle with MOTION_TIMEOUT, as a real arm's controller faults
    # a motion it cannot follow (weak arm.kp / arm.kd). The default gains stay within 0.05 mm
    # (0.046 mm on a blocked L3 stroke at -1.92 mm, 0.01-0.03 mm elsewhere); 0.1 mm is a fifth
    # of a region. The fault is latched: the station takes no further cycle. It bounds the
    # motion.*_speed too: the servo lags one plant step's travel (`servo_problems`).
    tracking_tolerance: float = 1.0e-4


@dc.dataclass
class GripperConfig:
    # Distance between the tool flange and the FFC clamp line (bottom edge of the pad) (m).
    grasp_offset: float = 0.06
    # Palm + finger mass (kg); carried by the arm's gravity-compensating controller.
    mass: float = 0.35


@dc.dataclass
class PadConfig:
    # LinearBushingRollPitchYaw of the soft elastomer pad, per axis in the pad frame
    # (x axial, + = up against the insertion; y lateral = world +x; z normal, + = into the finger):
    # N/m, N·s/m, N·m/rad, N·m·s/rad. The damping is explicit in SAP as the stiffness is:
    # damping·dt/mass (dt/inertia) <= 1.5 per axis (MAX_DAMPING_RATIO; the defaults 0.25, 0.25,
    # 0.5 and 1.0), and the rest sag (below) must stay under approach_height - lip_height.
    force_stiffness: list[float] = dc.field(default_factory=lambda: [2000.0, 2000.0, 5000.0])
    force_damping: list[float] = dc.field(default_factory=lambda: [5.0, 5.0, 10.0])
    torque_stiffness: list[float] = dc.field(default_factory=lambda: [0.5, 0.5, 0.5])
    torque_damping: list[float] = dc.field(default_factory=lambda: [0.002, 0.002, 0.002])
    # Moving mass of the pad (kg) and its rotational inertia about each axis (kg·m²). Not the
    # real part's: 20 g in the 18 × 10 × 1 mm pad is ~111 g/cm³, some 100× an elastomer skin
    # with its magnetic film and clamp plate. It is numerical mass scaling for SAP, which
    # applies the bushing explicitly: stability needs stiffness·dt²/mass ≲ 1 per axis (checked
    # by `station_problems`), i.e. mass ≥ 5 g for the 5000 N/m normal axis at the 1 ms step.
    # The scaled mass has effects of its own: the pad starts (and rests) sagged by
    # (pad + FFC mass)·g / force_stiffness[0] = 0.098 mm under gravity, which the sensor reads
    # as its rest (twin.station.MakeStation passes it on), and the pad rings at
    # √(k/m)/2π ≈ 50 Hz axially and laterally (80 Hz normal), not at a real pad's kHz.
    mass: float = 0.02
    inertia: float = 2.0e-6
    # Pad size (m): along world x (width), world z (height), world y (thickness).
    size: list[float] = dc.field(default_factory=lambda: [18.0e-3, 10.0e-3, 1.0e-3])


@dc.dataclass
class FfcConfig:
    pins: int = 15
    pitch: float = 1.0e-3
    width: float = 16.0e-3
    thickness: float = 0.3e-3
    # Free length between the clamp line and the tip (m), of which the last `tip_length` is the
    # stiffened contact end (a rigid link).
    free_length: float = 8.0e-3
    tip_length: float = 3.0e-3
    # "chain": `links` bodies (the stiffened tip included) joined by revolute joints about world x
    # (bending in the thickness direction) with RevoluteSpring stiffness (N·m/rad) and damping
    # (N·m·s/rad); "strip": one rigid body.
    model: str = "chain"
    links: int = 4
    bending_stiffness: float = 0.05
    bending_damping: float = 1.0e-4
    # Rotor-like inertia added on each chain joint (kg·m²): RevoluteSpring is explicit in SAP and
    # the real links weigh ~10 mg; keeps stiffness·dt²/inertia ≲ 1 (shared/docs/drake-notes.md).
    joint_inertia: float = 1.0e-7
    density: float = 1400.0
    # Compliant-hydroelastic modulus of the FFC boxes (Pa); the real polyimide is ≈ 2.5e9. A thin
    # compliant box is soft (its pressure field spans half the thickness), so a lower value lets
    # a corner resting just beyond the chamfer edge sink over it and slide into the slot:
    # 1.5e9 gives P_R - P_L ≈ 0.84 mm against the geometric 0.800 mm. It is the stiffest
    # value that ran clean (SAP, 1 ms) on dense offset grids across both edges and random sweeps
    # for both FFC models; 2e9 and 2.5e9 each diverged (the tip driven through a wall) at a few
    # edge offsets.
    hydroelastic_modulus: float = 1.5e9
    friction: float = 0.3
    # SAP's dissipation of the FFC boxes' contacts, `material/relaxation_time` (s): SAP damps a
    # contact as k·(φ + τ·φ̇) with τ the SUM of the two geometries' times (measured: moving
    # 0.1 s from one to the other leaves the forces bit-identical), so this enters the
    # connector's grip (socket.contact_relaxation_time) and the wall contacts alike. Default:
    # Drake's DefaultProximityProperties value, the one every fit ran with.
    relaxation_time: float = 0.1
    # In-plane roll misalignment of the grip (rad, + lowers the right (+x) corner by about
    # width/2·roll): the FFC is clamped turned about world y, its tip centre still under the
    # tool. The surrogate's counterpart, fitted to the recordings, is sensor.surrogate.tilt
    # (3.656e-5 rad by default).
    roll: float = 0.0


@dc.dataclass
class SocketConfig:
    # Slot width = FFC width + clearance; clearance is the study's δ = 0.5 mm.
    clearance: float = 0.5e-3
    # Entry chamfer lead-in per side (m, horizontal) and its depth (m, vertical).
    chamfer: float = 0.15e-3
    chamfer_depth: float = 0.3e-3
    # Usable slot depth below the housing top (m): the stroke (motion.insert_depth) and the
    # contact pads must end within it. No floor is built there: the slot runs through the
    # housing (housing_height) onto the PCB, which is drawn but not in contact.
    slot_depth: float = 3.0e-3
    # Slot opening across the FFC thickness (world y, m).
    slot_gap: float = 0.7e-3
    # Housing outer size (m) around the slot: x, y, z.
    housing_width: float = 22.0e-3
    housing_depth: float = 4.0e-3
    housing_height: float = 3.0e-3
    pcb_thickness: float = 1.6e-3
    friction: float = 0.3
    # "rigid" or "compliant" hydroelastic socket.
    compliance: str = "rigid"
    hydroelastic_modulus: float = 5.0e8
    # SAP relaxation time (s) of the housing's geometry (walls, chamfers, lips), rigid or
    # compliant: it adds to ffc.relaxation_time in a wall contact (both 0: a blocked stroke's
    # peak pad force at +1.5 mm drops 0.35 %). Default: Drake's, the value the fits ran with.
    relaxation_time: float = 0.1
    # Raised housing lip (m): a box on the housing top beyond each slot wall, from where the FFC
    # corner lands when the offset is `lip_distance` beyond the geometric insertable-region edge
    # (|x| = slot/2 + chamfer + lip_distance) out to the housing side, `lip_height` tall; a
    # blocked stroke far from the slot stands on it and meets the obstacle earlier. 0 = no lip.
    # Defaults: the surrogate's step (sensor.surrogate.step_distance, step_height) as calibrated
    # before the physics recalibration of f79f024 refitted it (0.873 mm, 0.278 mm now); the
    # physics study's figures are measured with these.
    lip_height: float = 0.646e-3
    lip_distance: float = 1.341e-3
    # The connector's contacts: spring beams in the slot that grip the FFC once its tip is
    # `contact_depth` (m) below the housing top, narrowing the gap across the FFC thickness to
    # `contact_gap` (m; less than the FFC's: the beams' preload) over `contact_length` (m, the
    # beams' contact bumps). Two compliant-hydroelastic pads (front and back, the slot's width),
    # modulus `contact_modulus` (Pa), friction `contact_friction`, SAP relaxation time
    # `contact_relaxation_time` (s): an aligned insertion meets an axial force that grows as the
    # FFC slides in, as the recordings' M strokes do (x rises a few samples after a blocked
    # stroke's onset). contact_gap >= slot_gap: no contacts.
    # The grip is mostly dissipation, not the beams' stiffness: SAP's contact force is
    # k·(φ + τ·φ̇) (Kelvin–Voigt), τ = contact_relaxation_time + ffc.relaxation_time (SAP adds
    # the two geometries' times) = 0.2 s by default. At the default speed (2.5 mm/s) the pads'
    # peak normal force is 0.74 N, 0.14 N with both times 0: about 80 % of the grip is the
    # speed-proportional term (0.45 / 0.74 / 1.18 N at motion.insert_speed 1.25 / 2.5 / 5 mm/s,
    # 0.14 N at each with τ = 0), so the M strokes' axial rise scales with motion.insert_speed.
    # contact_modulus was fitted with these times at Drake's default 0.1 s each (set implicitly
    # then); changing a time, or the speed, needs a refit of these fields.
    # Defaults: fitted to the recordings' mean M trace (x, samples 40-66: rms 8.7 counts; a
    # grid over depth 0.15-0.35 mm, length 0.15-0.6 mm, modulus 6e4-1e6 Pa, 4 strokes each).
    contact_depth: float = 0.25e-3
    contact_gap: float = 0.25e-3
    contact_length: float = 0.15e-3
    contact_modulus: float = 2.0e5
    contact_friction: float = 0.3
    contact_relaxation_time: float = 0.1


@dc.dataclass
class MotionConfig:
    # The study's cycle (Fig. 6C): translate by u·δ, insert (descend), ascend.
    # Tip height above the housing top before/after a stroke, and the descent below it (m):
    # the recorded rig's stroke (sensor.surrogate.approach_height / insert_depth, fitted by
    # `ffc-twin calibrate`).
    approach_height: float = 2.741e-3
    insert_depth: float = 0.981e-3
    # Speeds (m/s). The stroke (descent + dwell) of 3.722 mm at 2.5 mm/s lasts ~1.54 s, ~69
    # samples at 45 Hz, like the published series (62-75 samples; perception uses T = 66).
    # Each at most (1 - IK_TRACKING_SHARE) · arm.tracking_tolerance / plant_config.time_step
    # (0.05 m/s for the defaults): the arm's servo lags one plant step's travel.
    insert_speed: float = 2.5e-3
    ascend_speed: float = 10.0e-3
    translate_speed: float = 10.0e-3
    # Dwell after the translation, at the bottom of the stroke and after the ascent (s); the
    # hardware driver keeps the same cycle (twin.hardware).
    settle_time: float = 0.05
    # Record the ascent in the stroke too (stroke.active stays 1 until the tip is back up), on
    # either station.
    stroke_includes_ascent: bool = False
    # Inserted = the tip's lowest point ends the stroke at least this far below the housing top
    # (m) with the tip inside the slot; blocked otherwise.
    inserted_depth: float = 0.75e-3
    # Divergence guard: an FFC corner deeper than this inside a housing wall (m) stops the run.
    max_penetration: float = 0.3e-3
    # How often the primitive polls `arm.cycle_command` and steers the joint reference (s; a
    # whole number of plant steps: the reference is exact at each poll, see twin.primitive).
    # At most `poll_period_limit` (0.10775 s for these defaults; 0.107 s the largest whole
    # number of 1 ms plant steps under it): a coarser poll cuts the stroke's bottom off the
    # commanded path.
    poll_period: float = 0.01
    # How often the station monitor checks divergence and tracks the stroke outcome (s). At
    # most `monitor_period_limit` (0.096 s for these defaults): its ticks must see the stroke's
    # bottom, the gap between two strokes, and a wall before the tip is deep inside it. At
    # least plant_config.time_step (as poll_period), a tenth of it where max_penetration /
    # insert_speed asks for finer ticks.
    monitor_period: float = 0.01


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def poll_period_limit(m: MotionConfig) -> float:
    """Largest `motion.poll_period` (s) that still takes the tool to the stroke's bottom.

    The joint reference meets the plan only at polls and is a straight chord between them
    (twin.primitive), so a poll spanning the bottom of the stroke (descent at v_d =
    insert_speed, dwell d = settle_time, ascent at v_a = ascend_speed) cuts the corner: the
    deepest commanded point falls short of insert_depth by up to v_d·v_a/(v_d + v_a)·(P − d)
    for a poll period P > d. That shortfall is held to half the margin insert_depth −
    inserted_depth, so a tool that tracks its reference still inserts where it should (a
    poll of 1 s left the tool 0.37 mm above the housing: no contact at all).
    """
    margin = m.insert_depth - m.inserted_depth
    v = m.insert_speed * m.ascend_speed / (m.insert_speed + m.ascend_speed)
    return m.settle_time + 0.5 * margin / v


def monitor_period_limit(m: MotionConfig) -> tuple[float, str]:
    """(largest `motion.monitor_period` (s), what sets it): the station monitor only sees the
    tip at its ticks, and each of these needs one.

    - the stroke's bottom: it tracks the tip's lowest point at its ticks during the stroke,
      so one must fall while the commanded tip is within half the margin insert_depth −
      inserted_depth of the bottom: settle_time + margin/(2·insert_speed) before the stroke
      ends (at 0.6 s the ticks saw the tip at most 0.13 mm deep and an aligned insertion read
      blocked);
    - the divergence guard: between ticks the tip travels insert_speed·period, at most
      motion.max_penetration (a tip inside a wall is caught within twice the bound);
    - the gap between strokes: the outcome is latched (and the lowest point reset) at a tick
      that sees stroke.active at 0, which lasts at least the rest of the cycle after the
      stroke, one poll (the next cycle is accepted at a later poll) and the next cycle's
      settle_time.
    """
    margin = m.insert_depth - m.inserted_depth
    stroke = m.approach_height + m.insert_depth
    after = m.settle_time + (0.0 if m.stroke_includes_ascent else stroke / m.ascend_speed
                             + m.settle_time)
    limits = [
        (m.settle_time + 0.5 * margin / m.insert_speed,
         "a tick must see the tip within half of insert_depth - inserted_depth of the stroke's "
         "bottom (settle_time + that / insert_speed), or the stroke's outcome is misread"),
        (m.max_penetration / m.insert_speed,
         "the divergence guard must check before the tip travels motion.max_penetration "
         "(max_penetration / insert_speed)"),
        (after + m.poll_period + m.settle_time,
         "a tick must fall between two strokes (the rest of the cycle after the stroke, one "
         "motion.poll_period and settle_time), or the outcome is never latched"),
    ]
    return min(limits, key=lambda lw: lw[0])


def pad_rest_sag(scenario) -> tuple[float, float]:
    """(hanging mass kg, sag m) of the pad at rest: pad.mass plus the FFC's (density · width ·
    thickness · free_length) on pad.force_stiffness[0] under GRAVITY; sag 0 where that
    stiffness is not positive (refused elsewhere). The bound `station_problems` sets the
    approach height by, and `calibrate fit`'s floor for it (twin.calibrate_sensor)."""
    p, f = scenario.pad, scenario.ffc
    hanging = p.mass + f.density * f.width * f.thickness * f.free_length
    return hanging, (hanging * GRAVITY / p.force_stiffness[0] if p.force_stiffness[0] > 0
                     else 0.0)


def station_problems(s):
    """(field, value, why) for each impossible station value of a Scenario, in order."""
    a, g, p, f, k, m = s.arm, s.gripper, s.pad, s.ffc, s.socket, s.motion
    dt = s.plant_config.time_step
    for name, vals, n in (("arm.base_xyz", a.base_xyz, 3), ("arm.kp", a.kp, 6),
                          ("arm.kd", a.kd, 6), ("pad.force_stiffness", p.force_stiffness, 3),
                          ("pad.force_damping", p.force_damping, 3),
                          ("pad.torque_stiffness", p.torque_stiffness, 3),
                          ("pad.torque_damping", p.torque_damping, 3), ("pad.size", p.size, 3)):
        if len(vals) != n or not all(_finite(v) for v in vals):
            yield name, vals, f"needs {n} finite numbers"
            return
    for name, vals in (("arm.kp", a.kp), ("pad.force_stiffness", p.force_stiffness),
                       ("pad.torque_stiffness", p.torque_stiffness), ("pad.size", p.size)):
        if min(vals) <= 0:
            yield name, vals, "all values must be > 0"
    for name, vals in (("arm.kd", a.kd), ("pad.force_damping", p.force_damping),
                       ("pad.torque_damping", p.torque_damping)):
        if min(vals) < 0:
            yield name, vals, "all values must be >= 0"
    positive = {
        "arm.ik_position_tolerance": a.ik_position_tolerance,
        "arm.ik_orientation_tolerance": a.ik_orientation_tolerance,
        "arm.max_lateral_mm": a.max_lateral_mm, "arm.tracking_tolerance": a.tracking_tolerance,
        "gripper.grasp_offset": g.grasp_offset, "gripper.mass": g.mass,
        "pad.mass": p.mass, "pad.inertia": p.inertia,
        "ffc.pitch": f.pitch, "ffc.free_length": f.free_length, "ffc.tip_length": f.tip_length,
        "ffc.density": f.density, "ffc.hydroelastic_modulus": f.hydroelastic_modulus,
        "ffc.joint_inertia": f.joint_inertia,
        "socket.chamfer_depth": k.chamfer_depth, "socket.slot_depth": k.slot_depth,
        "socket.slot_gap": k.slot_gap, "socket.housing_width": k.housing_width,
        "socket.housing_depth": k.housing_depth,
        "socket.housing_height": k.housing_height, "socket.pcb_thickness": k.pcb_thickness,
        "socket.hydroelastic_modulus": k.hydroelastic_modulus,
        "socket.contact_depth": k.contact_depth, "socket.contact_gap": k.contact_gap,
        "socket.contact_modulus": k.contact_modulus, "socket.contact_length": k.contact_length,
        "motion.approach_height": m.approach_height, "motion.insert_depth": m.insert_depth,
        "motion.insert_speed": m.insert_speed, "motion.ascend_speed": m.ascend_speed,
        "motion.translate_speed": m.translate_speed, "motion.inserted_depth": m.inserted_depth,
        "motion.max_penetration": m.max_penetration, "motion.poll_period": m.poll_period,
        "motion.monitor_period": m.monitor_period,
    }
    for name, v in positive.items():
        if not (_finite(v) and v > 0):
            yield name, v, "must be a finite number > 0"
            return
    nonneg = {"socket.chamfer": k.chamfer, "socket.lip_height": k.lip_height,
              "socket.lip_distance": k.lip_distance, "ffc.bending_stiffness": f.bending_stiffness,
              "ffc.bending_damping": f.bending_damping, "ffc.friction": f.friction,
              "socket.friction": k.friction, "socket.contact_friction": k.contact_friction,
              "ffc.relaxation_time": f.relaxation_time,
              "socket.relaxation_time": k.relaxation_time,
              "socket.contact_relaxation_time": k.contact_relaxation_time,
              "motion.settle_time": m.settle_time}
    for name, v in nonneg.items():
        if not (_finite(v) and v >= 0):
            yield name, v, "must be a finite number >= 0"
            return
    if not (_finite(f.roll) and abs(f.roll) <= MAX_GRIP_ROLL):
        yield "ffc.roll", f.roll, f"must be a finite angle within ±{MAX_GRIP_ROLL:g} rad"
    # The IK's tolerances: a solution within them is taken as the waypoint, and the arm then
    # tracks it (a 1e9 m tolerance put the tool anywhere and faulted the first cycle as
    # MOTION_TIMEOUT, blaming arm.kp / arm.kd).
    budget = IK_TRACKING_SHARE * a.tracking_tolerance
    if IK_ACCEPTED_MISS * a.ik_position_tolerance > budget * (1 + 1e-9):
        yield "arm.ik_position_tolerance", a.ik_position_tolerance, (
            f"must be at most {budget / IK_ACCEPTED_MISS:.4g} m: the IK accepts a waypoint up "
            f"to {IK_ACCEPTED_MISS:g}× it off its target, which the path-following check "
            f"counts against arm.tracking_tolerance = {a.tracking_tolerance:g} m (half of that "
            "is left to the IK, the rest to the servo's lag)")
    # A tool tilted by θ swings the FFC tip ffc.free_length·θ sideways, which the tracking
    # check (the tool's position) does not see: held to the position's share, and a tilt
    # about world y is a grip roll (bounded as ffc.roll is).
    most = min(budget / f.free_length, MAX_GRIP_ROLL)
    if a.ik_orientation_tolerance > most * (1 + 1e-9):
        yield "arm.ik_orientation_tolerance", a.ik_orientation_tolerance, (
            f"must be at most {most:.4g} rad: a tool tilted by that swings the FFC tip "
            f"ffc.free_length·θ sideways, {IK_TRACKING_SHARE:g} × arm.tracking_tolerance = "
            f"{budget:.4g} m at most (and within ±{MAX_GRIP_ROLL:g} rad, the grip roll's bound)")
    if f.model == "chain" and f.bending_stiffness <= 0:
        yield "ffc.bending_stiffness", f.bending_stiffness, "a chain needs a stiffness > 0"
    if f.tip_length >= f.free_length and f.model == "chain":
        yield "ffc.tip_length", f.tip_length, (
            f"must be shorter than ffc.free_length = {f.free_length:.6g} m for a chain")
    if k.slot_gap <= f.thickness:
        yield "socket.slot_gap", k.slot_gap, (
            f"must exceed the FFC thickness {f.thickness:.6g} m")
    if k.housing_depth - k.slot_gap < 2 * MIN_SOCKET_WALL * (1 - 1e-9):
        # (a wall of zero or negative thickness aborted the process in Drake's Box())
        yield "socket.slot_gap", k.slot_gap, (
            f"leaves front/back housing walls of {0.5 * (k.housing_depth - k.slot_gap):.6g} m "
            f"each in socket.housing_depth = {k.housing_depth:.6g} m (half their difference): "
            f"each needs at least {MIN_SOCKET_WALL * 1e3:g} mm, so housing_depth >= slot_gap "
            f"+ {2 * MIN_SOCKET_WALL * 1e3:g} mm = {k.slot_gap + 2 * MIN_SOCKET_WALL:.6g} m")
    if k.contact_gap < k.slot_gap and k.contact_depth + k.contact_length > k.slot_depth:
        yield "socket.contact_length", k.contact_length, (
            f"reaches below the slot bottom: contact_depth + contact_length must be <= "
            f"socket.slot_depth = {k.slot_depth:.6g} m")
    if k.chamfer_depth >= k.housing_height:
        yield "socket.chamfer_depth", k.chamfer_depth, (
            f"must be below the housing height {k.housing_height:.6g} m")
    if k.slot_depth > k.housing_height:
        yield "socket.slot_depth", k.slot_depth, (
            f"cannot exceed the housing height {k.housing_height:.6g} m")
    slot = f.width + k.clearance
    if k.housing_width < slot + 2 * k.chamfer + 1e-3:
        yield "socket.housing_width", k.housing_width, (
            f"needs at least 0.5 mm of wall beside the slot and chamfers "
            f"({slot + 2 * k.chamfer + 1e-3:.6g} m)")
    if k.lip_height > 0 and 0.5 * slot + k.chamfer + k.lip_distance > 0.5 * k.housing_width - 0.1e-3:
        yield "socket.lip_distance", k.lip_distance, (
            f"puts the lip's inner edge at |x| = {0.5 * slot + k.chamfer + k.lip_distance:.6g} m, "
            f"less than 0.1 mm from the housing side ({0.5 * k.housing_width:.6g} m)")
    if k.lip_height >= m.approach_height:
        yield "socket.lip_height", k.lip_height, (
            f"must be below motion.approach_height = {m.approach_height:.6g} m (the FFC moves "
            "sideways at the approach height)")
    if m.insert_depth >= k.slot_depth:
        yield "motion.insert_depth", m.insert_depth, (
            f"must be less than socket.slot_depth = {k.slot_depth:.6g} m")
    if _finite(dt) and dt > 0 and m.poll_period < dt:
        yield "motion.poll_period", m.poll_period, f"must be >= plant_config.time_step = {dt} s"
    elif _finite(dt) and dt > 0 and _finite(m.poll_period) and \
            abs(m.poll_period / dt - round(m.poll_period / dt)) > 1e-6:
        yield "motion.poll_period", m.poll_period, (
            f"must be a whole number of plant steps (plant_config.time_step = {dt} s)")
    # The monitor's ticks are Drake events, each costing wall time (a cycle took 0.5 s at the
    # default 10 ms, 1.2 s at 0.1 ms, 6.9 s at 10 µs: 1e-6 s ran silently for hours), and the
    # plant's state changes once a plant step: as motion.poll_period and perception.poll_period,
    # at least plant_config.time_step, unless the divergence guard's bound asks for less
    # (max_penetration / insert_speed, `monitor_period_limit`), and never under a tenth of it.
    if _finite(dt) and dt > 0:
        guard = m.max_penetration / m.insert_speed
        floor = dt / MAX_MONITOR_TICKS_PER_STEP
        if guard < floor * (1 - 1e-9):
            yield "motion.max_penetration", m.max_penetration, (
                f"must be at least motion.insert_speed · plant_config.time_step / "
                f"{MAX_MONITOR_TICKS_PER_STEP} = {floor * m.insert_speed:.4g} m: the divergence "
                f"guard checks before the tip travels it, so a finer bound asks the station "
                f"monitor for more than {MAX_MONITOR_TICKS_PER_STEP} ticks per plant step, "
                "all seeing the same state")
            return
        if guard >= dt and m.monitor_period < dt * (1 - 1e-9):
            yield "motion.monitor_period", m.monitor_period, (
                f"must be >= plant_config.time_step = {dt} s (the plant's state changes once "
                "a step; each tick costs wall time)")
        elif m.monitor_period < floor * (1 - 1e-9):
            yield "motion.monitor_period", m.monitor_period, (
                f"must be >= plant_config.time_step / {MAX_MONITOR_TICKS_PER_STEP} = "
                f"{floor:.4g} s (below the step only as far as the divergence guard's "
                f"motion.max_penetration / insert_speed = {guard:.4g} s asks)")
    if m.inserted_depth >= m.insert_depth:
        yield "motion.inserted_depth", m.inserted_depth, (
            f"must be less than motion.insert_depth = {m.insert_depth:.6g} m")
    else:
        limit = poll_period_limit(m)
        if m.poll_period > limit * (1 + 1e-9):
            yield "motion.poll_period", m.poll_period, (
                f"must be at most {limit:.4g} s: the joint reference is a straight chord "
                "between polls, and a longer one cuts the stroke's bottom by more than half "
                "of motion.insert_depth - inserted_depth (the tool would stop short of the "
                "housing or of an insertion)")
        limit, why = monitor_period_limit(m)
        if m.monitor_period > limit * (1 + 1e-9):
            yield "motion.monitor_period", m.monitor_period, (
                f"must be at most {limit:.4g} s: {why}")
    if m.inserted_depth <= k.chamfer_depth:
        yield "motion.inserted_depth", m.inserted_depth, (
            f"must exceed socket.chamfer_depth = {k.chamfer_depth:.6g} m (a tip resting on "
            "the chamfer is not inserted)")
    if m.approach_height + m.insert_depth >= f.free_length + g.grasp_offset:
        yield "motion.approach_height", m.approach_height, "stroke longer than the gripper"
    if _finite(dt) and dt > 0:
        # Explicit bushing / RevoluteSpring stability (SAP): k·dt²/m ≲ 1.
        for i, kk in enumerate(p.force_stiffness):
            if kk * dt * dt / p.mass > 1.0:
                yield "pad.mass", p.mass, (
                    f"too light for pad.force_stiffness[{i}] = {kk} N/m at time_step {dt} s "
                    f"(needs mass >= {kk * dt * dt:.3g} kg; the bushing is explicit in SAP)")
                return
        for i, kk in enumerate(p.torque_stiffness):
            if kk * dt * dt / p.inertia > 1.0:
                yield "pad.inertia", p.inertia, (
                    f"too small for pad.torque_stiffness[{i}] = {kk} N·m/rad at time_step "
                    f"{dt} s (needs >= {kk * dt * dt:.3g} kg·m²)")
                return
        if f.model == "chain" and f.bending_stiffness * dt * dt / f.joint_inertia > 1.0:
            yield "ffc.joint_inertia", f.joint_inertia, (
                f"too small for ffc.bending_stiffness = {f.bending_stiffness} at time_step "
                f"{dt} s (needs >= {f.bending_stiffness * dt * dt:.3g} kg·m²)")
            return
        # Explicit bushing damping: c·dt/m <= MAX_DAMPING_RATIO per axis (see there).
        for name, vals, inertia, unit, what in (
                ("pad.force_damping", p.force_damping, p.mass, "N·s/m", "pad.mass"),
                ("pad.torque_damping", p.torque_damping, p.inertia, "N·m·s/rad", "pad.inertia")):
            for i, c in enumerate(vals):
                if c * dt / inertia > MAX_DAMPING_RATIO * (1 + 1e-9):
                    yield name, vals, (
                        f"[{i}] = {c:g} {unit} gives c·dt/{what} = {c * dt / inertia:.3g} at "
                        f"time_step {dt} s: must be at most {MAX_DAMPING_RATIO:g} (at most "
                        f"{MAX_DAMPING_RATIO * inertia / dt:.3g} {unit} here: lower it, "
                        f"plant_config.time_step, or raise {what}; the bushing's damping is "
                        f"explicit in SAP: near 2 a step overshoots the rest, and the pad "
                        f"rings, then diverges)")
                    return
    # The pad's rest sag under its and the FFC's weight along its axial x (= world z; as
    # twin.station.pad_rest_deformation gives it): the tip starts that far below the approach
    # height, and must still clear the housing top and its lips as it moves sideways there.
    if p.force_stiffness[0] > 0:
        hanging, sag = pad_rest_sag(s)
        clear = m.approach_height - k.lip_height
        if sag >= clear:
            yield "pad.force_stiffness", p.force_stiffness, (
                f"[0] = {p.force_stiffness[0]:g} N/m lets the pad sag {sag:.4g} m under "
                f"pad.mass + the FFC's mass ({hanging:.4g} kg): the tip would start at or below "
                f"the housing (and lip) top; the sag must stay under motion.approach_height - "
                f"socket.lip_height = {clear:.4g} m (stiffen the pad, lighten pad.mass, raise "
                f"motion.approach_height or lower socket.lip_height)")


# The station fields the physics engine of `dataset generate` scales per series by one draw
# from each of these `sensor.randomization` ranges (twin.dataset.physics_scenario); the sensor's
# own ranges (gain, noise) and the yaw/pitch draws do not reach the station.
RANDOMIZED_STATION_FIELDS = {
    "friction_scale_range": (("ffc", "friction"),),
    "pad_stiffness_scale_range": (("pad", "force_stiffness"), ("pad", "torque_stiffness")),
    "ffc_stiffness_scale_range": (("ffc", "bending_stiffness"),),
    "speed_scale_range": (("motion", "insert_speed"),),
    "depth_scale_range": (("motion", "insert_depth"),),
}


def _scaled(s, factors: dict):
    """The scenario `s` with the fields of each range in `factors` ({range name: factor})
    scaled as the physics engine scales them."""
    sections = {}
    for name, factor in factors.items():
        for section, field in RANDOMIZED_STATION_FIELDS[name]:
            part = sections.get(section) or getattr(s, section)
            v = getattr(part, field)
            v = [x * factor for x in v] if isinstance(v, list) else v * factor
            sections[section] = dc.replace(part, **{field: v})
    return dc.replace(s, **sections)


def randomization_problems(s):
    """(field, value, why) of the first `sensor.randomization` range whose extreme draw gives a
    station `station_problems` refuses (`dataset generate --engine physics` builds one per
    series: depth ×4 was refused there as `motion.insert_depth`, a field the user never set),
    or a speed its servo cannot follow (`servo_problems`).
    Run on a scenario whose own station passes. Every station bound is monotonic in each
    factor, so the corners of the ranges are the extreme draws; a failing corner is blamed on
    the fewest ranges that fail together."""
    r = s.sensor.randomization
    if not r.enabled:
        return
    ranges = {name: getattr(r, name) for name in RANDOMIZED_STATION_FIELDS}
    if not all(len(v) == 2 and all(_finite(x) and x > 0 for x in v) for v in ranges.values()):
        return  # (ValidateSensorConfig names a malformed range)

    def first_problem(factors):
        x = _scaled(s, factors)
        return next(iter(station_problems(x)), None) or next(iter(servo_problems(x)), None)

    names = list(ranges)
    if first_problem({}) is not None or all(
            first_problem(dict(zip(names, corner, strict=True))) is None
            for corner in itertools.product(*ranges.values())):
        return
    for size in range(1, len(names) + 1):
        for subset in itertools.combinations(names, size):
            for corner in itertools.product(*(ranges[n] for n in subset)):
                factors = dict(zip(subset, corner, strict=True))
                problem = first_problem(factors)
                if problem is None:
                    continue
                field, value, why = problem
                shown = (f"[{', '.join(f'{x:.6g}' for x in value)}]" if isinstance(value, list)
                         else f"{value:.6g}" if _finite(value) else repr(value))
                (first, f0), *others = factors.items()
                also = "".join(f" and sensor.randomization.{n}'s ×{f:g}" for n, f in others)
                yield (f"sensor.randomization.{first}", ranges[first],
                       f"at its draw ×{f0:g}{also}, `dataset generate --engine physics` "
                       f"builds its station with {field} = {shown}: {why}")
                return


def servo_problems(s):
    """(field, value, why) for each motion speed the simulated arm cannot follow: the twin's
    own servo (a real arm's controller follows its own limits, so `hil run` is not held to
    this: MakeStation's simulated path and `twin.scenario_fit`'s station checks are).

    The explicit joint servo (twin.station._add_joint_control: τ from the state at the start
    of each plant step, velocity feedforward, no acceleration's) follows its reference one
    plant step behind: the tool lags a motion at speed v by ~v·time_step, whatever arm.kp /
    arm.kd (measured on the ascent at 0.1 m/s, 1 ms: 0.105 mm at the default gains, 0.094-
    0.114 mm from kp ×0.5..×2 and kd ×0.5..×1.4; 0.051 mm at 0.5 ms), and the tracking check
    reads that lag at each poll. Held to the servo's share of arm.tracking_tolerance (the
    IK's is bounded by station_problems): 0.05 m/s by default, where the ascent misses by
    0.058 mm (0.076 mm at kp ×0.25, kd ×0.5); the default gains ran to 0.09 m/s and faulted
    every cycle as MOTION_TIMEOUT from 0.095 m/s (0.1 m/s was accepted, then blamed arm.kp /
    arm.kd). Run on a validated scenario."""
    a, m, dt = s.arm, s.motion, s.plant_config.time_step
    if _finite(dt) and dt > 0:
        most = (1 - IK_TRACKING_SHARE) * a.tracking_tolerance / dt
        for name, v in (("motion.translate_speed", m.translate_speed),
                        ("motion.insert_speed", m.insert_speed),
                        ("motion.ascend_speed", m.ascend_speed)):
            if v > most * (1 + 1e-9):
                yield name, v, (
                    f"must be at most {most:.4g} m/s: the arm's explicit joint servo follows "
                    f"its reference one plant step behind, a lag of the speed × "
                    f"plant_config.time_step = {dt:g} s whatever arm.kp / arm.kd, and the "
                    f"path-following check holds it to {1 - IK_TRACKING_SHARE:g} × "
                    f"arm.tracking_tolerance = {(1 - IK_TRACKING_SHARE) * a.tracking_tolerance:.4g}"
                    " m (the rest is the IK's; the servo's own transients, set by arm.kp / "
                    "arm.kd, add to it): at about twice this speed every cycle faults as "
                    "MOTION_TIMEOUT")
