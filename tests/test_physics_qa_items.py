"""The physics review's items: the contacts' SAP relaxation times are scenario fields (and the
defaults are the plant the fits ran with), the sensor rests at the pad's real sag, and the
bushing wrench's expression frame."""

import warnings

import numpy as np
import pytest

from twin import ports
from twin.scenario import DumpScenario, LoadScenario, ScenarioError

TIMES = ("socket.contact_relaxation_time", "ffc.relaxation_time", "socket.relaxation_time")


def _set(scenario, path, value):
    section, field = path.split(".")
    setattr(getattr(scenario, section), field, value)
    return scenario


def _cycle(scenario, offset_mm=0.0):
    from twin.station import run_cycle

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_cycle(scenario, offset_mm, seed=1)


@pytest.fixture(scope="module")
def default_cycle():
    return _cycle(LoadScenario())


# --- 1. SAP relaxation times ------------------------------------------------------------------
def test_every_contact_geometry_carries_its_scenario_relaxation_time():
    from twin.station import MakeStation

    s = LoadScenario()
    for path, value in zip(TIMES, (0.05, 0.07, 0.09), strict=True):
        _set(s, path, value)
    station = MakeStation(s, with_sensor=False)
    inspector = station.GetSubsystemByName("scene_graph").model_inspector()
    seen = {}
    for gid in inspector.GetAllGeometryIds():
        props = inspector.GetProximityProperties(gid)
        if props is None:
            continue
        name = inspector.GetName(gid)
        kind = ("contact" if "socket_contact" in name else "ffc" if "ffc_link" in name
                else "socket" if "socket_" in name else name)
        assert props.HasProperty("material", "relaxation_time"), name
        seen.setdefault(kind, set()).add(props.GetProperty("material", "relaxation_time"))
    assert seen == {"contact": {0.05}, "ffc": {0.07}, "socket": {0.09}}


def test_the_defaults_are_the_plant_the_fits_ran_with(monkeypatch, default_cycle):
    """Without the property the plant used a hidden 0.1 s: the defaults give that plant bit
    for bit, and the stored values of it (computed before the fields existed)."""
    import twin.station as S

    original = S._contact_props

    def without_time(*args):
        props = original(*args)
        props.RemoveProperty("material", "relaxation_time")
        return props

    monkeypatch.setattr(S, "_contact_props", without_time)
    old = _cycle(LoadScenario())
    np.testing.assert_array_equal(default_cycle["wrench"], old["wrench"])
    np.testing.assert_array_equal(default_cycle["series"].counts, old["series"].counts)
    # Pad axial force (N, pad x) of the default aligned stroke (seed 1) before the change.
    w = default_cycle["wrench"]
    assert len(w) == 69
    assert w[55, 3] == pytest.approx(-0.023272460052130035, rel=1e-6)
    assert w[65, 3] == pytest.approx(-0.2450339341239237, rel=1e-6)


def test_the_relaxation_time_controls_the_grip(default_cycle):
    """SAP adds the two geometries' times: the pads' 0 leaves the FFC's 0.1 s, both 0 remove
    the dissipation. The grip pushes the FFC (and the pad, -x) back up."""
    grip = -default_cycle["wrench"][:, 3].min()
    s = _set(LoadScenario(), "socket.contact_relaxation_time", 0.0)
    pads_only = -_cycle(s)["wrench"][:, 3].min()
    none = -_cycle(_set(s, "ffc.relaxation_time", 0.0))["wrench"][:, 3].min()
    assert grip == pytest.approx(0.245, abs=0.01)
    assert 0.05 < pads_only < 0.5 * grip
    assert none < 0.0  # no push-back: the pad still hangs (elastomer pulling up)


@pytest.mark.parametrize("path", TIMES)
@pytest.mark.parametrize("text", ["-0.1", ".nan", ".inf"])
def test_a_bad_relaxation_time_is_refused_naming_it(path, text):
    section, field = path.split(".")
    with pytest.raises(ScenarioError, match=rf"`{section}\.{field}`"):
        LoadScenario(data=f"{section}: {{{field}: {text}}}")


