"""Algorithm 1 stepped for a whole batch of episodes at once (the surrogate tiers).

All live episodes advance together: one vectorised policy step, one batched perception call per
iteration. The world is the continuous lateral offset e (mm): an action u moves it by u·δ (plus
N(0, σ²) when `memory.actuation_sigma_mm` > 0), the true status is `status_of_offset(e)` (clipped
to ±n like the labels), and a stroke inserts exactly when the status is 0 (M).

`perceive(status, offset_mm, rng) -> z` is the only thing a tier supplies: the matrix tier draws
z ~ p(z|s); the bank tier draws a series of the true region near e and runs the TCN on it.

Output: column arrays (`Columns`), the array form of `reliability.records` that the study store
writes; `to_episodes` turns them into `EpisodeRecord`s for small batches and tests.
"""

import dataclasses as dc

import numpy as np

from reliability.records import EpisodeRecord, IterationRecord
from twin.regions import status_of_offset

TRIAL_COLUMNS = ("trial", "initial_offset_mm", "seed", "outcome", "insertions", "fault")
ITERATION_COLUMNS = ("trial", "iteration", "action", "true_status", "true_offset_mm",
                     "perception", "estimate", "reliability", "inserted", "zero_mass", "stop")


@dc.dataclass
class Columns:
    """One batch of episodes of one variant as columns (trial order, iterations in order)."""

    variant: str
    trials: dict  # TRIAL_COLUMNS -> (B,) arrays
    iterations: dict  # ITERATION_COLUMNS -> (R,) arrays, R = total strokes

    def trial_rows(self, unit: int):
        t = self.trials
        return list(zip(t["trial"].tolist(), [self.variant] * len(t["trial"]),
                        [int(unit)] * len(t["trial"]), t["initial_offset_mm"].tolist(),
                        t["seed"].tolist(), t["outcome"].tolist(), t["insertions"].tolist(),
                        t["fault"].tolist(), strict=True))

    def iteration_rows(self):
        it = self.iterations
        rel = [None if r != r else r for r in it["reliability"].tolist()]  # NaN -> NULL
        off = [None if r != r else r for r in it["true_offset_mm"].tolist()]
        return list(zip(it["trial"].tolist(), [self.variant] * len(it["trial"]),
                        it["iteration"].tolist(), it["action"].tolist(),
                        it["true_status"].tolist(), off, it["perception"].tolist(),
                        it["estimate"].tolist(), rel, it["inserted"].tolist(),
                        it["zero_mass"].astype(int).tolist(), it["stop"].astype(int).tolist(),
                        strict=True))


def columns_from_episodes(variant: str, trials, episodes) -> Columns:
    """Columns of EpisodeRecords (the physics tier's output)."""
    tr = {"trial": np.asarray(trials, dtype=np.int64),
          "initial_offset_mm": np.array([e.initial_offset_mm for e in episodes], float),
          "seed": np.array([e.seed for e in episodes], dtype=np.int64),
          "outcome": np.array([e.outcome for e in episodes], dtype=object),
          "insertions": np.array([e.insertions for e in episodes], dtype=np.int64),
          "fault": np.array([e.fault or "" for e in episodes], dtype=object)}
    rows = [(t, it) for t, e in zip(trials, episodes, strict=True) for it in e.iterations]
    its = {"trial": np.array([t for t, _ in rows], dtype=np.int64)}
    for c in ITERATION_COLUMNS[1:]:
        vals = [getattr(it, c) for _, it in rows]
        if c in ("true_offset_mm", "reliability"):
            its[c] = np.array(vals, dtype=float)
        elif c in ("zero_mass", "stop"):
            its[c] = np.array(vals, dtype=bool)
        else:
            its[c] = np.array(vals, dtype=np.int64)
    return Columns(variant=variant, trials=tr, iterations=its)


def to_episodes(cols: Columns):
    """EpisodeRecords of a Columns batch (for tests and small batches)."""
    it = cols.iterations
    order = np.lexsort((it["iteration"], it["trial"]))
    by_trial = {}
    for k in order:
        by_trial.setdefault(int(it["trial"][k]), []).append(IterationRecord(
            iteration=int(it["iteration"][k]), action=int(it["action"][k]),
            true_status=int(it["true_status"][k]),
            true_offset_mm=float(it["true_offset_mm"][k]), perception=int(it["perception"][k]),
            estimate=int(it["estimate"][k]), reliability=float(it["reliability"][k]),
            inserted=int(it["inserted"][k]), zero_mass=bool(it["zero_mass"][k]),
            stop=bool(it["stop"][k])))
    t = cols.trials
    return [EpisodeRecord(variant=cols.variant, initial_offset_mm=float(t["initial_offset_mm"][i]),
                          seed=int(t["seed"][i]), outcome=str(t["outcome"][i]),
                          insertions=int(t["insertions"][i]),
                          iterations=by_trial.get(int(t["trial"][i]), []),
                          fault=str(t["fault"][i]))
            for i in range(len(t["trial"]))]


