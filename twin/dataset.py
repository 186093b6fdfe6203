"""Synthetic tactile series from the twin, in the published format.

Two engines turn a lateral offset into one stroke's pad deformation; the sensor model
(`twin.sensor.stroke_counts`, the same pure functions as the `MagneticTactileSensor` LeafSystem)
turns that into counts:

- `surrogate` (default): the quasi-static contact model below, cheap enough for calibration
  (thousands of strokes per second) and for large datasets;
- `physics`: one Drake insertion per series through `twin.station.run_cycle` (the
  MultibodyPlant station, ~2 s of wall time a stroke).

Both keep the first `sensor.max_samples` samples of a longer stroke, as the sensor's recorder
does.

Contact surrogate (quasi-static, pad frame of `twin/sensor.py`: x axial +up, y lateral = world
+x, z normal = compression)
-------------------------------------------------------------------------------------------
The tool descends at v = `insert_speed` from `approach_height` above the housing top to
`insert_depth` below it (the recorded rig's stroke, fields of `sensor.surrogate`, which
calibration also copies into `motion`); sample i (f_s = `sensor.sample_rate`) has travelled
D_i = v·i/f_s. With the offset e (m), edges P_L, P_R of the insertable region, side σ = +1 right of
P_R, −1 left of P_L, 0 inside, and the distance beyond the edge d ≥ 0, the tip first touches at
travel h_c = h_a − z_s + j (j ~ N(0, height_jitter²) per stroke) where the touched surface height is

    blocked:  z_s = −c_d·max(0, 1 − d/c_w) + h_r·logistic((d − d_r)/w_r) + σ·(w/2)·tilt
    inserted: z_s = −insert_contact_depth

(c_w, c_d: the socket's entry chamfer width and depth; h_r, d_r, w_r: `step_*`, the raised lip of
the housing). With the travel past contact s = max(0, D − h_c) the axial tip force is

    blocked:  F = k_eff·(1 + (step_stiffness_ratio − 1)·λ_s)·s,   λ_s = logistic((d − d_r)/w_r),
              k_eff = 1 / (1/k_x + 1/k_ffc),  k_ffc = axial_ratio·κ/L²
    inserted: F = ρ·k_eff·s_p·g(s/s_p),  g(u) = u (u ≤ 1), h + (1 − h)·e^(−(u − 1)) (u > 1)

(k_x: pad axial stiffness, κ: `ffc.bending_stiffness`, L: `ffc.free_length`, ρ, s_p, h: the
`insert_*` fields). The lateral tip force is, blocked, F_y = σ·(lateral_fraction + lateral_fraction_slope·d/δ
+ step_lateral_fraction·logistic(…))·F
and, inserted, F_y = (insert_lateral_bias + insert_lateral_slope·ξ)·F with ξ ∈ [−1, 1] the
position across the insertable region; both bounded by the friction cone |F_y| ≤ μ·F
(μ = `ffc.friction`). Both act at the tip, at r = (−L, r_y, n) from the bushing
origin (r_y = σ·(w/2 − d/2) the contact patch's centroid across the width, n = normal_lever),
so the bushing carries the force (F, F_y, 0) and the moment r × F, and deforms by

    u = (F/k_x, F_y/k_y, 0),   θ = (−n·F_y, n·F, −L·F_y − r_y·F) / k_θ        (per axis)

with k_x, k_y and k_θ from `pad.force_stiffness` / `pad.torque_stiffness`. Domain
randomisation (`sensor.randomization`) scales friction, pad and FFC stiffness, sensor gain and
noise, insertion speed and depth, and adds a small yaw/pitch misalignment (yaw adds to the tilt,
pitch rotates part of the axial force into the pad normal).

Seeding: series j of a run with seed S uses `SeedSequence(S).spawn` child j for its offset,
randomisation and noise, so the result is identical for any number of workers.
"""

import dataclasses as dc
import math
import re
from pathlib import Path

import numpy as np

from twin.regions import region_interval
from twin.sensor import stroke_counts

ENGINES = ("surrogate", "physics")