def test_relaxation_times_round_trip_through_yaml():
    s = LoadScenario()
    for path, value in zip(TIMES, (0.0, 0.25, 0.125), strict=True):
        _set(s, path, value)
    back = LoadScenario(data=DumpScenario(s), scenario_name="Default")
    assert (back.socket.contact_relaxation_time, back.ffc.relaxation_time,
            back.socket.relaxation_time) == (0.0, 0.25, 0.125)
    d = LoadScenario()  # the packaged default.yaml
    assert (d.socket.contact_relaxation_time, d.ffc.relaxation_time,
            d.socket.relaxation_time) == (0.1, 0.1, 0.1)


# --- 2. the sensor rests at the pad's sag -----------------------------------------------------
def _quiet(s, latency=0.0):
    s.sensor.noise_std = [0.0, 0.0, 0.0]
    s.sensor.drift = [0.0, 0.0, 0.0]
    s.sensor.latency = latency
    return s


def test_pad_rest_deformation_is_the_station_start():
    from twin.station import MakeStation, pad_rest_deformation

    s = LoadScenario()
    rest = pad_rest_deformation(s)
    assert rest[0] == pytest.approx(-0.098e-3, abs=1e-6) and not rest[1:].any()
    station = MakeStation(s, with_sensor=False)
    ctx = station.CreateDefaultContext()
    d = station.GetOutputPort(ports.TRUTH_PAD_DEFORMATION).Eval(ctx)
    np.testing.assert_allclose(d, rest, atol=1e-12)


def test_counts_before_the_first_stroke_read_zero():
    """They read -49 counts on x (the sag against a zero-deformation zero) before the fix."""
    from pydrake.systems.analysis import Simulator

    from twin.station import MakeStation

    s = _quiet(LoadScenario())
    station = MakeStation(s, offset_mm=0.0, seed=1)
    sim = Simulator(station)
    ctx = sim.get_mutable_context()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])  # no cycle
    sim.Initialize()
    for t in (0.1, 0.5):
        sim.AdvanceTo(t)
        counts = station.GetOutputPort(ports.TACTILE_COUNTS).Eval(ctx)
        assert np.abs(counts).max() <= 0.5 * s.sensor.lsb + 0.5, (t, counts)


def test_a_latency_does_not_zero_the_first_stroke_on_a_fake_rest():
    """With a latency the first stroke's zero comes from the delay line's initial contents:
    they were the zero-deformation reading, and samples 5-20 read ~-50 counts on x."""
    s = _quiet(LoadScenario(), latency=0.1)
    assert round(s.sensor.latency * s.sensor.sample_rate) > 3
    lag = _cycle(s)["series"].counts
    no_lag = _cycle(_quiet(LoadScenario()))["series"].counts
    assert np.abs(lag[:20, 0]).max() < 3.0
    assert abs(lag[5:20, 0].mean() - no_lag[5:20, 0].mean()) < 2.0


def test_the_leafsystem_and_stroke_counts_share_the_rest():
    """A stroke that starts within the latency reads the rest in both."""
    from pydrake.systems.analysis import Simulator

    from twin import sensor as S
    from twin.sensor_config import SensorConfig

    cfg = SensorConfig(latency=3 / 45.0)
    rest = np.array([-1e-4, 2e-5, 1e-5, 0.0, 1e-3, 0.0])
    rng = np.random.default_rng(2)
    stroke = rest + np.cumsum(rng.normal(0, 2e-5, (12, 6)), axis=0)
    system = S.MagneticTactileSensor(cfg, 3, rest_deformation=rest)
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    dt = 1.0 / cfg.sample_rate
    outs = []
    for i, (q, st) in enumerate([(rest, [0, 0])] + [(q, [1, 1]) for q in stroke]):
        system.deformation_input.FixValue(ctx, q)
        system.stroke_state_input.FixValue(ctx, np.asarray(st, float))
        sim.AdvanceTo(i * dt + 0.25 * dt)
        outs.append(system.counts_output.Eval(ctx).copy())
    expected = S.stroke_counts(stroke, cfg, seed=3, k0=1, rest_deformation=rest)
    np.testing.assert_allclose(np.array(outs[1:]), expected, atol=1e-12)
    # Before the stroke: the rest reading minus the noise-free rest zero.
    a = S.analog_counts(rest, cfg)
    np.testing.assert_allclose(outs[0], S.reading(a, 3, 0, cfg) - a, atol=1e-12)
    with pytest.raises(ValueError, match="rest_deformation"):
        S.MagneticTactileSensor(cfg, 3, rest_deformation=[0.0] * 5)
    with pytest.raises(ValueError, match="rest_deformation"):
        S.stroke_counts(stroke, cfg, seed=3, rest_deformation=[np.nan] * 6)


