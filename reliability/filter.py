"""The memory module's discrete Bayes filter (the study's Eq. 1 and Eq. 2), pure numpy.

Statuses S = {-n..n} are stored at indices 0..2n (index = status + n); a belief is an array whose
last axis has 2n+1 entries, either one belief (1-D) or a batch (B, 2n+1). Actions u are in units
of the region width δ: the FFC moves by u·δ along +x, so status s becomes s + u (CONTRIBUTING.md).

The perception matrix M has M[s, z] = p(z | s), rows = true status, columns = perceived status,
both in the order -n..n (the study's L3..R3).

Rules decided here (the study leaves them open):
- ties in argmax: the *lowest* status index wins (the most negative status), which is what a
  plain `argmax`/`list.index(max(...))` script does on exact ties; entries within `TIE_RTOL`
  (1e-12) relative of the largest count as tied, so a tie computed in another order (a few ulps
  apart) is broken the same way;
- zero mass (every p(z|s)·P̃(s) = 0, which the study's script turns into a division by zero): the
  event is flagged and the belief restarts from the normalised likelihood column p(z|·), i.e. the
  posterior of a uniform prior given this one perception; if that column is all zero too, the belief
  becomes uniform. No NaN ever leaves `update`.
"""

import math

import numpy as np
from scipy.special import ndtr

# The study's confusion counts behind its Table 2 (the perception distribution matrix p(z|s)):
# 383 series, 55 per true region and 53 for R2 (52/53 = 0.9811). Its Table 1 (385 test series,
# 55 per region) is a different confusion. Rows = true status L3..R3, columns = perceived status
# L3..R3.
STUDY_COUNTS = np.array(
    [
        [55, 0, 0, 0, 0, 0, 0],
        [1, 53, 1, 0, 0, 0, 0],
        [0, 1, 54, 0, 0, 0, 0],
        [0, 0, 1, 53, 1, 0, 0],
        [0, 0, 0, 1, 53, 1, 0],
        [0, 0, 0, 0, 1, 52, 0],
        [0, 0, 0, 0, 0, 1, 54],
    ],
    dtype=np.int64,
)


class FilterError(ValueError):
    """A bad matrix, belief, perception or action; the message names the value."""


def short_repr(value) -> str:
    """repr of a value read from a file, cut short for a message (a JSON integer of 400 digits
    would fill the screen)."""
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:20]}... ({len(text)} characters)"


def n_of(size: int) -> int:
    """n from the number of statuses 2n+1."""
    if size < 3 or size % 2 != 1:
        raise FilterError(f"a belief needs 2n+1 >= 3 entries (odd), got {size}")
    return (size - 1) // 2


def matrix_from_counts(counts, alpha: float = 0.0) -> np.ndarray:
    """p(z|s) from confusion counts (rows = true status), with additive smoothing α.

    P[s, z] = (C[s, z] + α) / (Σ_z' C[s, z'] + α·S). α = 0 reproduces the study's matrix exactly.
    """
    try:
        c = np.asarray(counts, dtype=float)
    except (TypeError, ValueError) as e:
        raise FilterError(f"confusion counts are not a numeric matrix: {e}") from None
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise FilterError(f"confusion counts must be a square matrix, got shape {c.shape}")
    n = n_of(c.shape[0])

    def cell(bad):  # by status and by position (row r is a CSV's line r + 1, 1-based)
        return (f"confusion count of true status {bad[0] - n:+d}, perceived {bad[1] - n:+d} "
                f"(row {bad[0] + 1}, column {bad[1] + 1})")

    if not np.all(np.isfinite(c)):
        bad = np.argwhere(~np.isfinite(c))[0]
        raise FilterError(f"{cell(bad)} = {c[tuple(bad)]} is not finite")
    if np.any(c < 0):
        bad = np.argwhere(c < 0)[0]
        raise FilterError(f"{cell(bad)} = {c[tuple(bad)]:g} is negative")
    if not (isinstance(alpha, (int, float, np.floating)) and math.isfinite(alpha) and alpha >= 0):
        raise FilterError(f"smoothing alpha = {alpha!r} must be a finite number >= 0")
    with np.errstate(over="ignore"):  # a sum beyond float64: divided through below
        sums = c.sum(axis=1)
    if alpha == 0 and np.any(sums <= 0):
        row = int(np.argmax(sums <= 0))
        raise FilterError(  # 1-based, as cell() (a CSV's line row + 1)
            f"confusion counts row {row + 1} (true status {row - n:+d}) is all zero: "
            "p(z|s) undefined (give alpha > 0 to smooth it)")
    if not math.isfinite(alpha * c.shape[1] + float(sums.max())):
        # A row's sum overflows: the same ratio with each row divided through by k, the larger
        # of alpha and its largest count (only here: it rounds differently). k > 0 (alpha = 0:
        # an all-zero row was refused above), and every term is then <= 1, so nothing
        # overflows (dividing by alpha alone did, and by alpha = 0 gave NaN).
        k = np.maximum(c.max(axis=1, keepdims=True), alpha)
        scaled, a = c / k, alpha / k
        return (scaled + a) / (scaled.sum(axis=1, keepdims=True) + a * c.shape[1])
    return (c + alpha) / (sums[:, None] + alpha * c.shape[1])


