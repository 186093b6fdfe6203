"""Algorithm 1 in the matrix tier: perceptions drawn from p(z|s) instead of a simulated stroke.

The true status follows the executed actions: s ← clip(s + u, -n, n) (an offset past n·δ is
still labelled ±n, twin.regions), or, with a `truth_kernel` (transition_kernel(..., clip=True)),
s' is drawn from T(·|s, u). Perceptions are drawn from the `truth_matrix` (default: the policy's
own matrix, i.e. a self-consistent model). Iteration i: action u_i (u_0 = 0), stroke, perception
z_i, policy step, stop check; after `max_iterations` strokes without a stop the outcome is
"no_stop".
"""

import math

import numpy as np

from reliability import filter as bf
from reliability.records import EpisodeRecord, IterationRecord, classify_outcome

OUTCOME_CODES = {0: "correct_stop", 1: "false_stop", 2: "no_stop"}


def _truth(policy, truth_matrix, truth_kernel):
    M = policy.matrix if truth_matrix is None else bf.validate_matrix(truth_matrix)
    if M.shape != policy.matrix.shape:
        raise bf.FilterError(f"truth matrix shape {M.shape} differs from the policy's "
                             f"{policy.matrix.shape}")
    n = policy.n
    if truth_kernel is not None:
        T = np.asarray(truth_kernel, dtype=float)
        if T.shape != (4 * n + 1, 2 * n + 1, 2 * n + 1):
            raise bf.FilterError(f"truth kernel shape {T.shape} does not fit n = {n}")
        # A row that loses mass (an unclipped kernel) has no next status to draw: normalising
        # it would divide by zero and send the truth to -n.
        sums = T.sum(axis=2)
        if not np.isfinite(T).all() or (T < 0).any() or (sums <= 0).any():
            raise bf.FilterError("truth kernel rows must be finite, non-negative and hold mass "
                                 "(build it with transition_kernel(..., clip=True))")
        truth_kernel = T
    return M, truth_kernel


def _check_s0(s0, n):
    a = np.asarray(s0)
    if a.dtype.kind not in "iu" or np.any(np.abs(a) > n):
        bad = a.ravel()[0] if a.dtype.kind not in "iu" else a[np.abs(a) > n].ravel()[0]
        bad = bad.item() if isinstance(bad, np.generic) else bad
        raise bf.FilterError(f"initial status {bad!r} must be an integer in -{n}..{n}")
    return a.astype(np.int64)


def run_matrix_episode(policy, s0: int, rng, truth_matrix=None, truth_kernel=None,
                       seed: int = 0, initial_offset_mm: float = math.nan) -> EpisodeRecord:
    """One episode of Algorithm 1 with perceptions drawn from p(z|s); an EpisodeRecord."""
    M, T = _truth(policy, truth_matrix, truth_kernel)
    n = policy.n
    s = int(_check_s0(s0, n))
    belief = policy.initial_belief()
    u = 0
    iterations = []
    stopped = False
    for i in range(policy.max_iterations):
        if T is None:
            s = min(max(s + u, -n), n)
        else:
            s = int(rng.choice(2 * n + 1, p=T[u + 2 * n, s + n] / T[u + 2 * n, s + n].sum())) - n
        z = int(rng.choice(2 * n + 1, p=M[s + n])) - n
        belief, s_hat, gamma, zero = policy.step(belief, u, z)
        stopped = bool(policy.should_stop(s_hat, gamma, belief=belief, iteration=i))
        iterations.append(IterationRecord(
            iteration=i, action=int(u), true_status=s, true_offset_mm=math.nan, perception=z,
            estimate=int(s_hat), reliability=float(gamma), inserted=int(s == 0),
            zero_mass=bool(zero), stop=stopped))
        if stopped:
            break
        u = int(policy.next_action(s_hat, belief=belief))
    return EpisodeRecord(variant=policy.name, initial_offset_mm=initial_offset_mm, seed=seed,
                         outcome=classify_outcome(stopped, s), insertions=len(iterations),
                         iterations=iterations)