# --- 3. documented facts ----------------------------------------------------------------------
def test_shear_channels_carry_no_half():
    """twin.sensor's docstring: b_x = e^(-kd)·sin(kξ) (twice B_x/B0), b_z keeps the ½."""
    from twin import sensor as S
    from twin.sensor_config import SensorConfig

    cfg = SensorConfig(x0=0.0, y0=0.0, chip_position=[0.0, 0.0])
    k = 2 * np.pi / cfg.wavelength
    b = S.normalized_field([-0.25 * cfg.wavelength, 0, 0, 0, 0, 0], cfg)  # ξ = π/2, η = 0
    decay = np.exp(-k * cfg.gap)
    np.testing.assert_allclose(b, [decay, 0.0, 0.5 * decay], atol=1e-15)


def test_drakes_bushing_force_is_expressed_in_frame_c():
    """bushing_wrench_on_pad expresses the wrench in A, CalcBushingSpatialForceOnFrameC in C:
    with the pad rotated, the force differs by R_CA alone; the torque also by the small-angle
    torque map."""
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.math import SpatialVelocity
    from pydrake.multibody.tree import ForceElementIndex

    from twin.station import (
        MakeStation,
        bushing_deformation,
        bushing_deformation_rate,
        bushing_wrench_on_pad,
    )

    s = LoadScenario()
    station = MakeStation(s, with_sensor=False)
    plant = station.GetSubsystemByName("plant")
    pc = plant.GetMyContextFromRoot(station.CreateDefaultContext())
    pad = plant.GetBodyByName("pad")
    X_WP = plant.EvalBodyPoseInWorld(pc, pad)
    A, C = plant.GetFrameByName("pad_mount"), plant.GetFrameByName("pad_skin")
    dX = RigidTransform(RollPitchYaw(0.01, -0.02, 0.015), [1e-4, 5e-5, 2e-4])
    plant.SetFreeBodyPose(pc, pad, RigidTransform(dX.rotation().multiply(X_WP.rotation()),
                                                  X_WP.translation() + dX.translation()))
    plant.SetFreeBodySpatialVelocity(pc, pad,
                                     SpatialVelocity([0.1, -0.2, 0.05], [1e-3, -2e-3, 3e-3]))
    XA, XC = A.CalcPoseInWorld(pc), C.CalcPoseInWorld(pc)
    rate = bushing_deformation_rate(XA, XC, A.CalcSpatialVelocityInWorld(pc),
                                    C.CalcSpatialVelocityInWorld(pc))
    mine = bushing_wrench_on_pad(bushing_deformation(XA, XC), rate, s.pad)
    (bushing,) = [e for e in (plant.get_force_element(ForceElementIndex(i))
                              for i in range(plant.num_force_elements()))
                  if type(e).__name__.startswith("LinearBushing")]
    F = bushing.CalcBushingSpatialForceOnFrameC(pc)
    R_CA = XC.rotation().inverse().multiply(XA.rotation()).matrix()
    scale = np.abs(F.translational()).max()
    assert np.abs(mine[3:] - F.translational()).max() > 0.01 * scale  # not the same frame
    np.testing.assert_allclose(R_CA @ mine[3:], F.translational(), rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(R_CA @ mine[:3], F.rotational(), rtol=0.03,
                               atol=0.03 * np.abs(F.rotational()).max())


def test_the_calibration_report_reads_a_latency_from_the_pads_rest():
    # The physics report's series once took the latency's first samples from zero deformation
    # (about -50 counts on x against the station's sagged pad).
    import dataclasses as dc

    from twin.calibrate_sensor import physics_report_set
    from twin.scenario import LoadScenario
    from twin.station import pad_rest_deformation

    s = LoadScenario()
    s.sensor = dc.replace(s.sensor, latency=0.1)
    still = np.tile(pad_rest_deformation(s), (60, 1))  # a stroke that never touches
    series, labels = physics_report_set(s, {0: [(None, still)]}, [0], {0: 3}, seed=1)
    assert series.shape == (3, 60, 3) and list(labels) == [0, 0, 0]
    assert abs(series[:, :20, 0].mean()) < 5.0
