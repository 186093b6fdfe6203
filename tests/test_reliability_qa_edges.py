"""Edges of the memory module found in review: batches with one perception, ties of the
Bayes stop at the cap, replay past the iteration cap, 1-based counts rows, the γ ceiling under
actuation noise, and the row dedup behind the exact analysis."""

import json
import math
import warnings

import numpy as np
import pytest

from reliability import analysis
from reliability import filter as bf
from reliability.memory import BayesStopPolicy, MemoryModule, NoMemoryPolicy
from twin.cli import main

M = bf.matrix_from_counts(bf.STUDY_COUNTS)
EDGES = (-0.419, 0.419)  # the default scenario's M, mm


# --- a batch of beliefs with one perception ---------------------------------------------------
def test_update_of_a_batch_with_one_perception_restarts_its_zero_mass_rows():
    # z = 3 (R3) is impossible from a belief certain at L3: that row restarts, the other not.
    batch = np.array([np.eye(7)[0], np.full(7, 1 / 7)])
    post, zero = bf.update(batch, 3, M)
    assert zero.tolist() == [True, False]
    assert np.allclose(post[0], M[:, 6] / M[:, 6].sum())
    assert np.allclose(post[1], bf.update(batch[1], 3, M)[0])
    assert np.array_equal(post, bf.update(batch, np.array([3, 3]), M)[0])


def test_no_memory_step_gives_one_belief_per_row_of_a_batch():
    p = NoMemoryPolicy(M)
    belief, s_hat, gamma, zero = p.step(np.full((2, 7), 1 / 7), 0, 3)
    assert belief.shape == (2, 7) and np.array_equal(belief, np.tile(np.eye(7)[6], (2, 1)))
    assert s_hat.tolist() == [3, 3] and np.isnan(gamma).all() and zero.tolist() == [False] * 2
    # one action per belief says the batch size too
    assert p.step(np.full(7, 1 / 7), np.array([0, 1, 2]), 0)[0].shape == (3, 7)
    with pytest.raises(bf.FilterError, match="perceptions for beliefs of shape"):
        p.step(np.full((2, 7), 1 / 7), 0, np.array([1, 2, 3]))


def test_memory_module_step_of_a_batch_with_one_perception_and_zero_mass():
    p = MemoryModule(M)
    belief, s_hat, gamma, zero = p.step(np.array([np.eye(7)[0], np.full(7, 1 / 7)]), 0, 3)
    assert belief.shape == (2, 7) and zero.tolist() == [True, False]
    assert s_hat.tolist() == [3, 3] and np.all(gamma > 0.9)


# --- bayes_stop at the cap: a tie stops, as the threshold rule ----------------------------------
def test_bayes_stop_stops_at_the_cap_on_a_belief_exactly_at_gamma_target():
    # 1 - 0.999 is not 0.001 in floats: λ·(1 - b) with λ = 1/(1 - γ) rounded to 1 ± an ulp.
    # The stop cost is (1 - b)/(1 - γ) with the default λ: exactly 1 = μ here, a tie.
    p = BayesStopPolicy(M, gamma_target=0.999, max_iterations=10)
    b = np.array([0, 0, 0, 0.999, 0.001, 0, 0])
    assert p.stop_cost(b[3]) == p.no_stop_cost == 1.0
    assert MemoryModule(M, gamma_target=0.999).should_stop(0, b[3])  # the threshold rule
    assert p.should_stop(0, b[3], belief=b, iteration=9)
    b[3], b[4] = np.nextafter(0.999, 0), 1 - np.nextafter(0.999, 0)
    assert not p.should_stop(0, b[3], belief=b, iteration=9)


def test_bayes_stop_stops_on_a_tie_with_strokes_left():
    # Before the cap too a tie stops (reliability/README.md): certain of R3 at iteration 0 of
    # K = 2, a stop costs λ·(1 - P(M)) = 1 and another stroke 1 + E[min(stop, μ = 0)] = 1.
    p = BayesStopPolicy(M, max_iterations=2, false_stop_cost=1.0, no_stop_cost=0.0)
    b = np.eye(7)[6]
    assert p.stop_cost(b[3]) == 1.0 and p._continue_cost(b, 1) == 1.0
    assert p.stop_decision(b, 0) is True
    assert p.should_stop(3, 1.0, belief=b, iteration=0) is True
    assert p.should_stop(np.array([3]), np.array([1.0]), belief=b[None, :],
                         iteration=0).tolist() == [True]