@dc.dataclass
class StrokeParams:
    """The physical values one surrogate stroke uses (SI), after domain randomisation."""

    k_pad: np.ndarray  # (3,) N/m, pad x y z
    k_rot: np.ndarray  # (3,) N·m/rad
    k_ffc: float  # N/m, axial compliance of the free FFC (series with the pad)
    friction: float
    speed: float  # m/s
    approach: float  # m above the housing top at the stroke start
    depth: float  # m below the housing top at the stroke end
    tilt: float  # rad, in-plane roll misalignment (+ lowers the right corner)
    pitch: float  # rad, misalignment about the width axis
    height_offset: float  # m, this stroke's contact-height scatter


def nominal_params(scenario) -> StrokeParams:
    sc = scenario.sensor.surrogate
    L = scenario.ffc.free_length
    return StrokeParams(
        k_pad=np.asarray(scenario.pad.force_stiffness, float),
        k_rot=np.asarray(scenario.pad.torque_stiffness, float),
        k_ffc=sc.axial_ratio * scenario.ffc.bending_stiffness / L**2,
        friction=scenario.ffc.friction,
        speed=sc.insert_speed,
        approach=sc.approach_height,
        depth=sc.insert_depth,
        tilt=sc.tilt,
        pitch=0.0,
        height_offset=0.0,
    )


def stroke_samples(p: StrokeParams, sample_rate: float) -> int:
    """Samples in one stroke: from the approach height to the insertion depth, both ends
    (before the recorder's `sensor.max_samples` cut)."""
    return int(round(sample_rate * (p.approach + p.depth) / p.speed)) + 1


def _logistic(x: float) -> float:
    """1 / (1 + e^−x), for any x: far below the step (x < −709.78, a narrow `step_width`) e^−x
    overflows a float (math.exp raises) and the value is e^x, to double precision. Elsewhere the
    plain form, so the results are the ones it always gave."""
    try:
        return 1.0 / (1.0 + math.exp(-x))
    except OverflowError:
        return math.exp(x)


def surrogate_deformation(offset_mm: float, scenario, p: StrokeParams, n_samples=None):
    """(T, 6) pad deformation of one stroke at lateral offset `offset_mm` (module docstring):
    T = `stroke_samples`, at most `sensor.max_samples` (the recorder keeps the first ones),
    or `n_samples`."""
    sc = scenario.sensor.surrogate
    fs = scenario.sensor.sample_rate
    T = min(stroke_samples(p, fs), scenario.sensor.max_samples) if n_samples is None \
        else int(n_samples)
    edges = scenario.regions.edges_mm
    e = float(offset_mm)
    if e > edges[1]:
        side, d = 1.0, (e - edges[1]) * 1e-3
    elif e < edges[0]:
        side, d = -1.0, (edges[0] - e) * 1e-3
    else:
        side, d = 0.0, 0.0
    w = scenario.ffc.width
    L = scenario.ffc.free_length
    k_eff = 1.0 / (1.0 / p.k_pad[0] + 1.0 / p.k_ffc)
    travel = p.speed * np.arange(T) / fs
    tilt = p.tilt
    on_step = 0.0
    if side != 0.0:
        cw, cd = scenario.socket.chamfer, scenario.socket.chamfer_depth
        on_step = _logistic((d - sc.step_distance) / sc.step_width)
        z_s = -cd * max(0.0, 1.0 - d / cw) + sc.step_height * on_step + side * 0.5 * w * tilt
    else:
        z_s = -sc.insert_contact_depth
    h_c = p.approach - z_s + p.height_offset
    s = np.maximum(0.0, travel - h_c)
    if side != 0.0:
        F = k_eff * (1.0 + (sc.step_stiffness_ratio - 1.0) * on_step) * s
        delta = scenario.regions.width_mm * 1e-3
        F_y = side * (sc.lateral_fraction + sc.lateral_fraction_slope * d / delta
                      + sc.step_lateral_fraction * on_step) * F
        r_y = side * (0.5 * w - 0.5 * d)
    else:
        sp = sc.insert_peak_travel
        u = s / sp
        hold = sc.insert_hold_fraction
        g = np.where(u <= 1.0, u, hold + (1.0 - hold) * np.exp(-(u - 1.0)))
        F = sc.insert_stiffness_ratio * k_eff * sp * g
        half = 0.5 * (edges[1] - edges[0])
        xi = (e - 0.5 * (edges[0] + edges[1])) / half if half > 0 else 0.0
        F_y = (sc.insert_lateral_bias + sc.insert_lateral_slope * xi) * F
        r_y = 0.0
    F_y = np.clip(F_y, -p.friction * F, p.friction * F)
    # A pitch misalignment tips part of the axial load into the pad normal.
    F_n = F * math.sin(p.pitch)
    F_x = F * math.cos(p.pitch)
    n = sc.normal_lever
    q = np.zeros((T, 6))
    q[:, 0] = F_x / p.k_pad[0]
    q[:, 1] = F_y / p.k_pad[1]
    q[:, 2] = F_n / p.k_pad[2]
    # Moment of the tip force applied at r = (−L, r_y, n): r × (F_x, F_y, F_n).
    q[:, 3] = (r_y * F_n - n * F_y) / p.k_rot[0]
    q[:, 4] = (n * F_x + L * F_n) / p.k_rot[1]
    q[:, 5] = (-L * F_y - r_y * F_x) / p.k_rot[2]
    return q