def run_batched(policy, variant: str, trials, offsets_mm, seeds, perceive, rng, *, edges_mm,
                width_mm: float, n: int, max_iterations: int,
                actuation_sigma_mm: float = 0.0) -> Columns:
    """Run Algorithm 1 for B episodes at once; returns their Columns.

    `policy` follows the reliability Policy protocol, vectorised over a leading batch axis:
    `initial_belief()`, `step(beliefs (B,S), u (B,), z (B,)) -> (beliefs, s_hat, gamma,
    zero_mass)`, `next_action(s_hat, belief=)`, `should_stop(s_hat, gamma, belief=, iteration=)`
    (`reliability.memory`).
    """
    trials = np.asarray(trials, dtype=np.int64)
    e0 = np.asarray(offsets_mm, dtype=float)
    B = e0.size
    offset = e0.copy()
    belief = np.repeat(np.asarray(policy.initial_belief(), float)[None, :], B, axis=0)
    u = np.zeros(B, dtype=np.int64)
    alive = np.ones(B, dtype=bool)
    stopped = np.zeros(B, dtype=bool)
    insertions = np.zeros(B, dtype=np.int64)
    last_status = np.zeros(B, dtype=np.int64)
    cols = {c: [] for c in ITERATION_COLUMNS}
    for k in range(int(max_iterations)):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        uk = u[idx]
        # Every stroke lands ε ~ N(0, σ²) mm off its target, the first (a zero move) too: the
        # physics arm's (twin.primitive), the memory's kernel and the exact analysis apply
        # T(.|s, u = 0) at iteration 0 as well. (Once skipped here: the bank tier's first
        # stroke then hit the commanded offset, another world than the one it was checked on.)
        if k > 0 or actuation_sigma_mm > 0:
            move = uk * width_mm
            if actuation_sigma_mm > 0:
                move = move + rng.normal(0.0, actuation_sigma_mm, size=idx.size)
            offset[idx] = offset[idx] + move
        e = offset[idx]
        s = np.atleast_1d(status_of_offset(e, edges_mm, width_mm, n, clip=True)).astype(np.int64)
        z = np.asarray(perceive(s, e, rng), dtype=np.int64)
        new_belief, s_hat, gamma, zero = policy.step(belief[idx], uk, z)
        belief[idx] = new_belief
        s_hat = np.asarray(s_hat, dtype=np.int64).reshape(idx.size)
        gamma = np.asarray(gamma, dtype=float).reshape(idx.size)
        stop = np.asarray(policy.should_stop(s_hat, gamma, belief=new_belief, iteration=k),
                          dtype=bool).reshape(idx.size)
        zero = np.asarray(zero, dtype=bool).reshape(idx.size)
        insertions[idx] += 1
        last_status[idx] = s
        for name, val in (("trial", trials[idx]), ("iteration", np.full(idx.size, k)),
                          ("action", uk), ("true_status", s), ("true_offset_mm", e),
                          ("perception", z), ("estimate", s_hat), ("reliability", gamma),
                          ("inserted", (s == 0).astype(np.int64)), ("zero_mass", zero),
                          ("stop", stop)):
            cols[name].append(np.asarray(val))
        stopped[idx[stop]] = True
        alive[idx[stop]] = False
        u[idx] = np.asarray(policy.next_action(s_hat, belief=new_belief),
                            dtype=np.int64).reshape(idx.size)
    outcome = np.where(~stopped, "no_stop",
                       np.where(last_status == 0, "correct_stop", "false_stop")).astype(object)
    iterations = {c: (np.concatenate(v) if v else np.zeros(0)) for c, v in cols.items()}
    for c in ("zero_mass", "stop"):
        iterations[c] = iterations[c].astype(bool)
    for c in ("trial", "iteration", "action", "true_status", "perception", "estimate",
              "inserted"):
        iterations[c] = iterations[c].astype(np.int64)
    trial_cols = {"trial": trials, "initial_offset_mm": e0,
                  "seed": np.asarray(seeds, dtype=np.int64), "outcome": outcome,
                  "insertions": insertions, "fault": np.full(B, "", dtype=object)}
    return Columns(variant=variant, trials=trial_cols, iterations=iterations)