def validate_matrix(M) -> np.ndarray:
    """Check a probability matrix p(z|s): square, 2n+1, entries in [0, 1], rows summing to 1."""
    m = np.asarray(M, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise FilterError(f"perception matrix must be square, got shape {m.shape}")
    n = n_of(m.shape[0])
    off = np.argwhere(~np.isfinite(m) | (m < 0) | (m > 1 + 1e-12))  # (NaN compares False)
    if off.size:
        i, j = (int(k) for k in off[0])
        raise FilterError(f"perception matrix entries must be probabilities in [0, 1]: row "
                          f"{i + 1} (true status {i - n:+d}), column {j + 1} (perceived "
                          f"{j - n:+d}) is {m[i, j]:g}")
    sums = m.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1) > 1e-6)
    if bad.size:
        raise FilterError(f"perception matrix row {bad[0] + 1} (true status "
                          f"{bad[0] - n:+d}) sums to {sums[bad[0]]:.6g}, not 1")
    return m


def uniform_belief(n: int, batch=None) -> np.ndarray:
    """The uniform prior over -n..n; shape (2n+1,) or (batch, 2n+1)."""
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise FilterError(f"n = {n!r} must be an integer >= 1")
    size = 2 * int(n) + 1
    shape = (size,) if batch is None else (int(batch), size)
    return np.full(shape, 1.0 / size)


def _check_actions(u, n: int) -> np.ndarray:
    ua = np.asarray(u)
    if ua.dtype.kind == "f":
        if not np.all(np.isfinite(ua)) or np.any(ua != np.round(ua)):
            bad = ua[~(np.isfinite(ua) & (ua == np.round(np.nan_to_num(ua))))].ravel()[0]
            raise FilterError(f"action u = {bad.item()!r} must be an integer number of regions δ")
        ua = ua.astype(np.int64)
    elif ua.dtype.kind not in "iu":
        raise FilterError(f"action u = {u!r} must be an integer number of regions δ")
    if np.any(np.abs(ua) > 2 * n):
        bad = ua[np.abs(ua) > 2 * n].ravel()[0]
        raise FilterError(f"action u = {int(bad)} is beyond ±2n = ±{2 * n} regions")
    return ua.astype(np.int64)


def _check_perceptions(z, n: int) -> np.ndarray:
    za = np.asarray(z)
    if za.dtype.kind == "f":
        ok = np.isfinite(za) & (za == np.round(np.nan_to_num(za)))
        if not np.all(ok):
            raise FilterError(f"perception z = {za[~ok].ravel()[0].item()!r} is not an integer "
                              "status")
        za = za.astype(np.int64)
    elif za.dtype.kind not in "iu":
        raise FilterError(f"perception z = {z!r} is not an integer status")
    if np.any(np.abs(za) > n):
        bad = za[np.abs(za) > n].ravel()[0]
        raise FilterError(f"perception z = {int(bad)} is outside the statuses -{n}..{n}")
    return za.astype(np.int64)