def _uniform(rng, lo_hi):
    lo, hi = lo_hi
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def randomized(scenario, rng):
    """(StrokeParams, SensorConfig) of one series, drawn from `sensor.randomization`."""
    p = nominal_params(scenario)
    cfg = scenario.sensor
    r = cfg.randomization
    sc = cfg.surrogate
    p.height_offset = float(rng.normal(0.0, sc.height_jitter)) if sc.height_jitter > 0 else 0.0
    if not r.enabled:
        return p, cfg
    p.friction *= _uniform(rng, r.friction_scale_range)
    p.k_pad = p.k_pad * _uniform(rng, r.pad_stiffness_scale_range)
    p.k_rot = p.k_rot * _uniform(rng, r.pad_stiffness_scale_range)
    p.k_ffc *= _uniform(rng, r.ffc_stiffness_scale_range)
    p.speed *= _uniform(rng, r.speed_scale_range)
    p.depth *= _uniform(rng, r.depth_scale_range)
    p.tilt += math.radians(_uniform(rng, r.yaw_deg_range))
    p.pitch = math.radians(_uniform(rng, r.pitch_deg_range))
    common = _uniform(rng, r.gain_scale_range)
    gain = [g * common * _uniform(rng, r.channel_gain_scale_range) for g in cfg.gain]
    noise = _uniform(rng, r.noise_scale_range)
    cfg = dc.replace(cfg, gain=gain, noise_std=[s * noise for s in cfg.noise_std])
    return p, cfg


def expected_lengths(scenario, engine: str) -> tuple[int, int]:
    """(fewest, most) samples a series of `engine` can have, before the `sensor.max_samples`
    cut, over the randomisation's speed and depth ranges: the surrogate's stroke is
    `sensor.surrogate`'s, the physics engine's `motion`'s (twin.scenario_fit.stroke_samples),
    both at `sensor.sample_rate`."""
    r = scenario.sensor.randomization
    speeds = r.speed_scale_range if r.enabled else [1.0, 1.0]
    depths = r.depth_scale_range if r.enabled else [1.0, 1.0]
    if engine == "physics":
        from twin.scenario_fit import stroke_samples as physics_samples

        m = scenario.motion
        ends = [physics_samples(dc.replace(scenario, motion=dc.replace(
            m, insert_speed=m.insert_speed * v, insert_depth=m.insert_depth * d)))
            for v, d in ((max(speeds), min(depths)), (min(speeds), max(depths)))]
        return ends[0][0], ends[1][1]
    p = nominal_params(scenario)
    fs = scenario.sensor.sample_rate
    few = stroke_samples(dc.replace(p, speed=p.speed * max(speeds), depth=p.depth * min(depths)),
                         fs)
    many = stroke_samples(dc.replace(p, speed=p.speed * min(speeds),
                                     depth=p.depth * max(depths)), fs)
    return few, many


