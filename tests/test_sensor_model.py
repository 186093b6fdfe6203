"""The magnetic tactile sensor: field model, digitisation, zeroing, seeding, LeafSystem."""

import dataclasses as dc
import math

import numpy as np
import pytest

from twin import sensor as S
from twin.sensor_config import SensorConfig, ValidateSensorConfig


def centred(**kw) -> SensorConfig:
    """A sensor with the chip centred in the pattern and on the pad, no drift, and fixed
    positive gains and period (the model's sign conventions, not the calibrated mounting)."""
    base = dict(x0=0.0, y0=0.0, chip_position=[0.0, 0.0], drift=[0.0, 0.0, 0.0],
                gain=[5757.0, 26203.0, 10929.0], wavelength=5.702e-3)
    base.update(kw)
    return SensorConfig(**base)


def quiet(**kw) -> SensorConfig:
    """A noise-free centred sensor with a fine lsb, so shapes can be compared exactly."""
    c = centred(noise_std=[0.0, 0.0, 0.0], lsb=1e-6, **kw)
    ValidateSensorConfig(c)
    return c


def deformation(ux=0.0, uy=0.0, uz=0.0, roll=0.0, pitch=0.0, yaw=0.0):
    return np.array([ux, uy, uz, roll, pitch, yaw])


def test_zero_deformation_reads_zero_after_zeroing():
    cfg = centred(x0=0.3e-3, y0=-0.2e-3, offset=[120.0, -40.0, 900.0], noise_std=[1.0, 1.0, 1.0])
    out = S.stroke_counts(np.zeros((50, 6)), cfg, seed=3)
    # Only noise remains: the mean error is the zero's (σ/√8 ≈ 0.35) plus the samples' (σ/√50),
    # ≈ 0.4 counts; 1.5 is ~4σ. The spread is noise_std (1 count) plus the lsb rounding.
    assert np.all(np.abs(out.mean(axis=0)) < 1.5)
    assert np.all(out.std(axis=0) < 2.0)
    noiseless = S.stroke_counts(np.zeros((10, 6)), quiet(x0=0.3e-3, offset=[5.0, 6.0, 7.0]), 0)
    np.testing.assert_allclose(noiseless, 0.0, atol=1e-6)


def test_pure_normal_load_changes_magnitude_only():
    cfg = quiet(x0=0.4e-3, y0=0.25e-3)
    b_rest = S.normalized_field(deformation(), cfg)
    for uz in (0.05e-3, 0.2e-3, 0.5e-3):
        b = S.normalized_field(deformation(uz=uz), cfg)
        k = 2 * math.pi / cfg.wavelength
        # Same direction, magnitude up by exactly e^(k·uz) (the gap shrinks by uz).
        np.testing.assert_allclose(b / np.linalg.norm(b), b_rest / np.linalg.norm(b_rest),
                                   atol=1e-12)
        assert np.linalg.norm(b) / np.linalg.norm(b_rest) == pytest.approx(math.exp(k * uz))
    # Relief (negative compression) weakens the field, also along the same direction.
    assert np.linalg.norm(S.normalized_field(deformation(uz=-0.2e-3), cfg)) < np.linalg.norm(b_rest)


def test_normal_load_does_not_move_shear_channels_at_centred_chip():
    cfg = quiet()
    counts = S.stroke_counts(np.array([deformation(), deformation(uz=0.3e-3)]), cfg, seed=0)
    assert counts[1, 0] == pytest.approx(0.0, abs=1e-6)
    assert counts[1, 1] == pytest.approx(0.0, abs=1e-6)
    assert counts[1, 2] > 100.0


def test_lateral_shear_sign_flips_y_channel():
    cfg = quiet()
    defs = np.array([deformation(), deformation(uy=0.1e-3), deformation(uy=-0.1e-3)])
    c = S.stroke_counts(defs, cfg, seed=0)
    assert c[1, 1] > 10.0
    assert c[2, 1] == pytest.approx(-c[1, 1], rel=1e-9)
    # Lateral shear does not leak into the axial channel.
    assert c[1, 0] == pytest.approx(0.0, abs=1e-6)


def test_axial_push_reads_positive_x_and_follows_the_sinusoid():
    cfg = quiet()
    lam = cfg.wavelength
    u = np.linspace(0.0, lam / 4, 6)
    c = S.stroke_counts(np.array([deformation(ux=v) for v in u]), cfg, seed=0)
    k = 2 * math.pi / lam
    expected = cfg.gain[0] * math.exp(-k * cfg.gap) * np.sin(k * u)
    np.testing.assert_allclose(c[:, 0], expected, rtol=1e-6, atol=1e-5)
    assert np.all(np.diff(c[:, 0]) > 0)


def test_yaw_at_offset_chip_is_local_shear():
    cfg = quiet(chip_position=[0.0, 2e-3])
    b_yaw = S.normalized_field(deformation(yaw=0.05), cfg)
    b_shear = S.normalized_field(deformation(ux=-0.05 * 2e-3), cfg)
    np.testing.assert_allclose(b_yaw, b_shear, atol=1e-15)


