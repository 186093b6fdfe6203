"""Scenario section of the magnetic tactile sensor (field model + digitisation).

The equations these parameters enter are derived in `twin/sensor.py`'s module docstring.
Units: SI (m, s, rad); gains, offsets, noise, lsb and saturation in sensor counts.
`ValidateSensorConfig` names the field and value of anything impossible.
"""

import dataclasses as dc
import math

from twin.station_config import MAX_GRIP_ROLL


@dc.dataclass
class SensorRandomization:
    """Domain-randomisation ranges for `ffc-twin dataset generate`, one draw per series.

    Each `*_range` is [low, high] (uniform), given as a multiplicative factor on the scenario's
    value (`*_scale_range`) or as an absolute angle (`*_deg_range`). [1, 1] / [0, 0] switch a
    randomisation off.
    """

    enabled: bool = True
    # Sensor gain per series (all three channels by one common factor, then each channel by its
    # own factor) and the noise standard deviation.
    gain_scale_range: list[float] = dc.field(default_factory=lambda: [0.9, 1.1])
    channel_gain_scale_range: list[float] = dc.field(default_factory=lambda: [0.97, 1.03])
    noise_scale_range: list[float] = dc.field(default_factory=lambda: [0.8, 1.25])
    # Contact/elastomer: FFC-socket friction, pad stiffness, FFC bending stiffness.
    friction_scale_range: list[float] = dc.field(default_factory=lambda: [0.8, 1.2])
    pad_stiffness_scale_range: list[float] = dc.field(default_factory=lambda: [0.9, 1.1])
    ffc_stiffness_scale_range: list[float] = dc.field(default_factory=lambda: [0.8, 1.2])
    # Small misalignment of the FFC in the gripper (deg; surrogate engine only): "yaw" is the
    # in-plane roll about the FFC's thickness axis (the pad normal, world y), added to
    # `surrogate.tilt` so one corner sits lower by w/2·tilt, not a turn about the insertion
    # axis; pitch is about the width axis.
    yaw_deg_range: list[float] = dc.field(default_factory=lambda: [-0.3, 0.3])
    pitch_deg_range: list[float] = dc.field(default_factory=lambda: [-0.5, 0.5])
    # Insertion speed and depth (the stroke length in samples follows them).
    speed_scale_range: list[float] = dc.field(default_factory=lambda: [0.99, 1.01])
    depth_scale_range: list[float] = dc.field(default_factory=lambda: [0.98, 1.02])


@dc.dataclass
class ContactSurrogateConfig:
    """Quasi-static stroke model used by calibration and fast dataset generation (twin/dataset.py).

    It turns a lateral offset into the pad deformation of one stroke without the multibody
    simulation; its shape parameters are fitted to the recordings by `ffc-twin calibrate`.
    Heights are relative to the socket housing top (m, + = up); distances beyond the region
    edge in m. See `twin/dataset.py` for the equations.
    """

    # The recorded rig's stroke: speed (m/s), start height above the housing top and end depth
    # below it (m). `ffc-twin calibrate` fits them and writes the same values into `motion` of
    # its scenario, so the physics station runs the same stroke.
    insert_speed: float = 2.5e-3
    approach_height: float = 2.741e-3
    insert_depth: float = 0.981e-3
    # Extra height of the obstacle met far from the slot (a raised housing lip), reached with a
    # logistic step of width `step_width` centred `step_distance` beyond the region edge.
    step_height: float = 0.2781e-3
    step_distance: float = 0.8733e-3
    step_width: float = 0.4e-3
    # Depth below the housing top where an aligned FFC meets the contact springs, its force
    # rise per metre of further travel relative to a blocked stroke's, the travel to the peak
    # and the fraction of the peak force kept afterwards (the tip slides in).
    insert_contact_depth: float = 0.4741e-3
    insert_stiffness_ratio: float = 1.988
    insert_peak_travel: float = 0.2585e-3
    insert_hold_fraction: float = 0.01101
    # Roll misalignment of the FFC in its plane (rad): the right corner sits lower by w/2·tilt.
    # The angle ffc.roll gives the physics station, bounded as it is (±0.1 rad, with the
    # randomisation's yaw draws added).
    tilt: float = 3.656e-05
    # Axial compliance of the free FFC in series with the pad: k_ffc = axial_ratio·κ/L².
    axial_ratio: float = 99.77
    # Lateral tip force of a blocked stroke as a signed fraction of the axial force, + = away
    # from the slot centre (friction-limited skid along the housing top).
    lateral_fraction: float = 0.04629
    # ... growing by this much per region width (δ) further beyond the edge.
    lateral_fraction_slope: float = -0.1834
    # ... plus this much where the tip stands on the raised lip (weighted by the same logistic).
    step_lateral_fraction: float = -0.2992
    # The lip is softer or stiffer than the housing top: its contact stiffness relative to k_eff.
    step_stiffness_ratio: float = 0.8051
    # Lateral force of an aligned insertion (fraction of F): a bias plus a part proportional to
    # the position within the insertable region (−1 at P_L, +1 at P_R): side-wall rubbing.
    insert_lateral_bias: float = -0.181
    insert_lateral_slope: float = 0.2894
    # Normal distance of the FFC mid-plane from the bushing origin (m): pitch lever of F.
    normal_lever: float = -1.669e-3
    # Std of the contact height from stroke to stroke (m): grip and PCB height scatter.
    height_jitter: float = 0.1838e-3


