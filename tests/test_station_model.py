"""Station pieces without a full simulation: geometry, validation, IK, plans, bushing math, ports."""

import math

import numpy as np
import pytest

from twin import ports
from twin.scenario import LoadScenario, ScenarioError


@pytest.fixture(scope="module")
def scenario():
    return LoadScenario()


def _load(text):
    return LoadScenario(data=text)


# --- geometry ---------------------------------------------------------------------------------
def test_capture_range_is_clearance_plus_both_chamfers(scenario):
    from twin.station import geometric_capture_range_mm

    k = scenario.socket
    assert geometric_capture_range_mm(scenario) == pytest.approx(1e3 * (k.clearance + 2 * k.chamfer))


def test_penetration_depth_of_points_in_the_walls(scenario):
    from twin.station import socket_geometry

    g = socket_geometry(scenario)
    half, top = 0.5 * g.slot_width, g.top
    assert g.penetration(0.0, top - 1e-3) == 0.0  # in the slot
    assert g.penetration(half + 1e-3, top + 1e-5) == 0.0  # above the housing
    assert g.penetration(half + 1e-3, top - 2e-5) == pytest.approx(2e-5)  # below the flat top
    assert g.penetration(-(half + 1e-3), top - 2e-5) == pytest.approx(2e-5)  # left side too
    assert g.penetration(half + 1e-5, top - 1.0e-3) == pytest.approx(1e-5)  # beside the slot wall
    # On the chamfer line itself the depth is zero; below it positive.
    x = half + 0.5 * g.chamfer
    z = top - 0.5 * g.chamfer_depth
    assert g.penetration(x, z) == pytest.approx(0.0, abs=1e-12)
    assert g.penetration(x + 1e-5, z - 1e-5) > 0


def test_raised_lip_stands_on_the_housing_top_beyond_its_distance(scenario):
    """The lip starts where the FFC corner lands `lip_distance` beyond the capture edge."""
    from twin.station import _socket_boxes, socket_geometry

    k, f = scenario.socket, scenario.ffc
    g = socket_geometry(scenario)
    assert k.lip_height > 0
    # An FFC offset P_R + d puts its corner at slot/2 + chamfer + d.
    p_r = 0.5 * (g.slot_width - f.width) + g.chamfer
    assert g.lip_x == pytest.approx(p_r + k.lip_distance + 0.5 * f.width)
    top, h = g.top, k.lip_height
    for side in (-1.0, 1.0):
        assert g.penetration(side * (g.lip_x + 2e-4), top + h - 3e-5) == pytest.approx(3e-5)
        assert g.penetration(side * (g.lip_x + 2e-4), top + h + 1e-6) == 0.0  # above the lip
        assert g.penetration(side * (g.lip_x - 1e-5), top + 1e-5) == 0.0  # before the lip
    lips = {name: (size, X.translation()) for name, size, X in _socket_boxes(scenario)
            if name.startswith("lip_")}
    assert set(lips) == {"lip_left", "lip_right"}
    for size, p in lips.values():
        assert abs(p[0]) - 0.5 * size[0] == pytest.approx(g.lip_x)  # inner edge
        assert abs(p[0]) + 0.5 * size[0] == pytest.approx(0.5 * k.housing_width)  # outer edge
        assert p[2] - 0.5 * size[2] == pytest.approx(top) and size[2] == pytest.approx(h)
    flat = _load("socket: {lip_height: 0.0}")
    assert not any(n.startswith("lip_") for n, _, _ in _socket_boxes(flat))
    assert socket_geometry(flat).penetration(g.lip_x + 2e-4, top + 1e-5) == 0.0


@pytest.mark.parametrize("model", ["chain", "strip"])
def test_ffc_roll_lowers_the_right_corner_with_the_tip_centre_under_the_tool(model):
    from twin.station import MakeStation, ffc_link_lengths

    roll = 0.01
    s = _load(f"ffc: {{roll: {roll}, model: {model}}}")
    station = MakeStation(s, offset_mm=0.3, with_sensor=False)
    plant = station.GetSubsystemByName("plant")
    ctx = plant.CreateDefaultContext()
    f = s.ffc
    tip = plant.GetBodyByName(f"ffc_link{len(ffc_link_lengths(f)) - 1}")
    X = plant.EvalBodyPoseInWorld(ctx, tip)
    L_tip = ffc_link_lengths(f)[-1]
    left, right = (X.multiply(np.array([sx * 0.5 * f.width, 0.0, -L_tip])) for sx in (-1, 1))
    assert left[2] - right[2] == pytest.approx(f.width * math.sin(roll), rel=2e-3)
    assert 0.5 * (left[0] + right[0]) == pytest.approx(0.3e-3, abs=1e-6)


