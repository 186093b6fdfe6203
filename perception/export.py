"""The perception probability matrix p(z|s) for the memory module (the study's Table 2).

File format (JSON): {"statuses": [-3..3], "counts": [[7x7 ints]], "probabilities": [[7x7]],
"n_series": N, "model": "...", "model_sha256": the fingerprint of the weights it describes
(`perception.model.weights_fingerprint`), "in_training_split": how many of the N series the
model trained on (`perception export`; > 0: an optimistic p(z|s),
`perception.selection.training_overlap_note`; null: not known, the model folder holding no
split.json of its weights), ...}; rows =
true status s, columns = perceived status z, each
probability row sums to 1 (counts / row total, optionally with additive smoothing).
"""

import json
from pathlib import Path

import numpy as np


class MatrixError(ValueError):
    """A p(z|s) file or confusion matrix that cannot be used; names the file and field."""


def perception_matrix(confusion, *, model: str = "", smoothing: float = 0.0, **extra) -> dict:
    """The p(z|s) document from a confusion matrix (rows true, columns perceived).

    `smoothing` adds that many pseudo-counts to every cell before normalising (0 = the
    empirical frequencies, as in the study; at most `reliability.memory.MAX_COUNT`, what the
    memory reads). A true status with no series is an error unless smoothing > 0 (its row
    would be undefined).
    """
    counts = np.asarray(confusion)
    if counts.ndim != 2 or counts.shape[0] != counts.shape[1] or counts.shape[0] % 2 != 1:
        raise MatrixError(f"confusion must be a square odd-sized matrix, got shape {counts.shape}")
    if (counts < 0).any() or not np.allclose(counts, np.round(counts)):
        raise MatrixError("confusion counts must be non-negative integers")
    from reliability.memory import MAX_COUNT

    # (the memory's reader refuses more: beyond it a row's sum loses the counts, near 1e308
    # it overflows into an all-zero row; compared, not math.isfinite'd, which overflows on an
    # integer of 400 digits; NaN fails the comparison)
    if not 0 <= smoothing <= MAX_COUNT:
        raise MatrixError(f"smoothing must be a number in [0, {MAX_COUNT:.0e}], got "
                          f"{smoothing}")
    counts = np.round(counts).astype(np.int64)
    n = counts.shape[0] // 2
    statuses = list(range(-n, n + 1))
    rows = counts.sum(axis=1)
    empty = [statuses[i] for i in np.flatnonzero(rows == 0)]
    if empty and smoothing == 0:
        raise MatrixError(f"no series with true status {empty}: p(z|s) undefined for that row "
                          "(evaluate on a set holding every status, or use smoothing > 0)")
    smoothed = counts + smoothing
    probs = smoothed / smoothed.sum(axis=1, keepdims=True)
    doc = {
        "statuses": statuses,
        "counts": counts.tolist(),
        "probabilities": probs.tolist(),
        "n_series": int(counts.sum()),
        "model": str(model),
        "smoothing": float(smoothing),
    }
    doc.update(extra)
    return doc


def write_matrix(doc: dict, path) -> Path:
    """`path` holds the p(z|s) document whole, or stays as it was (a full disk once left an
    empty file that the memory then refused, and --force lost the old one)."""
    from twin.cli_common import write_atomic

    path = Path(path)
    write_atomic(path, json.dumps(doc, indent=1) + "\n")
    return path


def load_matrix(path) -> dict:
    """Read and check a p(z|s) file: statuses -n..n, square counts/probabilities, rows sum 1."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        from perception.data import path_note

        raise MatrixError(f"{path}: perception matrix file not found{path_note(path)}") \
            from None
    except json.JSONDecodeError as e:
        raise MatrixError(f"{path}:{e.lineno}: invalid JSON: {e.msg}") from None
    if not isinstance(doc, dict):
        raise MatrixError(f"{path}: expected a JSON object")
    for key in ("statuses", "probabilities"):
        if key not in doc:
            raise MatrixError(f"{path}: missing field `{key}`")
    statuses = doc["statuses"]
    k = len(statuses)
    n = k // 2
    if k % 2 != 1 or statuses != list(range(-n, n + 1)):
        raise MatrixError(f"{path}: `statuses` must be [-n..n], got {statuses}")
    probs = np.asarray(doc["probabilities"], dtype=np.float64)
    if probs.shape != (k, k):
        raise MatrixError(f"{path}: `probabilities` must be {k}x{k}, got shape {probs.shape}")
    if not np.isfinite(probs).all() or (probs < 0).any():
        raise MatrixError(f"{path}: `probabilities` must be finite and >= 0")
    sums = probs.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1) > 1e-6)
    if bad.size:
        raise MatrixError(f"{path}: `probabilities` row for status {statuses[bad[0]]} sums to "
                          f"{sums[bad[0]]:.6g}, not 1")
    if "counts" in doc:
        counts = np.asarray(doc["counts"])
        if counts.shape != (k, k):
            raise MatrixError(f"{path}: `counts` must be {k}x{k}, got shape {counts.shape}")
    return doc
