"""Exact reliability of Algorithm 1 under the matrix model, by enumerating perception sequences.

Model (the matrix tier's, `reliability.algorithm1`): the true status moves with the executed
action, s ← clip(s + u, -n, n), or by the clipped transition kernel T(s'|s, u) (actuation
noise); each stroke's perception is drawn from the truth matrix p(z|s). A deterministic policy's
decisions depend only on its belief and the iteration, so the episode tree is enumerated level by
level over beliefs: each node is one belief carrying the joint probability of (initial status,
true status) that reached it, nodes with the same belief (to 1e-13) are merged, and nodes whose
total probability falls below `prune` (1e-15) are dropped; their total is reported as
`pruned_mass` (so the figures of each initial status add up to 1 - pruned_mass). With actuation
noise one belief is reached from many true statuses: a node per belief rather than per (belief,
true status) is what keeps K = 10 tractable (σ = 0.15 mm: 16 s at prune 1e-10, where the
per-status tree did not finish in minutes).

Per initial status s0: P(correct stop), P(false stop), P(no stop within K), E[insertions | stop]
(`e_insertions`, and the same value as `e_insertions_given_stop`, the name the frontier rows and
the matrix tier's `summarize` give it), E[insertions] over all episodes, a no stop counting K
(`e_insertions_all`, in the frontier rows too), and `e_zero_mass_updates`, the
expected number of updates per episode whose perception was impossible under the belief (zero
mass: the memory restarts from p(z|·), `filter.update`), a count, not a probability; `mean`
averages them over an initial
distribution (uniform over S by default; E[insertions | stop] is averaged with the stop weights).
Beliefs that tie exactly (common with α > 0) are broken as in the simulation, by
`filter.estimate`'s rule (the lowest status among entries within 1e-12 relative of the largest),
so an enumeration that sums in another order decides them the same way (plain argmax once left
them to the last bits: up to 16 % apart in a small P(no stop), 1.7 % at α = 0.5, K = 6).
"""

import math

import numpy as np

from reliability import filter as bf

PRUNE = 1e-15  # default: nothing of consequence dropped
# With actuation noise the tree is far wider; below this a branch is dropped (its total is the
# reported `pruned_mass`, about 1e-6 at σ = 0.15 mm, K = 10: the figures agree to 4 digits with
# 1e-12, at half the time and memory).
PRUNE_WITH_NOISE = 1e-10


def default_prune(truth_kernel) -> float:
    return PRUNE if truth_kernel is None else PRUNE_WITH_NOISE


