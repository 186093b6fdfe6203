"""The trial plan of a study: initial offsets and per-trial seeds, from one study seed.

Trials are grouped in fixed-size *units* (chunks). Unit c gets the c-th child of
`numpy.random.SeedSequence(seed).spawn(n_units)`, which it splits in two: the first draws the
unit's initial offsets (uniform over the study range, mm) and one 31-bit integer seed per trial;
the second seeds the generator a vectorised tier uses inside the unit. With unit size 1 (the
physics tier) every trial has its own spawned child, i.e. `SeedSequence(seed).spawn(trials)`.
The vectorised tiers use larger units (spawning 10⁶ children alone costs ~20 s), so a unit's
results depend only on (seed, unit size, unit index, the unit's trial count) — never on the
number of workers or on the order in which units finish. The unit's trial count is
min(unit size, trials − index · unit size): every unit but the last is full, but the last is
shorter, and its per-trial seeds are drawn after its offsets, so they (and its vectorised
draws) change with `--trials` (its offsets are a prefix and do not). E.g. with the default unit
of 2000, `--trials 50` and `--trials 60` give trial 0 the same offset but another seed; studies
of the same seed and unit size agree trial for trial only in the units both have in full.

Both variants (with / without memory) of a trial share its offset and seed (common random
numbers), so their difference is not diluted by different draws.
"""

import dataclasses as dc
import math

import numpy as np


@dc.dataclass(frozen=True)
class Unit:
    index: int
    start: int  # first trial index (global)
    offsets_mm: np.ndarray  # (n,) initial lateral offsets, mm
    seeds: np.ndarray  # (n,) per-trial integer seeds (int64, < 2**31)
    study_seed: int

    @property
    def trials(self) -> np.ndarray:
        return np.arange(self.start, self.start + len(self.offsets_mm))

    def episode_rng(self) -> np.random.Generator:
        """The unit's generator for a vectorised tier (the same for both variants)."""
        child = np.random.SeedSequence(self.study_seed, spawn_key=(self.index,))
        return np.random.default_rng(child.spawn(2)[1])


def n_units(trials: int, unit_size: int) -> int:
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if unit_size < 1:
        raise ValueError(f"unit size must be >= 1, got {unit_size}")
    return math.ceil(trials / unit_size)


def plan_units(seed: int, trials: int, unit_size: int, offset_range_mm, only=None):
    """The units of a study (all, or those whose index is in `only`), in index order."""
    lo, hi = float(offset_range_mm[0]), float(offset_range_mm[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"offset range must be finite with lo <= hi, got {offset_range_mm}")
    count = n_units(trials, unit_size)
    wanted = range(count) if only is None else sorted(set(only))
    units = []
    for c in wanted:
        if not 0 <= c < count:
            raise ValueError(f"unit index {c} outside 0..{count - 1}")
        # Identical to SeedSequence(seed).spawn(count)[c] without building all children.
        child = np.random.SeedSequence(int(seed), spawn_key=(c,))
        rng = np.random.default_rng(child.spawn(2)[0])
        n = min(unit_size, trials - c * unit_size)
        offsets = lo + (hi - lo) * rng.random(n)
        seeds = rng.integers(0, 2**31 - 1, size=n, dtype=np.int64)
        units.append(Unit(index=c, start=c * unit_size, offsets_mm=offsets, seeds=seeds,
                          study_seed=int(seed)))
    return units
