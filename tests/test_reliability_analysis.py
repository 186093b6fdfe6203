"""Exact analysis: consistency, a Monte Carlo cross-check of the same model, the frontier."""

import csv
import math

import numpy as np
import pytest

from reliability import filter as bf
from reliability.algorithm1 import run_matrix_episodes, summarize
from reliability.analysis import analyze, frontier, plot_frontier, write_frontier_csv
from reliability.memory import make_policy

M = bf.matrix_from_counts(bf.STUDY_COUNTS)


def _mc(policy, truth=None, truth_kernel=None, episodes=200_000, seed=11):
    """Monte Carlo of the same model, s0 uniform over S: the summary of all episodes, and per
    initial status s = -n..n that of the episodes started at s (with `se_insertions`)."""
    s0 = np.random.default_rng(seed).integers(-policy.n, policy.n + 1, episodes)
    res = run_matrix_episodes(policy, s0, np.random.default_rng(seed + 1), truth_matrix=truth,
                              truth_kernel=truth_kernel)
    per = []
    for s in range(-policy.n, policy.n + 1):
        part = {k: v[s0 == s] for k, v in res.items()}
        ins = part["insertions"]
        per.append({**summarize(part), "se_insertions": ins.std() / math.sqrt(ins.size)})
    return summarize(res), per


def _agree(exact, mc, key_exact, key_mc, z=4.5):
    p, q = exact[key_exact], mc[key_mc]
    se = math.sqrt(max(p * (1 - p), 1e-12) / mc["episodes"])
    assert abs(p - q) <= z * se + 1e-12, (key_exact, p, q, se)


# (exact key, Monte Carlo key): the figures compared per initial status
_PER_STATUS = (("p_false_stop", "p_false_stop"), ("p_correct", "p_correct_stop"),
               ("p_no_stop", "p_no_stop"), ("e_insertions_all", "e_insertions_all"))


def _tolerance(exact, mc, key_exact, z=4.5):
    if key_exact == "e_insertions_all":
        return z * mc["se_insertions"] + 1e-12
    p = exact[key_exact]
    return z * math.sqrt(max(p * (1 - p), 1e-12) / mc["episodes"]) + 1e-12


def _agree_per_status(exact_per, mc_per):
    """Each initial status's figures agree; returns how many (status, figure) pairs differ
    from the mirror status's exact figure by more than twice the tolerance (a Monte Carlo that
    started its episodes mirrored, s0 -> -s0, fails on those)."""
    mirror_apart = 0
    for k, (e, m) in enumerate(zip(exact_per, mc_per, strict=True)):
        assert e["s0"] == k - (len(exact_per) - 1) // 2
        for key_exact, key_mc in _PER_STATUS:
            tol = _tolerance(e, m, key_exact)
            assert abs(e[key_exact] - m[key_mc]) <= tol, (e["s0"], key_exact, e[key_exact],
                                                           m[key_mc], tol)
            mirror_apart += abs(e[key_exact] - exact_per[-1 - k][key_exact]) > 2 * tol
    return mirror_apart


def test_probabilities_add_up():
    for name in ("with_memory", "without_memory", "bayes_stop"):
        res = analyze(make_policy(name, M, max_iterations=8))
        for r in res["per_status"]:
            total = r["p_correct"] + r["p_false_stop"] + r["p_no_stop"] + r["pruned_mass"]
            assert total == pytest.approx(1, abs=1e-12)
        assert res["mean"]["p_correct"] > 0.99


def test_hand_computed_false_stop_path():
    # s0 = R1, z = 0 twice (p = (1/55)^2): γ = 53²/(53²+1) = 0.99964 >= 0.999 -> a false stop at
    # the second stroke. With K = 2 that is the only way to stop falsely from R1.
    res = analyze(make_policy("with_memory", M, max_iterations=2))
    r1 = res["per_status"][4]
    assert r1["s0"] == 1
    assert r1["p_false_stop"] == pytest.approx((1 / 55) ** 2, rel=1e-12)


@pytest.mark.parametrize("name", ["with_memory", "without_memory"])
def test_monte_carlo_agrees_with_exact(name):
    policy = make_policy(name, M, gamma_target=0.999, max_iterations=8)
    res = analyze(policy)
    exact = res["mean"]
    mc, mc_per = _mc(policy)
    _agree(exact, mc, "p_false_stop", "p_false_stop")
    _agree(exact, mc, "p_correct", "p_correct_stop")
    _agree(exact, mc, "p_no_stop", "p_no_stop")
    assert mc["e_insertions_all"] == pytest.approx(exact["e_insertions_all"], abs=0.01)
    assert mc["e_insertions_given_stop"] == pytest.approx(exact["e_insertions_given_stop"],
                                                          abs=0.01)
    # Per initial status too, and Table 2 is not symmetric (L3 is never confused; R1 is seen
    # as M more often than L1): the mirror statuses' figures differ by more than the Monte
    # Carlo's tolerance (without memory P(false stop | R1) ~ 0.019 against 0.0007 from L1;
    # with it E[insertions] 2.146 against 2.110), so a mirrored s0 cannot pass.
    assert _agree_per_status(res["per_status"], mc_per) >= 1