def run_matrix_episodes(policy, s0_array, rng, truth_matrix=None, truth_kernel=None,
                        record_iterations: bool = False) -> dict:
    """Many episodes at once, vectorised over the batch; a dict of arrays.

    Keys: `outcome` (0 correct stop, 1 false stop, 2 no stop; OUTCOME_CODES), `insertions`,
    `final_status`, `stop_iteration` (-1 without a stop), `zero_mass_events`; with
    `record_iterations` also (B, K) arrays `action`, `true_status`, `perception`, `estimate`,
    `reliability` (entries after the stop are -99 / nan) and `zero_mass` (bool, False after it).
    """
    if not isinstance(rng, np.random.Generator):
        # An int seeds a Generator (numpy's convention); None would be an unseeded run.
        if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
            rng = np.random.default_rng(int(rng))
        else:
            raise bf.FilterError(f"rng must be a numpy Generator or an integer seed >= 0, "
                                 f"got {rng!r}")
    M, T = _truth(policy, truth_matrix, truth_kernel)
    n, K = policy.n, policy.max_iterations
    size = 2 * n + 1
    s = _check_s0(s0_array, n).ravel().copy()
    B = s.shape[0]
    cum_m = np.cumsum(M, axis=1)
    cum_t = None if T is None else np.cumsum(T / T.sum(axis=2, keepdims=True), axis=2)
    belief = policy.initial_belief(B)
    u = np.zeros(B, dtype=np.int64)
    active = np.ones(B, dtype=bool)
    stop_it = np.full(B, -1, dtype=np.int64)
    insertions = np.zeros(B, dtype=np.int64)
    zero_events = np.zeros(B, dtype=np.int64)
    rec = None
    if record_iterations:
        rec = {k: np.full((B, K), -99, dtype=np.int64)
               for k in ("action", "true_status", "perception", "estimate")}
        rec["reliability"] = np.full((B, K), np.nan)
        rec["zero_mass"] = np.zeros((B, K), dtype=bool)
    idx = np.arange(B)
    for i in range(K):
        if idx.size == 0:
            break
        ua = u[idx]
        if T is None:
            s[idx] = np.clip(s[idx] + ua, -n, n)
        else:
            r = rng.random(idx.size)
            row = cum_t[ua + 2 * n, s[idx] + n]
            s[idx] = np.minimum((r[:, None] >= row).sum(axis=1), size - 1) - n
        r = rng.random(idx.size)
        z = np.minimum((r[:, None] >= cum_m[s[idx] + n]).sum(axis=1), size - 1) - n
        b_new, s_hat, gamma, zero = policy.step(belief[idx], ua, z)
        belief[idx] = b_new
        insertions[idx] += 1
        zero_events[idx] += zero
        stop = np.asarray(policy.should_stop(s_hat, gamma, belief=b_new, iteration=i))
        if rec is not None:
            rec["action"][idx, i] = ua
            rec["true_status"][idx, i] = s[idx]
            rec["perception"][idx, i] = z
            rec["estimate"][idx, i] = s_hat
            rec["reliability"][idx, i] = gamma
            rec["zero_mass"][idx, i] = zero
        stop_it[idx[stop]] = i
        active[idx[stop]] = False
        keep = ~stop
        u[idx[keep]] = policy.next_action(np.asarray(s_hat)[keep], belief=b_new[keep])
        idx = idx[keep]
    stopped = stop_it >= 0
    outcome = np.where(stopped, np.where(s == 0, 0, 1), 2)
    out = {"outcome": outcome, "insertions": insertions, "final_status": s.copy(),
           "stop_iteration": stop_it, "zero_mass_events": zero_events}
    if rec is not None:
        out.update(rec)
    return out


def summarize(result: dict) -> dict:
    """Rates of a run_matrix_episodes result (with binomial standard errors); the insertions
    under `analysis.analyze`'s names: `e_insertions_all` over all episodes (a no stop counting
    K), `e_insertions_given_stop` over the stopped ones (no bare `e_insertions` here: in
    `analyze` that name is the given-stop mean)."""
    o = result["outcome"]
    B = o.size
    stopped = o != 2
    out = {"episodes": int(B)}
    for code, name in OUTCOME_CODES.items():
        p = float(np.mean(o == code)) if B else math.nan
        out[f"p_{name}"] = p
        out[f"se_{name}"] = math.sqrt(max(p * (1 - p), 0.0) / B) if B else math.nan
    out["e_insertions_given_stop"] = (float(result["insertions"][stopped].mean())
                                      if stopped.any() else math.nan)
    out["e_insertions_all"] = float(result["insertions"].mean()) if B else math.nan
    out["zero_mass_rate"] = float(np.mean(result["zero_mass_events"] > 0)) if B else math.nan
    return out
