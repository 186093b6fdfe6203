"""The simulated insertion station: arm, gripper, tactile pad, FFC and socket in one Drake Diagram.

`MakeStation(scenario, hardware=False, meshcat=None, offset_mm=0.0)` returns a Diagram exporting
the public ports of `twin.ports` (PUBLIC_PORTS) plus sim-only `truth.*` ports:

- MultibodyPlant + SceneGraph from `scenario.plant_config` (discrete SAP, hydroelastic).
- The 6-DoF arm of `urdf/arm/arm6.urdf`, base welded at `arm.base_xyz`, joint-level PD (native
  systems, explicit at the plant step: `_add_joint_control`) on references the
  `InsertionPrimitive` (twin/primitive.py) steers through a native interpolator. The arm and
  gripper instances have gravity off: the arm's controller compensates gravity, as an
  industrial position-controlled arm does.
- The gripper: one body (palm + two closed fingers, FFC clamped between them) welded to the
  flange `tool0` with its axes parallel to world when the tool points down. Its tool frame T
  sits on the FFC clamp line (mid-plane of the FFC, bottom edge of the pad).
- The pad: its own floating body, tied to the +y finger by a `LinearBushingRollPitchYaw` (the
  elastomer). Bushing frames A (finger) and C (pad) share the PAD frame P, whose axes at rest are
  x_P = world +z (axial, + = the tip pushed back up), y_P = world +x (lateral, + = right),
  z_P = world +y (pad normal into the finger, + = compression). `pad.deformation` is the pose of
  C in A: [p_AoCo_A (m); roll, pitch, yaw of R_AC (rad)] — the sign conventions of twin/sensor.py.
- The FFC hangs from the pad's clamp line: a chain of `ffc.links` thin boxes (the last one the
  stiffened tip) on revolute joints about world x with `RevoluteSpring` bending, or one rigid
  strip, clamped turned in its plane by `ffc.roll` (the grip's roll misalignment; the tip
  centre stays under the tool). Compliant hydroelastic, friction `ffc.friction`.
- The socket on a PCB welded to world (`_socket_wall_vertices`, `_socket_boxes`,
  `SocketGeometry`): slot width = FFC width + clearance along x, `slot_gap` along y, entry
  chamfers (`chamfer` lead-in, `chamfer_depth`), housing top at z = housing_height, each side
  wall with its chamfer one convex prism; a raised lip (`lip_height`) from `lip_distance`
  beyond the capture edge out to the housing side and the front/back walls as boxes; rigid
  (or compliant) hydroelastic. Inside the slot the connector's contacts (`_contact_pads`): two
  soft compliant pads `contact_depth` below the top that grip the FFC (gap `contact_gap` <
  its thickness), so an aligned insertion meets friction (the recordings' M strokes) — most of
  the grip is SAP's speed-proportional dissipation (`socket.contact_relaxation_time`).
  Geometric capture range P_R - P_L = clearance + 2·chamfer (0.8 mm by default); the twin's
  bisection (`ffc-twin calibrate edges`) measures 0.839 mm at `--tol-mm 0.005` (the brackets'
  midpoints, which it prints and `--write`s; their inserted ends span 0.831 mm at its default
  `--tol-mm 0.01`).
- `StationMonitor` (no bushing-deformation getter exists: it works from the two bushing frames'
  poses) gives `pad.deformation` (the sensor's input), `arm.pose_measured` and the truth ports:
  `truth.offset_mm` (x of the tip's bottom-edge centre, mm), `truth.status` (twin.regions.status_of_offset),
  `truth.inserted` (last stroke: the whole tip edge got `motion.inserted_depth` below the housing
  top inside the slot), `truth.pad_deformation`, `truth.pad_wrench` (elastomer on the pad, pad
  frame: torque then force; the lateral force points to the side of the offset when blocked),
  `truth.tip_xz`. It stops the simulation (EventStatus.Failed → RuntimeError naming the time and
  place) on NaN or on the tip more than `motion.max_penetration` inside the housing.
- The sensor: `twin.sensor.MagneticTactileSensor` on `pad.deformation` and the primitive's
  `stroke.state`, exporting `tactile.counts` and `tactile.stroke`; its rest (the zero and the
  latency line before the first stroke) is the pad's initial sag under gravity.

`run_cycle(scenario, offset_mm, lateral_move_mm=0.0, seed=None)` runs one study cycle in a fresh
station and returns the stroke's series and ground truth (for tests, benchmarks, calibration and
dataset generation); seed None = the scenario's `random_seed`. `check_cycle_status` is its
end-of-cycle check (completed, no fault; StationError) and `await_stroke` its wait for the
cycle's own stroke on tactile.stroke (the sensor publishes it up to a sample period after the
cycle completes), for every caller that reads a cycle's stroke when arm.status completes it.
"""

import copy
import dataclasses as dc
import math
import time

import numpy as np

from twin import ports
from twin.ports import ErrorCode
from twin.station_config import IK_ACCEPTED_MISS  # (the miss station_problems bounds)

ARM_INSTANCE = "arm6"
GRIPPER_INSTANCE = "gripper"
FFC_INSTANCE = "ffc"
PAD_DEFORMATION_PORT = "pad.deformation"  # internal: monitor -> sensor

# Pad frame P in a world-aligned body frame (columns x_P, y_P, z_P): x_P = +z, y_P = +x, z_P = +y.
R_BODY_PAD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
# Joint-space guess for the tool pointing down in front of the base (elbow up).
Q_GUESS = np.array([0.0, 0.9, 1.6, 0.0, 0.65, 0.0])


class StationError(RuntimeError):
    """The station cannot be built or run as asked (unreachable pose, divergence)."""


# --------------------------------------------------------------------------------------------
# Geometry (pure functions of the scenario)
# --------------------------------------------------------------------------------------------
@dc.dataclass(frozen=True)
class SocketGeometry:
    slot_width: float  # m, along x: FFC width + clearance
    slot_gap: float  # m, along y
    top: float  # m, housing top (z)
    chamfer: float  # m, horizontal lead-in per side
    chamfer_depth: float  # m
    lip_x: float = math.inf  # m, |x| of the raised lip's inner edge (inf: no lip)
    lip_height: float = 0.0  # m, above the housing top
    half_width: float = math.inf  # m, housing half-width (the lip's outer edge)

    def capture_half_width(self, ffc_width: float) -> float:
        """Largest |offset| (m) whose FFC corner still lands on the chamfer: c/2 + chamfer."""
        return 0.5 * (self.slot_width - ffc_width) + self.chamfer

    def penetration(self, x, z):
        """Depth (m) of points inside a housing wall beside the slot, 0 outside (arrays ok).

        A wall's cross-section is convex (|x| >= s/2, z <= top, below the chamfer line), so the
        depth is the smallest of the distances to its bounding lines.
        """
        ax = np.abs(np.asarray(x, dtype=float))
        z = np.asarray(z, dtype=float)
        half = 0.5 * self.slot_width
        d = [ax - half, self.top - z]
        if self.chamfer > 0:
            # Chamfer line through (half, top - cd) and (half + ch, top); inside = below it.
            L = math.hypot(self.chamfer, self.chamfer_depth)
            d.append(((ax - half) * self.chamfer_depth - (z - self.top + self.chamfer_depth)
                      * self.chamfer) / L)
        depth = np.min(np.stack(d), axis=0)
        if self.lip_height > 0:
            # The lip box (lip_x <= |x| <= half_width, top <= z <= top + lip_height) on the
            # wall: the union's depth is at least the larger of the two.
            lip = np.min(np.stack([ax - self.lip_x, self.half_width - ax,
                                   self.top + self.lip_height - z]), axis=0)
            depth = np.maximum(depth, lip)
        depth = np.maximum(depth, 0.0)
        return float(depth) if depth.ndim == 0 else depth