def test_monte_carlo_agrees_with_actuation_error_and_model_mismatch():
    # Filter: smoothed matrix and the kernel; truth: raw counts, clipped kernel, σ = 0.15 mm.
    kern = bf.transition_kernel(3, 0.5, 0.15)
    truth_k = bf.transition_kernel(3, 0.5, 0.15, clip=True)
    policy = make_policy("with_memory", bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5),
                         gamma_target=0.99, max_iterations=5, kernel=kern)
    res = analyze(policy, truth_matrix=M, truth_kernel=truth_k)
    exact = res["mean"]
    mc, mc_per = _mc(policy, truth=M, truth_kernel=truth_k, episodes=100_000)
    assert exact["p_false_stop"] > 1e-3  # the actuation error makes false stops common
    _agree(exact, mc, "p_false_stop", "p_false_stop")
    _agree(exact, mc, "p_no_stop", "p_no_stop")
    # Per initial status too (here the mirror statuses differ by less than this sample
    # resolves: test_monte_carlo_agrees_with_exact is the one that tells them apart).
    _agree_per_status(res["per_status"], mc_per)


@pytest.mark.parametrize("false_stop_cost", [None, 5.0])
def test_bayes_stop_is_optimal_for_its_cost_when_the_filter_matches_the_world(false_stop_cost):
    # The DP minimises E[insertions] + λ P(false stop) + μ P(no stop) when its model is the
    # truth: a clipping boundary (the world clips) and the truth's own matrix. λ = 1/(1 - γ)
    # by default; a λ of its own (5: a false stop costs 5 insertions) is the cost then
    # minimised, whatever γ_target the threshold rule it is compared with has.
    for alpha, gamma in ((0.5, 0.999), (1.0, 0.99), (1.0, 0.999)):
        Ma = bf.matrix_from_counts(bf.STUDY_COUNTS, alpha)
        lam = 1 / (1 - gamma) if false_stop_cost is None else false_stop_cost
        cost = {}
        for name in ("with_memory", "bayes_stop"):
            kw = {} if name == "with_memory" else {"false_stop_cost": false_stop_cost}
            m = analyze(make_policy(name, Ma, gamma_target=gamma, max_iterations=6,
                                    boundary="clip", **kw))["mean"]
            cost[name] = m["e_insertions_all"] + lam * m["p_false_stop"] + m["p_no_stop"]
        assert cost["bayes_stop"] <= cost["with_memory"] + 1e-9, (alpha, gamma, cost)


def test_initial_distribution_and_errors():
    p = make_policy("with_memory", M, max_iterations=4)
    w = np.zeros(7)
    w[4] = 1  # all from R1 (s0 = +1), not its mirror L1 (index 2)
    res = analyze(p, initial=w)
    per = res["per_status"]
    assert per[4]["s0"] == 1
    keys = ("p_correct", "p_false_stop", "p_no_stop", "e_insertions", "e_insertions_all",
            "e_zero_mass_updates")
    for key in keys:
        assert res["mean"][key] == pytest.approx(per[4][key], rel=1e-12, abs=1e-15), key
    assert any(per[4][key] != pytest.approx(per[2][key], rel=1e-6) for key in keys)
    # a mixture weighs each status's figures by its own weight (E[insertions]: 2.106 from L1,
    # 2.141 from R1 at K = 4; their P(false stop) agree to 3e-4 relative)
    w = np.array([0, 0, 0.25, 0, 0.75, 0, 0])
    mean = analyze(p, initial=w)["mean"]
    assert mean["e_insertions_all"] == pytest.approx(
        0.25 * per[2]["e_insertions_all"] + 0.75 * per[4]["e_insertions_all"], rel=1e-12)
    with pytest.raises(bf.FilterError, match="initial distribution"):
        analyze(p, initial=[0.5, 0.5])
    with pytest.raises(bf.FilterError, match="truth matrix"):
        analyze(p, truth_matrix=np.eye(5))
    # weights that do not sum to 1 would scale every figure (P(correct) 6.99 from all ones)
    for bad in ([1.0] * 7, [0.5, 0.5, 0, 0, 0, 0, 0.1]):
        with pytest.raises(bf.FilterError, match="initial distribution"):
            analyze(p, initial=bad)