def draw_offset(label: int, scenario, rng) -> float:
    """A continuous offset (mm) uniform within region `label`'s interval."""
    lo, hi = region_interval(label, scenario.regions.edges_mm, scenario.regions.width_mm)
    return float(rng.uniform(lo, hi))


def physics_scenario(scenario, p: StrokeParams, sensor_cfg):
    """The scenario of one randomised physics stroke: friction, pad and FFC stiffness, stroke
    speed and depth and the sensor from the draw. (The station takes no grip misalignment, so
    the yaw/pitch draws only act in the surrogate: `ffc-twin dataset generate` warns of ranges
    other than the packaged ones, `twin.cmd_dataset`.)"""
    nominal = nominal_params(scenario)
    pad_scale = float(p.k_pad[0] / nominal.k_pad[0])
    rot_scale = float(p.k_rot[0] / nominal.k_rot[0])
    ffc = dc.replace(scenario.ffc, friction=p.friction,
                     bending_stiffness=scenario.ffc.bending_stiffness * p.k_ffc / nominal.k_ffc)
    pad = dc.replace(scenario.pad,
                     force_stiffness=[k * pad_scale for k in scenario.pad.force_stiffness],
                     torque_stiffness=[k * rot_scale for k in scenario.pad.torque_stiffness])
    motion = dc.replace(scenario.motion,
                        insert_speed=scenario.motion.insert_speed * p.speed / nominal.speed,
                        insert_depth=scenario.motion.insert_depth * p.depth / nominal.depth)
    return dc.replace(scenario, ffc=ffc, pad=pad, motion=motion, sensor=sensor_cfg)


class Series(tuple):
    """One generated series: (index, label, offset_mm, counts (T, 3)), a tuple its callers
    unpack as four, with `inserted`: whether its physics stroke inserted (the station's
    `run_cycle` "inserted"), None for the surrogate, which has no physics outcome (its label,
    from regions.edges_mm, decides its stroke). Pickles with `inserted` (the workers' results)."""

    def __new__(cls, items, inserted: bool | None = None):
        self = super().__new__(cls, items)
        self.inserted = inserted
        return self


def _physics_series(scenario, offset_mm, seed) -> tuple[np.ndarray, bool]:
    """(counts (T, 3), inserted) of one station stroke at `offset_mm`."""
    from twin import station

    result = station.run_cycle(scenario, offset_mm, seed=seed)
    series = result["series"]
    if series is None or len(series.counts) == 0:
        raise RuntimeError(f"the physics stroke at offset {offset_mm:+.3f} mm recorded no "
                           f"tactile series")
    return np.asarray(series.counts, float), bool(result["inserted"])


_SCENARIOS = {}


def _scenario_from_text(text):
    # Drake's config structs do not pickle: tasks carry the scenario as YAML, parsed once per
    # worker process.
    if text not in _SCENARIOS:
        from twin.scenario import LoadScenario

        _SCENARIOS.clear()
        _SCENARIOS[text] = LoadScenario(data=text, scenario_name="Twin")
    return _SCENARIOS[text]


def generate_one(task) -> Series:
    """One series: (index, label, offset_mm, counts (T, 3)), a `Series` (`inserted`: the
    physics stroke's outcome, None for the surrogate). `task` is picklable."""
    index, label, scenario_text, child_seed, engine = task
    scenario = _scenario_from_text(scenario_text)
    off_seed, rand_seed, noise_seed = child_seed.spawn(3)
    offset = draw_offset(label, scenario, np.random.default_rng(off_seed))
    rng = np.random.default_rng(rand_seed)
    sensor_seed = int(noise_seed.generate_state(1)[0])
    inserted = None
    if engine == "physics":
        p, cfg = randomized(scenario, rng)
        counts, inserted = _physics_series(physics_scenario(scenario, p, cfg), offset,
                                           sensor_seed)
    else:
        p, cfg = randomized(scenario, rng)
        q = surrogate_deformation(offset, scenario, p)
        counts = stroke_counts(q, cfg, seed=sensor_seed)
    return Series((index, label, offset, counts), inserted)