def _check_belief(P) -> np.ndarray:
    """P as a float array of beliefs (last axis = the 2n+1 statuses): finite and non-negative,
    else FilterError. A NaN belief would otherwise pass for an impossible perception and
    restart silently (zero mass)."""
    P = np.asarray(P, dtype=float)
    if P.ndim < 1:
        raise FilterError(f"a belief is an array of 2n+1 entries, got the scalar {P!r}")
    # One reduction: min() propagates NaN, so this refuses NaN and negative entries (update
    # also refuses an infinite total); the filter is memory-bound, a second pass costs ~20 %.
    if P.size and not P.min() >= 0:
        raise FilterError("belief entries must be finite and >= 0 (got NaN or a negative "
                          "value)")
    return P


def shift(P, u, n: int = None) -> np.ndarray:
    """Eq. 1: P̃(s) = P(s - u) where s - u ∈ S, else 0; the mass pushed past ±n is dropped.

    `u` is one int or one per belief of the batch. The result is *not* renormalised (as in the
    study; `update` normalises).
    """
    P = _check_belief(P)
    size = P.shape[-1]
    n = n_of(size) if n is None else int(n)
    if size != 2 * n + 1:
        raise FilterError(f"belief has {size} entries, expected 2n+1 = {2 * n + 1}")
    ua = _check_actions(u, n)
    if ua.ndim == 0:
        u0 = int(ua)
        out = np.zeros_like(P)
        if u0 >= 0:
            out[..., u0:] = P[..., : size - u0]
        else:
            out[..., : size + u0] = P[..., -u0:]
        return out
    if P.ndim != 2 or ua.shape != (P.shape[0],):
        raise FilterError(f"{ua.shape} actions for beliefs of shape {P.shape}")
    # Gather from a zero-padded copy: entry s of row b reads P[b, s - u_b] or a pad zero.
    pad = min(int(np.abs(ua).max(initial=0)), size)
    B, width = P.shape[0], size + 2 * pad
    padded = np.zeros((B, width))
    padded[:, pad: pad + size] = P
    start = np.arange(B) * width + pad - np.clip(ua, -pad, pad)
    return padded.ravel()[start[:, None] + np.arange(size)[None, :]]


def shift_clipped(P, u, n: int = None) -> np.ndarray:
    """Eq. 1 with the mass pushed past ±n kept at ±n instead of dropped.

    This is the physical truth of the matrix tier (an offset beyond n·δ is still labelled ±n,
    twin.regions), so a filter using it is consistent with that world; the study drops the mass.
    """
    P = np.asarray(P, dtype=float)
    out = shift(P, u, n)
    ua = np.asarray(u)
    lost = np.einsum("...s->...", P) - np.einsum("...s->...", out)
    out[..., -1] += np.where(ua > 0, lost, 0.0)
    out[..., 0] += np.where(ua < 0, lost, 0.0)
    return out


BOUNDARIES = ("drop", "clip")


def predict(P, u, kernel=None, boundary: str = "drop") -> np.ndarray:
    """The action's update of the belief: Eq. 1 without a kernel, else P̃(s') = Σ_s P(s)T(s'|s,u).

    `kernel` is the (4n+1, S, S) array of `transition_kernel` (index u + 2n); without one,
    `boundary` "drop" is the study's Eq. 1 and "clip" is `shift_clipped`.
    """
    if kernel is None:
        if boundary == "drop":
            return shift(P, u)
        if boundary == "clip":
            return shift_clipped(P, u)
        raise FilterError(f"boundary = {boundary!r} must be one of {BOUNDARIES}")
    P = _check_belief(P)
    n = n_of(P.shape[-1])
    if kernel.shape != (4 * n + 1, 2 * n + 1, 2 * n + 1):
        raise FilterError(f"transition kernel shape {kernel.shape} does not fit n = {n}")
    ua = _check_actions(u, n)
    if ua.ndim == 0:
        return P @ kernel[int(ua) + 2 * n]
    return np.einsum("bs,bst->bt", P, kernel[ua + 2 * n])


