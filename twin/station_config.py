"""Scenario sections of the physical station (arm, gripper, pad, FFC, socket, motion).

Units: SI (m, kg, s, N, rad) unless a field name says otherwise (`_mm`, `_deg`).
World frame: socket slot centre at the origin on the PCB top face, z up, the FFC is inserted
along -z; the FFC's width (and the lateral alignment error) runs along world x, its thickness
along world y. A positive lateral offset means the FFC sits at +x of the slot centre ("right",
positive status R1..Rn, as in the published labels L3..R3 = -3..3).
"""

import dataclasses as dc
from typing import List


@dc.dataclass
class ArmConfig:
    # Drake package URL of the 6-DoF arm model (package `ffc_twin_models`).
    model_url: str = "package://ffc_twin_models/arm/arm6.urdf"
    # Arm base position in world (m); the socket sits in front of the arm.
    base_xyz: List[float] = dc.field(default_factory=lambda: [-0.30, 0.0, -0.10])
    # Joint-level PD tracking gains (per joint, N·m/rad and N·m·s/rad).
    kp: List[float] = dc.field(default_factory=lambda: [800.0, 800.0, 600.0, 200.0, 200.0, 100.0])
    kd: List[float] = dc.field(default_factory=lambda: [40.0, 40.0, 30.0, 10.0, 10.0, 5.0])


@dc.dataclass
class GripperConfig:
    # Distance between the tool flange and the point where the fingers pinch the FFC (m).
    grasp_offset: float = 0.06


@dc.dataclass
class PadConfig:
    # LinearBushingRollPitchYaw of the soft elastomer pad, per axis in the pad frame
    # (x axial/insertion, y lateral, z normal to the pad): N/m, N·s/m, N·m/rad, N·m·s/rad.
    force_stiffness: List[float] = dc.field(default_factory=lambda: [2000.0, 2000.0, 5000.0])
    force_damping: List[float] = dc.field(default_factory=lambda: [5.0, 5.0, 10.0])
    torque_stiffness: List[float] = dc.field(default_factory=lambda: [0.5, 0.5, 0.5])
    torque_damping: List[float] = dc.field(default_factory=lambda: [0.002, 0.002, 0.002])
    mass: float = 0.002


@dc.dataclass
class FfcConfig:
    pins: int = 15
    pitch: float = 1.0e-3
    width: float = 16.0e-3
    thickness: float = 0.3e-3
    # Free length between the gripper and the tip (m).
    free_length: float = 8.0e-3
    # "chain": links joined by revolute joints with RevoluteSpring bending; "strip": one rigid body.
    model: str = "chain"
    links: int = 4
    bending_stiffness: float = 0.05
    bending_damping: float = 1.0e-4
    hydroelastic_modulus: float = 2.0e8
    friction: float = 0.3


@dc.dataclass
class SocketConfig:
    # Slot width = FFC width + clearance; clearance is the study's δ = 0.5 mm.
    clearance: float = 0.5e-3
    # Entry chamfer lead-in per side (m, horizontal) and its depth (m, vertical).
    chamfer: float = 0.15e-3
    chamfer_depth: float = 0.3e-3
    slot_depth: float = 3.0e-3
    # Housing outer size (m) around the slot.
    housing_width: float = 22.0e-3
    housing_depth: float = 4.0e-3
    housing_height: float = 3.0e-3
    friction: float = 0.3
    # "rigid" or "compliant" hydroelastic socket.
    compliance: str = "rigid"
    hydroelastic_modulus: float = 5.0e8


@dc.dataclass
class MotionConfig:
    # The study's cycle (Fig. 6C): translate by u·δ, insert (descend), ascend.
    approach_height: float = 2.0e-3
    insert_depth: float = 1.5e-3
    insert_speed: float = 4.0e-3
    ascend_speed: float = 10.0e-3
    translate_speed: float = 10.0e-3
    settle_time: float = 0.05