def _bad_truth_matrices():
    nan = M.copy()
    nan[0, 1] = np.nan
    return [(M * 2, "probabilities in"), (np.full((7, 7), 0.5 / 7), "sums to 0.5"),
            (nan, "probabilities in")]


@pytest.mark.parametrize("bad, words", _bad_truth_matrices())
def test_a_truth_matrix_that_is_no_probability_matrix_is_refused(bad, words):
    """A truth matrix with rows summing to 2 gave a mean P(correct) of 4.5, one with rows of
    0.5 a P(correct) of 0.015, and a NaN lost mass, each without an error, had it not been
    checked as the filter's own matrix is; the Monte Carlo draws from the same matrix."""
    p = make_policy("with_memory", M, max_iterations=4)
    with pytest.raises(bf.FilterError, match=words):
        analyze(p, truth_matrix=bad)
    with pytest.raises(bf.FilterError, match=words):
        run_matrix_episodes(p, np.zeros(4, dtype=int), 0, truth_matrix=bad)


def test_frontier_writes_csv_and_png(tmp_path):
    rows = frontier(bf.STUDY_COUNTS, gammas=(0.99, 0.9999), alphas=(0.0,), max_iterations=5,
                    policies=("with_memory", "bayes_stop", "without_memory"),
                    boundary=("drop", "clip"))
    assert len(rows) == 2 * 2 * 2 + 1
    hi = [r for r in rows if r["policy"] == "with_memory" and r["boundary"] == "drop"]
    assert hi[1]["p_false_stop"] < hi[0]["p_false_stop"]  # higher γ, fewer false stops
    assert hi[1]["e_insertions_all"] > hi[0]["e_insertions_all"]
    write_frontier_csv(rows, tmp_path / "f.csv")
    plot_frontier(rows, tmp_path / "f.png")
    with open(tmp_path / "f.csv") as f:
        got = list(csv.DictReader(f))
    assert len(got) == len(rows) and float(got[0]["gamma"]) == 0.99
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_unsmoothed_filter_is_fooled_by_unseen_confusions():
    # If the real perception can do what Table 2's 383 series never showed (truth α = 0.5), the
    # study's α = 0 filter meets "impossible" evidence with certainty (γ = 1 by elimination) and
    # stops falsely more often than no memory at all; smoothing the filter repairs it.
    truth = bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5)
    p_false = {}
    for name, alpha in (("with_memory", 0.0), ("with_memory", 0.5), ("without_memory", 0.0)):
        policy = make_policy(name, bf.matrix_from_counts(bf.STUDY_COUNTS, alpha),
                             max_iterations=4)
        p_false[(name, alpha)] = analyze(policy, truth_matrix=truth)["mean"]["p_false_stop"]
    assert p_false[("with_memory", 0.0)] > 0.02
    assert p_false[("with_memory", 0.0)] > p_false[("without_memory", 0.0)]
    assert p_false[("with_memory", 0.5)] < 1e-3


def test_a_truth_kernel_that_loses_mass_is_refused():
    """A world loses no probability: a non-clipped kernel (mass pushed past ±n dropped) is the
    filter's, not the truth's; it is refused by name, not turned into NaN figures."""
    k = bf.transition_kernel(3, 0.5, 0.0, [-0.419, 0.419], clip=False)
    policy = make_policy("with_memory", bf.matrix_from_counts(bf.STUDY_COUNTS, 0.0),
                         max_iterations=3, n=3)
    with pytest.raises(bf.FilterError, match="moves no mass anywhere"):
        analyze(policy, truth_kernel=k)
    # ... and so does the Monte Carlo that analyze cross-checks (it drew the truth to -n).
    from reliability.algorithm1 import run_matrix_episode

    for run in (lambda: run_matrix_episodes(policy, np.full(10, 3), 0, truth_kernel=k),
                lambda: run_matrix_episode(policy, 3, np.random.default_rng(0), truth_kernel=k)):
        with pytest.raises(bf.FilterError, match="truth kernel rows must be finite, "
                                                 "non-negative and hold mass"):
            run()


