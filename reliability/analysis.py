"""Exact reliability of Algorithm 1 under the matrix model, by enumerating perception sequences.

Model (the matrix tier's, `reliability.algorithm1`): the true status moves with the executed
action, s ← clip(s + u, -n, n), or by the clipped transition kernel T(s'|s, u); each stroke's
perception is drawn from the truth matrix p(z|s). A deterministic policy's decisions depend only on
its belief and the iteration, so the episode tree is enumerated level by level, nodes that share
(initial status, true status, belief) are merged, and branches whose probability falls below
`prune` (1e-15) are dropped; their total is reported as `pruned_mass` (so the figures of each
initial status add up to 1 - pruned_mass).

Per initial status s0: P(correct stop), P(false stop), P(no stop within K), E[insertions | stop]
(and E[insertions] over all episodes, a no stop counting K); `mean` averages them over an initial
distribution (uniform over S by default; E[insertions | stop] is averaged with the stop weights).
"""

import math

import numpy as np

from reliability import filter as bf


def analyze(policy, truth_matrix=None, truth_kernel=None, initial=None,
            prune: float = 1e-15) -> dict:
    """Exact outcome probabilities of `policy`; see the module docstring for the model."""
    n, K = policy.n, policy.max_iterations
    size = 2 * n + 1
    M = policy.matrix if truth_matrix is None else bf.validate_matrix(truth_matrix)
    if M.shape != (size, size):
        raise bf.FilterError(f"truth matrix shape {M.shape} does not fit n = {n}")
    if truth_kernel is not None and truth_kernel.shape != (4 * n + 1, size, size):
        raise bf.FilterError(f"truth kernel shape {truth_kernel.shape} does not fit n = {n}")
    w0 = np.full(size, 1.0 / size) if initial is None else np.asarray(initial, dtype=float)
    if w0.shape != (size,) or np.any(w0 < 0) or not math.isclose(w0.sum(), 1.0, rel_tol=1e-9):
        raise bf.FilterError(f"initial distribution must be {size} probabilities summing to 1, "
                             f"got {np.asarray(initial).tolist()}")
    if not (0 <= prune < 1):
        raise bf.FilterError(f"prune = {prune!r} must lie in [0, 1)")

    p_correct = np.zeros(size)
    p_false = np.zeros(size)
    p_nostop = np.zeros(size)
    ins_stop = np.zeros(size)  # Σ prob·insertions over stops
    pruned = np.zeros(size)
    zero_mass = np.zeros(size)  # expected number of zero-mass events (strokes) per episode
    nodes_total = 0

    # Nodes: initial status index, true status (-n..n), belief, probability, next action.
    s0 = np.arange(size)
    st = np.arange(size) - n
    belief = policy.initial_belief(size)
    prob = np.ones(size)
    u = np.zeros(size, dtype=np.int64)
    for i in range(K):
        if prob.size == 0:
            break
        # The action's effect on the truth.
        if truth_kernel is None:
            st = np.clip(st + u, -n, n)
        else:
            tr = truth_kernel[u + 2 * n, st + n]  # (N, S)
            tr = tr / tr.sum(axis=1, keepdims=True)
            parent, new = np.nonzero(tr > 0)
            s0, belief, u = s0[parent], belief[parent], u[parent]
            prob = prob[parent] * tr[parent, new]
            st = new - n
        # Branch on the perception.
        pz = M[st + n]  # (N, S)
        parent, zi = np.nonzero(pz > 0)
        s0, st, u = s0[parent], st[parent], u[parent]
        prob = prob[parent] * pz[parent, zi]
        belief, s_hat, gamma, zero = policy.step(belief[parent], u, zi - n)
        zero = np.asarray(zero, dtype=bool)
        np.add.at(zero_mass, s0[zero], prob[zero])
        nodes_total += prob.size
        stop = np.asarray(policy.should_stop(s_hat, gamma, belief=belief, iteration=i),
                          dtype=bool)
        good = stop & (st == 0)
        bad = stop & (st != 0)
        np.add.at(p_correct, s0[good], prob[good])
        np.add.at(p_false, s0[bad], prob[bad])
        np.add.at(ins_stop, s0[stop], prob[stop] * (i + 1))
        keep = ~stop
        s0, st, belief, prob = s0[keep], st[keep], belief[keep], prob[keep]
        s_hat = np.asarray(s_hat)[keep]
        if i == K - 1:
            np.add.at(p_nostop, s0, prob)
            break
        small = prob < prune
        np.add.at(pruned, s0[small], prob[small])
        s0, st, belief, prob, s_hat = (s0[~small], st[~small], belief[~small], prob[~small],
                                       s_hat[~small])
        u = np.asarray(policy.next_action(s_hat, belief=belief), dtype=np.int64)
        s0, st, belief, prob, u = _merge(s0, st, belief, prob, u)

    stop_p = p_correct + p_false
    per = []
    for k in range(size):
        e_stop = ins_stop[k] / stop_p[k] if stop_p[k] > 0 else math.nan
        e_all = ins_stop[k] + K * p_nostop[k]
        per.append({"s0": k - n, "p_correct": p_correct[k], "p_false_stop": p_false[k],
                    "p_no_stop": p_nostop[k], "e_insertions": e_stop,
                    "e_insertions_all": e_all, "pruned_mass": pruned[k],
                    "zero_mass": zero_mass[k]})
    mean_stop = float(w0 @ stop_p)
    mean = {"p_correct": float(w0 @ p_correct), "p_false_stop": float(w0 @ p_false),
            "p_no_stop": float(w0 @ p_nostop),
            "e_insertions": float(w0 @ ins_stop) / mean_stop if mean_stop > 0 else math.nan,
            "e_insertions_all": float(w0 @ (ins_stop + K * p_nostop)),
            "pruned_mass": float(w0 @ pruned), "zero_mass": float(w0 @ zero_mass),
            "p_false_given_stop": float(w0 @ p_false) / mean_stop if mean_stop > 0 else math.nan}
    return {"policy": policy.describe(), "per_status": per, "mean": mean, "nodes": nodes_total}


