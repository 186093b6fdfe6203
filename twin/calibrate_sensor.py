"""`ffc-twin calibrate fit --data DIR [--also DIR] --out DIR`: fit the sensor and contact model to
real recordings.

What is fitted (scipy `least_squares`, trust-region reflective, bounded, each parameter mapped
to [0, 1] between its bounds, log-mapped where it spans decades; forward-difference Jacobians
with a fixed step of 1 % of each range (0.1 % for `--engine physics`), taken back from a bound;
the bounds hold only scenarios ValidateScenario accepts: the chip on the scenario's pad, λ >= 2
mm so |x0|, |y0| <= 1 mm <= λ/2, an approach height above the housing lip and the pad's rest
sag that leaves the stroke deeper than motion.inserted_depth):
- sensor: gains x y z, wavelength λ, the chip's place in the pattern (x0, y0) and on the pad
  (chip_position); the noise std and the drift are measured directly from the pre-contact
  samples (detrended std; mean slope; with `--fix-sensor` the scenario's are kept);
- contact (the quasi-static surrogate of `twin/dataset.py`): obstacle step, aligned-insertion
  force profile, in-plane tilt, FFC axial compliance, lateral force fraction, normal lever,
  contact-height scatter; and the stroke: approach height (the insertion depth follows from the
  median series length at the stroke speed and sample rate). The stroke is also copied into
  `motion` of the written scenario so the physics station runs it.
- `--engine physics`: the sensor only (signed gains, λ, x0, y0, the chip's place kept on the
  pad), through the pad deformation of physics strokes across every region (the contact is the
  plant's); `--fix-sensor` (surrogate engine) then fits the contact surrogate alone, keeping that
  sensor (its noise std and drift included) and the approach height, so both engines read
  through one sensor (the insertion depth follows from the median length, as without it). The
  packaged defaults were made this way (README, "How close the twin is to the recordings").

Objective (over the median series length; each real sample averages the series that long): per
region (label) and axis, the residual between the real mean trace and the twin's mean trace
(noise-free, averaged over offsets spread across the region and 3 Gauss-Hermite contact
heights), each axis scaled by the RMS of its real mean traces; the same for the
per-sample std across the region's series (weight 1/2, twin std with the sensor noise added in
quadrature), which rules out explaining a mean by a mixture of unlike strokes; the log ratio of the
peak amplitudes of the mean traces (weight ~ T/4 samples on x and y, half on z); and a weak pull
of every parameter to its starting value (1 % of its range) so degenerate directions stay put.

Report (written to --out): per region and axis, the normalised cross-correlation (Pearson, zero
lag) of the mean traces, the peak-amplitude ratio twin/real of the mean traces, and the energy
distance between the real and twin series sets (each series flattened, axes scaled by the real
per-axis std; 0 = same distribution); plots `traces.png` (real vs twin mean ± std per region and
axis) and `trajectories.png` (the study's Fig. 3B: 3-D x, y, z mean trajectories, real beside
twin); `report.json`, `report.md`; the fitted scenario `scenario.yaml` (name `Default`). The fit
runs BLAS on one thread (report.json's `options.blas_threads`; its SVD steps otherwise changed
with the thread count), so one command on one data set writes the same scenario.yaml on any
machine.

A fit that does not converge writes no scenario: it prints its stop, cost, evaluation counts and
final residuals per region and axis, writes fit_failed.json (its end point's values included)
and exits 1. Outputs that cannot be written (a full disk) replace nothing in --out: the error
names the file, and the fitted scenario (or fit_failed.json's record) is printed to stderr
before it, so the fit is not lost. Not converged: scipy status <= 0 (the --max-nfev cap), a
cost not below the start, or a stall — a stop on --tol (scipy's `ftol`/`xtol`: the cost or the
step stopped changing) while one Jacobian step along the gradient (first-order optimality × the
step) would still lower the cost by more than 1 % (STALL_SHARE): the trust region shrank on
failing steps, not at a minimum. With several --starts the lowest cost wins; the report gives its evaluation counts
and the whole run's, each labelled, and each start's stop.
"""

import dataclasses as dc
import functools
import math
import shlex
import sys
from pathlib import Path

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_quiet_argument,
    add_scenario_arguments,
    emit_json,
    in_path_type,
    int_between,
    out_dir_type,
    seed_type,
    strict_json,
)

LOAD_LENGTH = 120  # longer than any recording; the loader pads, we mask by true length
# --offsets-per-region: every objective evaluation models offsets x 3 contact heights strokes
# per region (the physics engine runs one Drake stroke, ~2 s, per offset); the packaged fits
# used 10-15. A typo of 1e9 allocated GiB.
MAX_OFFSETS_PER_REGION = 1000
# --starts: lip positions spread evenly over 0.5 mm; 100 of them are 5 µm apart, far finer than
# the fit resolves (each start is a whole least-squares run: 1e20 ran without end).
DEFAULT_STARTS = 3
MAX_STARTS = 100


def add_arguments(parser):
    parser.add_argument("--data", required=True, metavar="DIR", type=in_path_type,
                        help="labelled real recordings (published format), e.g. offset_sweep")
    parser.add_argument("--also", action="append", default=[], metavar="DIR", type=in_path_type,
                        help="further labelled folders of real recordings fitted together "
                             "(duplicates dropped)")
    parser.add_argument("--out", required=True, metavar="DIR", type=out_dir_type,
                        help="report + scenario folder")
    parser.add_argument("--offsets-per-region", type=int, default=15,
                        help="twin offsets per region in the objective (default 15, at most "
                             f"{MAX_OFFSETS_PER_REGION})")
    parser.add_argument("--max-nfev", type=int, default=4000,
                        help="cap on the optimiser's function evaluations as scipy's "
                             "least_squares counts them (default 4000; the finite-difference "
                             "Jacobians' evaluations, one per free parameter each, come on top: "
                             "the report gives both)")
    parser.add_argument("--engine", choices=("surrogate", "physics"), default="surrogate",
                        help="surrogate: fit sensor + contact surrogate (default); physics: run "
                             "the Drake station once per offset of the grid and fit the sensor "
                             "parameters to its pad deformation (contact fixed)")
    parser.add_argument("--tol", type=float, default=1e-8,
                        help="relative cost/step tolerance of the optimiser (default 1e-8); a "
                             "stop on it with the gradient still large is a stall: reported "
                             "as not converged, no scenario written (a smaller --tol lets the "
                             "optimiser go on)")
    # default None: a --starts given with --engine physics is refused, not ignored
    parser.add_argument("--starts", type=int_between(1, MAX_STARTS, "a number of starts"),
                        default=None,
                        help=f"multi-start: lip positions tried, evenly over 0.9..1.4 mm, 1 to "
                             f"{MAX_STARTS} (default {DEFAULT_STARTS}; the surrogate engine "
                             "only: --engine physics fits the sensor with the contact fixed)")
    parser.add_argument("--fix-sensor", action="store_true",
                        help="surrogate engine: keep the scenario's sensor (gains, wavelength, "
                             "x0, y0, chip position, noise std, drift) and approach height "
                             "(e.g. the scenario an `--engine physics` fit wrote) and fit only "
                             "the contact surrogate, so that both engines read through one "
                             "sensor; the insertion depth (motion.insert_depth) still follows "
                             "from the recordings' median length")
    parser.add_argument("--seed", type=seed_type, default=None,
                        help="seed of the report's twin series (default: the scenario's "
                             "random_seed)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--force", action="store_true",
                        help="--out holds an earlier fit's results: replace them with this "
                             "run's outcome (a fit that does not converge leaves only its "
                             "fit_failed.json)")
    add_scenario_arguments(parser)
    add_json_argument(parser)
    add_quiet_argument(parser)


# --- real data --------------------------------------------------------------------------------
@dc.dataclass
class RealSet:
    series: "object"  # (N, LOAD_LENGTH, 3) float64, padded
    labels: "object"  # (N,)
    lengths: "object"  # (N,)
    files: list
    repaired_nan: int = 0
    duplicates: int = 0


def load_real(folders, n: int) -> RealSet:
    """Labelled real series via `perception.data.load_folders` (its NaN/format policy)."""
    import numpy as np

    from perception.data import DEFAULT_LENGTH, DataError, load_folders

    try:
        # Its warnings (a repaired NaN sample, a sample beyond any reading) reach the user.
        # (the floor every other reader of recordings applies at the default T = 66: a series
        # far shorter is no stroke of the published kind; it once took down to 8 samples)
        ds = load_folders([str(f) for f in folders], LOAD_LENGTH, n=n, labelled=True,
                          min_length=DEFAULT_LENGTH // 2,
                          min_length_why=f"the floor the perception and bank readers apply: "
                                         f"half the default series length {DEFAULT_LENGTH}")
    except DataError as e:
        raise CliError(str(e)) from None
    return RealSet(np.asarray(ds.series, float), np.asarray(ds.labels), np.asarray(ds.lengths),
                   list(ds.files), ds.repaired_nan, len(ds.duplicates))