def test_expected_zero_mass_updates_agree_with_the_monte_carlo():
    # The study's α = 0 filter against a world that can do what Table 2 never showed (truth
    # α = 0.5): some perceptions are impossible under the belief (zero mass, a restart), and
    # the exact expected count of those updates per episode is the Monte Carlo's mean count.
    truth = bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5)
    policy = make_policy("with_memory", M, max_iterations=6)
    res = analyze(policy, truth_matrix=truth)
    s0 = np.random.default_rng(3).integers(-3, 4, 200_000)
    mc = run_matrix_episodes(policy, s0, np.random.default_rng(4), truth_matrix=truth)
    events = mc["zero_mass_events"]
    exact = res["mean"]["e_zero_mass_updates"]
    assert exact > 0.01
    assert abs(exact - events.mean()) <= 4.5 * events.std() / math.sqrt(events.size), \
        (exact, events.mean())
    for r in res["per_status"]:
        part = events[s0 == r["s0"]]
        assert r["e_zero_mass_updates"] > 0
        assert abs(r["e_zero_mass_updates"] - part.mean()) <= (
            4.5 * part.std() / math.sqrt(part.size)), (r["s0"], r["e_zero_mass_updates"],
                                                        part.mean())
    # A filter whose matrix has no zeros finds no perception impossible: none, exactly.
    smooth = make_policy("with_memory", bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5),
                         max_iterations=6)
    for world in (None, M):
        res = analyze(smooth, truth_matrix=world)
        assert res["mean"]["e_zero_mass_updates"] == 0
        assert all(r["e_zero_mass_updates"] == 0 for r in res["per_status"])


def _enumerate(policy, truth):
    """Per initial status (p_correct, p_false_stop, p_no_stop, e_insertions_all) by brute force:
    every perception sequence z_1..z_K on its own, no two histories merged, with its
    probability Π p(z_i | s_i) and the policy's own decisions along it."""
    n, K = policy.n, policy.max_iterations
    out = []
    for s0 in range(-n, n + 1):
        acc = np.zeros(4)

        def walk(belief, s, u, i, prob, acc=acc):
            s = min(max(s + u, -n), n)  # the truth moves with the executed action
            # the 2n+1 perceptions of this stroke side by side (a batch: one row per z)
            zs = np.arange(-n, n + 1)
            b, s_hat, gamma, _ = policy.step(np.tile(belief, (zs.size, 1)),
                                             np.full(zs.size, u), zs)
            stop = policy.should_stop(s_hat, gamma, belief=b, iteration=i)
            after = policy.next_action(s_hat, belief=b)
            for z in zs:
                q = prob * truth[s + n, z + n]
                if q == 0:
                    continue
                if stop[z + n]:
                    acc[0 if s == 0 else 1] += q
                    acc[3] += (i + 1) * q
                elif i == K - 1:
                    acc[2] += q
                    acc[3] += K * q
                else:
                    walk(b[z + n], s, int(after[z + n]), i + 1, q)

        walk(policy.initial_belief(), s0, 0, 0, 1.0)
        out.append(acc)
    return np.array(out)


@pytest.mark.parametrize("sharpness, K", [(1, 4), (3, 3), (3, 4), (10, 4)])
def test_merged_beliefs_give_the_unmerged_enumerations_figures(sharpness, K):
    # analyze merges nodes whose beliefs agree to 1e-13. At γ_target = 1 - 1e-6 a stop turns on
    # the sixth decimal of γ, so merging beliefs any coarser (to 1e-4 say) joins histories the
    # policy tells apart and moves the figures: they must be the brute force's to the rounding.
    # A perception surer than the study's (its diagonal counts times `sharpness`) makes beliefs
    # near certain within K = 3 strokes, distinct only past the fourth decimal (with the study's
    # own counts that takes K = 8, too many sequences to enumerate here).
    counts = np.asarray(bf.STUDY_COUNTS, dtype=float)
    counts[np.diag_indices(7)] *= sharpness
    policy = make_policy("with_memory", bf.matrix_from_counts(counts, 0.5),
                         gamma_target=1 - 1e-6, max_iterations=K)
    res = analyze(policy)
    brute = _enumerate(policy, policy.matrix)
    assert brute[:, :3].sum(axis=1) == pytest.approx(np.ones(7), abs=1e-12)
    for r, (p_correct, p_false, p_none, e_all) in zip(res["per_status"], brute, strict=True):
        assert r["pruned_mass"] == 0
        assert r["p_correct"] == pytest.approx(p_correct, rel=1e-12), r["s0"]
        # (analyze has P(false stop) as P(stop) - P(correct stop): to ~1e-16 absolute)
        assert r["p_false_stop"] == pytest.approx(p_false, rel=1e-12, abs=1e-15), r["s0"]
        assert r["p_no_stop"] == pytest.approx(p_none, rel=1e-12), r["s0"]
        assert r["e_insertions_all"] == pytest.approx(e_all, rel=1e-12), r["s0"]
    mean = brute.mean(axis=0)
    assert res["mean"]["p_no_stop"] == pytest.approx(mean[2], rel=1e-12)
    assert res["mean"]["p_false_stop"] == pytest.approx(mean[1], rel=1e-12, abs=1e-15)
    assert mean[1] > 1e-9 and mean[2] > 1e-3  # both figures are there to be got wrong
