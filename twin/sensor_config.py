"""Scenario section of the magnetic tactile sensor (field model + digitisation)."""

import dataclasses as dc
from typing import List


@dc.dataclass
class SensorConfig:
    # Magnetisation period λ of the sinusoidal film (m) and rest gap d0 film→Hall sensor (m).
    wavelength: float = 2.0e-3
    gap: float = 1.0e-3
    # Hall sensor position x0 within one period (m).
    x0: float = 0.0
    # Counts per unit normalised field, per channel x, y, z.
    gain: List[float] = dc.field(default_factory=lambda: [200.0, 200.0, 200.0])
    offset: List[float] = dc.field(default_factory=lambda: [0.0, 0.0, 0.0])
    noise_std: List[float] = dc.field(default_factory=lambda: [1.0, 1.0, 1.0])
    # Quantisation step (counts) and saturation (±counts).
    lsb: float = 1.0
    saturation: float = 32767.0
    sample_rate: float = 45.0
    latency: float = 0.0