def socket_geometry(scenario) -> SocketGeometry:
    k, f = scenario.socket, scenario.ffc
    s = f.width + k.clearance
    lip = k.lip_height > 0
    return SocketGeometry(slot_width=s, slot_gap=k.slot_gap,
                          top=k.housing_height, chamfer=k.chamfer, chamfer_depth=k.chamfer_depth,
                          lip_x=0.5 * s + k.chamfer + k.lip_distance if lip else math.inf,
                          lip_height=k.lip_height if lip else 0.0,
                          half_width=0.5 * k.housing_width)


def geometric_capture_range_mm(scenario) -> float:
    """P_R - P_L the geometry allows (mm): clearance plus the chamfer lead-in on both sides."""
    g = socket_geometry(scenario)
    return 2e3 * g.capture_half_width(scenario.ffc.width)


def ffc_link_lengths(ffc) -> list:
    """Lengths (m) of the FFC bodies from the clamp line down; the last is the stiffened tip."""
    if ffc.model == "strip":
        return [ffc.free_length]
    n_flex = ffc.links - 1
    flex = (ffc.free_length - ffc.tip_length) / n_flex
    return [flex] * n_flex + [ffc.tip_length]


def ffc_link_masses(ffc) -> list:
    """The FFC bodies' masses (kg), root to tip: density · width · thickness · link length."""
    return [ffc.density * ffc.width * ffc.thickness * L for L in ffc_link_lengths(ffc)]


def pad_rest_deformation(scenario) -> np.ndarray:
    """`pad.deformation` (6,) of the pad resting on the finger at the start: hanging with the FFC
    under gravity, sagged by sag = (pad.mass + FFC mass)·g / pad.force_stiffness[0] (m) along
    −x of the pad frame (x = world +z), no rotation; 0.098 mm by default (the scaled pad mass,
    twin.station_config.PadConfig). MakeStation starts the pad there, and its sensor rests
    there (zero and latency line before the first stroke)."""
    # The FFC bodies' masses as MakeStation gives them, summed in the same order.
    hanging = scenario.pad.mass + sum(ffc_link_masses(scenario.ffc))
    sag = hanging * 9.81 / scenario.pad.force_stiffness[0]
    return np.array([-sag, 0.0, 0.0, 0.0, 0.0, 0.0])


def tool_height(scenario, phase_depth: float = 0.0) -> float:
    """Tool (clamp line) height (m) that puts the tip `phase_depth` below the approach point."""
    return (socket_geometry(scenario).top + scenario.motion.approach_height
            + scenario.ffc.free_length - phase_depth)


def _socket_wall_vertices(scenario, side: float) -> np.ndarray:
    """(3, N) vertices of the upper housing wall on `side` (±1): chamfer and top, one convex prism.

    Its cross-section (x, z) is the convex polygon chamfer foot (s/2, H − cd) → chamfer top
    (s/2 + ch, H) → housing side (W/2, H) → (W/2, H − cd), extruded over the housing depth; the
    wall below it is a box (`_socket_boxes`). One convex shape rather than a chamfer wedge and a
    top box: a blocked FFC resting on (or overhanging) the chamfer edge meets one contact pair,
    not two, with no box face inside the wall at the edge, and the hydroelastic contact costs a
    third less per step. (A single convex for the whole wall let a strip at 2e9 Pa tunnel
    through the slot face at a few edge offsets; this split ran clean.)
    """
    k = scenario.socket
    g = socket_geometry(scenario)
    H, s, W, D = g.top, g.slot_width, k.housing_width, k.housing_depth
    ch, cd = g.chamfer, g.chamfer_depth
    if ch > 0:
        profile = [(0.5 * s, H - cd), (0.5 * s + ch, H), (0.5 * W, H), (0.5 * W, H - cd)]
    else:  # no chamfer: the top slab of the wall, as deep as the chamfer would be
        profile = [(0.5 * s, H - cd), (0.5 * s, H), (0.5 * W, H), (0.5 * W, H - cd)]
    return np.array([[side * x, y, z] for x, z in profile for y in (-0.5 * D, 0.5 * D)]).T


def _socket_boxes(scenario):
    """(name, size xyz, X_W) of the housing's box pieces: the side walls below the chamfer, the
    raised lips on the top and the front/back walls across the FFC thickness (the chamfer and
    the top of each side wall are `_socket_wall_vertices`)."""
    from pydrake.math import RigidTransform

    k = scenario.socket
    g = socket_geometry(scenario)
    H, s, W, D = g.top, g.slot_width, k.housing_width, k.housing_depth
    ch, gap = g.chamfer, g.slot_gap
    zl = H - g.chamfer_depth
    lw = 0.5 * (W - s)
    boxes = [(f"wall_{'right' if side > 0 else 'left'}_low", [lw, D, zl],
              RigidTransform([side * (0.5 * s + 0.5 * lw), 0.0, 0.5 * zl])) for side in (-1.0, 1.0)]
    if g.lip_height > 0:
        for side in (-1.0, 1.0):
            tag = "right" if side > 0 else "left"
            # Raised lip on the housing top, from lip_x out to the housing side.
            lip_w = 0.5 * W - g.lip_x
            boxes.append((f"lip_{tag}", [lip_w, D, g.lip_height],
                          RigidTransform([side * (g.lip_x + 0.5 * lip_w), 0.0,
                                          H + 0.5 * g.lip_height])))
    # Front/back walls across the FFC thickness (world y).
    bw = 0.5 * (D - gap)
    for side in (-1.0, 1.0):
        tag = "back" if side > 0 else "front"
        boxes.append((f"wall_{tag}", [s + 2 * ch, bw, H],
                      RigidTransform([0.0, side * (0.5 * gap + 0.5 * bw), 0.5 * H])))
    return boxes


def _contact_pads(scenario):
    """(name, size xyz, X_W) of the connector contacts' two pads (front, back): each fills the
    slot gap from the wall to the contact gap, across the slot's width, `contact_length` tall
    from `contact_depth` below the housing top. None (an empty list) when contact_gap >=
    slot_gap."""
    from pydrake.math import RigidTransform

    k = scenario.socket
    g = socket_geometry(scenario)
    if k.contact_gap >= g.slot_gap:
        return []
    t = 0.5 * (g.slot_gap - k.contact_gap)
    top = g.top - k.contact_depth
    bottom = top - k.contact_length
    return [(f"contact_{'back' if side > 0 else 'front'}", [g.slot_width, t, top - bottom],
             RigidTransform([0.0, side * (0.5 * k.contact_gap + 0.5 * t),
                             0.5 * (top + bottom)])) for side in (-1.0, 1.0)]