def masked_stats(series, lengths, T):
    """Mean and std (T, 3) over series, sample i over the series at least i+1 long."""
    import numpy as np

    s = np.asarray(series, float)[:, :T]
    mask = (np.arange(T)[None, :] < np.asarray(lengths)[:, None]).astype(float)[..., None]
    cnt = np.maximum(mask.sum(axis=0), 1.0)
    mean = (s * mask).sum(axis=0) / cnt
    var = (((s - mean) ** 2) * mask).sum(axis=0) / cnt
    return mean, np.sqrt(var)


def real_profile(real: RealSet, labels, T):
    return {lab: masked_stats(real.series[real.labels == lab], real.lengths[real.labels == lab], T)
            for lab in labels}


def noise_estimate(real: RealSet, pre: int = 25):
    """Per-channel noise std (counts) from the first `pre` samples, each series detrended."""
    import numpy as np

    x = real.series[:, :pre]
    t = np.arange(pre) - (pre - 1) / 2
    slope = (x * t[None, :, None]).sum(axis=1) / (t**2).sum()
    resid = x - x.mean(axis=1, keepdims=True) - slope[:, None, :] * t[None, :, None]
    var = resid.var(axis=(0, 1)) * pre / (pre - 2)
    return np.sqrt(np.maximum(var - 1.0 / 12.0, 0.0))  # minus the 1-count quantisation