def analyze(policy, truth_matrix=None, truth_kernel=None, initial=None,
            prune: float = PRUNE) -> dict:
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
    # T[u + 2n][s, s']: where the truth goes from s under the executed action u.
    if truth_kernel is None:
        T = np.zeros((4 * n + 1, size, size))
        for ui, u in enumerate(range(-2 * n, 2 * n + 1)):
            T[ui, np.arange(size), np.clip(np.arange(size) + u, 0, size - 1)] = 1.0
    else:
        sums = truth_kernel.sum(axis=2, keepdims=True)
        empty = np.argwhere(sums[..., 0] <= 0)
        if empty.size:
            u0, s0_ = empty[0]
            raise bf.FilterError(f"truth kernel: action {u0 - 2 * n:+d} from status {s0_ - n:+d} "
                                 "moves no mass anywhere; a world loses no probability (build "
                                 "it with transition_kernel(..., clip=True))")
        T = truth_kernel / sums

    p_correct = np.zeros(size)
    p_false = np.zeros(size)
    p_nostop = np.zeros(size)
    ins_stop = np.zeros(size)
    pruned = np.zeros(size)
    zero_mass = np.zeros(size)
    nodes_total = 0

    # Nodes: a belief (the policy's whole state: its decisions depend on it and the iteration)
    # with the joint mass of (initial status s0, true status st) that led to it.
    belief = policy.initial_belief(1)
    mass = np.eye(size)[None]  # (N, s0, st)
    u = np.zeros(1, dtype=np.int64)
    for i in range(K):
        if mass.shape[0] == 0:
            break
        mass = np.einsum("nas,nst->nat", mass, T[u + 2 * n])  # the action moves the truth
        w = np.einsum("nas,sz->nz", mass, M)  # branch on the perception z
        parent, zi = np.nonzero(w > 0)
        mass = mass[parent] * M[:, zi].T[:, None, :]
        belief, s_hat, gamma, zero = policy.step(belief[parent], u[parent], zi - n)
        zero = np.asarray(zero, dtype=bool)
        per_s0 = mass.sum(axis=2)  # (N, s0)
        zero_mass += per_s0[zero].sum(axis=0)
        nodes_total += mass.shape[0]
        stop = np.asarray(policy.should_stop(s_hat, gamma, belief=belief, iteration=i), dtype=bool)
        good = mass[stop][:, :, n].sum(axis=0)
        p_correct += good
        p_false += per_s0[stop].sum(axis=0) - good
        ins_stop += (i + 1) * per_s0[stop].sum(axis=0)
        keep = ~stop
        mass, belief, per_s0 = mass[keep], belief[keep], per_s0[keep]
        s_hat = np.asarray(s_hat)[keep]
        if i == K - 1:
            p_nostop += per_s0.sum(axis=0)
            break
        small = per_s0.sum(axis=1) < prune
        pruned += per_s0[small].sum(axis=0)
        mass, belief, s_hat = mass[~small], belief[~small], s_hat[~small]
        u = np.asarray(policy.next_action(s_hat, belief=belief), dtype=np.int64)
        if mass.shape[0] > 1:  # nodes with the same belief (to 1e-13) are one node
            first, inv = bf.unique_rows(np.round(belief, 13))
            merged = np.zeros((first.size, size, size))
            np.add.at(merged, inv, mass)
            mass, belief, u = merged, belief[first], u[first]
    stop_p = p_correct + p_false
    per = []
    for k in range(size):
        e_stop = ins_stop[k] / stop_p[k] if stop_p[k] > 0 else math.nan
        per.append({"s0": k - n, "p_correct": p_correct[k], "p_false_stop": p_false[k],
                    "p_no_stop": p_nostop[k], "e_insertions": e_stop,
                    "e_insertions_given_stop": e_stop,
                    "e_insertions_all": ins_stop[k] + K * p_nostop[k], "pruned_mass": pruned[k],
                    "e_zero_mass_updates": zero_mass[k]})
    mean_stop = float(w0 @ stop_p)
    e_stop = float(w0 @ ins_stop) / mean_stop if mean_stop > 0 else math.nan
    mean = {"p_correct": float(w0 @ p_correct), "p_false_stop": float(w0 @ p_false),
            "p_no_stop": float(w0 @ p_nostop),
            "e_insertions": e_stop, "e_insertions_given_stop": e_stop,  # (one quantity)
            "e_insertions_all": float(w0 @ (ins_stop + K * p_nostop)),
            "pruned_mass": float(w0 @ pruned),
            "e_zero_mass_updates": float(w0 @ zero_mass),
            "p_false_given_stop": float(w0 @ p_false) / mean_stop if mean_stop > 0 else math.nan}
    return {"policy": policy.describe(), "per_status": per, "mean": mean, "nodes": nodes_total}