def test_truth_offset_and_status_read_the_tip_bottom_edge_not_the_link_frame():
    """The tip link's frame is tip_length above the edge the slot meets: with a roll of 0.05 rad
    that frame sits 0.15 mm to the side (it read 0.55 mm, R1, for an edge at 0.40 mm, M)."""
    from twin import ports
    from twin.station import MakeStation

    for roll in (0.0, 0.05):
        station = MakeStation(_load(f"ffc: {{roll: {roll}}}"), offset_mm=0.40, with_sensor=False)
        ctx = station.CreateDefaultContext()
        station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])
        offset = station.GetOutputPort(ports.TRUTH_OFFSET_MM).Eval(ctx)[0]
        assert offset == pytest.approx(0.40, abs=1e-3), roll
        assert offset == pytest.approx(1e3 * station.GetOutputPort(ports.TRUTH_TIP_XZ).Eval(ctx)[0])
        assert station.GetOutputPort(ports.TRUTH_STATUS).Eval(ctx)[0] == 0.0, roll


def test_socket_boxes_leave_the_slot_and_chamfer_open(scenario):
    """Sample points: inside the slot/chamfer no shape, inside the walls some shape."""
    from scipy.spatial import Delaunay

    from twin.station import _socket_boxes, _socket_wall_vertices, socket_geometry

    g = socket_geometry(scenario)
    boxes = _socket_boxes(scenario)
    walls = [Delaunay(_socket_wall_vertices(scenario, side).T) for side in (-1.0, 1.0)]

    def covered(p):
        for _, size, X in boxes:
            q = X.inverse().multiply(np.asarray(p))
            if np.all(np.abs(q) <= 0.5 * np.asarray(size) + 1e-12):
                return True
        return any(w.find_simplex(np.asarray(p), tol=1e-12) >= 0 for w in walls)

    half, top = 0.5 * g.slot_width, g.top
    rng = np.random.default_rng(0)
    for _ in range(400):
        x = rng.uniform(-half - 2e-3, half + 2e-3)
        z = rng.uniform(0.05e-3, top - 1e-6)
        depth = g.penetration(x, z)
        inside_wall = abs(x) > half and depth > 1e-7
        open_space = abs(x) < half - 1e-7 or (abs(x) > half and depth == 0.0 and z < top)
        if inside_wall:
            assert covered([x, 0.0, z]), (x, z)
        elif open_space and g.penetration(x, z) == 0.0 and abs(x) < half + g.chamfer:
            assert not covered([x, 0.0, z]), (x, z)


def test_ffc_links_add_up_to_the_free_length(scenario):
    from twin.station import ffc_link_lengths

    lengths = ffc_link_lengths(scenario.ffc)
    assert len(lengths) == scenario.ffc.links
    assert sum(lengths) == pytest.approx(scenario.ffc.free_length)
    assert lengths[-1] == pytest.approx(scenario.ffc.tip_length)
    strip = _load("ffc: {model: strip}")
    assert ffc_link_lengths(strip.ffc) == [strip.ffc.free_length]


# --- bad input ---------------------------------------------------------------------------------
@pytest.mark.parametrize("text, field", [
    ("socket: {clearance: 0.0}", "socket.clearance"),
    ("socket: {clearance: -0.0001}", "socket.clearance"),
    ("socket: {chamfer_depth: 0.004}", "socket.chamfer_depth"),
    ("socket: {slot_gap: 0.0002}", "socket.slot_gap"),
    ("motion: {insert_depth: 0.0035}", "motion.insert_depth"),
    ("motion: {inserted_depth: 0.0002}", "motion.inserted_depth"),
    ("pad: {mass: 0.0001}", "pad.mass"),
    ("pad: {inertia: 1.0e-9}", "pad.inertia"),
    ("ffc: {joint_inertia: 1.0e-11}", "ffc.joint_inertia"),
    ("ffc: {tip_length: 0.009}", "ffc.tip_length"),
    ("arm: {kp: [1.0, 2.0]}", "arm.kp"),
    ("motion: {insert_speed: -0.001}", "motion.insert_speed"),
    ("socket: {housing_width: 0.0168}", "socket.housing_width"),
    ("socket: {lip_height: -0.0001}", "socket.lip_height"),
    ("socket: {lip_distance: 0.003}", "socket.lip_distance"),
    ("socket: {lip_height: 0.003}", "socket.lip_height"),
    ("ffc: {roll: 0.2}", "ffc.roll"),
])
def test_impossible_station_values_name_the_field(text, field):
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        _load(text)