# --- metrics ----------------------------------------------------------------------------------
def ncc(a, b) -> float:
    """Zero-lag normalised cross-correlation (Pearson) of two traces; nan if one is flat."""
    import numpy as np

    a = np.asarray(a, float) - np.mean(a)
    b = np.asarray(b, float) - np.mean(b)
    den = math.sqrt(float((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else math.nan


def amplitude_ratio(twin, real) -> float:
    """Peak |mean trace| of the twin over the real's."""
    import numpy as np

    r = float(np.max(np.abs(real)))
    return float(np.max(np.abs(twin))) / r if r > 0 else math.nan


def energy_distance(X, Y) -> float:
    """Energy distance 2E|X−Y| − E|X−X'| − E|Y−Y'| between two sample sets (rows), unbiased:
    E|X−X'| over the pairs i ≠ j (the zero diagonal would add about E|X−X'|/n), so two samples
    of one distribution score about 0 (either sign)."""
    import numpy as np
    from scipy.spatial.distance import cdist

    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    if len(X) < 2 or len(Y) < 2:
        return math.nan

    def within(A):
        n = len(A)
        return cdist(A, A).sum() / (n * (n - 1))

    return float(2 * cdist(X, Y).mean() - within(X) - within(Y))


AXES = ("x", "y", "z")
HALVES_SEED = 0  # the real set's random split into halves (`compare`)


def compare(real: RealSet, twin_series, twin_labels, labels, T):
    """Per region and axis: NCC, amplitude ratio; per region: energy distance. Plain dicts."""
    import numpy as np

    twin_series = np.asarray(twin_series, float)
    twin_labels = np.asarray(twin_labels)
    twin_len = np.full(len(twin_series), twin_series.shape[1])
    scale = np.array([real.series[:, :T, a][np.arange(T)[None, :] < real.lengths[:, None]].std()
                      for a in range(3)])
    scale = np.maximum(scale, 1e-9)
    out = {}
    for lab in labels:
        rs = real.series[real.labels == lab]
        rl = real.lengths[real.labels == lab]
        ts = twin_series[twin_labels == lab]
        rm, _ = masked_stats(rs, rl, T)
        tm, _ = masked_stats(ts, twin_len[twin_labels == lab], T)
        row = {}
        for a, name in enumerate(AXES):
            row[f"ncc_{name}"] = ncc(tm[:, a], rm[:, a])
            row[f"amp_{name}"] = amplitude_ratio(tm[:, a], rm[:, a])
        # Energy distance on the common length, padded samples as loaded (last value held).
        X = (rs[:, :T] / scale).reshape(len(rs), -1)
        Y = (ts[:, :T] / scale).reshape(len(ts), -1)
        row["energy"] = energy_distance(X, Y)
        # Reference: the same statistic between two random halves of the real set (sampling
        # floor; file order would split recording blocks, not samples). Seeded per region, and
        # permuted from the series' content order: the folders' order (--data A --also B or
        # --data B --also A) once drew other halves of the same series.
        X = X[np.lexsort(X.T[::-1])]
        half = len(X) // 2
        order = np.random.default_rng([HALVES_SEED, int(lab) + 1000]).permutation(len(X))
        row["energy_real_halves"] = energy_distance(X[order[:half]], X[order[half:2 * half]])
        row["n_real"] = int(len(rs))
        row["n_twin"] = int(len(ts))
        out[int(lab)] = row
    return out


def targets_met(metrics) -> dict:
    nccs = [m[f"ncc_{a}"] for m in metrics.values() for a in ("x", "y")]
    amps = [m[f"amp_{a}"] for m in metrics.values() for a in ("x", "y")]
    return {"ncc_xy_min": min(nccs), "ncc_xy_ok": bool(min(nccs) >= 0.9),
            "amp_xy_min": min(amps), "amp_xy_max": max(amps),
            "amp_xy_ok": bool(0.8 <= min(amps) and max(amps) <= 1.25)}


# --- the fitted parameters -------------------------------------------------------------------
# (name, lower, upper, log-mapped). Every point of the box must be a scenario ValidateScenario
# accepts (an infeasible point has no residual a least-squares method can use: a flat penalty
# there once stalled the fit at its start): λ starts at 2 mm = 2·max|x0|, |y0|, so |x0|, |y0|
# <= λ/2 holds throughout; the chip's and the approach height's bounds depend on the scenario
# (`surrogate_params`: the chip on the pad, a stroke deeper than motion.inserted_depth; and
# `unit_lower_bounds`: an approach height above the lip and the pad's rest sag). The ±10 mm chip
# bounds below are placeholders that `chip_bounds` replaces.
PARAMS = [
    ("gain_x", 50.0, 5e5, True),  # |gain|; the sign is kept (GAIN_NAMES below)
    ("gain_y", 50.0, 5e5, True),
    ("gain_z", 50.0, 5e5, True),
    ("wavelength", 2.0e-3, 20e-3, True),
    ("x0", -1.0e-3, 1.0e-3, False),
    ("y0", -1.0e-3, 1.0e-3, False),
    ("chip_px", -10e-3, 10e-3, False),
    ("chip_py", -10e-3, 10e-3, False),
    ("step_height", 0.0, 2.0e-3, False),
    ("step_distance", 0.3e-3, 1.6e-3, False),
    ("step_width", 0.03e-3, 0.4e-3, True),
    ("step_stiffness_ratio", 0.05, 3.0, True),
    ("insert_contact_depth", 0.0, 2.0e-3, False),
    ("insert_stiffness_ratio", 0.02, 3.0, True),
    ("insert_peak_travel", 0.03e-3, 1.5e-3, True),
    ("insert_hold_fraction", 0.0, 1.0, False),
    ("tilt", -0.05, 0.05, False),
    ("axial_ratio", 0.01, 100.0, True),
    ("lateral_fraction", -0.3, 0.3, False),
    ("lateral_fraction_slope", -0.3, 0.3, False),
    ("step_lateral_fraction", -0.3, 0.3, False),
    ("insert_lateral_bias", -0.3, 0.3, False),
    ("insert_lateral_slope", -0.3, 0.3, False),
    ("normal_lever", -5e-3, 5e-3, False),
    ("height_jitter", 0.0, 0.4e-3, False),
    ("approach_height", 0.3e-3, 6.0e-3, False),
]


def get_params(scenario) -> dict:
    s, g = scenario.sensor, scenario.sensor.surrogate
    v = dict(gain_x=s.gain[0], gain_y=s.gain[1], gain_z=s.gain[2], wavelength=s.wavelength,
             x0=s.x0, y0=s.y0, chip_px=s.chip_position[0], chip_py=s.chip_position[1],
             drift_x=s.drift[0], drift_y=s.drift[1], drift_z=s.drift[2])
    for name, *_ in PARAMS:
        if hasattr(g, name):
            v[name] = getattr(g, name)
    return v


def set_params(scenario, v: dict, *, stroke_samples_target=None, noise_std=None):
    """A copy of `scenario` with the values `v` (names of PARAMS) applied."""
    s = scenario.sensor
    g = dc.replace(s.surrogate, **{k: float(v[k]) for k in v if hasattr(s.surrogate, k)})
    if stroke_samples_target is not None:
        # The stroke spans (T − 1) sample periods at the stroke speed.
        depth = (stroke_samples_target - 1) * g.insert_speed / s.sample_rate - g.approach_height
        g = dc.replace(g, insert_depth=float(depth))
    sensor = dc.replace(
        s, gain=[float(v["gain_x"]), float(v["gain_y"]), float(v["gain_z"])],
        wavelength=float(v["wavelength"]), x0=float(v["x0"]), y0=float(v["y0"]),
        chip_position=[float(v["chip_px"]), float(v["chip_py"])],
        drift=[float(v.get(f"drift_{a}", d)) for a, d in zip(AXES, s.drift, strict=True)],
        surrogate=g,
        noise_std=list(noise_std) if noise_std is not None else s.noise_std)
    # The physics station runs the same stroke as the surrogate.
    motion = dc.replace(scenario.motion, approach_height=g.approach_height,
                        insert_depth=g.insert_depth, insert_speed=g.insert_speed)
    return dc.replace(scenario, sensor=sensor, motion=motion)


# A gain's sign is the chip's mounting polarity on that axis (`--engine physics` finds it): the
# surrogate fit maps the magnitude and keeps the sign it starts from.
GAIN_NAMES = ("gain_x", "gain_y", "gain_z")


def sensor_placement_ok(scenario) -> bool:
    """The Hall chip's place as ValidateScenario accepts it: |x0|, |y0| <= λ/2 and the chip on
    the pad (twin.sensor_config.chip_position_problem)."""
    from twin.sensor_config import chip_position_problem

    c = scenario.sensor
    return (max(abs(c.x0), abs(c.y0)) <= 0.5 * c.wavelength
            and not chip_position_problem(c, scenario.pad.size))


def chip_bounds(scenario) -> dict:
    """The chip's half-ranges on the pad, as chip_position_problem accepts them: |p_x| <= half
    the pad's axial size (pad.size[1], world z), |p_y| <= half its lateral size (pad.size[0],
    world x); the bushing origin is the pad's centre."""
    return {"chip_px": 0.5 * scenario.pad.size[1], "chip_py": 0.5 * scenario.pad.size[0]}


# A stroke must end this much deeper than motion.inserted_depth at the least (m): the smallest
# margin the fit may leave, so the fitted stroke still inserts (strictly deeper).
MIN_INSERT_MARGIN = 1e-6


def approach_height_limit(scenario, T_target: int) -> float:
    """Largest approach height (m) that leaves the stroke of `T_target` samples (its depth
    follows: `set_params`) deeper than motion.inserted_depth by the margin that
    motion.poll_period and motion.monitor_period need (twin.station_config's limits), and by
    MIN_INSERT_MARGIN at least."""
    s, m = scenario.sensor, scenario.motion
    travel = (T_target - 1) * s.surrogate.insert_speed / s.sample_rate
    # poll_period <= settle + margin / (2 v), v = the descent and ascent speeds in series;
    # monitor_period <= settle + margin / (2 insert_speed)
    v = m.insert_speed * m.ascend_speed / (m.insert_speed + m.ascend_speed)
    margin = max(MIN_INSERT_MARGIN, 2.0 * v * (m.poll_period - m.settle_time),
                 2.0 * m.insert_speed * (m.monitor_period - m.settle_time))
    return travel - m.inserted_depth - margin


# The tip must clear the lip and the pad's rest sag by this much at the approach height (m) at
# the least: the fitted approach height stays strictly above both (twin.station_config).
MIN_LIP_CLEARANCE = 1e-6


def approach_height_floor(scenario) -> float:
    """Smallest approach height (m) twin.station_config's checks accept, by MIN_LIP_CLEARANCE:
    above socket.lip_height (the FFC moves sideways at the approach height) plus the pad's rest
    sag under its and the FFC's weight (the tip starts that far below the approach height;
    `twin.station_config.pad_rest_sag`, station_problems' sag check's)."""
    from twin.station_config import pad_rest_sag

    return scenario.socket.lip_height + pad_rest_sag(scenario)[1] + MIN_LIP_CLEARANCE


def surrogate_params(scenario, T_target: int):
    """PARAMS mapped for `scenario`: the chip on its pad (`chip_bounds`), the approach height
    at most `approach_height_limit`, and at least `approach_height_floor` inside its map
    (`unit_lower_bounds`). Inside these bounds every point is a scenario ValidateScenario
    accepts."""
    half = chip_bounds(scenario)
    out = []
    for n, lo, hi, lg in PARAMS:
        if n in half:
            lo, hi = -half[n], half[n]
        elif n == "approach_height":
            hi = min(hi, approach_height_limit(scenario, T_target))
        out.append((n, lo, hi, lg))
    return out


def unit_lower_bounds(scenario, params):
    """Each of `params`' lower bounds on its unit map: 0, but the approach height's, at
    `approach_height_floor` (PARAMS' 0.3 mm lay below the lip: a fit of series with an early
    onset ended "the fit ended at an invalid scenario ... socket.lip_height ... must be below
    motion.approach_height"). A bound inside the map, not a new `lo`: a new `lo` rescales the
    coordinate, and a fit of twin recordings far above the floor then stalled; inside the map
    only the trust region's scaling near the bound changes (that fit's end point moved by
    0.05 %, its cost by 0.007 %)."""
    import numpy as np

    lb = np.zeros(len(params))
    for i, (n, lo, hi, _) in enumerate(params):  # (the approach height's map is linear)
        if n == "approach_height":
            floor = approach_height_floor(scenario)
            lb[i] = min(max((floor - lo) / (hi - lo), 0.0), 1.0) if hi > lo else 0.0
    return lb


def gain_signs(v: dict) -> dict:
    return {name: math.copysign(1.0, float(v[name])) for name in GAIN_NAMES}


def _to_unit(v: dict, params=PARAMS):
    """`params` values on the unit cube (clamped to their bounds); a gain bounded above 0 maps
    its magnitude (its sign is the caller's, `gain_signs`)."""
    import numpy as np

    u = []
    for name, lo, hi, log in params:
        x = abs(float(v[name])) if name in GAIN_NAMES and lo > 0 else float(v[name])
        x = min(max(x, lo), hi)
        u.append((math.log(x / lo) / math.log(hi / lo)) if log else (x - lo) / (hi - lo))
    return np.clip(np.array(u), 0.0, 1.0)


def _from_unit(u, signs: dict | None = None, params=PARAMS) -> dict:
    """`params` values from the unit cube (the measured drift is not among them); `signs` gives
    each gain its sign (default +)."""
    out = {}
    for (name, lo, hi, log), x in zip(params, u, strict=True):
        # clamped: lo + 1.0·(hi − lo) can round past hi (a chip 1 ulp off the pad)
        out[name] = min(max(lo * (hi / lo) ** x if log else lo + x * (hi - lo), lo), hi)
    for name, sign in (signs or {}).items():
        out[name] *= sign
    return out


_GH = ((-1.224744871391589, 0.2954089751509193), (0.0, 1.1816359006036772),
       (1.224744871391589, 0.2954089751509193))  # 3-point Gauss-Hermite (physicists': Σw = √π;
# E f(μ + σZ) = Σ w f(μ + √2 σ z) / √π)


def twin_mean_traces(scenario, labels, T, per_region: int, with_std: bool = False, peak=None):
    """Noise-free twin mean trace (T, 3) per label, averaged over offsets and contact heights.

    With `with_std`, {label: (mean, std)}: the std over offsets and heights, with the sensor
    noise added in quadrature (what the real per-sample std holds). `peak` (3,), if given, is
    raised to the largest |analog reading| (counts, before the zero) of any stroke per channel.
    """
    import numpy as np

    from twin import dataset as D
    from twin.regions import region_interval
    from twin.sensor import analog_counts

    r = scenario.regions
    p0 = D.nominal_params(scenario)
    jit = scenario.sensor.surrogate.height_jitter
    wsum = sum(w for _, w in _GH)
    drift = np.asarray(scenario.sensor.drift)[None, :] * np.arange(T)[:, None] \
        / scenario.sensor.sample_rate
    out = {}
    for lab in labels:
        lo, hi = region_interval(int(lab), r.edges_mm, r.width_mm)
        offsets = lo + (np.arange(per_region) + 0.5) / per_region * (hi - lo)
        acc = np.zeros((T, 3))
        acc2 = np.zeros((T, 3))
        for e in offsets:
            for z, w in _GH:
                p = dc.replace(p0, height_offset=math.sqrt(2.0) * jit * z)
                q = D.surrogate_deformation(e, scenario, p)
                a = analog_counts(q, scenario.sensor)
                if peak is not None:
                    peak[:] = np.maximum(peak, np.abs(a).max(axis=0))
                c = a - a[0]
                if len(c) < T:
                    c = np.vstack([c, np.repeat(c[-1:], T - len(c), axis=0)])
                acc += (w / wsum) * c[:T]
                acc2 += (w / wsum) * c[:T] ** 2
        mean = acc / per_region
        if with_std:
            var = np.maximum(acc2 / per_region - mean**2, 0.0)
            std = np.sqrt(var + np.asarray(scenario.sensor.noise_std)[None, :] ** 2)
            out[int(lab)] = (mean + drift, std)
        else:
            out[int(lab)] = mean + drift
    return out


# Forward-difference step of the Jacobians on the unit cube (each coordinate's share of its
# range; 1 % for the surrogate, whose traces move in whole samples, 0.1 % for the physics fit's
# sensor, a smooth function of fixed deformations).
FIT_JAC_STEP = 1e-2
PHYSICS_JAC_STEP = 1e-3


def _unit_cube_jacobian(residuals, step):
    """(fun, jac) for `least_squares` on [0, 1]^n: a forward-difference Jacobian with the
    absolute step `step` per coordinate, taken backwards where x + step leaves the cube, so
    every evaluation stays inside the bounds. (scipy's `diff_step` is relative to |x|: at a
    coordinate on its lower bound, x = 0, its step was ~1e-8 of the range, at x = 1e-3 1e-5,
    too small for an objective that moves in whole samples.) `fun` keeps the last point and
    its residuals, which `jac` (called at the point just evaluated) reuses."""
    import numpy as np

    last = {}

    def fun(u):
        r = residuals(u)
        last["u"], last["r"] = np.array(u, float), r
        return r

    def jac(u):
        u = np.asarray(u, float)
        r0 = last["r"] if "u" in last and np.array_equal(last["u"], u) else residuals(u)
        J = np.empty((len(r0), len(u)))
        for i in range(len(u)):
            h = step if u[i] + step <= 1.0 else -step
            x = u.copy()
            x[i] += h
            J[:, i] = (residuals(x) - r0) / h
        return J

    return fun, jac


# A tolerance stop (scipy's ftol/xtol: the cost or the step stopped changing) is a stall, not a
# minimum, where one Jacobian step along the gradient would still lower the cost by more than
# this share of it: first-order optimality (scipy's `optimality`, the largest bound-scaled
# gradient component of the cost on the unit cube) × the step > STALL_SHARE × cost. Measured on
# offset_sweep at the defaults: a start whose Jacobian steps left the pad stopped at 11831 ×
# 0.01 = 1.2 × its cost; the bounded fit at 1.35 × 0.01 = 2.5e-4 × its cost, and a rerun from
# its end point at 2.8e-4.
STALL_SHARE = 0.01

# The fits run with BLAS (OpenBLAS, and any OpenMP pool) held to this many threads: each trust-
# region step of `least_squares` takes a dense SVD of the Jacobian, whose last digits depend on
# how many threads share its products; over the iterations they grew into every fitted value
# (measured on offset_sweep, OPENBLAS_NUM_THREADS 1 against 2: the 7th digit and on), so a fit
# was not reproduced on a machine with another core count (OpenBLAS's default). Recorded in
# report.json's `options.blas_threads`. (The Jacobians are small, ~2000 × 17: on one thread the
# fit ran no slower than on two, 6.7 s either way for the measurement above.)
BLAS_THREADS = 1


def _one_blas_thread(fit_function):
    """`fit_function` run under `threadpoolctl.threadpool_limits(BLAS_THREADS)` (see there)."""

    @functools.wraps(fit_function)
    def pinned(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=BLAS_THREADS):
            return fit_function(*args, **kwargs)

    return pinned


def _stop_record(r, start_cost: float, step: float) -> dict:
    """How one `least_squares` run stopped: its counts, cost, first-order optimality, and
    whether it is a stall (`STALL_SHARE`) rather than a minimum."""
    drop = (start_cost - float(r.cost)) / start_cost if start_cost > 0 else 0.0
    opt = float(r.optimality)
    gain = opt * step / float(r.cost) if r.cost > 0 else 0.0
    stalled = int(r.status) in (2, 3, 4) and gain > STALL_SHARE
    verdict = (f"stalled: it stopped on a tolerance with the cost down {100 * drop:.1f} % while "
               f"a {step:g} step along its gradient (first-order optimality {opt:.3g}) would "
               f"still lower the cost by about {100 * gain:.0f} % (a minimum: under "
               f"{100 * STALL_SHARE:g} %)") if stalled else ""
    return {"status": int(r.status), "message": str(r.message), "cost": float(r.cost),
            "nfev": int(r.nfev), "optimality": opt, "cost_drop": drop, "stalled": stalled,
            "verdict": verdict}


def converged_fit(info: dict) -> bool:
    """A fit that ends a run: scipy status > 0 (not the --max-nfev cap), not a stall, and a cost
    below the start's."""
    return bool(info["status"] > 0 and not info.get("stalled", False)
                and info["final_cost"] < info["start_cost"])


@_one_blas_thread
def fit(scenario, real: RealSet, *, per_region=15, max_nfev=4000, starts=3, tol=1e-8,
        log=print, fix_sensor=False):
    """Least-squares fit; returns (fitted scenario or None, info dict).

    `fix_sensor`: keep the scenario's sensor (gains, λ, x0, y0, chip position, noise std and
    drift; e.g. from `--engine physics`) and its approach height (the stroke the physics
    station ran) and fit only the contact surrogate, so that the surrogate reads through the
    same sensor, on the same stroke, as the physics station. The insertion depth follows from
    the recordings' median length either way (`set_params`; motion.insert_depth too). Run on
    BLAS_THREADS BLAS threads, so the result does not depend on the machine's core count."""
    import numpy as np
    from scipy.optimize import least_squares

    labels = sorted(int(x) for x in np.unique(real.labels))
    # The traces are compared over the median length (each real sample averaged over the series
    # that long): over the shortest one only, the samples after it — which the TCN reads — were
    # left free, and an aligned stroke's force could rise there unseen.
    T_target = int(np.median(real.lengths))
    T = T_target
    prof = real_profile(real, labels, T)
    real_means = np.stack([prof[lab][0] for lab in labels])  # (R, T, 3)
    real_stds = np.stack([prof[lab][1] for lab in labels])
    scale = np.sqrt((real_means**2).mean(axis=(0, 1)))
    scale = np.maximum(scale, 1e-6)
    # Measured from the pre-contact samples; with `fix_sensor` the scenario's (the help's "keep
    # the scenario's sensor": it was re-measured from --data, unlike the drift).
    noise = (list(scenario.sensor.noise_std) if fix_sensor else noise_estimate(real))
    base = set_params(scenario, get_params(scenario), stroke_samples_target=T_target,
                      noise_std=noise)
    names = [p[0] for p in PARAMS]
    kept = (*SENSOR_NAMES, "approach_height") if fix_sensor else ()
    params = surrogate_params(base, T_target)
    lowest = get_params(base)["approach_height"] if fix_sensor else \
        max(params[names.index("approach_height")][1], approach_height_floor(base))
    if lowest >= approach_height_limit(base, T_target):
        g = base.sensor.surrogate
        travel = (T_target - 1) / base.sensor.sample_rate * g.insert_speed
        raise CliError(
            f"the recordings' strokes ({T_target} samples, the median length) last "
            f"{(T_target - 1) / base.sensor.sample_rate:.3g} s at sensor.sample_rate = "
            f"{base.sensor.sample_rate:g} Hz: at the stroke speed {g.insert_speed:g} m/s the "
            f"tool travels {travel:.3g} m, not more than the "
            + ("approach height" if fix_sensor else "smallest approach height fitted")
            + f" {lowest:g} m plus motion.inserted_depth {base.motion.inserted_depth:g} m (and "
            "the margin motion.poll_period/monitor_period need): no insertion depth left to "
            "fit; set sensor.sample_rate to the recordings' rate")
    v0 = _initial_guess(base, real_means, labels, T, T_target, keep_sensor=fix_sensor)
    # The drift is measured (pre-contact slope), not fitted: the optimiser would use it to
    # patch the contact phase.
    base = set_params(base, v0, stroke_samples_target=T_target)
    # Fixed parameters keep their values (a signed gain has no place on the unit map).
    free = [i for i, name in enumerate(names) if name not in kept]
    fixed = {name: v0[name] for name in kept}
    lb_all = unit_lower_bounds(base, params)
    # a start outside the bounds is clamped onto them
    u_all = np.maximum(_to_unit(v0, params), lb_all)
    signs = gain_signs(v0)
    u0 = u_all[free]

    def values_of(u):
        full = u_all.copy()
        full[free] = u
        return {**_from_unit(full, signs, params), **fixed}

    prior_w = 0.01 * math.sqrt(real_means.size)
    # Peak amplitude of each mean trace (log ratio), its residual weighted like ~T/4 trace
    # samples on x, y and half that on z (a quarter of the weight in the squared cost: z's small
    # signals are mostly cross-talk).
    real_peaks = np.maximum(np.abs(real_means).max(axis=1), 1e-6)  # (R, 3)
    amp_w = math.sqrt(T / 4.0) * np.array([1.0, 1.0, 0.5])[None, :].repeat(len(labels), 0).ravel()
    # The per-sample std across a region's series, weight 1/2: it rules out explaining a mean
    # by a mixture of very different strokes.
    std_w = 0.5

    def model(u):
        sc = set_params(base, values_of(u), stroke_samples_target=T_target)
        # The bounds keep every point valid (a stroke deeper than motion.inserted_depth, the
        # Hall chip within half a period of the pattern and on the pad): a point outside
        # would be a defect of `surrogate_params`, not a region to penalise.
        if sc.sensor.surrogate.insert_depth <= sc.motion.inserted_depth or \
                not sensor_placement_ok(sc):
            raise RuntimeError(f"calibrate: the bounded fit reached an invalid scenario at "
                               f"{values_of(u)}")
        peak = np.zeros(3)
        tw = twin_mean_traces(sc, labels, T, per_region, with_std=True, peak=peak)
        return (np.stack([tw[lab][0] for lab in labels]),
                np.stack([tw[lab][1] for lab in labels]), peak / sc.sensor.saturation)

    # The ADC's rail: every reading saturates at ±sensor.saturation (twin.sensor), which the
    # zeroed, unquantised traces above do not see. Left free, a fit raised the gains ×150
    # (axial_ratio 100 → 0.016) until the rest reading lay beyond the rail: every generated
    # stroke was flat. A hinge on the peak |reading| (0 inside, C¹ in the squared cost) keeps it inside:
    # 1 % beyond costs about 7, against a data cost of ~50 at the packaged fit.
    rail_w = 10.0 * math.sqrt(real_means.size)

    def residuals(u):
        calls[0] += 1
        tm, ts, peak = model(u)
        data = np.concatenate([((tm - real_means) / scale).ravel(),
                               std_w * ((ts - real_stds) / scale).ravel()])
        amp = np.log(np.maximum(np.abs(tm).max(axis=1), 1e-6) / real_peaks).ravel()
        return np.concatenate([data, amp_w * amp, prior_w * (u - u0),
                               rail_w * np.maximum(peak - 1.0, 0.0)])

    calls = [0]  # every evaluation, the finite-difference Jacobians' too (scipy's nfev omits them)
    r0 = residuals(u0)
    start_cost = float(0.5 * r0 @ r0)
    log(f"calibrate: {len(real.labels)} real series, {len(labels)} regions, T = {T} samples "
        f"(median length {T_target}); {len(free)} parameters"
        + (" (the sensor's fixed)" if fix_sensor else "") + f"; start cost {start_cost:.4g}")
    fun, jac = _unit_cube_jacobian(residuals, FIT_JAC_STEP)
    # Multi-start over where the housing lip begins (the objective has a local minimum per
    # choice of which region's strokes meet it); the best end point wins.
    res, runs = None, []
    for k in range(max(1, starts)):
        u_start = u0.copy()
        row = {"start": k + 1}
        if starts > 1:
            lo, hi = params[names.index("step_distance")][1:3]
            d = min(max(0.9e-3 + 0.5e-3 * k / (starts - 1), lo), hi)
            u_start[free.index(names.index("step_distance"))] = (d - lo) / (hi - lo)
            row["step_distance"] = d
        before = calls[0]
        r = least_squares(fun, u_start, jac=jac, bounds=(lb_all[free], 1.0), method="trf",
                          x_scale=1.0, max_nfev=max_nfev, xtol=tol, ftol=tol)
        row.update(_stop_record(r, start_cost, FIT_JAC_STEP),
                   evaluations=calls[0] - before)
        runs.append(row)
        log(f"  start {k + 1}/{max(1, starts)}: cost {r.cost:.4g} ({r.message}; "
            f"{row['nfev']} optimiser / {row['evaluations']} objective evaluations)"
            + (f" — {row['verdict']}" if row["stalled"] else ""))
        if res is None or r.cost < res.cost:
            res, best = r, row
    vals = values_of(res.x)
    tm = model(res.x)[0]
    per = {}
    for i, lab in enumerate(labels):
        per[lab] = {a: float(np.sqrt(np.mean(((tm[i, :, k] - real_means[i, :, k]) / scale[k])**2)))
                    for k, a in enumerate(AXES)}
    info = dict(status=int(res.status), message=str(res.message),
                **{k: best[k] for k in ("nfev", "evaluations", "optimality", "cost_drop",
                                        "stalled", "verdict")},
                best_start=best["start"], starts=runs,
                peak_reading_of_saturation=model(res.x)[2].tolist(),
                nfev_total=sum(row["nfev"] for row in runs),
                evaluations_total=int(calls[0]),  # the start cost's evaluation included
                start_cost=start_cost, final_cost=float(res.cost),
                residual_rms=per, values=vals, start_values=values_of(u0), T=T, T_target=T_target,
                noise_std=[float(x) for x in noise], labels=labels, scale=scale.tolist(),
                bounds={n: [float(_from_unit(lb_all, params=params)[n]) if b else lo, hi]
                        for (n, lo, hi, _), b in zip(params, lb_all, strict=True)})
    info["converged"] = converged_fit(info)
    if not info["converged"]:
        return None, info
    fitted = set_params(base, vals, stroke_samples_target=T_target, noise_std=noise)
    return fitted, info


def _initial_guess(base, real_means, labels, T, T_target, keep_sensor=False):
    """Start: onset from the data's blocked regions, drift from the samples before it, gains by
    linear scaling of the twin. With `keep_sensor`, the scenario's own values: its sensor, drift
    and stroke are kept."""
    import numpy as np

    v = get_params(base)
    if keep_sensor:
        return v
    fs = base.sensor.sample_rate
    speed = base.sensor.surrogate.insert_speed
    blocked = [i for i, lab in enumerate(labels) if lab != 0]
    onsets = []
    for i in blocked:
        x = real_means[i, :, 0]
        above = np.flatnonzero(x > 0.1 * x.max())
        if len(above):
            onsets.append(above[0])
    if onsets:
        v["approach_height"] = float(np.median(onsets)) * speed / fs
    # Drift: the mean slope of the pre-contact part.
    pre = int(max(5, min(onsets) - 3)) if onsets else T // 2
    t = np.arange(pre) / fs
    for k, a in enumerate(AXES):
        y = real_means[:, :pre, k].mean(axis=0)
        v[f"drift_{a}"] = float(np.polyfit(t, y, 1)[0])
    sc = set_params(base, v, stroke_samples_target=T_target)
    tw = twin_mean_traces(sc, labels, T, 5)
    tm = np.stack([tw[lab] for lab in labels])
    for k, a in enumerate(AXES):
        num = float((tm[blocked, :, k] * real_means[blocked, :, k]).sum())
        den = float((tm[blocked, :, k] ** 2).sum())
        if den > 0 and num > 0:
            v[f"gain_{a}"] = v[f"gain_{a}"] * num / den
    return v


# --- the sensor on the physics station ---------------------------------------------------------
SENSOR_PARAMS = [
    # Signed gains: the physics fixes the sign of the pad's shear, so the fit finds the chip's
    # mounting polarity per axis.
    ("gain_x", -1e5, 1e5, False),
    ("gain_y", -1e5, 1e5, False),
    ("gain_z", -1e5, 1e5, False),
    ("wavelength", 2.0e-3, 20e-3, True),  # >= 2·max|x0|, |y0| (PARAMS)
    ("x0", -1.0e-3, 1.0e-3, False),
    ("y0", -1.0e-3, 1.0e-3, False),
    ("chip_px", -10e-3, 10e-3, False),  # placeholders: `chip_bounds` (the pad) replaces them
    ("chip_py", -10e-3, 10e-3, False),
]


SENSOR_NAMES = tuple(p[0] for p in SENSOR_PARAMS)  # what `fit(..., fix_sensor=True)` keeps


def physics_sensor_params(scenario):
    """SENSOR_PARAMS with the chip kept on the pad (`chip_bounds`)."""
    half = chip_bounds(scenario)
    return [(n, -half[n], half[n], lg) if n in half else (n, lo, hi, lg)
            for n, lo, hi, lg in SENSOR_PARAMS]


def physics_deformations(scenario, labels, per_region: int, seed: int = 0, log=print):
    """{label: [(offset_mm, (T, 6) pad deformation)]} from one `twin.station.run_cycle` each."""
    import numpy as np

    from twin.regions import region_interval
    from twin.station import run_cycle

    r = scenario.regions
    out = {}
    for lab in labels:
        lo, hi = region_interval(int(lab), r.edges_mm, r.width_mm)
        out[int(lab)] = []
        for e in lo + (np.arange(per_region) + 0.5) / per_region * (hi - lo):
            res = run_cycle(scenario, float(e), seed=seed)
            out[int(lab)].append((float(e), np.asarray(res["deformation"], float)))
        log(f"  physics: region {lab:+d}: {per_region} strokes")
    return out


def _physics_traces(scenario, defs, labels, T):
    import numpy as np

    from twin.sensor import analog_counts

    drift = np.asarray(scenario.sensor.drift)[None, :] * np.arange(T)[:, None] \
        / scenario.sensor.sample_rate
    noise = np.asarray(scenario.sensor.noise_std)[None, :]
    means, stds = [], []
    for lab in labels:
        cs = []
        for _, q in defs[lab]:
            a = analog_counts(q, scenario.sensor)
            c = a - a[0]
            if len(c) < T:
                c = np.vstack([c, np.repeat(c[-1:], T - len(c), axis=0)])
            cs.append(c[:T])
        cs = np.stack(cs)
        means.append(cs.mean(axis=0) + drift)
        stds.append(np.sqrt(cs.var(axis=0) + noise**2))
    return np.stack(means), np.stack(stds)


@_one_blas_thread
def fit_physics(scenario, real: RealSet, *, per_region=5, max_nfev=4000, tol=1e-8, log=print):
    """Fit the sensor parameters to the real mean traces through the physics station's pad
    deformation (simulated once per grid offset; the sensor is a pure function of it).
    Returns (fitted scenario or None, info) like `fit` (on BLAS_THREADS BLAS threads, as it)."""
    import numpy as np
    from scipy.optimize import least_squares

    labels = sorted(int(x) for x in np.unique(real.labels))
    T = int(np.median(real.lengths))  # as `fit`: the median length, masked per sample
    prof = real_profile(real, labels, T)
    real_means = np.stack([prof[lab][0] for lab in labels])
    real_stds = np.stack([prof[lab][1] for lab in labels])
    scale = np.maximum(np.sqrt((real_means**2).mean(axis=(0, 1))), 1e-6)
    real_peaks = np.maximum(np.abs(real_means).max(axis=1), 1e-6)
    noise = noise_estimate(real)
    v = get_params(scenario)
    base = set_params(scenario, v, noise_std=noise)
    pre = max(5, T // 2)
    t = np.arange(pre) / base.sensor.sample_rate
    base = dc.replace(base, sensor=dc.replace(base.sensor, drift=[
        float(np.polyfit(t, real_means[:, :pre, k].mean(axis=0), 1)[0]) for k in range(3)]))
    log(f"calibrate (physics): {len(real.labels)} real series, {len(labels)} regions, T = {T}; "
        f"simulating {per_region} strokes per region")
    defs = physics_deformations(base, labels, per_region, log=log)
    params = physics_sensor_params(base)
    names = [p[0] for p in params]

    def values(u):
        return _from_unit(u, params=params)

    def unit(vals):
        return _to_unit(vals, params)

    def scen(u):
        s = base.sensor
        w = values(u)
        return dc.replace(base, sensor=dc.replace(
            s, gain=[w["gain_x"], w["gain_y"], w["gain_z"]], wavelength=w["wavelength"],
            x0=w["x0"], y0=w["y0"], chip_position=[w["chip_px"], w["chip_py"]]))

    calls = [0]  # every evaluation, the finite-difference Jacobian's too (nfev omits them)

    def residuals(u):
        calls[0] += 1
        sc = scen(u)
        if not sensor_placement_ok(sc):  # the bounds keep |x0|, |y0| <= λ/2, the chip on the pad
            raise RuntimeError(f"calibrate: the bounded fit reached an invalid sensor at "
                               f"{values(u)}")
        tm, ts = _physics_traces(sc, defs, labels, T)
        amp = np.log(np.maximum(np.abs(tm).max(axis=1), 1e-6) / real_peaks)
        return np.concatenate([((tm - real_means) / scale).ravel(),
                               0.5 * ((ts - real_stds) / scale).ravel(),
                               math.sqrt(T / 4.0) * amp.ravel()])

    # Start: gains (with sign) by linear least squares of each channel on the twin's trace.
    u0 = unit({n: v[n] for n in names})
    tm, _ = _physics_traces(scen(u0), defs, labels, T)
    start = {n: v[n] for n in names}
    for k, a in enumerate(AXES):
        den = float((tm[:, :, k] ** 2).sum())
        if den > 0:
            start[f"gain_{a}"] *= float((tm[:, :, k] * real_means[:, :, k]).sum()) / den
    u0 = unit(start)
    r0 = residuals(u0)
    start_cost = float(0.5 * r0 @ r0)
    fun, jac = _unit_cube_jacobian(residuals, PHYSICS_JAC_STEP)
    before = calls[0]
    res = least_squares(fun, u0, jac=jac, bounds=(0.0, 1.0), method="trf",
                        max_nfev=max_nfev, xtol=tol, ftol=tol)
    row = _stop_record(res, start_cost, PHYSICS_JAC_STEP) | {"start": 1,
                                                               "evaluations": calls[0] - before}
    tm, _ = _physics_traces(scen(res.x), defs, labels, T)
    per = {lab: {a: float(np.sqrt(np.mean(((tm[i, :, k] - real_means[i, :, k]) / scale[k])**2)))
                 for k, a in enumerate(AXES)} for i, lab in enumerate(labels)}
    info = dict(status=int(res.status), message=str(res.message),
                **{k: row[k] for k in ("nfev", "evaluations", "optimality", "cost_drop",
                                        "stalled", "verdict")},
                best_start=1, starts=[row], nfev_total=row["nfev"],
                evaluations_total=int(calls[0]),  # the start cost's evaluation included
                start_cost=start_cost, final_cost=float(res.cost), residual_rms=per,
                values=values(res.x), T=T, T_target=int(np.median(real.lengths)),
                noise_std=[float(x) for x in noise], labels=labels, scale=scale.tolist(),
                engine="physics", physics_strokes=per_region * len(labels))
    info["bounds"] = {n: [lo, hi] for n, lo, hi, _ in params}
    info["converged"] = converged_fit(info)
    info["_defs"] = defs
    return (scen(res.x) if info["converged"] else None), info


def physics_report_set(scenario, defs, labels, per_region_counts: dict, seed: int):
    """Noisy series from the simulated deformations (each reused with fresh sensor noise)."""
    import numpy as np

    from twin.sensor import stroke_counts
    from twin.station import pad_rest_deformation

    # (the pad rests sagged before each stroke, as in the station: what a sensor latency reads)
    rest = pad_rest_deformation(scenario)
    series, labs = [], []
    for lab in labels:
        strokes = defs[lab]
        for j in range(per_region_counts[lab]):
            q = strokes[j % len(strokes)][1]
            series.append(stroke_counts(q, scenario.sensor,
                                        seed=seed * 100003 + (lab + 50) * 1009 + j,
                                        rest_deformation=rest))
            labs.append(lab)
    L = max(len(x) for x in series)
    out = np.stack([np.vstack([x, np.repeat(x[-1:], L - len(x), axis=0)]) for x in series])
    return out, np.asarray(labs)


# --- report ----------------------------------------------------------------------------------
def twin_report_set(scenario, labels, per_region_counts: dict, seed: int):
    """Noisy, randomised twin series (as `ffc-twin dataset generate` makes), per label."""
    import numpy as np

    from twin import dataset as D
    from twin.scenario import DumpScenario

    # Dumped once per call, never cached across calls: a scenario changed in place (or a new
    # object reusing a freed id) must not be served a stale YAML.
    text = DumpScenario(scenario, "Twin")
    series, labs = [], []
    for lab in labels:
        k = per_region_counts[lab]
        ss = np.random.SeedSequence([seed, lab + 100])
        for child in ss.spawn(k):
            _, _, _, counts = D.generate_one((0, lab, text, child, "surrogate"))
            series.append(counts)
            labs.append(lab)
    L = max(len(s) for s in series)
    out = np.stack([np.vstack([s, np.repeat(s[-1:], L - len(s), axis=0)]) for s in series])
    return out, np.asarray(labs)


def plot_traces(path, real: RealSet, twin_series, twin_labels, labels, T):
    import numpy as np
    from matplotlib.figure import Figure  # (no pyplot: the caller's backend stays as it is)

    names = {-3: "L3", -2: "L2", -1: "L1", 0: "M", 1: "R1", 2: "R2", 3: "R3"}
    fig = Figure(figsize=(2.6 * len(labels), 7))
    axes = fig.subplots(3, len(labels), sharex=True, squeeze=False)
    t = np.arange(T)
    tl = np.full(len(twin_series), twin_series.shape[1])
    for j, lab in enumerate(labels):
        rm, rs = masked_stats(real.series[real.labels == lab], real.lengths[real.labels == lab], T)
        tm, ts = masked_stats(twin_series[twin_labels == lab], tl[twin_labels == lab], T)
        for k, a in enumerate(AXES):
            ax = axes[k, j]
            ax.plot(t, rm[:, k], color="k", lw=1.5, label="real")
            ax.fill_between(t, rm[:, k] - rs[:, k], rm[:, k] + rs[:, k], color="k", alpha=0.15)
            ax.plot(t, tm[:, k], color="tab:red", lw=1.5, label="twin")
            ax.fill_between(t, tm[:, k] - ts[:, k], tm[:, k] + ts[:, k], color="tab:red",
                            alpha=0.15)
            if k == 0:
                ax.set_title(names.get(lab, str(lab)))
            if j == 0:
                ax.set_ylabel(f"{a} (counts)")
            if k == 2:
                ax.set_xlabel("sample")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("real vs twin: mean ± std per region and axis")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def plot_trajectories(path, real: RealSet, twin_series, twin_labels, labels, T):
    import matplotlib
    import numpy as np
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 5))
    cmap = matplotlib.colormaps["coolwarm"]
    tl = np.full(len(twin_series), twin_series.shape[1])
    means = [masked_stats(real.series[real.labels == lab], real.lengths[real.labels == lab], T)[0]
             for lab in labels]
    means += [masked_stats(twin_series[twin_labels == lab], tl[twin_labels == lab], T)[0]
              for lab in labels]
    allm = np.concatenate(means)
    lims = [(allm[:, k].min(), allm[:, k].max()) for k in range(3)]
    for col, (title, getter) in enumerate((
            ("real", lambda lab: masked_stats(real.series[real.labels == lab],
                                              real.lengths[real.labels == lab], T)[0]),
            ("twin", lambda lab: masked_stats(twin_series[twin_labels == lab],
                                              tl[twin_labels == lab], T)[0]))):
        ax = fig.add_subplot(1, 2, col + 1, projection="3d")
        for lab in labels:
            m = getter(lab)
            c = cmap((lab - min(labels)) / max(1, max(labels) - min(labels)))
            ax.plot(m[:, 0], m[:, 1], m[:, 2], color=c, label=str(lab))
            ax.scatter(m[-1:, 0], m[-1:, 1], m[-1:, 2], color=c, s=12)
        ax.set_xlim(*lims[0])
        ax.set_ylim(*lims[1])
        ax.set_zlim(*lims[2])
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        ax.set_title(f"{title}: mean (x, y, z) per region")
        if col == 0:
            ax.legend(fontsize=7, title="label")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def fit_summary(info) -> list:
    """The fit's stop, cost and evaluation counts as report lines: the winning start's counts
    and the run's totals, each labelled (with several --starts they differ)."""
    runs = info.get("starts") or []
    drop = info.get("cost_drop")
    lines = [f"fit: status {info['status']} ({info['message']}), cost "
             f"{info['start_cost']:.4g} → {info['final_cost']:.4g}"
             + (f" ({-100 * drop:+.1f} %)" if drop is not None else "")
             + (f", first-order optimality {info['optimality']:.3g}"
                if info.get("optimality") is not None else "")]
    if info.get("stalled"):
        lines.append(f"**not converged — {info['verdict']}**")
    which = f"start {info['best_start']} of {len(runs)}, the lowest cost" if len(runs) > 1 \
        else "the fit"
    lines.append(f"{which}: {info['nfev']} optimiser evaluations ({info['evaluations']} "
                 "objective evaluations with the finite-difference Jacobians)")
    if "evaluations_total" in info:
        lines.append(f"whole run ({len(runs)} start{'s' if len(runs) != 1 else ''}): "
                     f"{info['nfev_total']} optimiser evaluations, {info['evaluations_total']} "
                     "objective evaluations (the start cost's included)")
    if len(runs) > 1:
        lines += ["", "| start | step_distance (mm) | cost | stop | optimality | optimiser "
                  "evaluations | objective evaluations |", "|---|---|---|---|---|---|---|"]
        for r in runs:
            lines.append(f"| {r['start']} | {1e3 * r.get('step_distance', math.nan):.3f} | "
                         f"{r['cost']:.4g} | {r['message']}"
                         + (" (stalled)" if r["stalled"] else "")
                         + f" | {r['optimality']:.3g} | {r['nfev']} | {r['evaluations']} |")
    return lines


def _markdown(metrics, info, targets, data_desc):
    lines = [f"# Sensor/contact calibration ({data_desc})", "", *fit_summary(info), "",
             "| region | NCC x | NCC y | NCC z | amp x | amp y | amp z | energy | energy (real halves) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for lab, m in metrics.items():
        lines.append(f"| {lab} | {m['ncc_x']:.3f} | {m['ncc_y']:.3f} | {m['ncc_z']:.3f} | "
                     f"{m['amp_x']:.2f} | {m['amp_y']:.2f} | {m['amp_z']:.2f} | "
                     f"{m['energy']:.2f} | {m['energy_real_halves']:.2f} |")
    lines += ["", f"targets: min NCC(x, y) = {targets['ncc_xy_min']:.3f} (≥ 0.9: "
              f"{targets['ncc_xy_ok']}); amplitude ratios (x, y) in "
              f"[{targets['amp_xy_min']:.2f}, {targets['amp_xy_max']:.2f}] (0.8–1.25: "
              f"{targets['amp_xy_ok']})", ""]
    return "\n".join(lines)


# What a converged fit writes into --out (with --force, run removes these and fit_failed.json
# first: one fit's outcome per folder).
_FIT_OUTPUTS = ("scenario.yaml", "report.json", "report.md", "traces.png", "trajectories.png")
# Held (flock, twin.cli_common.output_lock) inside --out by the run writing it, for the whole
# run; hidden, removed when the run ends. (Not `.calibrate-*`, the staging folders' names,
# which `staging_folder` globs for a dead run's.)
LOCK_NAME = ".calibrate.lock"


def _earlier_outputs(out: Path) -> list:
    """The names of an earlier fit's outcome in `out` (`_FIT_OUTPUTS`, fit_failed.json)."""
    return [name for name in (*_FIT_OUTPUTS, "fit_failed.json") if (out / name).exists()]


def _replace_outputs(out: Path, files: dict, force: bool = True) -> None:
    """Put one fit's outcome in `out` in place of the previous fit's (every `_FIT_OUTPUTS` name
    and fit_failed.json): `files` maps a name to its text or to a function writing that path.
    All are written into a staging folder inside `out` first; then, with Ctrl-C and SIGTERM
    held, the previous fit's files go and the new ones move in, in `files`' order (the
    scenario last). An interrupt while writing or drawing leaves the previous fit whole (it
    deleted it first and could leave a scenario.yaml with no report). So does a failed write
    (a full disk): its OSError names the file in `out` being written (a write's ENOSPC names
    none, the staging folder's a hidden path), and an `out` this call made is removed again
    when nothing moved in. Without `force`, an earlier fit's outcome found in `out` just
    before the move (written meanwhile by a process that took no lock: `run` checked the
    folder at its start) is kept: FileExistsError naming it, nothing moved in."""
    import errno
    import os

    from twin.cli_common import interrupts_held, staged_error, staging_folder

    created = not out.exists()
    try:
        with staging_folder(out, ".calibrate-") as stage:
            for name, content in files.items():
                try:
                    if callable(content):
                        content(stage / name)
                    else:
                        # (a --data path that is no UTF-8, `lat\xe4n`: lone surrogates in
                        # Python, in scenario.yaml's first line and report.md, written as the
                        # escape `\udce4`: a strict encoder lost the finished fit)
                        (stage / name).write_text(content, encoding="utf-8",
                                                  errors="backslashreplace")
                except OSError as e:
                    raise staged_error(e, stage, out, out / name) from e
            with interrupts_held():
                earlier = [] if force else _earlier_outputs(out)
                if earlier:
                    raise FileExistsError(
                        errno.EEXIST, "an earlier fit's result appeared there during this run, "
                        "written by a process that took no lock: give another --out, or "
                        "--force to replace it", str(out / earlier[0]))
                for name in (*_FIT_OUTPUTS, "fit_failed.json"):
                    if name not in files:
                        (out / name).unlink(missing_ok=True)
                for name in files:
                    os.replace(stage / name, out / name)
    finally:
        if created and out.is_dir() and not any(out.iterdir()):  # nothing moved in
            out.rmdir()


def _write_outputs(out: Path, files: dict, keep: str, what: str, force: bool = True) -> None:
    """`_replace_outputs(out, files, force)`; where that fails (a full disk, a folder gone
    read-only, an earlier fit's outcome that appeared meanwhile), the text of `files[keep]`,
    the file holding the fit's values, is printed to stderr first (`what` says what it is), so
    a fit that ran for minutes is not lost with the write. The OSError then goes on (the CLI
    names the file and exits 2)."""
    try:
        _replace_outputs(out, files, force)
    except OSError as e:
        print(f"ffc-twin calibrate: the outputs could not be written to {out} "
              f"({e.strerror or e}); nothing there was replaced. {what} follows, as {keep} "
              "would have held it (save it to a file to keep it):\n"
              + files[keep].rstrip("\n"), file=sys.stderr, flush=True)
        raise


def run(args) -> int:
    from twin.cli_common import load_scenario_from_args

    scenario = load_scenario_from_args(args)
    if not (args.tol > 0 and math.isfinite(args.tol)):
        raise CliError(f"--tol must be > 0, got {args.tol}")
    if args.max_nfev < 1:
        raise CliError(f"--max-nfev must be >= 1, got {args.max_nfev}")
    if not 1 <= args.offsets_per_region <= MAX_OFFSETS_PER_REGION:
        raise CliError(f"--offsets-per-region must be 1..{MAX_OFFSETS_PER_REGION} (each "
                       "objective evaluation models that many strokes per region and contact "
                       f"height; the packaged fits used 10-15), got {args.offsets_per_region}")
    if args.fix_sensor and args.engine == "physics":
        raise CliError("--fix-sensor is for --engine surrogate (the physics engine fits the "
                       "sensor itself)")
    if args.starts is not None and args.engine == "physics":
        raise CliError(f"--starts {args.starts} is for --engine surrogate (--engine physics "
                       "fits the sensor with the contact fixed, from one start): drop it")
    if args.starts is None and args.engine == "surrogate":  # (physics: null in the report)
        args.starts = DEFAULT_STARTS
    from perception.data import folder_not_found, is_twin_dataset

    folders = [Path(args.data)] + [Path(p) for p in args.also]
    for option, f in zip(["--data"] + ["--also"] * len(args.also), folders, strict=True):
        if not f.is_dir():
            raise CliError(folder_not_found(f))
        # (as `perception train --data` refuses one): fitted to its own series, the twin
        # would reproduce itself and the report would read as a fit to the rig.
        if is_twin_dataset(f):
            raise CliError(f"{option} {f} is a twin dataset (its offsets.csv was written by "
                           "`ffc-twin dataset generate`): calibrate fit fits the twin to "
                           "recordings; give a folder of labelled real recordings")
    out = Path(args.out)
    from twin.cli_common import output_lock

    # Locked for the whole run, and checked under the lock: two runs into one --out both exited
    # 0, the second replacing the first's finished fit without --force; a second one is now
    # refused at once, naming the first's pid.
    with output_lock(out, LOCK_NAME, "`calibrate fit`"):
        earlier = _earlier_outputs(out)
        if earlier and not args.force:
            raise CliError(f"{out} holds an earlier fit's results ({', '.join(earlier)}): give "
                           "another --out, or --force to replace them with this run's outcome")
        return _fit_into(args, scenario, folders, out)


def _fit_into(args, scenario, folders, out: Path) -> int:
    """`run`'s fit and its outputs in `out` (locked by `run`)."""
    from twin.scenario import DumpScenario, ScenarioError, ValidateScenario

    real = load_real(folders, scenario.regions.n)
    n = scenario.regions.n
    missing = sorted(set(range(-n, n + 1)) - {int(v) for v in real.labels})
    if missing:
        # Fitted regardless, the sensor and contact would be set by the regions present only
        # (an M-only folder has no blocked stroke to place the housing's contact by) and the
        # written scenario would look as good as any.
        raise CliError(f"{', '.join(str(f) for f in folders)}: no recording of region(s) "
                       f"{', '.join(f'{m:+d}' for m in missing)}; the fit needs every region "
                       f"-{n}..{n} (add a folder with --also)")
    # The report (its table, what was written) is printed unless --json; the fit's progress
    # lines (start cost, each start's stop, the physics strokes) unless --json or --quiet.
    say = (lambda *a, **k: None) if args.json else print
    log = (lambda *a, **k: None) if args.json or args.quiet else print
    if args.engine == "physics":
        fitted, info = fit_physics(scenario, real, per_region=args.offsets_per_region,
                                   max_nfev=args.max_nfev, tol=args.tol, log=log)
    else:
        fitted, info = fit(scenario, real, per_region=args.offsets_per_region,
                           max_nfev=args.max_nfev, starts=args.starts, tol=args.tol, log=log,
                           fix_sensor=args.fix_sensor)
    defs = info.pop("_defs", None)
    if fitted is not None:
        try:  # before anything in --out is replaced: an invalid fit is a failed fit, recorded
            ValidateScenario(fitted)
        except ScenarioError as e:
            fitted = None
            info.update(status="invalid", message=f"the fitted scenario is not valid: {e}",
                        converged=False)
    # where the fit started (with --fix-sensor, also where its sensor comes from)
    start = {"scenario": str(Path(args.scenario).resolve()) if getattr(args, "scenario", None)
             else "the packaged default.yaml",
             "scenario_name": getattr(args, "scenario_name", None) or "Default"}
    run = {"data": [str(f) for f in folders], "engine": args.engine, "start": start,
           "options": {"offsets_per_region": args.offsets_per_region,
                       "max_nfev": args.max_nfev, "tol": args.tol, "starts": args.starts,
                       "seed": args.seed, "fix_sensor": args.fix_sensor,
                       "blas_threads": BLAS_THREADS}}
    if fitted is None:
        rows = "; ".join(f"{lab}: " + ", ".join(f"{a} {v:.3f}" for a, v in r.items())
                         for lab, r in info["residual_rms"].items())
        if info["status"] == "invalid":
            what = "ended at an invalid scenario"
        elif info.get("stalled"):
            what = f"did not converge ({info['verdict']})"
        else:
            what = "did not converge"
        # the counts (the verdict is said above; each start's stop is in fit_failed.json)
        counts = "; ".join(line for line in fit_summary(info)[1:]
                           if line and line[0] not in "|*")
        print(f"ffc-twin calibrate: the fit {what} (status {info['status']}: "
              f"{info['message']}; cost {info['start_cost']:.4g} → {info['final_cost']:.4g}; "
              f"{counts}); final RMS residuals per region and axis (in units of the axis' "
              f"RMS): {rows}. No scenario written"
              # A stall is a stop on --tol (the cost or the step changed by less than it)
              # short of a minimum: a smaller --tol lets the optimiser go on (measured: --tol
              # 0.1 stalled, 1e-3 converged).
              + ("; the end point's values are in fit_failed.json (rerun with --scenario set "
                 f"to a scenario holding them, other --starts or a smaller --tol than "
                 f"{args.tol:g}: the stop on it came before a minimum)"
                 if info.get("stalled") else "") + ".", file=sys.stderr)
        _write_outputs(out, {"fit_failed.json": strict_json(
            run | {k: v for k, v in info.items() if k != "values"} | {"values": info["values"]},
            indent=1) + "\n"}, "fit_failed.json", "The failed fit's record (its end point's "
            "values included)", force=args.force)
        if args.json:
            emit_json({"converged": False, **{k: info.get(k) for k in
                                              ("status", "message", "start_cost", "final_cost",
                                               "stalled", "verdict")}})
        return 1
    labels = info["labels"]
    T = info["T"]
    # At least 200 twin series per region so the twin side's sampling noise stays small.
    counts = {lab: max(200, int((real.labels == lab).sum())) for lab in labels}
    if defs is not None:
        twin_series, twin_labels = physics_report_set(fitted, defs, labels, counts, args.seed)
    else:
        twin_series, twin_labels = twin_report_set(fitted, labels, counts, args.seed)
    metrics = compare(real, twin_series, twin_labels, labels, T)
    targets = targets_met(metrics)
    report = run | {"series": int(len(real.labels)),
              "duplicates_dropped": real.duplicates, "nan_repaired": real.repaired_nan,
              "fit": {k: v for k, v in info.items()}, "metrics": metrics, "targets": targets}
    files = {"report.json": strict_json(report, indent=1) + "\n",
             "report.md": _markdown(metrics, info, targets, ", ".join(f.name for f in folders))}
    if not args.no_plots:
        files["traces.png"] = lambda path: plot_traces(path, real, twin_series, twin_labels,
                                                       labels, T)
        files["trajectories.png"] = lambda path: plot_trajectories(
            path, real, twin_series, twin_labels, labels, T)
    # last: a scenario.yaml in --out always has its report beside it
    files["scenario.yaml"] = ("# Fitted by `ffc-twin calibrate` on "
                              + ", ".join(str(f) for f in folders) + "\n"
                              + DumpScenario(fitted, "Default"))
    _write_outputs(out, files, "scenario.yaml", "The fitted scenario", force=args.force)
    say(_markdown(metrics, info, targets, ", ".join(f.name for f in folders)))
    say(f"wrote {out / 'scenario.yaml'}, report.md, report.json"
        + ("" if args.no_plots else ", traces.png, trajectories.png"))
    if not (targets["ncc_xy_ok"] and targets["amp_xy_ok"]):
        # under --json the table is not printed: say where it is
        where = "(report.md; `targets` in the JSON line)" if args.json else "above"
        print("ffc-twin calibrate: warning: the fit converged but misses the shape/amplitude "
              f"targets {where}; treat the written scenario as a starting point",
              file=sys.stderr)
    # The shipped perception models and their p(z|s) were trained on strokes of the previous
    # sensor/contact model: a changed one needs its own twin model before the memory's p(z|s)
    # can be trusted (otherwise stops can be false). A changed stroke (insert depth) also moves
    # where the physics station inserts, which regions.edges_mm must follow.
    # (shell-quoted: an --out with a space, `cal 2`, printed a command that named two words)
    fitted_file = str(out / "scenario.yaml")
    edges = shlex.join(["ffc-twin", "calibrate", "edges", "--scenario", fitted_file,
                        "--write", fitted_file])
    print("ffc-twin calibrate: note: regions.edges_mm and perception.model_dir are unchanged; "
          f"measure the edges of this scenario (`{edges}`), retrain the twin model "
          "on its strokes (`ffc-twin dataset generate --engine physics --scenario ...`, then "
          "`ffc-twin perception train --synthetic ...` and `perception export --from-cv`) and "
          "set perception.model_dir before studies", file=sys.stderr)
    if args.json:
        emit_json({"converged": True, "out": str(out), "targets": targets,
                   "metrics": metrics, "start_cost": info["start_cost"],
                   "final_cost": info["final_cost"]})
    return 0