def gamma_ceiling(policy, max_strokes: int = 10_000) -> float:
    """The γ the policy's filter settles at when every stroke perceives M (z = 0) and nothing
    moves (u = 0): the fixed point of b <- update(predict(b, 0), z = 0), from its prior.

    With an actuation kernel each stroke leaks part of M's mass into ±1 even at u = 0 (σ = 0.1
    mm: 9.5 %), so repeated perceptions of M stop raising γ at this value; below γ_target an
    episode of the threshold rule that reaches M often ends without a stop (README.md here).
    Without a kernel (σ = 0) the shift with u = 0 keeps the belief and γ tends to 1: 1.0 is
    returned, for any policy. With a kernel, nan for a policy without a belief (without_memory).
    """
    if getattr(policy, "kernel", None) is None:
        return 1.0
    b = policy.initial_belief()
    for _ in range(int(max_strokes)):
        nb, _s_hat, g, _zero = policy.step(b, 0, 0)
        if math.isnan(g):
            return math.nan
        settled = np.max(np.abs(nb - b)) <= 1e-15
        b = nb
        if settled:
            break
    return float(b[policy.n])  # P(M): what the threshold rule compares with γ_target


class GammaCeilingWarning(UserWarning):
    """γ_target lies above what repeated perceptions of M reach under the actuation noise."""


def gamma_ceiling_note(policy, sigma_mm: float) -> tuple[float, str]:
    """(`gamma_ceiling(policy)`, why the threshold rule (with_memory) can then hardly stop from
    M — its γ_target above the ceiling — or "")."""
    ceiling = gamma_ceiling(policy)
    if policy.name != "with_memory" or not ceiling < policy.gamma_target:
        return ceiling, ""
    leak = 1.0 - float(policy.kernel[2 * policy.n][policy.n, policy.n])  # u = 0, from M
    return ceiling, (
        f"actuation σ = {sigma_mm:g} mm moves {leak:.1%} of M's mass out of M per stroke "
        f"even with u = 0, so repeated perceptions of M settle the memory at γ = "
        f"{ceiling:.6g}, below γ_target = {policy.gamma_target:.12g}: an episode that "
        "reaches M often ends without stop (see P(no stop); reliability/README.md)")


def warn_gamma_ceiling(policy, sigma_mm: float) -> float:
    """`gamma_ceiling(policy)`, with a GammaCeilingWarning saying `gamma_ceiling_note`'s why."""
    ceiling, why = gamma_ceiling_note(policy, sigma_mm)
    if why:
        import warnings

        warnings.warn(why, GammaCeilingWarning, stacklevel=2)
    return ceiling


# --- frontier -------------------------------------------------------------------------------
DEFAULT_GAMMAS = (0.9, 0.95, 0.98, 0.99, 0.995, 0.999, 0.9995, 0.9999, 1 - 1e-5, 1 - 1e-6,
                  1 - 1e-7, 1 - 1e-8, 1 - 1e-9)
DEFAULT_ALPHAS = (0.0, 0.5, 1.0)


def frontier(counts, gammas=DEFAULT_GAMMAS, alphas=DEFAULT_ALPHAS, max_iterations: int = 8,
             truth_alpha: float = 0.0, policies=("with_memory", "bayes_stop"), n: int = 3,
             kernel=None, truth_kernel=None, boundary: str = "drop", progress=None,
             truth_matrix=None, initial=None, prune: float = 1e-15, on_row=None) -> list:
    """Exact P(false stop), P(no stop), E[insertions] over a γ × α grid for each policy.

    Each row's `e_insertions_all` is E[insertions] over all episodes (a no stop counting K) and
    `e_insertions_given_stop` E[insertions | stop], the names `analyze` gives them (there is no
    `e_insertions` column: it once held the all-episodes mean here while `analyze`'s
    `e_insertions` is the given-stop one, so a reader of the old column fails rather than
    reading the other quantity).

    The truth is fixed (`truth_matrix` where given, else the counts smoothed with
    `truth_alpha`); α changes only the filter's matrix. `initial`, `prune`: as in `analyze`.
    The no-memory baseline has no γ: it is one row per α (with its γ column nan). `boundary`
    is one rule or a sequence of them (swept too); `kernel` may be a {boundary: kernel} dict.
    The points are computed in `frontier_jobs`' order; `on_row(rows)`, where given, is called
    with the rows finished so far as each point is finished, so a caller interrupted mid-sweep
    still holds them (the first len(rows) of `frontier_jobs`).
    """
    from reliability.memory import make_policy

    truth = (bf.matrix_from_counts(counts, truth_alpha) if truth_matrix is None
             else bf.validate_matrix(truth_matrix))
    rows = []
    jobs = frontier_jobs(gammas, alphas, policies, boundary)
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
                     "p_correct": m["p_correct"], "e_insertions_all": m["e_insertions_all"],
                     "e_insertions_given_stop": m["e_insertions_given_stop"],
                     "pruned_mass": m["pruned_mass"]})
        if on_row is not None:
            on_row(rows)
    return rows


