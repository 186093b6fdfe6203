"""Error regions of the study (its Fig. 4B): offsets in mm ↔ status s ∈ {-n..n}.

The insertable middle region M = [P_L, P_R] (mm, lateral offset of the FFC centre from the slot
centre, + = right = world +x) is a property of the geometry (found by bisection in the twin, as
the study did on the rig). Beyond the nearer edge, |s| = k for errors in ((k-1)·δ, k·δ]; the sign
follows the published labels (L3..R3 = -3..3): left of P_L is negative, right of P_R positive.
Offsets beyond n·δ of an edge keep |s| = n here (`clip=True`), or report n+1, n+2, ... unclipped.
"""

import math

import numpy as np


def status_of_offset(offset_mm, edges_mm, width_mm: float, n: int, clip: bool = True):
    """Status of one offset or an array of offsets (mm). Edges count as insertable."""
    e = np.asarray(offset_mm, dtype=float)
    p_l, p_r = float(edges_mm[0]), float(edges_mm[1])
    if not p_l <= p_r:
        raise ValueError(f"region edges must satisfy P_L <= P_R, got {edges_mm}")
    if width_mm <= 0:
        raise ValueError(f"region width must be > 0 mm, got {width_mm}")
    if np.any(~np.isfinite(e)):
        raise ValueError("offset must be finite")
    right = np.ceil((e - p_r) / width_mm - 1e-12)
    left = -np.ceil((p_l - e) / width_mm - 1e-12)
    s = np.where(e > p_r, right, np.where(e < p_l, left, 0.0)).astype(int)
    if clip:
        s = np.clip(s, -n, n)
    return int(s) if s.ndim == 0 else s


def region_interval(status: int, edges_mm, width_mm: float):
    """Offset interval (lo, hi) in mm of a status; M is closed, the others half-open outward."""
    p_l, p_r = float(edges_mm[0]), float(edges_mm[1])
    if status == 0:
        return p_l, p_r
    if status > 0:
        return p_r + (status - 1) * width_mm, p_r + status * width_mm
    k = -status
    return p_l - k * width_mm, p_l - (k - 1) * width_mm


def offset_range(edges_mm, margin_mm: float):
    """The study's initial-offset range I_e = [P_L - margin, P_R + margin] (mm)."""
    if not (math.isfinite(margin_mm) and margin_mm >= 0):
        raise ValueError(f"offset margin must be finite and >= 0 mm, got {margin_mm}")
    return float(edges_mm[0]) - margin_mm, float(edges_mm[1]) + margin_mm