def test_roll_and_pitch_at_offset_chip_are_local_compression():
    """The chip at (p_x, p_y) sees u + θ × p (module docstring; roll θ_x, pitch θ_y, z =
    compression positive): u_z,loc = u_z + θ_x·p_y − θ_y·p_x. So a roll θ at a chip at
    (0, p_y) compresses it by +θ·p_y, a pitch θ at (p_x, 0) by −θ·p_x (it opens the gap for
    θ, p_x > 0), and neither moves it in plane."""
    theta, p = 0.02, 2e-3
    cfg = quiet(chip_position=[0.0, p])
    np.testing.assert_allclose(S.local_displacement(deformation(roll=theta), cfg),
                               [0.0, 0.0, theta * p], atol=1e-18)
    np.testing.assert_allclose(S.local_displacement(deformation(roll=-theta), cfg),
                               [0.0, 0.0, -theta * p], atol=1e-18)
    np.testing.assert_allclose(S.normalized_field(deformation(roll=theta), cfg),
                               S.normalized_field(deformation(uz=theta * p), cfg), atol=1e-15)
    cfg = quiet(chip_position=[p, 0.0])
    np.testing.assert_allclose(S.local_displacement(deformation(pitch=theta), cfg),
                               [0.0, 0.0, -theta * p], atol=1e-18)
    np.testing.assert_allclose(S.normalized_field(deformation(pitch=theta), cfg),
                               S.normalized_field(deformation(uz=-theta * p), cfg), atol=1e-15)
    # both at a chip off both axes: the two terms add, u_z = θ_x·p_y − θ_y·p_x
    cfg = quiet(chip_position=[3e-3, 2e-3])
    assert S.local_displacement(deformation(uz=1e-5, roll=0.01, pitch=0.02), cfg)[2] == \
        pytest.approx(1e-5 + 0.01 * 2e-3 - 0.02 * 3e-3, abs=1e-18)


def test_yaw_at_a_chip_off_x_is_lateral_shear():
    """The in-plane part of u + θ × p: a yaw θ_z at a chip at (p_x, 0) moves it by
    u_y,loc = +θ_z·p_x (and at (0, p_y) by u_x,loc = −θ_z·p_y, the test above)."""
    cfg = quiet(chip_position=[2e-3, 0.0])
    np.testing.assert_allclose(S.local_displacement(deformation(yaw=0.05), cfg),
                               [0.0, 0.05 * 2e-3, 0.0], atol=1e-18)
    np.testing.assert_allclose(S.normalized_field(deformation(yaw=0.05), cfg),
                               S.normalized_field(deformation(uy=0.05 * 2e-3), cfg), atol=1e-15)


def test_gap_cannot_close():
    cfg = quiet()
    b_full = S.normalized_field(deformation(uz=5 * cfg.gap), cfg)
    b_min = S.normalized_field(deformation(uz=cfg.gap * (1 - cfg.min_gap_fraction)), cfg)
    np.testing.assert_allclose(b_full, b_min)
    assert np.all(np.isfinite(b_full))


def test_quantisation_and_saturation():
    cfg = SensorConfig(lsb=4.0, saturation=100.0)
    np.testing.assert_array_equal(S.quantize([1.9, 2.1, -6.1], cfg), [0.0, 4.0, -8.0])
    np.testing.assert_array_equal(S.quantize([99.0, 1e6, -1e6], cfg), [100.0, 100.0, -100.0])
    # In a stroke the ADC clips the raw reading, so a huge push holds at saturation − zero.
    cfg = dc.replace(centred(), noise_std=[0.0, 0.0, 0.0], saturation=300.0)
    defs = np.array([deformation(), deformation(ux=0.5e-3), deformation(ux=0.9e-3)])
    c = S.stroke_counts(defs, cfg, seed=0)
    assert c[1, 0] == c[2, 0] == 300.0
    # Zeroing after quantisation: counts stay multiples of the lsb relative to the zero.
    cfg = centred(lsb=2.0, noise_std=[3.0, 3.0, 3.0])
    c = S.stroke_counts(np.zeros((20, 6)), cfg, seed=5)
    zero = S.zero_baseline(S.analog_counts(np.zeros(6), cfg), 5, 0, cfg)
    steps = (c + zero) / 2.0
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)


