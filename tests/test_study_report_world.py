"""The world the study's exact analysis models, per tier (`studies.tiers.analysis_truth_kernel`).

The TCN tiers (bank, physics) move a continuous offset by u·δ and label where it lands; M is
0.838 mm wide against δ = 0.5 mm, so from M a wrong ŝ = ±1 often leaves the FFC in M. The
analysis of those tiers once took the matrix tier's Eq. 1 at σ = 0 (the status moves by exactly
u), and its "measured p(z|s) as independent" column lay a quarter to a third above a bank drawn
per region (no correlation at all): the gap was blamed on correlation.
"""

import json

import numpy as np
import pytest

from reliability.analysis import analyze
from reliability.filter import transition_kernel
from studies import summary
from studies.batched import run_batched
from studies.report import analyses, empirical_confusion, outside_ci_text, world_text
from studies.tiers import analysis_truth_kernel, analysis_world, make_policy
from twin.scenario import LoadScenario

VARIANTS = ("with_memory", "without_memory")


def _scenario(sigma=0.0):
    s = LoadScenario()
    s.memory.actuation_sigma_mm = sigma
    return s


def _weights(s):
    r = s.regions
    return summary.status_weights(r.edges_mm[0] - 1.5, r.edges_mm[1] + 1.5, r.edges_mm,
                                  r.width_mm, r.n)


def _noisy_truth(n, right=0.8):
    """A perception that errs often (so that a few thousand episodes measure false stops):
    `right` on the diagonal, the rest to the neighbours."""
    size = 2 * n + 1
    m = np.zeros((size, size))
    for i in range(size):
        near = [j for j in (i - 1, i + 1) if 0 <= j < size]
        m[i, i] = right
        m[i, near] = (1 - right) / len(near)
    return m


def _draws(policy, truth, s, trials, seed):
    """`trials` episodes of `policy` in the TCN tiers' world (`run_batched`'s continuous
    offset), each stroke's perception drawn from `truth` given the region alone: strokes
    independent given the region, as a bank without offsets draws them."""
    r = s.regions
    cum = np.cumsum(truth, axis=1)

    def perceive(status, _offset, rng):
        u = rng.random(status.size)[:, None]
        return np.minimum((u >= cum[status + r.n]).sum(axis=1), 2 * r.n) - r.n

    rng = np.random.default_rng(seed)
    e0 = rng.uniform(r.edges_mm[0] - 1.5, r.edges_mm[1] + 1.5, trials)
    return run_batched(policy, policy.name, np.arange(trials), e0, np.zeros(trials, int),
                       perceive, np.random.default_rng(seed + 1), edges_mm=r.edges_mm,
                       width_mm=r.width_mm, n=r.n, max_iterations=s.memory.max_iterations)


@pytest.mark.parametrize("tier", ["bank", "physics"])
def test_the_tcn_tiers_are_analysed_with_the_real_widths_kernel_at_sigma_0(tier):
    s = _scenario()
    r = s.regions
    w = _weights(s)
    T = transition_kernel(r.n, r.width_mm, 0.0, r.edges_mm, clip=True)
    np.testing.assert_array_equal(analysis_truth_kernel(s, tier), T)
    # (a stroke from every status, so that the measured confusion has every row)
    truth = _noisy_truth(r.n)
    its = {}
    for v in VARIANTS:
        cols = _draws(make_policy(s, v), truth, s, 300, seed=3)
        its[v] = cols.iterations
    out = analyses(s, VARIANTS, w, its, tier)
    for v in VARIANTS:
        policy = make_policy(s, v)
        want = analyze(policy, truth_kernel=T, initial=w)["mean"]
        assert out[v]["model"]["mean"] == pytest.approx(want, rel=1e-12)
        emp, _ = empirical_confusion(its[v], r.n, policy.matrix)
        want = analyze(policy, truth_matrix=emp, truth_kernel=T, initial=w)["mean"]
        assert out[v]["independent_measured"]["mean"] == pytest.approx(want, rel=1e-12)
        # ... not Eq. 1's (the old analysis): the two differ at the default regions
        eq1 = analyze(policy, truth_matrix=emp, initial=w)["mean"]
        assert abs(eq1["p_false_stop"] - want["p_false_stop"]) > 0.1 * want["p_false_stop"]
    assert analysis_world(s, tier) == {"status_moves": "real_widths_kernel",
                                       "actuation_sigma_mm": 0.0}