def test_offset_outside_the_workspace_fails_before_simulating(scenario):
    from twin.station import MakeStation

    with pytest.raises(ScenarioError, match="offset_mm"):
        MakeStation(scenario, offset_mm=25.0)
    with pytest.raises(ScenarioError, match="offset_mm"):
        MakeStation(scenario, offset_mm=math.nan)


def test_unreachable_arm_base_fails_with_ik_message():
    from twin.station import MakeStation

    far = _load("arm: {base_xyz: [-2.0, 0.0, -0.1]}")
    with pytest.raises(ScenarioError, match=r"offset_mm.*arm\.base_xyz.*inverse kinematics"):
        MakeStation(far, offset_mm=0.0)


def test_hardware_flavour_exports_the_same_public_ports(scenario):
    from twin.station import MakeStation

    sim = ports.public_port_names(MakeStation(scenario, with_sensor=True))
    hw = MakeStation(scenario, hardware=True)
    assert ports.public_port_names(hw) == sim
    assert not any(hw.get_output_port(i).get_name().startswith(ports.TRUTH_PREFIX)
                   for i in range(hw.num_output_ports()))


def test_no_station_output_feeds_through_from_an_input_on_either_path(scenario):
    """A controller that reads `arm.status` and commands `arm.cycle_command` from its own
    state must build against both stations: a sim output declared with Drake's default
    prerequisites (every input) reported an algebraic loop the hardware station does not."""
    from pydrake.systems.framework import DiagramBuilder, LeafSystem

    from twin.station import MakeStation

    class Commander(LeafSystem):  # default prerequisites: its output depends on its input
        def __init__(self):
            super().__init__()
            self.DeclareVectorInputPort("status", 4)
            self.DeclareVectorOutputPort("command", 2, lambda c, o: o.SetFromVector([0.0, 0.0]))

    for hardware in (False, True):
        station = MakeStation(scenario, hardware=hardware)
        assert [(i, o) for i in range(station.num_input_ports())
                for o in range(station.num_output_ports())
                if station.HasDirectFeedthrough(i, o)] == [], hardware
        builder = DiagramBuilder()
        builder.AddSystem(station)
        me = builder.AddSystem(Commander())
        builder.Connect(station.GetOutputPort(ports.ARM_STATUS), me.get_input_port())
        builder.Connect(me.get_output_port(), station.GetInputPort(ports.ARM_CYCLE_COMMAND))
        builder.Build()


# --- IK and the cycle plan ---------------------------------------------------------------------
def test_ik_reaches_the_waypoints_exactly(scenario):
    from twin.station import Q_GUESS, ArmKinematics, tool_height

    kin = ArmKinematics(scenario)
    for x in (-1.5e-3, 0.0, 0.35e-3, 3e-3):
        p = np.array([x, 0.0, tool_height(scenario)])
        q = kin.solve(p, Q_GUESS)
        X = kin.fk(q)
        assert np.linalg.norm(X.translation() - p) < 1e-6
        # (the orientation constraint is on 1 - cos θ: 5e-5 rad moves the tip < 1 µm)
        assert np.allclose(X.rotation().matrix(), np.eye(3), atol=5e-5)
        assert np.all(q >= kin.lower - 1e-9) and np.all(q <= kin.upper + 1e-9)