# --------------------------------------------------------------------------------------------
# Kinematics of the arm + gripper (IK for the primitive and the initial pose)
# --------------------------------------------------------------------------------------------
def _add_arm_and_gripper(plant, parser, scenario):
    """Arm welded at its base, gripper body welded to tool0; returns (arm, gripper, body, T)."""
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.tree import SpatialInertia, UnitInertia

    from twin.models import add_model_package

    add_model_package(parser)
    url = scenario.arm.model_url
    try:
        (arm,) = parser.AddModelsFromUrl(url)
    except (RuntimeError, ValueError) as e:  # (ValidateScenario checks it; a caller may not)
        from twin.scenario import ScenarioError, arm_model_problem

        raise ScenarioError(f"scenario field `arm.model_url` = {url!r}: "
                            f"{arm_model_problem(url) or e}") from None
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", arm),
                     RigidTransform(list(scenario.arm.base_xyz)))
    gripper = plant.AddModelInstance(GRIPPER_INSTANCE)
    g = scenario.gripper
    # Palm centre 15 mm below the flange; fingers reach down to the clamp line.
    M = SpatialInertia.MakeFromCentralInertia(
        g.mass, [0.0, 0.0, -0.015], UnitInertia.SolidBox(0.04, 0.03, 0.03) * g.mass)
    body = plant.AddRigidBody("gripper", gripper, M)
    # Gripper frame: world-aligned when tool0 points down (tool0 = RotY(pi) in world).
    plant.WeldFrames(plant.GetFrameByName("tool0", arm), body.body_frame(),
                     RigidTransform(RollPitchYaw(0.0, math.pi, 0.0), [0.0, 0.0, 0.0]))
    from pydrake.multibody.tree import FixedOffsetFrame

    T = plant.AddFrame(FixedOffsetFrame("tool", body.body_frame(),
                                        RigidTransform([0.0, 0.0, -g.grasp_offset])))
    return arm, gripper, body, T


class ArmKinematics:
    """A plant of the arm + gripper alone, for IK of the tool frame T and forward kinematics."""

    def __init__(self, scenario):
        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import MultibodyPlant

        self.scenario = scenario
        plant = MultibodyPlant(0.0)
        self.arm, _, self.gripper_body, _ = _add_arm_and_gripper(plant, Parser(plant), scenario)
        plant.Finalize()
        self.plant = plant
        self.tool = plant.GetFrameByName("tool")
        self.context = plant.CreateDefaultContext()
        self.lower = plant.GetPositionLowerLimits()
        self.upper = plant.GetPositionUpperLimits()

    def fk(self, q):
        """X_WT (RigidTransform) of the tool frame at joint positions q."""
        self.plant.SetPositions(self.context, q)
        return self.tool.CalcPoseInWorld(self.context)

    def fk_gripper(self, q):
        self.plant.SetPositions(self.context, q)
        return self.gripper_body.EvalPoseInWorld(self.context)

    def solve(self, p_WT, q_guess, what: str = "waypoint"):
        """Joint positions putting T at p_WT (m) with T's axes along world's; raises StationError."""
        from pydrake.math import RotationMatrix
        from pydrake.multibody.inverse_kinematics import InverseKinematics
        from pydrake.solvers import Solve

        a = self.scenario.arm
        ik = InverseKinematics(self.plant, with_joint_limits=True)
        p = np.asarray(p_WT, dtype=float)
        tol = a.ik_position_tolerance
        ik.AddPositionConstraint(self.tool, [0.0, 0.0, 0.0], self.plant.world_frame(),
                                 p - tol, p + tol)
        ik.AddOrientationConstraint(self.plant.world_frame(), RotationMatrix(), self.tool,
                                    RotationMatrix(), a.ik_orientation_tolerance)
        q = ik.q()

        def attempt(guess, pull: bool):
            guess = np.clip(np.asarray(guess, dtype=float), self.lower, self.upper)
            cost = ik.prog().AddQuadraticErrorCost(np.eye(len(guess)), guess, q) if pull else None
            ik.prog().SetInitialGuess(q, guess)
            res = Solve(ik.prog())
            if cost is not None:
                ik.prog().RemoveCost(cost)
            q_res = res.GetSolution(q)
            e = float(np.linalg.norm(self.fk(q_res).translation() - p)) if res.is_success() \
                else math.inf
            return res, q_res, e

        result, q_sol, err = attempt(q_guess, pull=True)
        if result.is_success() and err > IK_ACCEPTED_MISS * tol:
            # The cost pulling q toward the guess can stop the solver a little outside the
            # tolerance box when the guess is already close (seen: 1.5 µm for a 2 µm move):
            # polish from its own answer with the constraints alone, on the same branch.
            polished = attempt(q_sol, pull=False)
            if polished[2] <= IK_ACCEPTED_MISS * tol and np.abs(polished[1] - q_sol).max() <= 1e-3:
                result, q_sol, err = polished
        if not result.is_success() or err > IK_ACCEPTED_MISS * tol:
            raise StationError(
                f"inverse kinematics failed for the {what}: tool at {np.round(p * 1e3, 4)} mm "
                f"(world) is not reachable by the arm with base at {a.base_xyz} m "
                f"({result.get_solution_result()}, position error {err:.3g} m)")
        return q_sol


# --------------------------------------------------------------------------------------------
# Pad bushing: deformation and wrench as pure functions (the monitor wraps them)
# --------------------------------------------------------------------------------------------
def bushing_deformation(X_WA, X_WC):
    """[p_AoCo_A (m); rpy(R_AC) (rad)] of the bushing frames A (finger) and C (pad)."""
    from pydrake.math import RollPitchYaw

    X_AC = X_WA.inverse().multiply(X_WC)
    return np.concatenate([X_AC.translation(), RollPitchYaw(X_AC.rotation()).vector()])


def bushing_deformation_rate(X_WA, X_WC, V_WA, V_WC):
    """d/dt of `bushing_deformation` (small-angle: rpy rate ≈ relative angular velocity in A)."""
    R_AW = X_WA.rotation().inverse().matrix()
    w_A = V_WA.rotational()
    p_AC_W = X_WC.translation() - X_WA.translation()
    v_rel_W = V_WC.translational() - V_WA.translational() - np.cross(w_A, p_AC_W)
    w_rel = R_AW @ (V_WC.rotational() - w_A)
    return np.concatenate([R_AW @ v_rel_W, w_rel])


def bushing_wrench_on_pad(deformation, rate, pad):
    """[torque (N·m); force (N)] the elastomer applies to the pad C, expressed in the pad frame A.

    Drake's LinearBushingRollPitchYaw: the force is -(K·x + D·ẋ) with x = p_AoCo expressed in
    the frame B halfway between A and C (ẋ its derivative in B), applied at Co; the torque is
    -(K₀·q + D₀·q̇) for the roll-pitch-yaw angles q, mapped through N(q) — taken here in its
    small-angle form (within ~2 % below 0.05 rad).
    """
    from pydrake.common.eigen_geometry import AngleAxis
    from pydrake.math import RollPitchYaw, RotationMatrix

    d = np.asarray(deformation, dtype=float)
    r = np.asarray(rate, dtype=float)
    R_AC = RotationMatrix(RollPitchYaw(d[3:])).matrix()
    aa = AngleAxis(R_AC)
    R_AB = RotationMatrix(AngleAxis(0.5 * aa.angle(), aa.axis())).matrix()
    w_AB = 0.5 * r[3:]
    x_B = R_AB.T @ d[:3]
    xdot_B = R_AB.T @ (r[:3] - np.cross(w_AB, d[:3]))
    f_B = -(np.asarray(pad.force_stiffness) * x_B + np.asarray(pad.force_damping) * xdot_B)
    torque = -(np.asarray(pad.torque_stiffness) * d[3:] + np.asarray(pad.torque_damping) * r[3:])
    return np.concatenate([torque, R_AB @ f_B])