# The defaults of SensorConfig are the values `ffc-twin calibrate fit --engine physics` fitted to
# the published offset_sweep + train_valid_set through the physics station's pad deformation
# (10 strokes per region; the chip kept on the pad), rounded to 4 digits. Two ended on their
# bounds, so the fit wanted more than the model allows: y0 at -1.0 mm (of ±1 mm, in a 16.4 mm
# period) and the chip's pad-x at 4.993 mm, 7 µm inside the pad's 5 mm half-height. Before
# it, the sensor was fitted through the contact surrogate, and on the physics station it read
# the lateral (y) channel mirrored and 4-17x too large (energy distance to the recordings 227-314 per blocked
# region, against 3-12 now: README, "How close the twin is to the recordings"). ContactSurrogateConfig holds
# the surrogate refitted with that sensor and stroke kept (`calibrate fit --fix-sensor`), so
# both engines read through one sensor. The stroke (approach_height, insert_depth,
# insert_speed) is the recorded rig's, which `motion` of a calibrated scenario repeats for the
# physics station.
@dc.dataclass
class SensorConfig:
    # Magnetisation period λ of the sinusoidal film (m) and rest gap d0 film→Hall sensor (m).
    wavelength: float = 16.4e-3
    gap: float = 1.0e-3
    # Hall sensor position within one period of each pattern axis (m): x0 (axial), y0 (lateral),
    # each in [-wavelength/2, +wavelength/2] (the field is periodic in them: a value beyond is
    # the same phase as one inside, most likely mm typed as m).
    x0: float = -0.1542e-3
    y0: float = -1.000e-3
    # Hall chip position in the pad plane relative to the bushing frame origin (m, pad x, y):
    # pad rotations then move the film locally (shear from yaw, compression from tilt). The
    # origin is the pad's centre, so the chip lies on the pad: |p_x| <= pad.size[1]/2 (pad x =
    # world z, the pad's height), |p_y| <= pad.size[0]/2 (pad y = world x, its width).
    chip_position: list[float] = dc.field(default_factory=lambda: [4.993e-3, -2.285e-3])
    # The elastomer cannot close the gap completely: d >= min_gap_fraction·d0.
    min_gap_fraction: float = 0.1
    # Counts per unit normalised field b, per channel x, y, z (twin.sensor: b_x, b_y are
    # 2·B_x/B0, 2·B_y/B0 and b_z is B_z/B0, so gain_x, gain_y are half of what counts per unit
    # B/B0 would be; fitted, the factor does not change a reading). A negative gain is a chip
    # mounted with that axis reversed.
    gain: list[float] = dc.field(default_factory=lambda: [1916.0, -1221.0, -1459.0])
    offset: list[float] = dc.field(default_factory=lambda: [0.0, 0.0, 0.0])
    noise_std: list[float] = dc.field(default_factory=lambda: [2.37, 2.37, 2.23])
    # Quantisation step (counts) and saturation (±counts) of the raw reading.
    lsb: float = 1.0
    saturation: float = 32767.0
    sample_rate: float = 45.0
    # Elastomer creep after the zero (counts/s per channel), added to the reading.
    drift: list[float] = dc.field(default_factory=lambda: [-5.999, 0.9635, 1.937])
    # Reading latency (s), rounded to whole samples: at most MAX_STROKE_SAMPLES of them.
    latency: float = 0.0
    # The zero taken at each stroke start averages this many readings (non-integer baseline,
    # as in the published series): every published value is a whole multiple of 0.02 counts,
    # with one fractional part per file and channel (e.g. 5.76, -0.24, 1.76): integer readings
    # minus a mean of 50.
    zero_samples: int = 50
    # Recorder capacity per stroke (samples); a longer stroke keeps its first max_samples.
    max_samples: int = 2000
    randomization: SensorRandomization = dc.field(default_factory=SensorRandomization)
    surrogate: ContactSurrogateConfig = dc.field(default_factory=ContactSurrogateConfig)