def test_plan_follows_straight_lines_and_the_set_speeds(scenario):
    from twin.primitive import (
        DESCENT_KNOTS,
        PLAN_KNOTS,
        cycle_times,
        interpolate_plan,
        knot_path_error,
        plan_cycle,
    )
    from twin.station import Q_GUESS, ArmKinematics, tool_height

    kin = ArmKinematics(scenario)
    q0 = kin.solve([0.0, 0.0, tool_height(scenario)], Q_GUESS)
    plan = plan_cycle(scenario, kin, q0, 0.0, 0.5)
    assert len(plan["times"]) == PLAN_KNOTS
    assert np.all(np.diff(plan["times"]) >= 0)
    t = cycle_times(scenario, 0.5)
    assert plan["times"][-1] == pytest.approx(t[-1])
    m = scenario.motion
    assert t[3] - t[2] == pytest.approx((m.approach_height + m.insert_depth) / m.insert_speed)
    # The tool stays within 1 µm of the commanded straight path (joint-linear between knots).
    assert knot_path_error(scenario, kin, plan) < 1e-6
    # Mid-descent the commanded pose is at x = 0.5 mm, descending at the insert speed.
    s = 0.5 * (t[2] + t[3])
    _, _, pose = interpolate_plan(plan, s)
    assert pose[0] == pytest.approx(0.5e-3)
    _, _, pose2 = interpolate_plan(plan, s + 0.01)
    assert (pose[2] - pose2[2]) / 0.01 == pytest.approx(m.insert_speed, rel=1e-6)
    assert plan["times"][3 + DESCENT_KNOTS] == pytest.approx(t[4])


def test_interpolate_plan_holds_before_and_after():
    from twin.primitive import hold_plan, interpolate_plan

    plan = hold_plan(np.arange(6.0), 0.1, 0.02)
    for s in (-1.0, 0.0, 5.0):
        q, v, pose = interpolate_plan(plan, s)
        assert np.allclose(q, np.arange(6.0)) and np.allclose(v, 0.0)
        assert pose[0] == pytest.approx(1e-4)


# --- the pad bushing ---------------------------------------------------------------------------
def test_bushing_math_agrees_with_drake(scenario):
    """Deformation and wrench of the monitor's pure functions vs Drake's bushing force."""
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.math import SpatialVelocity

    from twin.station import (
        MakeStation,
        bushing_deformation,
        bushing_deformation_rate,
        bushing_wrench_on_pad,
    )

    station = MakeStation(scenario, with_sensor=False)
    plant = station.GetSubsystemByName("plant")
    ctx = station.CreateDefaultContext()
    pc = plant.GetMyContextFromRoot(ctx)
    pad = plant.GetBodyByName("pad")
    X_WP = plant.EvalBodyPoseInWorld(pc, pad)
    A = plant.GetFrameByName("pad_mount")
    C = plant.GetFrameByName("pad_skin")
    d0 = bushing_deformation(A.CalcPoseInWorld(pc), C.CalcPoseInWorld(pc))  # the static sag
    assert d0[0] < 0 and abs(d0[1]) < 1e-9
    # Push the pad up 0.2 mm, right 0.1 mm, into the finger 0.05 mm, tilt it, and move it.
    dX = RigidTransform(RollPitchYaw(0.01, -0.02, 0.015), [1e-4, 5e-5, 2e-4])
    plant.SetFreeBodyPose(pc, pad, RigidTransform(dX.rotation().multiply(X_WP.rotation()),
                                                  X_WP.translation() + dX.translation()))
    plant.SetFreeBodySpatialVelocity(pc, pad,
                                     SpatialVelocity([0.1, -0.2, 0.05], [1e-3, -2e-3, 3e-3]))
    d = bushing_deformation(A.CalcPoseInWorld(pc), C.CalcPoseInWorld(pc))
    # Pad frame axes: x = world +z (up), y = world +x, z = world +y (into the finger).
    assert d[:3] - d0[:3] == pytest.approx([2e-4, 1e-4, 5e-5], abs=1e-8)
    out = station.GetOutputPort(ports.TRUTH_PAD_DEFORMATION).Eval(ctx)
    assert np.allclose(out, d)
    V_WA = A.CalcSpatialVelocityInWorld(pc)
    V_WC = C.CalcSpatialVelocityInWorld(pc)
    rate = bushing_deformation_rate(A.CalcPoseInWorld(pc), C.CalcPoseInWorld(pc), V_WA, V_WC)
    mine = bushing_wrench_on_pad(d, rate, scenario.pad)
    (bushing,) = [plant.get_force_element(i) for i in
                  [__import__("pydrake.multibody.tree", fromlist=["ForceElementIndex"])
                   .ForceElementIndex(k) for k in range(plant.num_force_elements())]
                  if type(plant.get_force_element(i)).__name__.startswith("LinearBushing")]
    # pydrake 1.51 returns this spatial force expressed in frame C (pad_skin), bushing_wrench_
    # on_pad in frame A (pad_mount): the same frame without rotation, where only the pad-x =
    # world-z stiffness can carry the static sag. With the pad rotated 0.027 rad the force
    # differs by ~3 % from that frame alone (R_CA·force matches Drake's to 1e-14), the torque
    # by ~1.4 % (the frame and the small-angle N(q) torque map): test_physics_qa_items.py.
    F = bushing.CalcBushingSpatialForceOnFrameC(pc)
    assert np.allclose(mine[3:], F.translational(), rtol=0.05, atol=1e-2)
    assert np.allclose(mine[:3], F.rotational(), rtol=0.05, atol=2e-4)
    wrench = station.GetOutputPort(ports.TRUTH_PAD_WRENCH).Eval(ctx)
    assert np.allclose(wrench, mine)
    # Without rotation (and with velocity) the force agrees exactly.
    plant.SetFreeBodyPose(pc, pad, RigidTransform(X_WP.rotation(),
                                                  X_WP.translation() + dX.translation()))
    plant.SetFreeBodySpatialVelocity(pc, pad,
                                     SpatialVelocity([0.0, 0.0, 0.0], [1e-3, -2e-3, 3e-3]))
    XA, XC = A.CalcPoseInWorld(pc), C.CalcPoseInWorld(pc)
    rate = bushing_deformation_rate(XA, XC, A.CalcSpatialVelocityInWorld(pc),
                                    C.CalcSpatialVelocityInWorld(pc))
    mine = bushing_wrench_on_pad(bushing_deformation(XA, XC), rate, scenario.pad)
    F = bushing.CalcBushingSpatialForceOnFrameC(pc)
    assert np.allclose(mine[3:], F.translational(), rtol=1e-4, atol=1e-7)
    assert mine[3] < 0  # pushed up: the elastomer pulls the pad back down (pad x = world up)