def label_contradictions(results, edges_mm, tol_mm: float
                         ) -> tuple[list[tuple[int, int, float, bool]], int]:
    """(index, label, offset_mm, inserted) of each series of `results` whose label the physics
    contradicts (label 0, M, but not inserted, or inserted outside M: regions.edges_mm that do
    not fit the geometry), and how many series have a known outcome (`Series.inserted`; the
    surrogate's have none) farther than `tol_mm` from both edges. Series within the edges'
    measuring tolerance may go either way and are left out, as a study's truth check leaves
    them (`studies.store.StudyStore.truth_disagreements`, the same rule)."""
    lo, hi = (float(e) for e in edges_mm)
    bad, known = [], 0
    for r in results:
        inserted = getattr(r, "inserted", None)
        index, label, offset, _ = r
        if inserted is None or abs(offset - lo) <= tol_mm or abs(offset - hi) <= tol_mm:
            continue
        known += 1
        if (label == 0) != bool(inserted):
            bad.append((int(index), int(label), float(offset), bool(inserted)))
    return bad, known


def no_contact_series(results, min_peak_counts: float) -> list[tuple[int, int, float]]:
    """(index, label, peak |counts|) of each series of `results` (`generate`'s) that saw no
    contact by the rule `simulate`'s perception and the rig's driver apply
    (`perception.system.no_contact`: zeroed counts that never reach `min_peak_counts`; 0 = no
    check): rest noise, or nothing at all, however it is labelled."""
    from perception.system import no_contact, stroke_peak

    return [(int(i), int(label), stroke_peak(counts)) for i, label, _, counts in results
            if no_contact(i, counts, min_peak_counts)]


def plan(scenario, per_region: int, seed: int, engine: str = "surrogate"):
    """The picklable tasks of a dataset: per_region series for each label −n..n, in order."""
    if per_region < 1:
        raise ValueError(f"--per-region must be >= 1, got {per_region}")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    n = scenario.regions.n
    labels = [lab for lab in range(-n, n + 1) for _ in range(per_region)]
    from twin.scenario import DumpScenario

    text = DumpScenario(scenario, "Twin")
    children = np.random.SeedSequence(seed).spawn(len(labels))
    return [(i, lab, text, children[i], engine) for i, lab in enumerate(labels)]


def generate(scenario, per_region: int, seed: int, *, workers: int = 1,
             engine: str = "surrogate", progress=None):
    """All series of a dataset: list of (index, label, offset_mm, counts), index order.

    `progress(iterable, total)` wraps the result stream (a tqdm bar in the CLI). The values do not
    depend on `workers`: each series has its own spawned seed.
    """
    tasks = plan(scenario, per_region, seed, engine)
    wrap = progress or (lambda it, total: it)
    results = [None] * len(tasks)
    from twin.parallel import imap_unordered, runs_in_process

    # One process runs no more physics strokes than a recycled worker: each one's diagram stays
    # in memory for good (pydrake's leak; twin.parallel). The surrogate builds no diagram.
    if workers <= 1 and (engine != "physics" or runs_in_process(workers, len(tasks))):
        for res in wrap(map(generate_one, tasks), len(tasks)):
            results[res[0]] = res
        return results
    from contextlib import closing

    stream = imap_unordered(generate_one, tasks, workers, what="dataset worker",
                            tasks_per_worker="default" if engine == "physics" else None)
    with closing(stream):
        for res in wrap(stream, len(tasks)):
            results[res[0]] = res
    return results


# The series' names: `twin-NNNNN.txt`, six digits and more beyond 99,999 (a run may write up to
# 7 × 100,000 series: twin.cmd_dataset.MAX_PER_REGION).
SERIES_NAME = re.compile(r"twin-\d{5,}\.txt")
# Held (flock) by the run writing a folder, inside it: hidden and no `*.txt`, so no loader reads
# it (an unlabelled folder is read as its `*.txt`), and removed when the run ends.
LOCK_NAME = ".dataset-generate.lock"
STAGING_PREFIX = ".writing-"


class DatasetFolderError(Exception):
    """An output folder `write_dataset` may not (or could not) write; the message names it and
    says what to do."""