# --------------------------------------------------------------------------------------------
# The station monitor: pad deformation, tool pose, ground truth and the divergence guard
# --------------------------------------------------------------------------------------------
def _make_monitor_class():
    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.math import SpatialVelocity
    from pydrake.systems.framework import EventStatus, LeafSystem

    from twin.regions import status_of_offset

    class StationMonitor(LeafSystem):
        """Reads the plant's body poses and velocities; all ground truth comes from here.

        Discrete state: [inserted (-1 none, 0 blocked, 1 inserted), stroke active at the last
        poll, shallowest tip corner's lowest z during the stroke (m), tip x there (m)].
        A periodic discrete update at
        `motion.monitor_period` latches the stroke outcome at the falling edge of `stroke.active`
        and fails the simulation (EventStatus.Failed) on NaN or on penetration beyond
        `motion.max_penetration` into the housing. Between the stroke's end and that tick
        `truth.inserted` already gives the outcome of the stroke just ended (from the tracked
        lowest point), so a reader at the cycle's completion never sees the previous one.
        The ticks must be fine enough to see the stroke's bottom, the gap between strokes and
        a wall in time: `twin.station_config.monitor_period_limit` bounds the period.
        """

        def __init__(self, scenario, indices):
            super().__init__()
            self._scenario = scenario
            self._idx = indices  # dict of body indices and fixed offsets
            self._geom = socket_geometry(scenario)
            self._state = self.DeclareDiscreteState(np.array([-1.0, 0.0, math.inf, 0.0]))
            self.poses_input = self.DeclareAbstractInputPort(
                "body_poses", AbstractValue.Make([RigidTransform()]))
            self.velocities_input = self.DeclareAbstractInputPort(
                "body_spatial_velocities", AbstractValue.Make([SpatialVelocity()]))
            self.active_input = self.DeclareVectorInputPort("stroke.active", 1)
            # Each output reads only the inputs it names (the plant's body poses and
            # velocities, state-only outputs of the plant): no feedthrough from the station's
            # command input, as on the hardware station.
            poses = {self.input_port_ticket(self.poses_input.get_index())}
            moving = poses | {self.input_port_ticket(self.velocities_input.get_index())}
            self.deformation_output = self.DeclareVectorOutputPort(
                PAD_DEFORMATION_PORT, 6, self._CalcDeformation, prerequisites_of_calc=poses)
            self.truth_deformation_output = self.DeclareVectorOutputPort(
                ports.TRUTH_PAD_DEFORMATION, 6, self._CalcDeformation,
                prerequisites_of_calc=poses)
            self.wrench_output = self.DeclareVectorOutputPort(
                ports.TRUTH_PAD_WRENCH, 6, self._CalcWrench, prerequisites_of_calc=moving)
            self.offset_output = self.DeclareVectorOutputPort(
                ports.TRUTH_OFFSET_MM, 1, self._CalcOffset, prerequisites_of_calc=poses)
            self.status_output = self.DeclareVectorOutputPort(
                ports.TRUTH_STATUS, 1, self._CalcStatus, prerequisites_of_calc=poses)
            self.inserted_output = self.DeclareVectorOutputPort(
                ports.TRUTH_INSERTED, 1, self._CalcInserted,
                prerequisites_of_calc={self.discrete_state_ticket(self._state),
                                       self.input_port_ticket(self.active_input.get_index())})
            self.pose_output = self.DeclareVectorOutputPort(
                ports.ARM_POSE_MEASURED, 6, self._CalcPose, prerequisites_of_calc=poses)
            self.tip_output = self.DeclareVectorOutputPort(ports.TRUTH_TIP_XZ, 2, self._CalcTip,
                                                           prerequisites_of_calc=poses)
            self.DeclarePeriodicDiscreteUpdateEvent(
                scenario.motion.monitor_period, 0.0, self._DoCheck)

        def _frames(self, context):
            poses = self.poses_input.Eval(context)
            i = self._idx
            X_WA = poses[i["gripper"]].multiply(i["X_GA"])
            X_WC = poses[i["pad"]].multiply(i["X_PC"])
            return poses, X_WA, X_WC

        def _CalcDeformation(self, context, output):
            _, X_WA, X_WC = self._frames(context)
            output.SetFromVector(bushing_deformation(X_WA, X_WC))

        def _CalcWrench(self, context, output):
            poses, X_WA, X_WC = self._frames(context)
            vels = self.velocities_input.Eval(context)
            i = self._idx
            V_WA = vels[i["gripper"]].Shift(
                poses[i["gripper"]].rotation().multiply(i["X_GA"].translation()))
            V_WC = vels[i["pad"]].Shift(
                poses[i["pad"]].rotation().multiply(i["X_PC"].translation()))
            d = bushing_deformation(X_WA, X_WC)
            rate = bushing_deformation_rate(X_WA, X_WC, V_WA, V_WC)
            output.SetFromVector(bushing_wrench_on_pad(d, rate, self._scenario.pad))

        def _tip_corners(self, context):
            """World positions (3, 4) of the tip's bottom-edge corners, the part the slot
            meets (the tip link's frame sits tip_length above them)."""
            return self.poses_input.Eval(context)[self._idx["tip"]].multiply(
                self._idx["tip_edge"][:, self._idx["corner_columns"]])

        def _CalcTip(self, context, output):
            edge = self._tip_corners(context)
            output.SetFromVector([edge[0].mean(), edge[2].max()])

        def _tip_centre_x_mm(self, context) -> float:
            """World x (mm) of the centre of the tip's bottom edge: not the tip link's frame,
            which a roll of the cable or the pad's yaw in a blocked stroke (~0.02 rad) moves
            ~50 µm from it."""
            return 1e3 * float(self._tip_corners(context)[0].mean())

        def _CalcOffset(self, context, output):
            output.SetFromVector([self._tip_centre_x_mm(context)])

        def _CalcStatus(self, context, output):
            r = self._scenario.regions
            e = self._tip_centre_x_mm(context)
            output.SetFromVector([status_of_offset(e, r.edges_mm, r.width_mm, r.n)
                                  if math.isfinite(e) else 0.0])

        def _outcome(self, x) -> float:
            """1.0 inserted / 0.0 blocked for the stroke tracked in state `x`: its shallowest
            corner got motion.inserted_depth below the housing top with the tip inside the
            slot (within the guard's slack)."""
            depth = self._geom.top - x[2]
            slack = 0.5 * self._geom.slot_width + self._scenario.motion.max_penetration
            inside = abs(x[3]) + 0.5 * self._scenario.ffc.width <= slack
            return 1.0 if (depth >= self._scenario.motion.inserted_depth and inside) else 0.0

        def _CalcInserted(self, context, output):
            x = context.get_discrete_state(self._state).get_value()
            if x[1] > 0.5 and not self.active_input.Eval(context)[0] > 0.5:
                # The stroke has ended since the last tick, which latches it at the next one.
                output.SetFromVector([self._outcome(x)])
                return
            output.SetFromVector([x[0]])

        def _CalcPose(self, context, output):
            X_WT = self.poses_input.Eval(context)[self._idx["gripper"]].multiply(
                self._idx["X_GT"])
            output.SetFromVector(np.concatenate(
                [X_WT.translation(), RollPitchYaw(X_WT.rotation()).vector()]))

        def _DoCheck(self, context, discrete_state):
            poses = self.poses_input.Eval(context)
            edge = poses[self._idx["tip"]].multiply(self._idx["tip_edge"])  # (3, N) points
            if not np.all(np.isfinite(edge)) or not np.all(
                    np.isfinite(poses[self._idx["pad"]].translation())):
                # (Failed(self, ...) crashes pydrake 1.51; the message names the monitor.)
                return EventStatus.Failed(
                    None, f"station monitor: simulation diverged at t = {context.get_time():.4f} "
                    "s: NaN in the pad/FFC state (lower plant_config.time_step or stiffen the "
                    "contact)")
            if edge[2].min() < self._geom.top:  # (only then can the tip be inside a wall)
                bound = self._scenario.motion.max_penetration
                depth = self._geom.penetration(edge[0], edge[2])
                depth[np.abs(edge[0]) > 0.5 * self._scenario.socket.housing_width] = 0.0
                k = int(np.argmax(depth))
                if depth[k] > bound:
                    return EventStatus.Failed(
                        None, f"station monitor: simulation diverged at t = "
                        f"{context.get_time():.4f} s: the FFC tip edge at x = "
                        f"{edge[0, k] * 1e3:.3f} mm, z = {edge[2, k] * 1e3:.3f} mm is "
                        f"{depth[k] * 1e3:.4f} mm inside the housing (bound "
                        f"motion.max_penetration = {bound} m)")
            # `discrete_state` arrives holding the current values.
            x = discrete_state.get_mutable_value(self._state)
            active = self.active_input.Eval(context)[0] > 0.5
            # The shallowest tip corner: the whole tip edge must go in (a tilted, blocked tip
            # may dip one corner into the slot).
            corners = edge[:, self._idx["corner_columns"]]
            high = corners[2].max()
            if active:
                if x[1] < 0.5:
                    x[2], x[3] = math.inf, 0.0
                if high < x[2]:
                    x[2] = high
                    x[3] = corners[0].mean()
            elif x[1] > 0.5:
                x[0] = self._outcome(x)
            x[1] = 1.0 if active else 0.0
            return EventStatus.Succeeded()

    return StationMonitor