def _merge(s0, st, belief, prob, u):
    """Sum the probability of nodes with the same initial status, true status and belief."""
    if prob.size < 2:
        return s0, st, belief, prob, u
    key = np.concatenate([s0[:, None].astype(float), st[:, None].astype(float),
                          np.round(belief, 13)], axis=1)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    merged = np.bincount(inv, weights=prob, minlength=first.size)
    return s0[first], st[first], belief[first], merged, u[first]


# --- frontier -------------------------------------------------------------------------------
DEFAULT_GAMMAS = (0.9, 0.95, 0.98, 0.99, 0.995, 0.999, 0.9995, 0.9999, 1 - 1e-5, 1 - 1e-6,
                  1 - 1e-7, 1 - 1e-8, 1 - 1e-9)
DEFAULT_ALPHAS = (0.0, 0.5, 1.0)


def frontier(counts, gammas=DEFAULT_GAMMAS, alphas=DEFAULT_ALPHAS, max_iterations: int = 8,
             truth_alpha: float = 0.0, policies=("with_memory", "bayes_stop"), n: int = 3,
             kernel=None, truth_kernel=None, boundary: str = "drop", progress=None,
             truth_matrix=None, initial=None, prune: float = 1e-15) -> list:
    """Exact P(false stop), P(no stop), E[insertions] over a γ × α grid for each policy.

    The truth is fixed (`truth_matrix` where given, else the counts smoothed with
    `truth_alpha`); α changes only the filter's matrix. `initial`, `prune`: as in `analyze`.
    The no-memory baseline has no γ: it is one row per α (with its γ column nan). `boundary`
    is one rule or a sequence of them (swept too); `kernel` may be a {boundary: kernel} dict.
    """
    from reliability.memory import make_policy

    truth = (bf.matrix_from_counts(counts, truth_alpha) if truth_matrix is None
             else bf.validate_matrix(truth_matrix))
    boundaries = (boundary,) if isinstance(boundary, str) else tuple(boundary)
    rows = []
    jobs = []
    for b in boundaries:
        for alpha in alphas:
            for name in policies:
                if name == "without_memory":
                    if b == boundaries[0]:  # the baseline has no filter: one row per α
                        jobs.append((name, b, alpha, math.nan))
                else:
                    jobs.extend((name, b, alpha, g) for g in gammas)
    it = jobs if progress is None else progress(jobs)
    for name, b, alpha, gamma in it:
        matrix = bf.matrix_from_counts(counts, alpha)
        kern = None
        if kernel is not None:  # the filter's kernel follows its boundary rule
            kern = kernel[b] if isinstance(kernel, dict) else kernel
        kw = {"max_iterations": max_iterations, "n": n, "kernel": kern, "boundary": b}
        if not math.isnan(gamma):
            kw["gamma_target"] = gamma
        policy = make_policy(name, matrix, **kw)
        res = analyze(policy, truth_matrix=truth, truth_kernel=truth_kernel, initial=initial,
                      prune=prune)
        m = res["mean"]
        rows.append({"policy": name, "boundary": b, "alpha": alpha, "gamma": gamma,
                     "p_false_stop": m["p_false_stop"], "p_no_stop": m["p_no_stop"],
                     "p_correct": m["p_correct"], "e_insertions": m["e_insertions_all"],
                     "e_insertions_given_stop": m["e_insertions"],
                     "pruned_mass": m["pruned_mass"]})
    return rows


