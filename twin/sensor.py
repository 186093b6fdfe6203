"""The magnetic tactile sensor: a sinusoidally magnetised soft skin over a 3-axis Hall chip.

Field model (soft magnetic skin with force self-decoupling)
-----------------------------------------------------------
The pad's elastomer skin carries a thin film magnetised normal to its plane with a two-axis
sinusoidal pattern of period λ (`wavelength`, m), k = 2π/λ (rad/m):

    M_z(ξ, η) = M0·[cos(kξ) + cos(kη)] / 2,          ξ, η = film coordinates along pad x, y.

The film is a magnetic surface charge σ = M_z; its scalar potential is harmonic and, for each
Fourier term, decays away from the film as e^(−k·|z|). At the Hall chip, a distance d below the
film, H = −∇φ gives for the ξ term  B_ξ ∝ sin(kξ)·e^(−kd),  B_z ∝ cos(kξ)·e^(−kd)  (same for η).
Each term of M_z has amplitude ½, so normalising by the surface amplitude B0 gives, with the
chip at film coordinates (ξ, η), B_x/B0 = ½·e^(−k·d)·sin(k·ξ), B_y/B0 = ½·e^(−k·d)·sin(k·η) and
B_z/B0 = e^(−k·d)·[cos(k·ξ) + cos(k·η)]/2. The code computes the shear channels without that ½:

    b_x = e^(−k·d) · sin(k·ξ)                     (= 2·B_x/B0)
    b_y = e^(−k·d) · sin(k·η)                     (= 2·B_y/B0)
    b_z = e^(−k·d) · [cos(k·ξ) + cos(k·η)] / 2    (= B_z/B0)

The factor does not matter: each channel has its own fitted, signed gain (`gain`, counts per
unit b, below), so a constant per-channel factor only rescales the fitted gain_x and gain_y
(each half of what it would be with the ½ kept); the counts, the field direction's dependence
on shear alone and the decoupling below are the same. (The ratios quoted below are of these b.)

Shear moves the film over the fixed chip: with the chip at rest at (x0, y0) within one period and
the skin displaced by (u_x, u_y), the chip sits at ξ = x0 − u_x, η = y0 − u_y. Normal load
compresses the elastomer: d = d0 − u_z (`gap` = d0), clamped at d ≥ min_gap_fraction·d0 (the skin
cannot close the gap). Hence the self-decoupling the study's sensor relies on: the ratios
b_x : b_y : b_z depend on the shear only, and a pure normal load scales all three components by
the same factor e^(k·u_z): it changes |B|, never the field direction. For small shear the shear
channels are linear, b_x ≈ −e^(−k·d0)·k·u_x (x0 = 0), with the sinusoid's saturation beyond
u ≈ λ/8.

Input, axes and signs
---------------------
`pad.deformation` (6): the pad bushing's deformation in the PAD frame, translations (m) then
roll/pitch/yaw (rad), skin (FFC side) relative to the gripper (chip side):
- x = axial, along the insertion direction; positive when the tip is pushed back up into the
  gripper (world +z when the tool points down);
- y = lateral, along world +x (the FFC width direction, + = "right");
- z = pad normal; **positive = compression** of the elastomer (the gap shrinks).
The chip at `chip_position` (p_x, p_y) in the pad plane sees the small-angle local displacement
u + θ × p:  u_x,loc = u_x − θ_z·p_y,  u_y,loc = u_y + θ_z·p_x,  u_z,loc = u_z + θ_x·p_y − θ_y·p_x.

Channel mapping to the published x, y, z: the chip's x and y sensing axes point along −x and −y
of the pad (its mounting), so a positive shear reads positive:

    analog = gain ⊙ (−b_x, −b_y, b_z) + offset          (counts; gain may be negative)

published x ≈ insertion axis (rises when the tip is pushed back up), y ≈ lateral, z ≈ normal.

Digitisation
------------
reading = clip(lsb·round((analog(t − L/f_s) + n) / lsb), −saturation, +saturation), with
n ~ N(0, noise_std²) per channel and sample, L = round(latency·f_s) whole samples of latency
(`sample_rate` f_s, Hz). `drift` (counts/s) adds the slow creep of the elastomer after the zero,
drift·(t − t_zero), to the analog value (the published series sag by ~5 counts on x before contact). At the rising edge of a stroke the sensor takes its zero: the mean of
`zero_samples` independent readings of the current value (a non-integer baseline, as in the
published series); every output is reading − zero. Before the first stroke the zero is the
noise-free rest reading (of `rest_deformation`: the pad's sag under gravity on the station,
zero deformation by default), and the creep runs from the first sample (the simulator's start
time). The latency line starts full of that rest reading too, so with a latency a first stroke
that begins within L samples of the start takes its zero from the rest the pad really had.

Randomness: the noise of sample k is row k mod B of a block of B = NOISE_BLOCK samples drawn from
`numpy.random.default_rng([seed, k // B, tag, rows])`, a pure function of the seed and the sample
counter held in Drake state, so the same seed gives the same series however the simulation is
cloned, rewound or parallelised (blocks are memoised: seeding a generator per sample cost more
than the rest of a sample).

`MagneticTactileSensor(config, seed)` wraps these pure functions in a LeafSystem; a test checks
that it and `stroke_counts` agree sample for sample.
"""