def update(P_tilde, z, M):
    """Eq. 2: P'(s) ∝ p(z|s)·P̃(s). Returns (P', zero_mass) (bool or bool array).

    Zero mass (the perception is impossible under P̃) restarts from the normalised column
    p(z|·), or the uniform belief where that column is zero too (module docstring).
    """
    P = _check_belief(P_tilde)
    M = validate_matrix(M)
    size = P.shape[-1]
    if M.shape != (size, size):
        raise FilterError(f"perception matrix shape {M.shape} does not fit beliefs of {size}")
    n = n_of(size)
    za = _check_perceptions(z, n)
    if za.ndim != 0 and (P.ndim != 2 or za.shape != (P.shape[0],)):
        raise FilterError(f"{za.shape} perceptions for beliefs of shape {P.shape}")
    with np.errstate(invalid="ignore"):  # inf · 0 = NaN: refused just below, not warned
        if za.ndim == 0:
            unnorm = P * M[:, int(za) + n]
        else:
            unnorm = np.take(M.T, za + n, axis=0)  # (B, S) likelihood rows, then in place
            np.multiply(P, unnorm, out=unnorm)
        # einsum and in-place division: a 1e6-row reduction without the temporaries of sum().
        total = np.einsum("...s->...", unnorm)[..., None]
    if not np.isfinite(total).all():
        raise FilterError("belief entries must be finite (an infinite entry)")
    zero = ~(total > 0)
    if P.ndim == 1:
        if not zero[0]:
            return unnorm / total, False
        return _restart(M[:, int(za) + n]), True
    zero = zero[..., 0]
    if not zero.any():
        unnorm /= total
        return unnorm, zero
    total[zero] = 1.0
    unnorm /= total
    # One perception for the whole batch (a scalar z): every zero-mass row restarts alike.
    like = M[:, int(za) + n] if za.ndim == 0 else M.T[za[zero] + n]
    unnorm[zero] = _restart(like)
    return unnorm, zero


def unique_rows(a):
    """(first, inverse) of the distinct rows of a 2-D float array, as `np.unique(a, axis=0,
    return_index=True, return_inverse=True)` gives them (rows in lexicographic order, `first`
    the first occurrence of each, `a[first][inverse] == a`), the same arrays to the bit.

    np.unique sorts the rows as structured records, about 6x slower than this lexsort (a
    bayes_stop decision at α = 1, K = 10 spent 8 of its 10 s there, on levels of 1.5e6 rows;
    2 s with this).
    """
    a = np.asarray(a)
    if a.ndim != 2:
        raise FilterError(f"unique_rows needs a 2-D array, got shape {a.shape}")
    if a.shape[0] == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    order = np.lexsort(a.T[::-1])  # stable: equal rows keep their order, the first leads
    rows = a[order]
    new = np.empty(a.shape[0], dtype=bool)
    new[0] = True
    np.any(rows[1:] != rows[:-1], axis=1, out=new[1:])
    inverse = np.empty(a.shape[0], dtype=np.intp)
    inverse[order] = np.cumsum(new) - 1
    return order[new], inverse


def _restart(like):
    """The zero-mass recovery: the normalised likelihood p(z|·), uniform where it is all zero."""
    like = np.asarray(like, dtype=float)
    tot = like.sum(axis=-1, keepdims=True)
    return np.where(tot > 0, like / np.where(tot > 0, tot, 1.0), 1.0 / like.shape[-1])


# Entries within this relative distance of the largest count as tied: an exact tie computed in
# another order differs in its last bits, and argmax alone then picked either status (the exact
# analysis and a hand recursion disagreed on ~4 % of the mass from s0 = -2 at α = 0.5).
TIE_RTOL = 1e-12


def estimate(P):
    """(ŝ, γ): ŝ = argmax P as a status -n..n (ties, to `TIE_RTOL` relative: the lowest status
    wins), γ = P[ŝ]."""
    P = _check_belief(P)
    n = n_of(P.shape[-1])
    top = P.max(axis=-1, keepdims=True)
    idx = np.argmax(P >= top * (1.0 - TIE_RTOL), axis=-1)
    if P.ndim == 1:
        return int(idx) - n, float(P[idx])
    if P.ndim == 2:
        return idx - n, P[np.arange(P.shape[0]), idx]
    gamma = np.take_along_axis(P, idx[..., None], axis=-1)[..., 0]
    return idx - n, gamma


def _g(x):
    """∫Φ: G(x) = xΦ(x) + φ(x), so ∫_a^b Φ(c - e) de = G(c - a) - G(c - b)."""
    return x * ndtr(x) + np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)


def _interval_integral(c_minus_lo, c_minus_hi, sigma):
    """∫ over e in [lo, hi] of Φ((c - e)/σ) de, from c - lo and c - hi."""
    return sigma * (_g(c_minus_lo / sigma) - _g(c_minus_hi / sigma))