# --- ports -------------------------------------------------------------------------------------
def test_station_exports_exactly_the_public_ports_plus_truth(scenario):
    from twin.station import MakeStation

    station = MakeStation(scenario)
    names = ports.public_port_names(station)
    assert names["inputs"] == set(ports.PUBLIC_PORTS["inputs"])
    assert names["outputs"] == set(ports.PUBLIC_PORTS["outputs"])
    outs = {station.get_output_port(i).get_name() for i in range(station.num_output_ports())}
    for truth in (ports.TRUTH_OFFSET_MM, ports.TRUTH_STATUS, ports.TRUTH_INSERTED,
                  ports.TRUTH_PAD_DEFORMATION, ports.TRUTH_PAD_WRENCH):
        assert truth in outs
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])
    assert station.GetOutputPort(ports.ARM_STATE_MEASURED).Eval(ctx).shape == (12,)
    assert list(station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)) == [0.0, 0.0, 0.0, 0.0]
    assert station.GetOutputPort(ports.TRUTH_INSERTED).Eval(ctx)[0] == -1.0


def test_start_offset_and_pose_ports(scenario):
    from twin.station import MakeStation, tool_height

    station = MakeStation(scenario, offset_mm=-0.75)
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])
    assert station.GetOutputPort(ports.TRUTH_OFFSET_MM).Eval(ctx)[0] == pytest.approx(-0.75,
                                                                                      abs=2e-3)
    r = scenario.regions
    from twin.regions import status_of_offset

    assert station.GetOutputPort(ports.TRUTH_STATUS).Eval(ctx)[0] == status_of_offset(
        -0.75, r.edges_mm, r.width_mm, r.n)
    cmd = station.GetOutputPort(ports.ARM_POSE_COMMANDED).Eval(ctx)
    meas = station.GetOutputPort(ports.ARM_POSE_MEASURED).Eval(ctx)
    assert cmd[:3] == pytest.approx([-0.75e-3, 0.0, tool_height(scenario)], abs=1e-9)
    assert np.allclose(meas[:3], cmd[:3], atol=2e-7)  # the IK's position tolerance
    assert np.allclose(meas[3:], cmd[3:], atol=1e-5)