import functools
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from twin.ports import StrokeSeries
from twin.sensor_config import SensorConfig, ValidateSensorConfig

DEFORMATION_PORT = "pad.deformation"
STROKE_STATE_PORT = "stroke.state"
COUNTS_PORT = "tactile.counts"
STROKE_PORT = "tactile.stroke"

# The chip's x/y sensing axes are mounted along −x/−y of the pad (see the module docstring).
_POLARITY = np.array([-1.0, -1.0, 1.0])
_TAG_SAMPLE = 0
_TAG_ZERO = 1


def local_displacement(deformation, config: SensorConfig):
    """Skin displacement (…, 3) at the chip (m; z = compression) from the pad deformation (…, 6)."""
    q = np.asarray(deformation, dtype=float)
    if q.shape[-1] != 6:
        raise ValueError(f"pad deformation must have 6 entries (x y z roll pitch yaw), "
                         f"got shape {q.shape}")
    px, py = config.chip_position
    ux = q[..., 0] - q[..., 5] * py
    uy = q[..., 1] + q[..., 5] * px
    uz = q[..., 2] + q[..., 3] * py - q[..., 4] * px
    return np.stack([ux, uy, uz], axis=-1)


def normalized_field(deformation, config: SensorConfig):
    """b = B / B0 at the chip (…, 3), from the pad deformation (…, 6); see the module docstring."""
    u = local_displacement(deformation, config)
    k = 2.0 * math.pi / config.wavelength
    d = np.maximum(config.gap - u[..., 2], config.min_gap_fraction * config.gap)
    decay = np.exp(-k * d)
    xi = k * (config.x0 - u[..., 0])
    eta = k * (config.y0 - u[..., 1])
    return np.stack([decay * np.sin(xi), decay * np.sin(eta),
                     decay * 0.5 * (np.cos(xi) + np.cos(eta))], axis=-1)


def analog_counts(deformation, config: SensorConfig):
    """Noise-free, unquantised reading in counts (…, 3): gain ⊙ polarity ⊙ b + offset."""
    b = normalized_field(deformation, config)
    return np.asarray(config.gain) * _POLARITY * b + np.asarray(config.offset)


def quantize(values, config: SensorConfig):
    """ADC: round to the lsb, then saturate at ±saturation (counts)."""
    q = config.lsb * np.round(np.asarray(values, dtype=float) / config.lsb)
    return np.clip(q, -config.saturation, config.saturation)


NOISE_BLOCK = 256


@functools.lru_cache(maxsize=64)
def _noise_block(seed: int, block: int, tag: int, rows: int) -> np.ndarray:
    """Unit normals (NOISE_BLOCK, max(rows, 1), 3) of samples block·B … block·B + B − 1."""
    rng = np.random.default_rng([seed, block, tag, rows])
    out = rng.standard_normal((NOISE_BLOCK, max(rows, 1), 3))
    out.flags.writeable = False  # shared by the cache
    return out