# --------------------------------------------------------------------------------------------
# Building the plant
# --------------------------------------------------------------------------------------------
def _friction(mu):
    from pydrake.multibody.plant import CoulombFriction

    return CoulombFriction(mu, mu)


def _contact_props(mu, compliant: bool, modulus: float, hint: float, relaxation_time: float):
    """Proximity properties: friction mu, hydroelastic (compliant with `modulus` Pa, or rigid)
    at resolution `hint` (m), and SAP's `material/relaxation_time` (s).

    The relaxation time is set explicitly: left out, the plant uses a default of 0.1 s unseen
    (the value of Drake's DefaultProximityProperties; measured: an explicit 0.1 gives the same
    forces bit for bit), and SAP damps a contact by k·τ·φ̇ with τ the sum of both geometries'
    times — most of the connector's grip (see twin.station_config.SocketConfig). The scenario
    defaults are that 0.1 s, so the plant is the one the fits ran with.
    """
    from pydrake.geometry import (
        AddCompliantHydroelasticProperties,
        AddContactMaterial,
        AddRigidHydroelasticProperties,
        ProximityProperties,
    )

    props = ProximityProperties()
    AddContactMaterial(friction=_friction(mu), properties=props)
    props.AddProperty("material", "relaxation_time", float(relaxation_time))
    if compliant:
        AddCompliantHydroelasticProperties(hint, modulus, props)
    else:
        AddRigidHydroelasticProperties(hint, props)
    return props


def _add_socket(plant, scenario):
    from pydrake.geometry import Box, Convex
    from pydrake.math import RigidTransform

    k = scenario.socket
    world = plant.world_body()
    compliant = k.compliance == "compliant"
    props = _contact_props(k.friction, compliant, k.hydroelastic_modulus, 0.5e-3,
                           k.relaxation_time)
    grey = np.array([0.25, 0.25, 0.3, 1.0])
    for side in (-1.0, 1.0):
        name = f"socket_wall_{'right' if side > 0 else 'left'}_top"
        shape = Convex(_socket_wall_vertices(scenario, side), name)
        plant.RegisterCollisionGeometry(world, RigidTransform(), shape, name, props)
        plant.RegisterVisualGeometry(world, RigidTransform(), shape, name, grey)
    for name, size, X in _socket_boxes(scenario):
        shape = Box(*size)
        plant.RegisterCollisionGeometry(world, X, shape, f"socket_{name}", props)
        plant.RegisterVisualGeometry(world, X, shape, f"socket_{name}", grey)
    for name, size, X in _contact_pads(scenario):
        shape = Box(*size)
        pad_props = _contact_props(k.contact_friction, True, k.contact_modulus, size[1],
                                   k.contact_relaxation_time)
        plant.RegisterCollisionGeometry(world, X, shape, f"socket_{name}", pad_props)
        plant.RegisterVisualGeometry(world, X, shape, f"socket_{name}",
                                     np.array([0.8, 0.65, 0.2, 1.0]))
    pcb = Box(0.06, 0.04, k.pcb_thickness)
    plant.RegisterVisualGeometry(world, RigidTransform([0.0, 0.0, -0.5 * k.pcb_thickness]), pcb,
                                 "pcb", np.array([0.1, 0.45, 0.15, 1.0]))


def _add_pad_and_ffc(plant, scenario, gripper_body):
    """The pad on its bushing and the FFC below it; returns (pad body, tip body, extras)."""
    from pydrake.geometry import Box
    from pydrake.math import RigidTransform, RotationMatrix
    from pydrake.multibody.tree import (
        FixedOffsetFrame,
        LinearBushingRollPitchYaw,
        RevoluteJoint,
        RevoluteSpring,
        RotationalInertia,
        SpatialInertia,
        UnitInertia,
        WeldJoint,
    )

    p, f, g = scenario.pad, scenario.ffc, scenario.gripper
    inst = plant.AddModelInstance(FFC_INSTANCE)
    # Pad centre in the gripper frame (world-aligned at rest): beside the FFC's +y face, its
    # bottom edge on the clamp line.
    sx, sz, sy = p.size
    p_G_pad = np.array([0.0, 0.5 * f.thickness + 0.5 * sy, -g.grasp_offset + 0.5 * sz])
    M_pad = SpatialInertia.MakeFromCentralInertia(
        p.mass, [0.0, 0.0, 0.0], RotationalInertia(p.inertia, p.inertia, p.inertia))
    pad = plant.AddRigidBody("pad", inst, M_pad)
    plant.RegisterVisualGeometry(pad, RigidTransform(), Box(sx, sy, sz), "pad_visual",
                                 np.array([0.9, 0.5, 0.1, 0.8]))
    R_P = RotationMatrix(R_BODY_PAD)
    frame_A = plant.AddFrame(FixedOffsetFrame("pad_mount", gripper_body.body_frame(),
                                              RigidTransform(R_P, p_G_pad)))
    frame_C = plant.AddFrame(FixedOffsetFrame("pad_skin", pad.body_frame(),
                                              RigidTransform(R_P, [0.0, 0.0, 0.0])))
    bushing = plant.AddForceElement(LinearBushingRollPitchYaw(
        frame_A, frame_C, list(p.torque_stiffness), list(p.torque_damping),
        list(p.force_stiffness), list(p.force_damping)))
    # The FFC bodies: frames at their top edge (mid-plane), world-aligned at rest.
    lengths = ffc_link_lengths(f)
    props = _contact_props(f.friction, True, f.hydroelastic_modulus, f.thickness,
                           f.relaxation_time)
    white = np.array([0.85, 0.75, 0.3, 1.0])
    # The clamp turned by `ffc.roll` about world y, shifted so the tip centre stays below the
    # tool: RotY(roll) takes the tip centre (0, 0, -L) to (-L·sin(roll), 0, -L·cos(roll)).
    R_roll = RotationMatrix.MakeYRotation(f.roll)
    parent, X_parent_joint = pad, RigidTransform(
        R_roll, [f.free_length * math.sin(f.roll), -p_G_pad[1], -0.5 * sz])
    links = []
    for i, (L, mass) in enumerate(zip(lengths, ffc_link_masses(f), strict=True)):
        M = SpatialInertia.MakeFromCentralInertia(
            mass, [0.0, 0.0, -0.5 * L], UnitInertia.SolidBox(f.width, f.thickness, L) * mass)
        body = plant.AddRigidBody(f"ffc_link{i}", inst, M)
        box = Box(f.width, f.thickness, L)
        X_box = RigidTransform([0.0, 0.0, -0.5 * L])
        plant.RegisterCollisionGeometry(body, X_box, box, f"ffc_link{i}", props)
        plant.RegisterVisualGeometry(body, X_box, box, f"ffc_link{i}", white)
        jf = plant.AddFrame(FixedOffsetFrame(f"ffc_joint{i}_parent", parent.body_frame(),
                                             X_parent_joint))
        if f.model == "strip":
            plant.AddJoint(WeldJoint(f"ffc_clamp{i}", jf, body.body_frame(), RigidTransform()))
        else:
            joint = plant.AddJoint(RevoluteJoint(f"ffc_bend{i}", jf, body.body_frame(),
                                                 [1.0, 0.0, 0.0], f.bending_damping))
            plant.AddForceElement(RevoluteSpring(joint, 0.0, f.bending_stiffness))
            act = plant.AddJointActuator(f"ffc_bend{i}_inertia", joint)
            act.set_default_rotor_inertia(f.joint_inertia)
            act.set_default_gear_ratio(1.0)
        links.append(body)
        parent, X_parent_joint = body, RigidTransform([0.0, 0.0, -L])
    return pad, links, bushing, frame_A, frame_C, inst