def transition_kernel(n: int, width_mm: float, sigma_mm: float, edges_mm=None,
                      clip: bool = False) -> np.ndarray:
    """T[u + 2n, s, s'] = P(status s' after action u | status s), for u in -2n..2n.

    The offset is uniform within region s (M = [P_L, P_R], the others δ wide: twin.regions),
    the action moves it by u·δ + ε with ε ~ N(0, σ²) (the arm's lateral positioning error, mm).
    The probability of landing beyond ±n is dropped (rows sum to < 1, like Eq. 1) unless
    `clip`, which adds it to ±n (offsets past n·δ are labelled ±n; the status then forgets how
    far past, where a continuous offset remembers: reliability/README.md).
    σ = 0 with M as wide as δ gives exactly Eq. 1; with a wider M (the default 0.838 mm) the
    σ → 0 limit is not Eq. 1: the memory and the matrix tier use the plain shift at σ = 0, the
    study's analysis of its TCN tiers (continuous offsets) this kernel at σ = 0
    (`studies.tiers.analysis_truth_kernel`).
    """
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise FilterError(f"n = {n!r} must be an integer >= 1")
    if not (math.isfinite(width_mm) and width_mm > 0):
        raise FilterError(f"region width = {width_mm!r} mm must be > 0")
    if not (math.isfinite(sigma_mm) and sigma_mm >= 0):
        raise FilterError(f"actuation sigma = {sigma_mm!r} mm must be >= 0")
    if edges_mm is None:
        edges_mm = (-width_mm / 2, width_mm / 2)
    p_l, p_r = float(edges_mm[0]), float(edges_mm[1])
    if not p_l <= p_r:
        raise FilterError(f"region edges {list(edges_mm)} must satisfy P_L <= P_R")
    size = 2 * n + 1
    statuses = np.arange(-n, n + 1)
    lo = np.where(statuses > 0, p_r + (statuses - 1) * width_mm,
                  np.where(statuses < 0, p_l + statuses * width_mm, p_l))
    hi = np.where(statuses > 0, p_r + statuses * width_mm,
                  np.where(statuses < 0, p_l + (statuses + 1) * width_mm, p_r))
    if clip:
        lo_t, hi_t = lo.copy(), hi.copy()
        lo_t[0], hi_t[-1] = -np.inf, np.inf
    else:
        lo_t, hi_t = lo, hi
    T = np.zeros((4 * n + 1, size, size))
    for k, u in enumerate(range(-2 * n, 2 * n + 1)):
        a = lo + u * width_mm  # source interval after the nominal move, (S,)
        b = hi + u * width_mm
        length = b - a
        if sigma_mm == 0:
            # Overlap fraction of the moved source interval with each target interval.
            ov = np.clip(np.minimum(b[:, None], hi_t[None, :])
                         - np.maximum(a[:, None], lo_t[None, :]), 0, None)
            if np.any(length == 0):
                # A point-like M (P_L = P_R): the mass goes where the point lands.
                pt = a[length == 0]
                inside = (pt[:, None] >= lo_t[None, :]) & (pt[:, None] <= hi_t[None, :])
                first = np.argmax(inside, axis=1)
                row = np.zeros((pt.size, size))
                row[np.arange(pt.size), first] = inside.any(axis=1)
                ov[length == 0] = row
                length = np.where(length == 0, 1.0, length)
            T[k] = ov / length[:, None]
        else:
            # P(lo_t <= e + ε < hi_t) averaged over e uniform in [a, b].
            T[k] = np.clip(_cdf_avg(hi_t, a, b, sigma_mm) - _cdf_avg(lo_t, a, b, sigma_mm),
                           0.0, 1.0)
    return T


def _cdf_avg(c, a, b, sigma):
    """(S, S): mean over e uniform in [a_i, b_i] of Φ((c_j - e)/σ); a point where a_i = b_i."""
    size = a.size
    length = b - a
    c = np.broadcast_to(c[None, :], (size, size))
    with np.errstate(invalid="ignore"):
        val = np.where(length[:, None] > 0,
                       _interval_integral(c - a[:, None], c - b[:, None], sigma)
                       / np.where(length > 0, length, 1.0)[:, None],
                       ndtr((c - a[:, None]) / sigma))
    return np.where(np.isposinf(c), 1.0, np.where(np.isneginf(c), 0.0, val))