@pytest.mark.parametrize("gamma", [0.999, 0.95, 0.9995])
def test_bayes_stop_never_stops_later_than_the_threshold_at_gamma_target(gamma):
    p = BayesStopPolicy(M, gamma_target=gamma, max_iterations=3)
    for it in range(3):
        b = np.zeros(7)
        b[3], b[2] = gamma, 1 - gamma
        assert p.should_stop(0, gamma, belief=b, iteration=it)


def test_exact_analysis_of_bayes_stop_and_the_threshold_agree_on_a_lone_stroke():
    # K = 1: both stop exactly when P(M) >= γ_target. With γ_target = the posterior of a first
    # perception of M (53/54 as the filter computes it) every z = 0 branch is a tie, which the
    # strict cap test refused (P(correct) 0 against 0.964).
    first = MemoryModule(M, max_iterations=1).step(bf.uniform_belief(3), 0, 0)[2]
    for gamma in (float(first), 0.9, 0.999):
        a = analysis.analyze(MemoryModule(M, gamma_target=gamma, max_iterations=1))
        b = analysis.analyze(BayesStopPolicy(M, gamma_target=gamma, max_iterations=1))
        for key in ("p_correct", "p_false_stop", "p_no_stop"):
            assert b["mean"][key] == pytest.approx(a["mean"][key], rel=1e-12, abs=1e-300)
    tie = analysis.analyze(BayesStopPolicy(M, gamma_target=float(first), max_iterations=1))
    assert tie["mean"]["p_correct"] > 0.1


def test_bayes_stop_monte_carlo_agrees_with_the_exact_analysis_on_the_tie():
    from reliability.algorithm1 import run_matrix_episodes, summarize

    first = float(MemoryModule(M, max_iterations=1).step(bf.uniform_belief(3), 0, 0)[2])
    p = BayesStopPolicy(M, gamma_target=first, max_iterations=1)
    exact = analysis.analyze(p)["per_status"][3]  # s0 = 0: stops iff z = 0
    sim = summarize(run_matrix_episodes(p, np.zeros(4000, dtype=np.int64),
                                        np.random.default_rng(5)))
    assert exact["p_correct"] == pytest.approx(53 / 55)
    assert abs(sim["p_correct_stop"] - exact["p_correct"]) < 4 * sim["se_correct_stop"] + 1e-9


# --- replay past the cap -------------------------------------------------------------------------
LOG = """test,iteration,action,perception
a,0,0,2
a,1,-2,1
a,2,-1,1
a,3,-1,0
a,4,0,0
b,0,0,0
b,1,0,0
"""


@pytest.mark.parametrize("policy, past_stops", [("with_memory", 0), ("without_memory", 1)])
def test_replay_counts_tests_logged_past_the_cap(tmp_path, capsys, policy, past_stops):
    log, out = tmp_path / "log.csv", tmp_path / "o.csv"
    log.write_text(LOG)
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--max-iter",
                 "3", "--policy", policy, "--json"]) == 0
    text = capsys.readouterr().out
    d = json.loads(text.strip().splitlines()[-1])
    assert d["tests_past_cap"] == 1 and d["stops_past_cap"] == past_stops
    assert d["past_cap_details"][0]["test"] == "a"
    assert d["past_cap_details"][0]["cap"] == 3
    assert d["past_cap_details"][0]["recorded_iterations"] == 5
    assert "1 test(s) logged past K = 3" in text
    assert d["rows"] == 7  # every row is still replayed
    # with the cap of the log's length nothing is flagged
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--max-iter",
                 "5", "--policy", policy, "--json", "--force"]) == 0
    text = capsys.readouterr().out
    assert json.loads(text.strip().splitlines()[-1])["tests_past_cap"] == 0
    assert "logged past" not in text


def test_replay_help_says_what_max_iter_does(capsys):
    with pytest.raises(SystemExit):
        main(["reliability", "replay", "--help"])
    assert "tests_past_cap" in capsys.readouterr().out