def test_the_matrix_tier_keeps_its_own_world():
    s = _scenario()
    w = _weights(s)
    assert analysis_truth_kernel(s, "matrix") is None  # Eq. 1: the status moves by u
    out = analyses(s, VARIANTS, w, {}, "matrix")
    for v in VARIANTS:
        want = analyze(make_policy(s, v), initial=w)["mean"]
        assert out[v]["model"]["mean"] == pytest.approx(want, rel=1e-12)
        assert "independent_measured" not in out[v]
    assert analysis_world(s, "matrix") == {"status_moves": "shift", "actuation_sigma_mm": 0.0}
    assert "clip(s + u" in world_text(analysis_world(s, "matrix"), 3)
    # With actuation noise every tier's world is the clipped kernel at σ.
    noisy = _scenario(0.05)
    r = noisy.regions
    T = transition_kernel(r.n, r.width_mm, 0.05, r.edges_mm, clip=True)
    for tier in ("matrix", "bank", "physics"):
        np.testing.assert_array_equal(analysis_truth_kernel(noisy, tier), T)
        assert analysis_world(noisy, tier)["status_moves"] == "real_widths_kernel"


def test_independent_draws_in_the_continuous_world_meet_the_independent_analysis():
    """A bank drawn per region is independent given the region: its measured false-stop rate
    must agree with the "measured p(z|s) as independent" analysis (it lay 4-7 standard errors
    off with Eq. 1)."""
    s = _scenario()
    r = s.regions
    w = _weights(s)
    truth = _noisy_truth(r.n)
    trials = 20_000
    its, measured = {}, {}
    for v in VARIANTS:
        cols = _draws(make_policy(s, v), truth, s, trials, seed=11)
        its[v] = cols.iterations
        measured[v] = float(np.mean(cols.trials["outcome"] == "false_stop"))
    out = analyses(s, VARIANTS, w, its, "bank")
    for v in VARIANTS:
        p = out[v]["independent_measured"]["mean"]["p_false_stop"]
        se = np.sqrt(p * (1 - p) / trials)
        assert abs(measured[v] - p) < 4 * se, (v, measured[v], p, se)
        # The old world (Eq. 1) is far off: the test can tell the two apart.
        emp, _ = empirical_confusion(its[v], r.n, make_policy(s, v).matrix)
        old = analyze(make_policy(s, v), truth_matrix=emp, initial=w)["mean"]["p_false_stop"]
        assert abs(measured[v] - old) > 6 * se, (v, measured[v], old, se)


def test_the_report_lists_the_tcn_tiers_model_differences():
    text = outside_ci_text("bank", 3)
    assert "clips the true status at ±3" in text and "not uniform after moves" in text
    assert "correlated" in text
    assert "Monte Carlo noise" in outside_ci_text("matrix", 3)
    assert "real-widths" in world_text({"status_moves": "real_widths_kernel",
                                        "actuation_sigma_mm": 0.0}, 3)


def test_a_study_writes_the_world_it_analysed(tmp_path, capsys):
    from twin.cli import main

    out = tmp_path / "m"
    rc = main(["study", "--quiet", "--perception", "matrix", "--trials", "20", "--out",
               str(out)])
    assert rc == 0, capsys.readouterr().err
    full = json.loads((out / "summary.json").read_text())
    assert full["analysis_world"] == {"status_moves": "shift", "actuation_sigma_mm": 0.0}
    assert "s ← clip(s + u, −3, 3)" in (out / "report.html").read_text()
