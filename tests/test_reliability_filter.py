"""The Bayes filter's pure functions: Eq. 1, Eq. 2, estimate, zero mass, kernel, bad input."""

import numpy as np
import pytest

from reliability import filter as bf

M = bf.matrix_from_counts(bf.STUDY_COUNTS)


def test_study_worked_check():
    # The study's logs, uniform prior: z = +2 -> γ = 0.964262, ŝ = +2; u = -2, z = 0 -> 0.99965.
    P = bf.uniform_belief(3)
    P, zero = bf.update(bf.shift(P, 0), 2, M)
    s, g = bf.estimate(P)
    assert (s, round(g, 6), zero) == (2, 0.964262, False)
    P, zero = bf.update(bf.shift(P, -2), 0, M)
    s, g = bf.estimate(P)
    assert (s, round(g, 5), zero) == (0, 0.99965, False)


def test_matrix_from_counts_rows_and_smoothing():
    assert np.allclose(M.sum(axis=1), 1)
    assert M[5, 5] == pytest.approx(52 / 53)
    assert M[0, 0] == 1.0
    Ms = bf.matrix_from_counts(bf.STUDY_COUNTS, alpha=1.0)
    assert Ms[0, 6] == pytest.approx(1 / 62) and np.all(Ms > 0)
    assert np.allclose(Ms.sum(axis=1), 1)
    c = np.asarray(bf.STUDY_COUNTS, dtype=float)
    assert bf.matrix_from_counts(c, alpha=2.5) == pytest.approx(
        (c + 2.5) / (c.sum(axis=1, keepdims=True) + 2.5 * 7))
    # A huge (finite) alpha is the uniform matrix, not an overflow to "row sums to 0".
    assert bf.matrix_from_counts(c, alpha=1e308) == pytest.approx(np.full((7, 7), 1 / 7))


def test_shift_is_eq1_and_drops_mass():
    P = np.arange(1, 8, dtype=float)
    out = bf.shift(P, 2)
    assert np.array_equal(out, [0, 0, 1, 2, 3, 4, 5])  # P̃(s) = P(s - u); 6, 7 pushed past +3
    assert np.array_equal(bf.shift(P, -3), [4, 5, 6, 7, 0, 0, 0])
    assert np.array_equal(bf.shift(P, 6), [0, 0, 0, 0, 0, 0, 1])


def test_batch_equals_single():
    rng = np.random.default_rng(3)
    P = rng.dirichlet(np.ones(7), size=300)
    P[:20] = np.eye(7)[rng.integers(0, 7, 20)]  # one-hot beliefs provoke zero mass
    u = rng.integers(-6, 7, 300)
    z = rng.integers(-3, 4, 300)
    Pb, zb = bf.update(bf.shift(P, u), z, M)
    sb, gb = bf.estimate(Pb)
    assert zb.any()
    for i in range(300):
        p1, z1 = bf.update(bf.shift(P[i], int(u[i])), int(z[i]), M)
        s1, g1 = bf.estimate(p1)
        assert np.array_equal(p1, Pb[i]) and z1 == zb[i] and s1 == sb[i] and g1 == gb[i]


def test_zero_mass_flagged_and_recovered_without_nan():
    P = np.zeros(7)
    P[6] = 1.0  # certain of R3
    out, zero = bf.update(P, -3, M)  # p(L3 | R3) = 0: impossible
    assert zero is True
    assert np.all(np.isfinite(out)) and out.sum() == pytest.approx(1)
    col = M[:, 0] / M[:, 0].sum()  # restart = the uniform prior's posterior given z
    assert np.allclose(out, col)
    # Everything shifted out of S: zero mass too.
    out, zero = bf.update(bf.shift(P, 1), 3, M)
    assert zero and np.allclose(out, M[:, 6] / M[:, 6].sum())
    # A perception column of zeros -> uniform.
    Mz = M.copy()
    Mz[:, 0] = 0
    Mz[:, 1] += M[:, 0]
    out, zero = bf.update(P, -3, Mz)
    assert zero and np.allclose(out, 1 / 7)