def _exclude_ffc_self_collisions(plant, scene_graph, bodies):
    from pydrake.geometry import CollisionFilterDeclaration, GeometrySet

    ids = []
    for b in bodies:
        ids.extend(plant.GetCollisionGeometriesForBody(b))
    manager = scene_graph.collision_filter_manager()
    manager.Apply(CollisionFilterDeclaration().ExcludeWithin(GeometrySet(ids)))


def _add_joint_control(builder, plant, arm, scenario, q0, primitive):
    """The arm's joint servo, all native systems (no Python per plant step).

    reference interpolator: a discrete LinearSystem at the plant step h,
        q_ref[n+1] = q_ref[n] + h·v,   output [q_ref, v]   (v from the primitive's poll);
    PD: τ = kp ⊙ (q_ref − q) + kd ⊙ (v − q̇)   (N·m, a MatrixGain on [q_ref, v, q, q̇]),
    clipped to the URDF's effort limits, into the arm's actuation input. The PD is explicit in
    the plant step (SAP's implicit PD actuators cost ~40 µs per step more here). An explicit
    PD on a joint of inertia M_ii (mass matrix at q0, reflected rotor inertia included) rings
    or diverges as kd·h/M_ii nears 2 or kp·h²/M_ii nears 1: gains past 1.5 / 0.5 are refused
    (defaults: ≤ 1.03 / 0.052; the arm's rotor inertias keep M_ii ≥ 0.05 kg·m²).
    """
    from pydrake.systems.primitives import LinearSystem, MatrixGain, Multiplexer, Saturation

    from twin.scenario import ScenarioError

    h = scenario.plant_config.time_step
    n = len(q0)
    actuators = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices(arm)]
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, arm, q0)
    M = plant.CalcMassMatrix(ctx)
    for i, act in enumerate(actuators):
        dof = act.joint().velocity_start()
        m_ii = M[dof, dof]
        for field, gain, power, bound in (("arm.kd", scenario.arm.kd[i], 1, 1.5),
                                          ("arm.kp", scenario.arm.kp[i], 2, 0.5)):
            ratio = gain * h**power / m_ii
            if ratio >= bound:
                raise ScenarioError(
                    f"{field}[{i}] = {gain}: too stiff for the explicit joint servo at "
                    f"plant_config.time_step = {h} s (gain·h{'' if power == 1 else '²'}/M "
                    f"= {ratio:.3g} ≥ {bound}, M = {m_ii:.4g} kg·m² on joint {i + 1})")
    eye, zero = np.eye(n), np.zeros((n, n))
    interp = builder.AddSystem(LinearSystem(
        A=eye, B=h * eye, C=np.vstack([eye, zero]), D=np.vstack([zero, eye]), time_period=h))
    interp.set_name("reference_interpolator")
    interp.configure_default_state(np.asarray(q0, dtype=float))
    kp, kd = np.diag(scenario.arm.kp), np.diag(scenario.arm.kd)
    mux = builder.AddSystem(Multiplexer([2 * n, 2 * n]))
    mux.set_name("pd_error_mux")  # (unnamed it would carry its address: not found by name)
    pd = builder.AddSystem(MatrixGain(np.hstack([kp, kd, -kp, -kd])))
    pd.set_name("joint_pd")
    limit = np.array([a.effort_limit() for a in actuators])
    sat = builder.AddSystem(Saturation(-limit, limit))
    sat.set_name("effort_limit")
    builder.Connect(primitive.reference_velocity_output, interp.get_input_port())
    builder.Connect(interp.get_output_port(), primitive.reference_input)
    builder.Connect(interp.get_output_port(), mux.get_input_port(0))
    builder.Connect(plant.get_state_output_port(arm), mux.get_input_port(1))
    builder.Connect(mux.get_output_port(), pd.get_input_port())
    builder.Connect(pd.get_output_port(), sat.get_input_port())
    builder.Connect(sat.get_output_port(), plant.get_actuation_input_port(arm))