FRONTIER_COLUMNS = ("policy", "boundary", "alpha", "gamma", "p_false_stop", "p_no_stop", "p_correct",
                    "e_insertions", "e_insertions_given_stop", "pruned_mass")


def write_frontier_csv(rows, path):
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FRONTIER_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.12g}" if isinstance(r[k], float) else r[k])
                        for k in FRONTIER_COLUMNS})


def plot_frontier(rows, path, title="Algorithm 1: exact P(false stop) vs E[insertions]"):
    """One panel per boundary rule; colour = α, line = policy, × = the no-memory baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    floor = 1e-18  # a zero probability drawn on the log axis
    boundaries = sorted({r["boundary"] for r in rows if r["policy"] != "without_memory"}) or [""]
    alphas = sorted({r["alpha"] for r in rows})
    colours = {a: plt.cm.viridis(i / max(1, len(alphas) - 1) * 0.85) for i, a in
               enumerate(alphas)}
    styles = {"with_memory": ("o", "-"), "bayes_stop": ("s", "--")}
    base = [r for r in rows if r["policy"] == "without_memory"]
    fig, axes = plt.subplots(1, len(boundaries), figsize=(6.5 * len(boundaries), 5),
                             sharey=True, squeeze=False)
    for ax, b in zip(axes[0], boundaries, strict=True):
        for name in sorted({r["policy"] for r in rows} - {"without_memory"}):
            for a in alphas:
                sel = [r for r in rows if (r["policy"], r["boundary"], r["alpha"]) == (name, b, a)]
                if not sel:
                    continue
                m, ls = styles.get(name, ("^", ":"))
                ax.semilogy([r["e_insertions"] for r in sel],
                            [max(r["p_false_stop"], floor) for r in sel], marker=m, ls=ls,
                            color=colours[a], ms=4, label=f"{name}, α={a:g}")
        if base:
            ax.semilogy([base[0]["e_insertions"]], [max(base[0]["p_false_stop"], floor)], "kx",
                        ms=8, label="without_memory")
        ax.set_xlabel("E[insertions] per episode (a no stop counts K)")
        ax.set_title(f"{title}\nboundary: {b}" if b else title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("P(false stop)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