def _read_listing(path: Path) -> str | None:
    """The text of a dataset folder's index.txt or offsets.csv (`path`), None where there is
    none, or a folder (`check_destinations` names it). DatasetFolderError naming it where it is
    no regular file (a FIFO hung `dataset generate --force`) or over the cap
    (`perception.data.MAX_INDEX_BYTES`, `perception.data.MAX_OFFSETS_BYTES`: a sparse 2 GB
    offsets.csv took 4.3 GB), or cannot be read."""
    from perception.data import MAX_INDEX_BYTES, MAX_OFFSETS_BYTES, DataError, read_regular_file

    try:
        if not path.exists() or path.is_dir():
            return None
    except OSError as e:
        raise DatasetFolderError(f"{path}: cannot read it ({e.strerror or e})") from None
    cap = MAX_OFFSETS_BYTES if path.name == "offsets.csv" else MAX_INDEX_BYTES
    try:
        raw = read_regular_file(path, cap)
    except DataError as e:
        raise DatasetFolderError(f"{e}; move it away, or choose another --out (nothing was "
                                 "written)") from None
    # errors="replace": a binary or corrupted file is simply not ours (no traceback);
    # utf-8-sig: a BOM an editor wrote is no text (before offsets.csv's stamp it hid it, and
    # --force refused to replace our own dataset; the loaders read past it too)
    return raw.decode("utf-8-sig", errors="replace")


def _listed_series(folder: Path) -> list[str]:
    """The series names (SERIES_NAME only) a dataset in `folder` lists: its index.txt's and its
    offsets.csv's (a swap cut short by kill -9 leaves series that only offsets.csv lists)."""
    names = []
    for file, sep in (("index.txt", None), ("offsets.csv", ",")):
        text = _read_listing(folder / file)
        if text is None:
            continue
        for line in text.splitlines():
            tokens = line.split(sep)
            name = tokens[0].strip() if tokens else ""
            if SERIES_NAME.fullmatch(name):
                names.append(name)
    return list(dict.fromkeys(names))


def written_by_us(folder) -> bool:
    """`folder` holds a dataset `dataset generate` wrote, so --force may replace it: its
    offsets.csv carries the stamp and its index.txt (if any) lists only `twin-NNNNN.txt` series.
    A stamped offsets.csv without index.txt is one whose swap was cut short (kill -9, a failed
    move): no dataset, but this command's files."""
    from perception.data import TWIN_DATASET_STAMP

    folder = Path(folder)
    offsets = _read_listing(folder / "offsets.csv")
    if offsets is None or not offsets.startswith(TWIN_DATASET_STAMP):
        return False
    index = _read_listing(folder / "index.txt")
    if index is None:
        return True
    for line in index.splitlines():
        name = line.split()[0] if line.split() else ""
        if name and not SERIES_NAME.fullmatch(name):
            return False
    return True


def _not_content(p: Path) -> bool:
    """An entry of an output folder that does not make it non-empty: the lock, and a staging
    folder of this process or of a dead run (twin.cli_common.staging_folder names them
    `.writing-PID-XXXX` and removes a dead run's)."""
    import os

    from twin.cli_common import dead_pid

    if p.name == LOCK_NAME:
        return True
    if not p.name.startswith(STAGING_PREFIX) or p.is_symlink() or not p.is_dir():
        return False
    pid = p.name[len(STAGING_PREFIX):].split("-", 1)[0]
    # (dead_pid: '²' is a "digit" int() refused, a pid beyond any overflowed os.kill)
    return pid == str(os.getpid()) or dead_pid(pid)