def MakeStation(scenario, hardware: bool = False, meshcat=None, offset_mm: float = 0.0,
                seed: int | None = None, with_sensor: bool = True):
    """The station Diagram, FFC starting `offset_mm` right of the slot centre at approach height.

    `seed` seeds the sensor's noise (None: the scenario's random_seed). Ports: exactly
    twin.ports.PUBLIC_PORTS plus `truth.*` (truth.tip_xz: mean x and the shallowest corner's z
    of the FFC tip, m). Without a sensor (`with_sensor=False`) the `tactile.*` outputs are
    absent.
    """
    from twin.scenario import ScenarioError, ValidateScenario

    if not isinstance(hardware, bool):  # ("no", a non-empty string, would build the rig's)
        raise TypeError(f"MakeStation: hardware must be True or False, got {hardware!r}")
    ValidateScenario(scenario)  # either station: the rig's safety limits are scenario fields
    # The station keeps what it was built with: a caller editing the object afterwards (to
    # build a second, other station) must not change this one, unvalidated.
    scenario = copy.deepcopy(scenario)
    if hardware:
        from twin.hardware import MakeHardwareStation

        given = [name for name, value, default in (
            ("meshcat", meshcat, None), ("offset_mm", offset_mm, 0.0), ("seed", seed, None),
            ("with_sensor", with_sensor, True)) if value != default]
        if given:  # the rig has its own offset, sensor and noise: never ignore them in silence
            raise ValueError(f"MakeStation(hardware=True): {', '.join(given)} describe the "
                             "simulated station only")
        return MakeHardwareStation(scenario)
    from twin.scenario_fit import check_servo_fit

    check_servo_fit(scenario)  # (the twin's arm only: a rig's follows its own limits)
    from pydrake.math import RigidTransform
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlant
    from pydrake.systems.framework import DiagramBuilder

    from twin.primitive import InsertionPrimitive

    offset_mm = float(offset_mm)
    if not math.isfinite(offset_mm) or abs(offset_mm) > scenario.arm.max_lateral_mm:
        raise ScenarioError(
            f"offset_mm = {offset_mm!r}: outside the lateral workspace "
            f"±arm.max_lateral_mm = ±{scenario.arm.max_lateral_mm} mm")
    kin = ArmKinematics(scenario)
    p_start = np.array([1e-3 * offset_mm, 0.0, tool_height(scenario)])
    try:
        q0 = kin.solve(p_start, Q_GUESS, what="start pose (offset_mm)")
    except StationError as e:
        raise ScenarioError(f"offset_mm = {offset_mm!r} with arm.base_xyz = "
                            f"{scenario.arm.base_xyz}: {e}") from None

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    plant.set_name("plant")
    arm, gripper, gripper_body, tool = _add_arm_and_gripper(plant, Parser(plant), scenario)
    pad, links, bushing, frame_A, frame_C, ffc_inst = _add_pad_and_ffc(
        plant, scenario, gripper_body)
    _add_socket(plant, scenario)
    plant.set_gravity_enabled(arm, False)
    plant.set_gravity_enabled(gripper, False)
    plant.Finalize()
    _exclude_ffc_self_collisions(plant, scene_graph, [pad] + links)

    # Initial state: arm at q0, pad at its rest pose on the finger, sagged by its own weight.
    plant.SetDefaultPositions(arm, q0)
    # The sensor rests there too: its zero and latency line before the first stroke (the sag
    # reads −49 counts on x against zero deformation by default).
    X_WG = kin.fk_gripper(q0)
    rest_deformation = pad_rest_deformation(scenario)
    X_GP = frame_A.GetFixedPoseInBodyFrame()
    X_WPad = X_WG.multiply(RigidTransform(X_GP.translation() + [0.0, 0.0, rest_deformation[0]]))
    plant.SetDefaultFloatingBaseBodyPose(pad, X_WPad)

    step = scenario.plant_config.time_step
    primitive = builder.AddSystem(InsertionPrimitive(
        scenario, kin, q0, offset_mm, step,
        seed=scenario.random_seed if seed is None else seed))
    primitive.set_name("primitive")
    _add_joint_control(builder, plant, arm, scenario, q0, primitive)

    f = scenario.ffc
    tip = links[-1]
    L_tip = ffc_link_lengths(f)[-1]
    corners = [np.array([sx * 0.5 * f.width, sy * 0.5 * f.thickness, -L_tip])
               for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)]
    # Points along the tip's bottom edges (both faces) for the penetration guard.
    xs = np.linspace(-0.5 * f.width, 0.5 * f.width, 33)
    tip_edge = np.vstack([np.concatenate([xs, xs]),
                          np.concatenate([np.full(33, -0.5), np.full(33, 0.5)]) * f.thickness,
                          np.full(66, -L_tip)])
    indices = dict(gripper=int(gripper_body.index()), pad=int(pad.index()), tip=int(tip.index()),
                   tip_edge=tip_edge, corner_columns=[0, 32, 33, 65],
                   X_GA=frame_A.GetFixedPoseInBodyFrame(),
                   X_PC=frame_C.GetFixedPoseInBodyFrame(),
                   X_GT=tool.GetFixedPoseInBodyFrame(), tip_corners=corners)
    monitor = builder.AddSystem(_make_monitor_class()(scenario, indices))
    monitor.set_name("monitor")
    builder.Connect(plant.get_body_poses_output_port(), monitor.poses_input)
    builder.Connect(plant.get_body_spatial_velocities_output_port(), monitor.velocities_input)
    builder.Connect(primitive.stroke_active_output, monitor.active_input)
    builder.Connect(monitor.pose_output, primitive.pose_measured_input)

    builder.ExportInput(primitive.command_input, ports.ARM_CYCLE_COMMAND)
    builder.ExportOutput(primitive.pose_commanded_output, ports.ARM_POSE_COMMANDED)
    builder.ExportOutput(monitor.pose_output, ports.ARM_POSE_MEASURED)
    builder.ExportOutput(plant.get_state_output_port(arm), ports.ARM_STATE_MEASURED)
    builder.ExportOutput(primitive.status_output, ports.ARM_STATUS)
    builder.ExportOutput(primitive.stroke_active_output, ports.STROKE_ACTIVE)
    for port in (monitor.truth_deformation_output, monitor.wrench_output, monitor.offset_output,
                 monitor.status_output, monitor.inserted_output, monitor.tip_output):
        builder.ExportOutput(port, port.get_name())
    if with_sensor:
        from twin.sensor import MagneticTactileSensor

        sensor = builder.AddSystem(MagneticTactileSensor(
            scenario.sensor, scenario.random_seed if seed is None else seed,
            rest_deformation=rest_deformation))
        sensor.set_name("sensor")
        builder.Connect(monitor.deformation_output, sensor.deformation_input)
        builder.Connect(primitive.stroke_state_output, sensor.stroke_state_input)
        builder.ExportOutput(sensor.counts_output, ports.TACTILE_COUNTS)
        builder.ExportOutput(sensor.stroke_output, ports.TACTILE_STROKE)
    if meshcat is not None:
        # MeshcatVisualizers + ContactVisualizer as scenario.visualization asks, without LCM
        # (ApplyVisualizationConfig refuses the scenario's lcm_bus "" without an LcmBuses
        # object).
        from twin.meshcat_viz import AddStationVisualization

        AddStationVisualization(builder, meshcat, scenario, plant, scene_graph)
    diagram = builder.Build()
    diagram.set_name("station")
    return diagram


# --------------------------------------------------------------------------------------------
# One cycle, for tests, benchmarks, calibration and datasets
# --------------------------------------------------------------------------------------------
def cycle_duration(scenario, lateral_move_mm: float) -> float:
    """Seconds from accepting a cycle command to its completion (see twin.primitive)."""
    from twin.primitive import cycle_times

    return cycle_times(scenario, lateral_move_mm)[-1]


def cycle_span(scenario, lateral_move_mm: float) -> float:
    """Sim seconds `run_cycle` runs one cycle from the clock's start: the cycle is accepted at
    the first poll, and two polls/ticks more let it complete and the monitor latch it."""
    m = scenario.motion
    return cycle_duration(scenario, lateral_move_mm) + 2 * max(m.poll_period, m.monitor_period)


def check_cycle_status(station, station_context, t_end: float, scenario, offset_mm: float,
                       lateral_move_mm: float = 0.0) -> None:
    """Raise StationError unless the station's one cycle, run to `t_end` (s), completed
    (`arm.status` completed = 1) without a fault (error code OK): `run_cycle`'s checks, for
    every caller that runs a cycle itself (`studies.bench.station`: a faulted arm stops where
    it is and the cycle's figures would describe a stroke that never happened). Its stroke may
    not be on tactile.stroke yet: `await_stroke`."""
    status = station.GetOutputPort(ports.ARM_STATUS).Eval(station_context)
    if int(status[0]) != 1:
        raise StationError(f"the cycle did not complete by t = {t_end:.3f} s "
                           f"(arm.status = {list(status)})")
    if int(status[3]) != ErrorCode.OK:
        raise StationError(f"the arm faulted the cycle: error code "
                           f"{ports.describe_error(status[3])} (offset_mm={offset_mm}, "
                           f"lateral_move_mm={lateral_move_mm}; arm.tracking_tolerance = "
                           f"{scenario.arm.tracking_tolerance:g} m)")


def stroke_wait_s(scenario) -> float:
    """Sim seconds after arm.status completes a cycle by which the twin's sensor has published
    its stroke on tactile.stroke: it publishes at its first sample after the stroke's end (the
    stroke ends at or before the completion), so one sample period 1/sensor.sample_rate, plus
    a plant step (a sample and the primitive's update at one instant, each on a grid of its
    own and rounded apart, come in either order) and a poll period (the completion is seen at
    the primitive's poll, up to one after the stroke's end)."""
    return (1.0 / scenario.sensor.sample_rate + scenario.plant_config.time_step
            + scenario.motion.poll_period)