# --- counts rows are 1-based in every message ---------------------------------------------------
def test_an_all_zero_counts_row_is_named_1_based(tmp_path, capsys):
    rows = bf.STUDY_COUNTS.copy()
    rows[2] = 0  # the third line, true status -1
    f = tmp_path / "c.csv"
    f.write_text("\n".join(",".join(map(str, r)) for r in rows) + "\n")
    assert main(["reliability", "analyze", "--counts", str(f), "--max-iter", "2"]) == 2
    err = capsys.readouterr().err
    assert "row 3 (true status -1) is all zero" in err


def test_a_perception_matrix_row_not_summing_to_one_is_named_1_based():
    m = M.copy()
    m[0, 0] = 0.5
    with pytest.raises(bf.FilterError, match=r"row 1 \(true status -3\) sums to 0.5"):
        bf.validate_matrix(m)


# --- the γ ceiling under actuation noise --------------------------------------------------------
def _policy(sigma, gamma=0.999, name=MemoryModule):
    return name(M, gamma_target=gamma, kernel=bf.transition_kernel(3, 0.5, sigma, EDGES))


def test_gamma_ceiling_is_the_fixed_point_of_perceiving_m_without_a_move():
    assert analysis.gamma_ceiling(MemoryModule(M)) == 1.0  # σ = 0: γ tends to 1
    assert math.isnan(analysis.gamma_ceiling(_policy(0.1, name=NoMemoryPolicy)))
    p = _policy(0.1)
    c = analysis.gamma_ceiling(p)
    b = np.zeros(7)
    b[2:5] = [1 - c, c, 0]  # any belief: its fixed point is the same
    for _ in range(200):
        b = p.step(b, 0, 0)[0]
    assert b[3] == pytest.approx(c, abs=1e-12)
    assert 0.9985 < c < 0.999 < analysis.gamma_ceiling(_policy(0.05))


def test_analyze_warns_when_sigma_puts_gamma_target_out_of_reach(capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # σ = 0.05: no warning
        assert analysis.warn_gamma_ceiling(_policy(0.05), 0.05) > 0.999
    with pytest.warns(analysis.GammaCeilingWarning, match="9.5% of M's mass"):
        assert analysis.warn_gamma_ceiling(_policy(0.1), 0.1) < 0.999
    # the threshold rule only: bayes_stop weighs a stop below γ_target itself
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        analysis.warn_gamma_ceiling(_policy(0.1, name=BayesStopPolicy), 0.1)
    assert main(["reliability", "analyze", "--sigma", "0.1", "--max-iter", "2", "--json"]) == 0
    cap = capsys.readouterr()
    assert "ffc-twin: warning: actuation σ = 0.1 mm" in cap.err
    assert json.loads(cap.out.strip().splitlines()[-1])["gamma_ceiling"] < 0.999


# --- the row dedup of the analysis and the stop rule --------------------------------------------
def test_unique_rows_is_numpys_unique_to_the_bit():
    rng = np.random.default_rng(3)
    for trial in range(60):
        a = rng.integers(0, 3, size=(rng.integers(1, 300), rng.integers(1, 8))) / 2.0
        if trial % 3 == 0:
            a[rng.random(a.shape) < 0.3] = -0.0  # equal to 0.0, as for np.unique
        _, first, inv = np.unique(a, axis=0, return_index=True, return_inverse=True)
        f2, i2 = bf.unique_rows(a)
        assert np.array_equal(first, f2) and np.array_equal(inv.ravel(), i2)
    f, i = bf.unique_rows(np.zeros((0, 7)))
    assert f.size == 0 and i.size == 0
    with pytest.raises(bf.FilterError, match="2-D"):
        bf.unique_rows(np.zeros(3))


def test_huge_initial_weights_are_normalised_not_overflowed(capsys):
    # Weights near 1e308 once summed to inf: a distribution of zeros, refused under another name.
    assert main(["reliability", "analyze", "--initial", "1e308", "1e308", "1e308", "1", "1", "1",
                 "1", "--json"]) == 0
    huge = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert main(["reliability", "analyze", "--initial", "1", "1", "1", "0", "0", "0", "0",
                 "--json"]) == 0
    plain = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert huge["mean"] == pytest.approx(plain["mean"], rel=1e-9)
    assert plain["mean"]["p_false_stop"] > 0