def frontier_jobs(gammas=DEFAULT_GAMMAS, alphas=DEFAULT_ALPHAS,
                  policies=("with_memory", "bayes_stop"), boundary="drop") -> list:
    """The points of `frontier`'s sweep, (policy, boundary, α, γ), in the order it computes
    them: per boundary rule, per α, per policy, per γ (the no-memory baseline: γ nan, one per
    α, under the first boundary rule alone)."""
    boundaries = (boundary,) if isinstance(boundary, str) else tuple(boundary)
    jobs = []
    for b in boundaries:
        for alpha in alphas:
            for name in policies:
                if name == "without_memory":
                    if b == boundaries[0]:  # the baseline has no filter: one row per α
                        jobs.append((name, b, alpha, math.nan))
                else:
                    jobs.extend((name, b, alpha, g) for g in gammas)
    return jobs


FRONTIER_COLUMNS = ("policy", "boundary", "alpha", "gamma", "p_false_stop", "p_no_stop", "p_correct",
                    "e_insertions_all", "e_insertions_given_stop", "pruned_mass")


def write_frontier_csv(rows, path):
    """The frontier table at `path`, in one piece (twin.cli_common.atomic_output)."""
    import csv

    from twin.cli_common import atomic_output

    with atomic_output(path, newline="") as f:
        w = csv.DictWriter(f, fieldnames=FRONTIER_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.12g}" if isinstance(r[k], float) else r[k])
                        for k in FRONTIER_COLUMNS})


def plot_frontier(rows, path, title="Algorithm 1: exact P(false stop) vs E[insertions]"):
    """One panel per boundary rule; colour = α, line = policy, × = the no-memory baseline."""
    import matplotlib
    from matplotlib.figure import Figure  # (no pyplot: the caller's backend stays as it is)

    floor = 1e-18  # a zero probability drawn on the log axis
    boundaries = sorted({r["boundary"] for r in rows if r["policy"] != "without_memory"}) or [""]
    alphas = sorted({r["alpha"] for r in rows})
    colours = {a: matplotlib.colormaps["viridis"](i / max(1, len(alphas) - 1) * 0.85) for i, a in
               enumerate(alphas)}
    styles = {"with_memory": ("o", "-"), "bayes_stop": ("s", "--")}
    base = [r for r in rows if r["policy"] == "without_memory"]
    fig = Figure(figsize=(6.5 * len(boundaries), 5))
    axes = fig.subplots(1, len(boundaries), sharey=True, squeeze=False)
    for ax, b in zip(axes[0], boundaries, strict=True):
        for name in sorted({r["policy"] for r in rows} - {"without_memory"}):
            for a in alphas:
                sel = [r for r in rows if (r["policy"], r["boundary"], r["alpha"]) == (name, b, a)]
                if not sel:
                    continue
                m, ls = styles.get(name, ("^", ":"))
                ax.semilogy([r["e_insertions_all"] for r in sel],
                            [max(r["p_false_stop"], floor) for r in sel], marker=m, ls=ls,
                            color=colours[a], ms=4, label=f"{name}, α={a:g}")
        if base:
            ax.semilogy([base[0]["e_insertions_all"]], [max(base[0]["p_false_stop"], floor)], "kx",
                        ms=8, label="without_memory")
        ax.set_xlabel("E[insertions] per episode (a no stop counts K)")
        ax.set_title(f"{title}\nboundary: {b}" if b else title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("P(false stop)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
