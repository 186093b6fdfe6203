"""The MagneticTactileSensor LeafSystem: ports, zeroing per stroke, recorder, agreement with the
pure functions."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from twin import sensor as S
from twin.ports import StrokeSeries
from twin.sensor_config import SensorConfig


def drive(cfg, seed, schedule, t_after=None):
    """Feed (deformation, [active, seq]) per sample; return (counts per sample, final context)."""
    system = S.MagneticTactileSensor(cfg, seed)
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    dt = 1.0 / cfg.sample_rate
    outs = []
    for i, (q, stroke) in enumerate(schedule):
        system.deformation_input.FixValue(ctx, np.asarray(q, float))
        system.stroke_state_input.FixValue(ctx, np.asarray(stroke, float))
        # Samples happen at t = i·dt; stop just after each one so the input of the next holds.
        sim.AdvanceTo(i * dt + 0.25 * dt)
        outs.append(system.counts_output.Eval(ctx).copy())
    return system, ctx, np.array(outs)


def test_ports_and_names():
    system = S.MagneticTactileSensor(SensorConfig(), seed=0)
    assert system.get_input_port(0).get_name() == "pad.deformation"
    assert system.get_input_port(0).size() == 6
    assert system.get_input_port(1).get_name() == "stroke.state"
    assert system.get_output_port(0).get_name() == "tactile.counts"
    assert system.get_output_port(1).get_name() == "tactile.stroke"
    ctx = system.CreateDefaultContext()
    series = system.stroke_output.Eval(ctx)
    assert isinstance(series, StrokeSeries) and series.seq == 0 and series.counts.shape == (0, 3)


def test_the_creep_before_the_first_stroke_runs_from_the_start_time():
    """With simulator_config.start_time = 100 s the rest counts before any stroke read
    drift·100 s off zero (−500 counts on x here), as if the sensor had crept since t = 0."""
    cfg = SensorConfig(noise_std=[0.0, 0.0, 0.0], drift=[-5.0, 1.0, 2.0])
    system = S.MagneticTactileSensor(cfg, seed=0)
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    ctx.SetTime(100.0)
    system.deformation_input.FixValue(ctx, np.zeros(6))
    system.stroke_state_input.FixValue(ctx, np.zeros(2))
    sim.Initialize()
    dt = 1.0 / cfg.sample_rate
    sim.AdvanceTo(100.0 + 9.25 * dt)
    np.testing.assert_allclose(system.counts_output.Eval(ctx), np.array([-5.0, 1.0, 2.0]) * 9 * dt,
                               atol=cfg.lsb)


def test_leafsystem_matches_pure_functions_and_publishes_stroke():
    cfg = SensorConfig(noise_std=[1.5, 1.0, 2.0], latency=2 / 45.0, x0=0.2e-3, drift=[-5.0, 1.0, 2.0])
    rng = np.random.default_rng(1)
    stroke_defs = np.cumsum(rng.normal(0, 2e-5, (30, 6)), axis=0)
    pre = [(np.zeros(6), [0, 0])] * 5
    during = [(q, [1, 7]) for q in stroke_defs]
    post = [(np.zeros(6), [0, 7])] * 3
    system, ctx, outs = drive(cfg, 4, pre + during + post)
    series = system.stroke_output.Eval(ctx)
    assert series.seq == 7
    assert series.counts.shape == (30, 3)
    # The pure pipeline, with the stroke starting at global sample 5, gives the same numbers.
    expected = S.stroke_counts(stroke_defs, cfg, seed=4, k0=5)
    np.testing.assert_allclose(series.counts, expected, atol=1e-12)
    np.testing.assert_allclose(outs[5:35], expected, atol=1e-12)
    dt = 1 / cfg.sample_rate
    assert series.t_start == pytest.approx(5 * dt)
    assert series.t_end == pytest.approx(34 * dt)


def test_rezeroes_at_each_stroke():
    cfg = SensorConfig(noise_std=[0.0, 0.0, 0.0], lsb=1e-6, drift=[0.0, 0.0, 0.0], x0=0.0, y0=0.0,
                       chip_position=[0.0, 0.0], gain=[5757.0, 26203.0, 10929.0],
                       wavelength=5.702e-3)  # positive gains: the reading has the shear's sign
    held = np.array([2e-4, -1e-4, 1e-4, 0, 0, 0])  # a deformation left over from stroke 1
    sched = ([(np.zeros(6), [1, 1])] + [(held, [1, 1])] * 3 + [(held, [0, 1])]
             + [(held, [1, 2])] * 3 + [(held, [0, 2])])
    system, ctx, outs = drive(cfg, 0, sched)
    assert abs(outs[3, 0]) > 50 and outs[3, 1] < -20
    # The second stroke starts from the held deformation and reads zero.
    np.testing.assert_allclose(outs[5:8], 0.0, atol=1e-5)
    series = system.stroke_output.Eval(ctx)
    assert series.seq == 2 and series.counts.shape == (3, 3)


def test_seq_change_while_active_starts_a_new_stroke():
    cfg = SensorConfig()
    sched = [(np.zeros(6), [1, 1])] * 4 + [(np.zeros(6), [1, 2])] * 2
    system, ctx, _ = drive(cfg, 0, sched)
    series = system.stroke_output.Eval(ctx)
    assert series.seq == 1 and series.counts.shape == (4, 3)


def test_recorder_capacity():
    cfg = SensorConfig(max_samples=5)
    sched = [(np.zeros(6), [1, 3])] * 9 + [(np.zeros(6), [0, 3])]
    system, ctx, _ = drive(cfg, 0, sched)
    assert system.stroke_output.Eval(ctx).counts.shape == (5, 3)


def test_same_seed_same_series_in_the_system():
    cfg = SensorConfig()
    sched = [(np.array([1e-5 * i, 0, 0, 0, 0, 0]), [1, 1]) for i in range(10)]
    sched.append((np.zeros(6), [0, 1]))
    a = drive(cfg, 9, sched)
    S._noise_block.cache_clear()  # drawn again from the seed, not the memoised blocks
    b = drive(cfg, 9, sched)
    c = drive(cfg, 10, sched)
    sa, sb, sc = (r[0].stroke_output.Eval(r[1]).counts for r in (a, b, c))
    np.testing.assert_array_equal(sa, sb)
    assert not np.array_equal(sa, sc)


def test_bad_seed_rejected():
    with pytest.raises(ValueError, match="seed"):
        S.MagneticTactileSensor(SensorConfig(), seed=-1)


@pytest.mark.parametrize("q, stroke, port", [
    ([np.nan, 0, 0, 0, 0, 0], [1.0, 1.0], "pad.deformation"),
    ([np.inf, 0, 0, 0, 0, 0], [1.0, 1.0], "pad.deformation"),
    ([0.0] * 6, [1.0, np.nan], "stroke.state"),
])
def test_a_non_finite_input_is_a_simulation_failure_naming_its_port(q, stroke, port):
    """The ADC model passed NaN through np.clip (and sin(inf) is NaN, not saturation): an
    all-NaN stroke was published. An episode records the RuntimeError as SIM_DIVERGED."""
    system = S.MagneticTactileSensor(SensorConfig(), 0)
    name = system.deformation_input.get_name() if port == "pad.deformation" else port
    with pytest.raises(RuntimeError, match=rf"tactile sensor at t = .* input {name} = .* is "
                                           "not finite"):
        drive(SensorConfig(), 0, [(q, stroke)] * 3)