def test_zero_is_an_average_of_several_readings():
    cfg = SensorConfig(zero_samples=8, noise_std=[2.0, 2.0, 2.0])
    analog = np.array([10.0, 20.0, 30.0])
    zeros = np.array([S.zero_baseline(analog, seed=1, k=k, config=cfg) for k in range(4)])
    # Integer readings averaged over 8: multiples of 1/8, and some an odd multiple (a mean of
    # 4 readings or fewer is a multiple of 1/4).
    np.testing.assert_allclose(zeros * 8, np.round(zeros * 8), atol=1e-9)
    assert np.any(np.round(zeros * 8) % 2 == 1), zeros
    assert np.all(np.abs(zeros - analog) < 4.0)
    # ... exactly the mean of the 8 quantised readings the module docstring describes: row
    # k mod B of the block drawn from default_rng([seed, k // B, tag = 1 (zero), rows = 8]).
    B = S.NOISE_BLOCK
    for k in (0, 3, B + 5):
        unit = np.random.default_rng([1, k // B, 1, 8]).standard_normal((B, 8, 3))[k % B]
        readings = np.round(analog + 2.0 * unit)  # lsb 1, far from saturation
        np.testing.assert_allclose(S.zero_baseline(analog, seed=1, k=k, config=cfg),
                                   readings.mean(axis=0), rtol=0, atol=1e-12)


def test_default_strokes_have_the_published_zero_resolution():
    """The published values are multiples of 0.02 counts with one fractional part per file and
    channel (a zero averaged over 50 readings); the twin's default strokes are too."""
    from twin import dataset as D
    from twin.scenario import LoadScenario

    sc = LoadScenario()
    assert sc.sensor.zero_samples == 50 and sc.sensor.lsb == 1.0
    odd = 0
    for _, _, _, series in D.generate(sc, 1, 0)[:3]:
        a = np.asarray(series) * 50
        np.testing.assert_allclose(a, np.round(a), atol=1e-6)
        assert np.ptp(np.round(a) % 50, axis=0).max() == 0  # one zero per channel
        odd += np.count_nonzero(np.round(a[0]) % 2 == 1)
    # integer readings minus the zero: a fractional part an odd multiple of 1/50, which a
    # zero of 25 readings or of one (even multiples) cannot give
    assert odd >= 1


def test_same_seed_same_series_other_seed_other_series():
    cfg = SensorConfig()
    rng = np.random.default_rng(0)
    defs = np.cumsum(rng.normal(0, 1e-5, (60, 6)), axis=0)
    a = S.stroke_counts(defs, cfg, seed=11)
    S._noise_block.cache_clear()  # drawn again from the seed, not the memoised blocks
    b = S.stroke_counts(defs, cfg, seed=11)
    c = S.stroke_counts(defs, cfg, seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_latency_delays_whole_samples():
    fs = 50.0
    cfg = quiet(sample_rate=fs, latency=0.04)  # 2 samples
    defs = np.array([deformation(ux=1e-4 * i) for i in range(8)])
    no_lag = S.stroke_counts(defs, quiet(sample_rate=fs), seed=0)
    lag = S.stroke_counts(defs, cfg, seed=0)
    np.testing.assert_allclose(lag[2:], no_lag[:-2], atol=1e-6)
    np.testing.assert_allclose(lag[:2], 0.0, atol=1e-6)


def test_bad_inputs_named():
    with pytest.raises(ValueError, match="6 entries"):
        S.normalized_field(np.zeros(5), SensorConfig())
    with pytest.raises(ValueError, match=r"sensor\.wavelength"):
        ValidateSensorConfig(SensorConfig(wavelength=-1.0))
    with pytest.raises(ValueError, match=r"sensor\.noise_std"):
        ValidateSensorConfig(SensorConfig(noise_std=[1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match=r"sensor\.randomization\.yaw_deg_range"):
        c = SensorConfig()
        c.randomization.yaw_deg_range = [2.0, -2.0]
        ValidateSensorConfig(c)


def test_scenario_rejects_bad_sensor_field():
    from twin.scenario import LoadScenario, ScenarioError

    with pytest.raises(ScenarioError, match=r"sensor\.zero_samples"):
        LoadScenario(data="sensor: {zero_samples: 0}")


def test_drift_grows_linearly_from_the_zero():
    cfg = quiet(drift=[-4.5, 0.0, 9.0], sample_rate=45.0)
    c = S.stroke_counts(np.zeros((46, 6)), cfg, seed=0)
    np.testing.assert_allclose(c[:, 0], -4.5 * np.arange(46) / 45.0, atol=1e-5)
    assert c[45, 2] == pytest.approx(9.0, abs=1e-5)


def test_noise_is_a_pure_function_of_seed_and_sample_across_blocks():
    """Block-memoised noise: the same (seed, k) always gives the same draw, neighbours across a
    block boundary differ, the zeroing draws are their own stream, negative k is refused."""
    cfg = SensorConfig()
    b = S.NOISE_BLOCK
    a = [S.sample_noise(3, k, cfg) for k in (0, b - 1, b, 5 * b + 7)]
    S._noise_block.cache_clear()
    again = [S.sample_noise(3, k, cfg) for k in (0, b - 1, b, 5 * b + 7)]
    for x, y in zip(a, again, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[1], a[2])
    assert not np.allclose(S.sample_noise(4, 0, cfg), a[0])
    zero = S.sample_noise(3, 0, cfg, rows=cfg.zero_samples, tag=S._TAG_ZERO)
    assert zero.shape == (cfg.zero_samples, 3) and not np.allclose(zero[0], a[0])
    # Standard normals scaled by noise_std (per channel): over many samples the spread matches.
    many = np.array([S.sample_noise(11, k, cfg) for k in range(4 * b)])
    np.testing.assert_allclose(many.std(axis=0), np.asarray(cfg.noise_std), rtol=0.1)
    with pytest.raises(ValueError, match="sample counter"):
        S.sample_noise(3, -1, cfg)