def check_output(folder, overwrite: bool) -> None:
    """Refuse (DatasetFolderError) an output folder `write_dataset` must not write: one that is
    not empty and holds no dataset `dataset generate` wrote (recordings, a model, a user's own
    `twin-00003.txt`: --force is no way out of those), or, without `overwrite`, one holding such
    a dataset. A new or empty folder passes."""
    folder = Path(folder)
    if not folder.is_dir():
        return
    try:
        entries = sorted(p.name for p in folder.iterdir() if not _not_content(p))
    except OSError as e:
        raise DatasetFolderError(f"{folder}: cannot list it ({e.strerror or e})") from None
    if not entries:
        return
    # Whose files first: a folder of recordings is never answered with "pass --force".
    if not written_by_us(folder):
        if (folder / "index.txt").exists():
            raise DatasetFolderError(
                f"{folder} holds a dataset this command did not write (no `# ffc-twin "
                "dataset` offsets.csv, or series not named twin-NNNNN.txt): --force would "
                "replace its index.txt and labels, so it is refused there; choose another "
                "--out (a new or empty folder, or one an earlier `dataset generate` wrote)")
        shown = ", ".join(entries[:3]) + (f", ... ({len(entries)} entries)"
                                          if len(entries) > 3 else "")
        raise DatasetFolderError(
            f"{folder} is not empty ({shown}) and holds no dataset `dataset generate` wrote "
            "(no `# ffc-twin dataset` offsets.csv): its files would be mixed with the series "
            "(or overwritten), so it is refused, with --force too; choose another --out (a "
            "new or empty folder, or one an earlier `dataset generate` wrote)")
    if not overwrite:
        if (folder / "index.txt").exists():
            raise DatasetFolderError(f"{folder / 'index.txt'} exists (an earlier `dataset "
                                     "generate`); pass --force to overwrite")
        raise DatasetFolderError(f"{folder / 'offsets.csv'} exists (an earlier `dataset "
                                 "generate` whose write was cut short: no index.txt, no "
                                 "dataset); pass --force to overwrite")


def output_lock(folder):
    """The output folder `folder` locked for the block against another `dataset generate`
    (`twin.cli_common.output_lock` on its LOCK_NAME file): DatasetFolderError at once where
    another process holds it."""
    from twin.cli_common import output_lock as folder_lock

    return folder_lock(folder, LOCK_NAME, "`dataset generate`", DatasetFolderError)


def write_dataset(folder, results, scenario, seed: int, engine: str, overwrite=False) -> Path:
    """Write `results` with `perception.data.write_folder`, plus `offsets.csv` (ground truth).

    The folder is locked (`output_lock`) and must pass `check_output` (again just before the
    swap). The files are written into a hidden folder inside `folder` first (the same
    filesystem, so each move is a rename: beside it, a mount point as --out made every rename
    fail across devices) and moved in at the end with SIGINT/SIGTERM held (`_swap`), so an
    interrupted write leaves the previous dataset (or nothing). A loader reads only the folder's
    own files, never the hidden one's."""
    from twin.cli_common import staging_folder

    folder = Path(folder)
    with output_lock(folder), staging_folder(folder, STAGING_PREFIX) as tmp:
        _stage_and_swap(folder, tmp, results, seed, engine, overwrite, scenario)
    return folder


def _stage_and_swap(folder: Path, tmp: Path, results, seed, engine, overwrite, scenario):
    """write_dataset's files written into the staging folder `tmp`, then moved into `folder`
    with interrupts held (`_swap`)."""
    from perception.data import write_folder
    from twin.cli_common import interrupts_held, staged_error

    names = [series_name(i) for i, *_ in results]
    try:
        write_folder(tmp, [r[3] for r in results], [r[1] for r in results], names,
                     n=scenario.regions.n)
        # Not part of the published format (whose loaders read only index.txt and the
        # series): the continuous offset behind each series, for analysis, and for the
        # physics engine whether its stroke inserted (1/0: a label the physics contradicts,
        # `label_contradictions`, is seen in the file). Its readers take columns by the
        # header's names (studies.bank) or the first one (`_listed_series`).
        outcome = engine == "physics"
        with open(tmp / "offsets.csv", "w") as f:
            f.write(stamp_line(seed, engine, scenario) + "\n"
                    f"file,label,offset_mm{',inserted' if outcome else ''}\n")
            for name, r in zip(names, results, strict=True):
                _, label, offset, _ = r
                inserted = getattr(r, "inserted", None)
                tail = "" if not outcome else f",{'' if inserted is None else int(inserted)}"
                f.write(f"{name},{label},{offset:.6f}{tail}\n")
    except OSError as e:
        # About the user's folder, not the hidden staging one: a write's ENOSPC names no file
        # (then `folder`), a staged file's open names the hidden path (then the file of
        # `folder` it stands for). Nothing in `folder` was touched yet.
        named = staged_error(e, tmp, folder, note=" (writing the new dataset; the folder is "
                                                  "left as it was)")
        if named is e:
            raise  # about another path than the new dataset's files
        raise named from e
    with interrupts_held():
        # Under the lock, but a process that takes none may have written meanwhile.
        check_output(folder, overwrite)
        _swap(folder, tmp, names)


