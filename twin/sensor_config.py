"""Scenario section of the magnetic tactile sensor (field model + digitisation).

The equations these parameters enter are derived in `twin/sensor.py`'s module docstring.
Units: SI (m, s, rad); gains, offsets, noise, lsb and saturation in sensor counts.
`ValidateSensorConfig` names the field and value of anything impossible.
"""

import dataclasses as dc
import math
from typing import List


@dc.dataclass
class SensorRandomization:
    """Domain-randomisation ranges for `ffc-twin dataset generate`, one draw per series.

    Each `*_range` is [low, high] (uniform), given as a multiplicative factor on the scenario's
    value (`*_scale_range`) or as an absolute value (`*_deg_range`, `offset_jitter_mm`).
    [1, 1] / [0, 0] switch a randomisation off.
    """

    enabled: bool = True
    # Sensor gain per series (all three channels by one common factor, then each channel by its
    # own factor) and the noise standard deviation.
    gain_scale_range: List[float] = dc.field(default_factory=lambda: [0.85, 1.15])
    channel_gain_scale_range: List[float] = dc.field(default_factory=lambda: [0.95, 1.05])
    noise_scale_range: List[float] = dc.field(default_factory=lambda: [0.7, 1.5])
    # Contact/elastomer: FFC-socket friction, pad stiffness, FFC bending stiffness.
    friction_scale_range: List[float] = dc.field(default_factory=lambda: [0.7, 1.3])
    pad_stiffness_scale_range: List[float] = dc.field(default_factory=lambda: [0.8, 1.2])
    ffc_stiffness_scale_range: List[float] = dc.field(default_factory=lambda: [0.7, 1.3])
    # Small misalignment of the FFC in the gripper: yaw about the insertion axis and pitch
    # about the width axis (deg).
    yaw_deg_range: List[float] = dc.field(default_factory=lambda: [-1.0, 1.0])
    pitch_deg_range: List[float] = dc.field(default_factory=lambda: [-1.0, 1.0])
    # Insertion speed and depth (the stroke length in samples follows them).
    speed_scale_range: List[float] = dc.field(default_factory=lambda: [0.95, 1.05])
    depth_scale_range: List[float] = dc.field(default_factory=lambda: [0.95, 1.05])


@dc.dataclass
class SensorConfig:
    # Magnetisation period λ of the sinusoidal film (m) and rest gap d0 film→Hall sensor (m).
    wavelength: float = 4.0e-3
    gap: float = 1.0e-3
    # Hall sensor position within one period of each pattern axis (m): x0 (axial), y0 (lateral).
    x0: float = 0.0
    y0: float = 0.0
    # Hall chip position in the pad plane relative to the bushing frame origin (m, pad x, y):
    # pad rotations then move the film locally (shear from yaw, compression from tilt).
    chip_position: List[float] = dc.field(default_factory=lambda: [0.0, 0.0])
    # The elastomer cannot close the gap completely: d >= min_gap_fraction·d0.
    min_gap_fraction: float = 0.1
    # Counts per unit normalised field (B / B0), per channel x, y, z. A negative gain is a chip
    # mounted with that axis reversed.
    gain: List[float] = dc.field(default_factory=lambda: [5000.0, 5000.0, 5000.0])
    offset: List[float] = dc.field(default_factory=lambda: [0.0, 0.0, 0.0])
    noise_std: List[float] = dc.field(default_factory=lambda: [1.0, 1.0, 1.0])
    # Quantisation step (counts) and saturation (±counts) of the raw reading.
    lsb: float = 1.0
    saturation: float = 32767.0
    sample_rate: float = 45.0
    # Reading latency (s), rounded to whole samples.
    latency: float = 0.0
    # The zero taken at each stroke start averages this many readings (non-integer baseline,
    # as in the published series).
    zero_samples: int = 8
    # Recorder capacity per stroke (samples); a longer stroke keeps its first max_samples.
    max_samples: int = 2000
    randomization: SensorRandomization = dc.field(default_factory=SensorRandomization)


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
        if not _ok_number(getattr(c, name)):
            bad(name, getattr(c, name), "must be a finite number")
    if not (_ok_number(c.latency) and c.latency >= 0):
        bad("latency", c.latency, "must be a finite number >= 0")
    if not (_ok_number(c.min_gap_fraction) and 0 < c.min_gap_fraction < 1):
        bad("min_gap_fraction", c.min_gap_fraction, "must lie in (0, 1)")
    for name in ("gain", "offset", "noise_std"):
        v = getattr(c, name)
        if len(v) != 3 or not all(_ok_number(x) for x in v):
            bad(name, v, "needs 3 finite values (x, y, z)")
    if any(g == 0 for g in c.gain):
        bad("gain", c.gain, "a zero gain makes a dead channel")
    if any(s < 0 for s in c.noise_std):
        bad("noise_std", c.noise_std, "must be >= 0")
    if len(c.chip_position) != 2 or not all(_ok_number(x) for x in c.chip_position):
        bad("chip_position", c.chip_position, "needs 2 finite values (pad x, y) in m")
    if not (isinstance(c.zero_samples, int) and c.zero_samples >= 1):
        bad("zero_samples", c.zero_samples, "must be an integer >= 1")
    if not (isinstance(c.max_samples, int) and c.max_samples >= 1):
        bad("max_samples", c.max_samples, "must be an integer >= 1")
    r = c.randomization
    for f in dc.fields(r):
        if not f.name.endswith("_range"):
            continue
        v = getattr(r, f.name)
        if len(v) != 2 or not all(_ok_number(x) for x in v) or v[0] > v[1]:
            bad(f"randomization.{f.name}", v, "must be [low, high] with low <= high")
        if "scale" in f.name and v[0] <= 0:
            bad(f"randomization.{f.name}", v, "scale factors must be > 0")