def test_tie_rule_lowest_status():
    s, g = bf.estimate(np.array([0, 0.4, 0, 0.2, 0, 0.4, 0]))
    assert (s, g) == (-2, 0.4)
    s, g = bf.estimate(np.array([[0, 0, 0, 0.5, 0.5, 0, 0]]))
    assert s[0] == 0 and g[0] == 0.5
    # An exact tie summed in another order lands a few ulps either way: still the lowest.
    # (The helper's α = 0.5 log (0,-2),(2,1),(0,0),(0,1) ended so; argmax picked by the bits.)
    a = 0.5 + 1.1e-16
    for P in ([0, 0, 0, 0.5, a, 0, 0], [0, 0, 0, a, 0.5, 0, 0]):
        s, g = bf.estimate(np.array(P))
        assert s == 0 and g == pytest.approx(0.5, rel=1e-15)
    s, _ = bf.estimate(np.array([[0, 0, 0, 0.5, a, 0, 0], [0, 0, 0, 0.49, 0.51, 0, 0]]))
    assert s.tolist() == [0, 1]  # a real difference is no tie
    # the filter's own recursion on that log (boundary clip): an exact tie of 0 and +1, read 0
    M = bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5)
    P = bf.uniform_belief(3)
    for u, z in [(0, -2), (2, 1), (0, 0), (0, 1)]:
        P = bf.update(bf.shift_clipped(P, u), z, M)[0]
    assert P[3] == pytest.approx(P[4], rel=1e-14) and bf.estimate(P)[0] == 0


def test_kernel_sigma_zero_is_eq1():
    T = bf.transition_kernel(3, 0.5, 0.0)
    rng = np.random.default_rng(0)
    P = rng.dirichlet(np.ones(7), size=50)
    for u in range(-6, 7):
        assert np.allclose(bf.predict(P, u, T), bf.shift(P, u))
        assert np.allclose(bf.predict(P[0], u, T), bf.shift(P[0], u))
    Tc = bf.transition_kernel(3, 0.5, 0.0, clip=True)
    assert np.allclose(Tc.sum(axis=2), 1)
    assert Tc[6 + 2, 6, 6] == 1.0  # R3 moved right stays R3 (clipped)


def test_kernel_with_sigma_spreads_symmetrically():
    T = bf.transition_kernel(3, 0.5, 0.2)
    assert np.all(T.sum(axis=2) <= 1 + 1e-12)
    K0 = T[6]  # u = 0
    assert K0[3, 3] < 1 and K0[3, 2] == pytest.approx(K0[3, 4]) and K0[3, 2] > 0.05
    # Monte Carlo of the same model: offset uniform in M, move 0 ± N(0, 0.2).
    rng = np.random.default_rng(1)
    e = rng.uniform(-0.25, 0.25, 200_000) + rng.normal(0, 0.2, 200_000)
    assert np.mean(np.abs(e) <= 0.25) == pytest.approx(K0[3, 3], abs=0.005)
    Tc = bf.transition_kernel(3, 0.5, 0.2, clip=True)
    assert np.allclose(Tc.sum(axis=2), 1)
    # A wider M (edges) changes the region of status 0.
    Tw = bf.transition_kernel(3, 0.5, 0.0, edges_mm=[-0.5, 0.5])
    assert Tw[6 + 1, 3, 4] == pytest.approx(0.5)  # half of M moved by δ is still in M


@pytest.mark.parametrize("counts, match", [
    (np.ones((7, 6)), "square"),
    (np.ones((6, 6)), "2n\\+1"),
    (np.where(np.eye(7) > 0, 5, 0) - np.eye(7, k=1), "negative"),
    (np.vstack([np.zeros((1, 7)), np.ones((6, 7))]), "row 1 .*true status -3.*all zero"),
])
def test_bad_counts(counts, match):
    with pytest.raises(bf.FilterError, match=match):
        bf.matrix_from_counts(counts)


def test_zero_row_is_fine_when_smoothed():
    c = np.vstack([np.zeros((1, 7)), np.ones((6, 7))])
    assert np.allclose(bf.matrix_from_counts(c, alpha=0.5)[0], 1 / 7)


def test_bad_perception_and_action():
    P = bf.uniform_belief(3)
    with pytest.raises(bf.FilterError, match="z = 4"):
        bf.update(P, 4, M)
    with pytest.raises(bf.FilterError, match="z = -5"):
        bf.update(np.tile(P, (2, 1)), np.array([0, -5]), M)
    with pytest.raises(bf.FilterError, match="u = 7"):
        bf.shift(P, 7)
    with pytest.raises(bf.FilterError, match="u = -9"):
        bf.shift(np.tile(P, (2, 1)), np.array([0, -9]))
    with pytest.raises(bf.FilterError, match="integer"):
        bf.shift(P, 1.5)
    with pytest.raises(bf.FilterError, match="alpha"):
        bf.matrix_from_counts(bf.STUDY_COUNTS, alpha=-1)