def sample_noise(seed: int, k: int, config: SensorConfig, rows: int = 0, tag: int = _TAG_SAMPLE):
    """Gaussian noise (counts) of sample k: (3,), or (rows, 3) for the zeroing readings."""
    k = int(k)
    if k < 0:
        raise ValueError(f"sample counter must be >= 0, got {k}")
    z = _noise_block(int(seed), k // NOISE_BLOCK, int(tag), int(rows))[k % NOISE_BLOCK]
    return (z if rows else z[0]) * np.asarray(config.noise_std)


def reading(analog, seed: int, k: int, config: SensorConfig):
    """The raw digital reading of sample k (counts, (3,))."""
    return quantize(np.asarray(analog) + sample_noise(seed, k, config), config)


def zero_baseline(analog, seed: int, k: int, config: SensorConfig):
    """The zero taken at sample k: mean of `zero_samples` independent readings (counts, (3,))."""
    n = sample_noise(seed, k, config, rows=config.zero_samples, tag=_TAG_ZERO)
    return quantize(np.asarray(analog)[None, :] + n, config).mean(axis=0)


def latency_samples(config: SensorConfig) -> int:
    return int(round(config.latency * config.sample_rate))


def stroke_counts(deformations, config: SensorConfig, seed: int, k0: int = 0,
                  rest_deformation=None):
    """The zeroed series (T, 3) of one stroke whose samples k0, k0+1, … see `deformations` (T, 6).

    Latency: the first L samples read the deformation before the stroke (`rest_deformation`
    (6,), default None = zero deformation, the LeafSystem's default too), exactly as the
    LeafSystem does when the pad was at rest there before the stroke. For a stroke of the
    station's pad pass its rest (MakeStation's sag; `twin.station.pad_rest_deformation`), or
    the stroke's first deformation where the pad was still before it.
    """
    q = np.asarray(deformations, dtype=float)
    if q.ndim != 2 or q.shape[1] != 6:
        raise ValueError(f"deformations must be (T, 6), got shape {q.shape}")
    ValidateSensorConfig(config)
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ValueError(f"sensor seed must be an integer >= 0, got {seed!r}")
    lag = latency_samples(config)
    rest = _rest(rest_deformation)
    a = analog_counts(np.vstack([np.repeat(rest[None, :], lag, axis=0), q]), config)
    a = a[:len(q)]  # sample i reads the analog value of i - lag
    out = np.empty((len(q), 3))
    zero = zero_baseline(a[0], seed, k0, config)
    drift = np.asarray(config.drift) / config.sample_rate
    for i in range(len(q)):
        out[i] = reading(a[i] + drift * i, seed, k0 + i, config) - zero
    return out


def _rest(rest_deformation) -> np.ndarray:
    """The pad deformation (6,) the sensor rests at before a stroke; None = zero deformation."""
    if rest_deformation is None:
        return np.zeros(6)
    rest = np.asarray(rest_deformation, dtype=float)
    if rest.shape != (6,) or not np.isfinite(rest).all():
        raise ValueError(f"rest_deformation must be 6 finite numbers (m, m, m, rad, rad, rad in "
                         f"the pad frame), got {rest_deformation!r}")
    return rest


# --- the LeafSystem ------------------------------------------------------------------------
# Discrete state group 0 layout (all persistent values live in Drake state).
_K, _ACTIVE, _SEQ, _N, _T0, _T1 = 0, 1, 2, 3, 4, 5
_ZERO = slice(6, 9)
_COUNTS = slice(9, 12)
_DELAY0 = 12
# Layout of the published-stroke group.
_PUB_SEQ, _PUB_N, _PUB_T0, _PUB_T1, _PUB_COUNTS = 0, 1, 2, 3, 4


class MagneticTactileSensor(LeafSystem):
    """Pad deformation → three digital channels at `config.sample_rate`, zeroed per stroke.

    Inputs: `pad.deformation` (6: m, m, m, rad, rad, rad in the pad frame; z = compression),
    `stroke.state` (2: [active 0/1, seq]). Outputs: `tactile.counts` (3, counts, zeroed at
    the stroke start; before the first stroke, at the noise-free reading of
    `rest_deformation`), `tactile.stroke` (StrokeSeries of the last completed stroke).
    `rest_deformation` (6, pad frame as the input; None = zero deformation) is where the pad
    starts: the zero before the first stroke and the latency line's initial contents.
    """

    def __init__(self, config: SensorConfig, seed: int, rest_deformation=None):
        super().__init__()
        ValidateSensorConfig(config)
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"sensor seed must be an integer >= 0, got {seed!r}")
        self._config = config
        self._seed = int(seed)
        self._lag = latency_samples(config)
        self._period = 1.0 / config.sample_rate
        # The initial zero and latency line (Drake state) read the pad's rest, not zero
        # deformation: on the station the pad starts sagged (−49 counts on x against zero deformation).
        rest = analog_counts(_rest(rest_deformation), config)
        x0 = np.zeros(_DELAY0 + 3 * self._lag)
        x0[_ZERO] = rest
        x0[_DELAY0:] = np.tile(rest, self._lag)
        self._state_index = self.DeclareDiscreteState(x0)
        # The stroke being recorded (3·max_samples counts), and the last completed one:
        # [seq, n, t_start, t_end, 3·max_samples counts]. Discrete, not abstract: an abstract
        # state is deep-copied at every update of this system.
        self._buffer_index = self.DeclareDiscreteState(np.zeros(3 * config.max_samples))
        self._stroke_index = self.DeclareDiscreteState(
            np.zeros(_PUB_COUNTS + 3 * config.max_samples))
        self.deformation_input = self.DeclareVectorInputPort(DEFORMATION_PORT, 6)
        self.stroke_state_input = self.DeclareVectorInputPort(STROKE_STATE_PORT, 2)
        self.counts_output = self.DeclareVectorOutputPort(
            COUNTS_PORT, BasicVector(3), self._CalcCounts,
            prerequisites_of_calc={self.discrete_state_ticket(self._state_index)})
        self.stroke_output = self.DeclareAbstractOutputPort(
            STROKE_PORT, lambda: AbstractValue.Make(StrokeSeries()), self._CalcStroke,
            prerequisites_of_calc={self.discrete_state_ticket(self._stroke_index)})
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._DoSample)

    def config(self) -> SensorConfig:
        return self._config

    def _CalcCounts(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._state_index).get_value()[_COUNTS])

    def _CalcStroke(self, context, output):
        p = context.get_discrete_state(self._stroke_index).get_value()
        n = int(round(p[_PUB_N]))
        output.set_value(StrokeSeries(
            seq=int(round(p[_PUB_SEQ])), counts=np.array(p[_PUB_COUNTS:_PUB_COUNTS + 3 * n])
            .reshape(n, 3), t_start=float(p[_PUB_T0]), t_end=float(p[_PUB_T1])))

    def _DoSample(self, context, state):
        # `state` (DiscreteValues) arrives holding the current values.
        cfg = self._config
        s = context.get_discrete_state(self._state_index).get_value().copy()
        buf = context.get_discrete_state(self._buffer_index).get_value()
        k = int(round(s[_K]))
        t = context.get_time()
        active_in, seq_in = self.stroke_state_input.Eval(context)
        deformation = self.deformation_input.Eval(context)
        for port, value in ((self.stroke_state_input, (active_in, seq_in)),
                            (self.deformation_input, deformation)):
            if not np.isfinite(value).all():
                # A plant that diverged (the ADC would read NaN, and sin(inf) is NaN, not
                # saturation): a simulation failure, which an episode records as SIM_DIVERGED.
                raise RuntimeError(f"tactile sensor at t = {t:.4f} s: input {port.get_name()} "
                                   f"= {list(value)} is not finite")
        active = bool(active_in > 0.5)
        seq_in = int(round(seq_in))
        was_active = bool(s[_ACTIVE] > 0.5)
        now = analog_counts(deformation, cfg)
        if self._lag:
            delay = s[_DELAY0:].reshape(self._lag, 3)
            seen = delay[0].copy()
            s[_DELAY0:] = np.vstack([delay[1:], now[None, :]]).ravel()
        else:
            seen = now
        # A seq change while active is a new stroke: publish the old one, zero again.
        if was_active and (not active or seq_in != int(round(s[_SEQ]))):
            self._Publish(state, s, buf)
            was_active = False
        if k == 0:  # the creep runs from the first sample, whatever the start time
            s[_T0] = t
        if active and not was_active:
            s[_ZERO] = zero_baseline(seen, self._seed, k, cfg)
            s[_SEQ] = seq_in
            s[_N] = 0
            s[_T0] = t
        seen = seen + np.asarray(cfg.drift) * (t - s[_T0])
        s[_COUNTS] = reading(seen, self._seed, k, cfg) - s[_ZERO]
        if active:
            n = int(round(s[_N]))
            if n < cfg.max_samples:
                state.get_mutable_value(self._buffer_index)[3 * n:3 * n + 3] = s[_COUNTS]
                s[_N] = n + 1
                s[_T1] = t
        s[_ACTIVE] = 1.0 if active else 0.0
        s[_K] = k + 1
        state.get_mutable_value(self._state_index)[:] = s

    def _Publish(self, state, s, buf):
        n = int(round(s[_N]))
        p = state.get_mutable_value(self._stroke_index)
        p[_PUB_SEQ], p[_PUB_N], p[_PUB_T0], p[_PUB_T1] = s[_SEQ], n, s[_T0], s[_T1]
        p[_PUB_COUNTS:_PUB_COUNTS + 3 * n] = buf[:3 * n]