def stamp_line(seed: int, engine: str, scenario) -> str:
    """offsets.csv's first line: `TWIN_DATASET_STAMP` (how a twin dataset is told apart) and
    what made the series, as `name value` fields after a colon, comma-separated: the seed, the
    engine, the region width the labels mean (`regions.width_mm`, read back by `perception train`
    into its model's label_width_mm: `perception.train.folder_label_width`), the sensor rate the
    series were sampled at (`sensor.sample_rate` Hz, recorded as the model's sample_rate_hz:
    `perception.train.stamped_sample_rate`) and `twin.provenance.versions()`. Read by
    `perception.train.offsets_stamp`, which takes older lines too (they end after the engine or
    the width); `perception train` records the whole line's fields in its training.json
    (`dataset_stamps`)."""
    from perception.data import TWIN_DATASET_STAMP
    from twin.provenance import versions

    fields = [f"seed {seed}", f"engine {engine}", f"regions.width_mm {scenario.regions.width_mm!r}",
              f"sensor.sample_rate {float(scenario.sensor.sample_rate)!r}",
              *(f"{name} {value}" for name, value in versions().items())]
    return f"{TWIN_DATASET_STAMP}: " + ", ".join(fields)


def series_name(index: int) -> str:
    """The file name of series `index` (SERIES_NAME)."""
    return f"twin-{index:05d}.txt"


def check_destinations(folder, names) -> list[str]:
    """Refuse (DatasetFolderError) a folder where the swap of a dataset of series `names`
    would fail halfway: a folder (not a file) in the place of a series, offsets.csv, index.txt
    or a previous series to remove. Returns those previous series (not among `names`)."""
    folder = Path(folder)
    new = set(names)
    old = [n for n in _listed_series(folder) if n not in new]
    for name in [*old, *names, "offsets.csv", "index.txt"]:
        p = folder / name
        if p.is_dir() and not p.is_symlink():
            raise DatasetFolderError(f"{p} is a folder: `dataset generate` writes a file of that "
                                     f"name there; move it away (nothing was written)")
    return old


def _swap(folder: Path, tmp: Path, names) -> None:
    """Move the staged dataset (`names`, offsets.csv, index.txt in `tmp`) into `folder` over
    the previous one (its series removed: a smaller dataset leaves no stale series for a loader
    that reads every `*.txt`; other files are left alone).

    Nothing is touched before every destination is known to take a file (a folder of a
    series' name failed the move halfway). Then, in this order: the old index.txt goes (the
    folder is no dataset from here), the old series go (offsets.csv, stamped, still lists
    those left), the new offsets.csv comes in (stamped: listing the series to come), the series,
    and index.txt last. At every step each series there is listed in offsets.csv and no
    index.txt labels another dataset's series: a move that fails (or a kill -9) leaves a folder
    that no loader takes for a dataset or for recordings (`perception.data.is_twin_dataset`),
    which `--force` then replaces whole."""
    import os

    old = check_destinations(folder, names)
    step, touched = "index.txt", False
    try:
        if (folder / "index.txt").exists() or (folder / "index.txt").is_symlink():
            (folder / "index.txt").unlink()
            touched = True
        for name in old:
            step = name
            (folder / name).unlink(missing_ok=True)
            touched = True
        for name in ["offsets.csv", *names, "index.txt"]:
            step = name
            os.replace(tmp / name, folder / name)
            touched = True
    except OSError as e:
        why = f"{folder}: moving the new dataset in failed at {step} ({e.strerror or e})"
        if not touched:
            raise DatasetFolderError(f"{why}; the folder is left as it was") from None
        raise DatasetFolderError(
            f"{why}; the folder holds no dataset now (no index.txt: no loader takes it for "
            "one, and its offsets.csv marks it as twin series, not recordings): fix that and "
            "run `dataset generate` again with --force") from None