@pytest.mark.parametrize("fn", [lambda P: bf.shift(P, 1), lambda P: bf.update(P, 0, M),
                                lambda P: bf.estimate(P), lambda P: bf.predict(P, 1),
                                lambda P: bf.shift_clipped(P, 1)])
@pytest.mark.parametrize("bad", [np.nan, -0.1])
def test_bad_beliefs_are_errors_not_a_restart(fn, bad):
    """A NaN or negative belief is bad input: a FilterError, never the zero-mass restart that
    an impossible perception legitimately gets (an infinite entry: next test)."""
    P = bf.uniform_belief(3)
    P[2] = bad
    batch = np.tile(bf.uniform_belief(3), (4, 1))
    batch[3, 5] = bad
    for b in (P, batch):
        with pytest.raises(bf.FilterError, match="finite and >= 0"):
            fn(b)


def test_update_refuses_an_infinite_belief_and_a_bad_matrix():
    P = bf.uniform_belief(3)
    P[1] = np.inf
    with pytest.raises(bf.FilterError, match="finite"):
        bf.update(P, 0, M)
    bad = M.copy()
    bad[0, 0] = 5.0
    with pytest.raises(bf.FilterError, match="probabilities in"):
        bf.update(bf.uniform_belief(3), 0, bad)
    with pytest.raises(bf.FilterError, match="probabilities in"):
        bf.update(bf.uniform_belief(3), 0, -M)
    with pytest.raises(bf.FilterError, match="scalar"):
        bf.estimate(0.5)


def test_validate_matrix_names_a_non_finite_entry_and_holds_rows_to_1e_6():
    """NaN passes every range comparison (NaN < 0 and |NaN - 1| > tol are False): only the
    finiteness check stops it, and JSON's NaN literal reads into an export's probabilities."""
    m = M.copy()
    m[0, 1] = np.nan
    with pytest.raises(bf.FilterError, match=r"row 1 \(true status -3\), column 2 "
                                             r"\(perceived -2\) is nan"):
        bf.validate_matrix(m)
    m = M.copy()
    m[4, 6] = np.inf
    with pytest.raises(bf.FilterError, match=r"row 5 \(true status \+1\), column 7"):
        bf.validate_matrix(m)
    m = M.copy()
    m[0, 0] -= 0.005  # a rounded export, 0.5 % short
    with pytest.raises(bf.FilterError, match=r"row 1 \(true status -3\) sums to 0.995"):
        bf.validate_matrix(m)
    m = M.copy()
    m[0, 0] -= 1e-9  # float rounding of a row-normalised matrix is not an error
    assert np.array_equal(bf.validate_matrix(m), m)


def test_matrix_episodes_take_a_generator_or_a_seed():
    from reliability.algorithm1 import run_matrix_episodes
    from reliability.memory import make_policy

    pol = make_policy("with_memory", M)
    a = run_matrix_episodes(pol, [0, 2, -3], 7)
    b = run_matrix_episodes(pol, [0, 2, -3], np.random.default_rng(7))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    for rng in (None, -1, 1.5):
        with pytest.raises(bf.FilterError, match="integer seed"):
            run_matrix_episodes(pol, [0], rng)


def test_predict_batch_with_a_kernel_equals_one_belief_at_a_time():
    # σ > 0: T[u] is not symmetric (nor a permutation), so a batch that contracted the wrong
    # axis of T (Σ_s P(s) T(s|s', u) instead of T(s'|s, u)) would differ from the scalar path.
    T = bf.transition_kernel(3, 0.5, 0.15)
    rng = np.random.default_rng(12)
    P = rng.dirichlet(np.ones(7), size=200)
    u = rng.integers(-6, 7, 200)
    out = bf.predict(P, u, T)
    assert out.shape == (200, 7)
    for i in range(200):
        assert np.allclose(out[i], bf.predict(P[i], int(u[i]), T), rtol=1e-12, atol=1e-15), i
    # ... and the scalar path is P̃(s') = Σ_s P(s) T[u + 2n][s, s'] (filter.predict's docstring)
    i = 7
    hand = [sum(P[i, s] * T[u[i] + 6, s, t] for s in range(7)) for t in range(7)]
    assert np.allclose(out[i], hand, rtol=1e-12, atol=1e-15)