MAX_ZERO_SAMPLES = 256
MAX_STROKE_SAMPLES = 100_000


def _ok_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def ValidateSensorConfig(c: SensorConfig, prefix: str = "sensor") -> None:
    """Raise ValueError naming `prefix.field = value` for anything the model cannot use."""

    def bad(field, value, why):
        raise ValueError(f"scenario field `{prefix}.{field}` = {value!r}: {why}")

    for name in ("wavelength", "gap", "sample_rate", "lsb", "saturation"):
        v = getattr(c, name)
        if not (_ok_number(v) and v > 0):
            bad(name, v, "must be a finite number > 0")
    for name in ("x0", "y0"):
        v = getattr(c, name)
        if not _ok_number(v):
            bad(name, v, "must be a finite number")
        # (wavelength is checked above; inclusive: ±λ/2 are the same phase)
        if abs(v) > 0.5 * c.wavelength:
            bad(name, v, f"must lie within one period, |{name}| <= sensor.wavelength/2 = "
                         f"{0.5 * c.wavelength:.6g} m (a position in the pattern, in m)")
    if not (_ok_number(c.latency) and c.latency >= 0):
        bad("latency", c.latency, "must be a finite number >= 0")
    # The latency line (Drake state, twin.sensor) holds round(latency·sample_rate) readings and
    # is allocated when the sensor is built: 1e9 s at 45 Hz asked for 1006 GiB. The bound is
    # the stroke buffer's (the sample rate is checked > 0 above).
    lag = c.latency * c.sample_rate  # (twin.sensor.latency_samples rounds it)
    if lag > MAX_STROKE_SAMPLES + 0.5:
        bad("latency", c.latency, f"must be at most {MAX_STROKE_SAMPLES} samples at "
                                  f"sensor.sample_rate = {c.sample_rate:g} Hz, i.e. "
                                  f"{MAX_STROKE_SAMPLES / c.sample_rate:.6g} s (the latency line "
                                  f"holds latency·sample_rate = {lag:.4g} readings; the "
                                  "calibrated sensor has latency 0)")
    if not (_ok_number(c.min_gap_fraction) and 0 < c.min_gap_fraction < 1):
        bad("min_gap_fraction", c.min_gap_fraction, "must lie in (0, 1)")
    for name in ("gain", "offset", "noise_std", "drift"):
        v = getattr(c, name)
        if len(v) != 3 or not all(_ok_number(x) for x in v):
            bad(name, v, "needs 3 finite values (x, y, z)")
    if any(g == 0 for g in c.gain):
        bad("gain", c.gain, "a zero gain makes a dead channel")
    if any(s < 0 for s in c.noise_std):
        bad("noise_std", c.noise_std, "must be >= 0")
    if len(c.chip_position) != 2 or not all(_ok_number(x) for x in c.chip_position):
        bad("chip_position", c.chip_position, "needs 2 finite values (pad x, y) in m")
    # Upper bounds: both size arrays (the zero's noise block, the stroke buffer in state).
    if not (isinstance(c.zero_samples, int) and 1 <= c.zero_samples <= MAX_ZERO_SAMPLES):
        bad("zero_samples", c.zero_samples, f"must be an integer in 1..{MAX_ZERO_SAMPLES}")
    if not (isinstance(c.max_samples, int) and 1 <= c.max_samples <= MAX_STROKE_SAMPLES):
        bad("max_samples", c.max_samples, f"must be an integer in 1..{MAX_STROKE_SAMPLES}")
    g = c.surrogate
    for f in dc.fields(g):
        v = getattr(g, f.name)
        if not _ok_number(v):
            bad(f"surrogate.{f.name}", v, "must be a finite number")
    for name in ("step_width", "insert_peak_travel", "axial_ratio", "insert_speed",
                 "step_stiffness_ratio",
                 "approach_height", "insert_depth"):
        if getattr(g, name) <= 0:
            bad(f"surrogate.{name}", getattr(g, name), "must be > 0")
    for name in ("step_height", "insert_stiffness_ratio", "height_jitter"):
        if getattr(g, name) < 0:
            bad(f"surrogate.{name}", getattr(g, name), "must be >= 0")
    if not 0 <= g.insert_hold_fraction <= 1:
        bad("surrogate.insert_hold_fraction", g.insert_hold_fraction, "must lie in [0, 1]")
    # The surrogate's tilt is the grip's in-plane roll (the right corner lower by w/2·tilt),
    # the angle ffc.roll gives the physics station: the same bound.
    if abs(g.tilt) > MAX_GRIP_ROLL:
        bad("surrogate.tilt", g.tilt, f"must be an angle within ±{MAX_GRIP_ROLL:g} rad (the "
                                      "grip's roll misalignment, bounded as ffc.roll is)")
    r = c.randomization
    for f in dc.fields(r):
        if not f.name.endswith("_range"):
            continue
        v = getattr(r, f.name)
        if len(v) != 2 or not all(_ok_number(x) for x in v) or v[0] > v[1]:
            bad(f"randomization.{f.name}", v, "must be [low, high] with low <= high")
        if "scale" in f.name and v[0] <= 0:
            bad(f"randomization.{f.name}", v, "scale factors must be > 0")
    # Each series' yaw draw adds to the surrogate's tilt (twin.dataset.randomized): both ends
    # stay within the grip roll's bound too.
    if r.enabled:
        for end in r.yaw_deg_range:
            if abs(g.tilt + math.radians(end)) > MAX_GRIP_ROLL:
                bad("randomization.yaw_deg_range", r.yaw_deg_range,
                    f"its end {end:g} deg added to sensor.surrogate.tilt = {g.tilt:.6g} rad "
                    f"gives a roll of {g.tilt + math.radians(end):.6g} rad, beyond "
                    f"±{MAX_GRIP_ROLL:g} rad ({math.degrees(MAX_GRIP_ROLL):.4g} deg; the "
                    "grip's roll misalignment, bounded as ffc.roll is)")


def chip_position_problem(c: SensorConfig, pad_size, prefix: str = "sensor") -> str:
    """Why `chip_position` lies off a pad of `pad_size` (`pad.size`, m along world x, z, y: the
    pad's y, x and normal), "" when it is on it (edges included) or either is malformed (their
    own checks name that)."""
    if len(c.chip_position) != 2 or len(pad_size) != 3 or not all(
            _ok_number(v) for v in (*c.chip_position, *pad_size)):
        return ""
    half = (0.5 * pad_size[1], 0.5 * pad_size[0])  # pad x = world z (height), pad y = world x
    for i, (v, h, what) in enumerate(zip(c.chip_position, half, ("pad.size[1]", "pad.size[0]"),
                                         strict=True)):
        if abs(v) > h:
            return (f"its pad-{'xy'[i]} = {v:.6g} m lies off the pad: |p_{'xy'[i]}| must be <= "
                    f"{what}/2 = {h:.6g} m (the bushing origin is the pad's centre)")
    return ""