def await_stroke(simulator, station, station_context, seq: int, scenario):
    """The StrokeSeries of cycle `seq` on the station's tactile.stroke, read once arm.status
    says the cycle completed without a fault: advance `simulator` (a Drake Simulator whose
    context holds `station_context`, or a function advance_to(t) of sim time t, s) a poll
    period at a time until the series with that seq is published, `stroke_wait_s` at most
    (the controller waits for it the same way: twin.ports). Reading the port at completion
    took the previous stroke's series (or seq 0's empty one) as this cycle's: 45 Hz with the
    ascent in the stroke and settle_time 0.005 s completed before the sensor's next sample.
    StationError (`check_stroke_seq`) if it never appears, e.g. no sample fell within the
    stroke at a very low sensor.sample_rate; a RuntimeError of the simulation propagates."""
    advance = simulator if callable(simulator) else simulator.AdvanceTo
    port = station.GetOutputPort(ports.TACTILE_STROKE)
    series = port.Eval(station_context)
    t_done = station_context.get_time()
    t_max = t_done + stroke_wait_s(scenario)
    step = scenario.motion.poll_period
    while int(series.seq) != int(seq) and station_context.get_time() < t_max:
        advance(min(t_max, station_context.get_time() + step))
        series = port.Eval(station_context)
    check_stroke_seq(series, seq, scenario,
                     f"by t = {t_done:.3f} s (waited to t = {station_context.get_time():.3f} s)")
    return series


def check_stroke_seq(series, seq: int, scenario, when: str) -> None:
    """Raise StationError unless `series` (tactile.stroke, read after `await_stroke`'s wait
    for cycle `seq`) is that cycle's stroke: a reader that took the one there would take the
    previous stroke's series (or seq 0's empty one) as this cycle's."""
    if int(series.seq) == int(seq):
        return
    rate = scenario.sensor.sample_rate
    held = f"stroke {series.seq}'s series" if series.seq else "no stroke yet (seq 0)"
    raise StationError(
        f"cycle {seq} completed {when} but tactile.stroke holds {held}, not its own: the "
        f"simulated sensor did not publish it within one sample period (1/sensor.sample_rate "
        f"= {1.0 / rate:.4g} s) of the completion; it publishes a stroke at its first sample "
        f"after the stroke's end, and none if no sample fell within the stroke (raise "
        f"sensor.sample_rate)")


def run_cycle(scenario, offset_mm: float, lateral_move_mm: float = 0.0,
              seed: int | None = None, meshcat=None, log_period: float = 0.0) -> dict:
    """Build a station at `offset_mm`, run one cycle moving by `lateral_move_mm`, return results.

    Returns a dict:
    - `series`: the stroke's `StrokeSeries` (tactile counts (T, 3));
    - `inserted`: True if the stroke inserted, False if blocked;
    - `truth`: offset_mm (at the stroke start), status, offset_end_mm, tip_depth_mm (how far the
      shallowest tip corner got below the housing top), max_force_n (max |pad force|), lateral_force_n (the lateral
      force y on the pad, N, where |pad force| peaks: its sign is the side of the offset);
    - `t`, `deformation` (T, 6), `wrench` (T, 6): the pad during the stroke, sampled at
      `log_period` (default: the sensor's sample period);
    - `sim_time` (s simulated, from simulator_config.start_time), `wall_time` (s).
    """
    import numbers

    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

    if (not isinstance(lateral_move_mm, numbers.Real) or isinstance(lateral_move_mm, bool)
            or not math.isfinite(lateral_move_mm)):
        # (NaN reached Simulator.AdvanceTo as the end time, which aborts the process; inf
        # never returned)
        raise ValueError(f"run_cycle: lateral_move_mm must be a finite number (mm), got "
                         f"{lateral_move_mm!r}")
    t_wall = time.perf_counter()
    station = MakeStation(scenario, offset_mm=offset_mm, seed=seed, meshcat=meshcat)
    builder = DiagramBuilder()
    builder.AddSystem(station)
    cmd = builder.AddSystem(ConstantVectorSource([1.0, float(lateral_move_mm)]))
    builder.Connect(cmd.get_output_port(), station.GetInputPort(ports.ARM_CYCLE_COMMAND))
    period = log_period or 1.0 / scenario.sensor.sample_rate
    logs = {name: LogVectorOutput(station.GetOutputPort(name), builder, period)
            for name in (ports.TRUTH_PAD_DEFORMATION, ports.TRUTH_PAD_WRENCH, ports.STROKE_ACTIVE,
                         ports.TRUTH_OFFSET_MM, ports.TRUTH_TIP_XZ)}
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    context = simulator.get_mutable_context()
    simulator.Initialize()
    station_context = station.GetMyContextFromRoot(context)
    executed = lateral_move_mm
    if scenario.memory.actuation_sigma_mm > 0:  # the arm lands off target (twin.primitive)
        from twin.primitive import actuation_error_mm

        executed += actuation_error_mm(scenario.random_seed if seed is None else seed, 1,
                                       scenario.memory.actuation_sigma_mm)
    # From the clock's start (simulator_config.start_time).
    t0 = context.get_time()
    t_end = t0 + cycle_span(scenario, executed)
    try:
        simulator.AdvanceTo(t_end)
    except RuntimeError as e:
        raise StationError(f"run_cycle(offset_mm={offset_mm}, lateral_move_mm="
                           f"{lateral_move_mm}): {e}") from None
    check_cycle_status(station, station_context, t_end, scenario, offset_mm, lateral_move_mm)
    try:  # (published up to a sample period after the completion: twin.ports)
        series = await_stroke(simulator, station, station_context, 1, scenario)
    except StationError:
        raise
    except RuntimeError as e:  # (the simulation's, as the cycle's above)
        raise StationError(f"run_cycle(offset_mm={offset_mm}, lateral_move_mm="
                           f"{lateral_move_mm}): {e}") from None
    data = {k: v.FindLog(context) for k, v in logs.items()}
    active = data[ports.STROKE_ACTIVE].data()[0] > 0.5
    t = data[ports.STROKE_ACTIVE].sample_times()
    deformation = data[ports.TRUTH_PAD_DEFORMATION].data().T[active]
    wrench = data[ports.TRUTH_PAD_WRENCH].data().T[active]
    offsets = data[ports.TRUTH_OFFSET_MM].data()[0][active]
    tip = data[ports.TRUTH_TIP_XZ].data().T[active]
    inserted = station.GetOutputPort(ports.TRUTH_INSERTED).Eval(station_context)[0]
    r = scenario.regions
    from twin.regions import status_of_offset

    e0 = float(offsets[0]) if len(offsets) else math.nan
    peak = int(np.argmax(np.linalg.norm(wrench[:, 3:], axis=1))) if len(wrench) else 0
    return {
        "series": series,
        "inserted": bool(inserted > 0.5),
        "truth": {
            "offset_mm": e0,
            "status": status_of_offset(e0, r.edges_mm, r.width_mm, r.n) if len(offsets) else 0,
            "offset_end_mm": float(offsets[-1]) if len(offsets) else math.nan,
            "tip_depth_mm": float(1e3 * (socket_geometry(scenario).top - tip[:, 1].min()))
            if len(tip) else math.nan,
            "max_force_n": float(np.max(np.linalg.norm(wrench[:, 3:], axis=1)))
            if len(wrench) else math.nan,
            "lateral_force_n": float(wrench[peak, 4]) if len(wrench) else math.nan,
        },
        "t": t[active],
        "deformation": deformation,
        "wrench": wrench,
        "sim_time": float(context.get_time() - t0),
        "wall_time": time.perf_counter() - t_wall,
    }
