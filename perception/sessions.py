"""Per-session label-transition matrices: one physical scale for the TCN, one label map per session.

The published recordings' labels are measured from each session's own reference edges, and the
same label means a different force level from one session to the next (default model card:
a session held out whole is perceived at 51-100 %, 77 % on average). With `TrainConfig.session_transitions` the
TCN's softmax p(c|x) is trained through a learned row-stochastic matrix per recording session
(`perception.data.session_of`): p(label | x, s) = sum_c p(c|x) T_s[c, label] (a noise-adaptation
layer, Goldberger & Ben-Reuven 2017, one per session). The session with the most training series
is the anchor (T = identity), so the TCN's classes are on its scale; each other session learns
its own map. At inference the series' session picks its T; a session not trained on (or no
session given: a live stroke without the scenario's `perception.session`) reads on the anchor's
scale.
"""

import collections

import numpy as np
import torch
from torch import nn

# Initial logits of T_s: 4 * I gives rows with ~0.9 on the diagonal (near the identity, so the
# TCN first learns as plain training would, then the sessions' shifts move off-diagonal).
INIT_LOGIT = 4.0
# Added to q before the log: keeps the loss finite where a mapped probability underflows.
LOG_EPS = 1e-8


class SessionTransitions:
    """The trainable matrices of the sessions in `sessions` (one entry per training series)."""

    def __init__(self, sessions, n_classes: int):
        counts = collections.Counter(sessions)
        if not counts:
            raise ValueError("session transitions need at least one training series")
        self.names = sorted(counts)
        # Most series first, then the name: a deterministic anchor.
        self.anchor = min(self.names, key=lambda s: (-counts[s], s))
        self.n_classes = n_classes
        self._index = {s: i for i, s in enumerate(self.names)}
        eye = torch.eye(n_classes)
        self.logits = nn.Parameter(INIT_LOGIT * eye.repeat(len(self.names), 1, 1))
        self._anchor_mask = torch.tensor([s == self.anchor for s in self.names])[:, None, None]

    def index(self, sessions) -> torch.Tensor:
        """Row of each series' session; -1 (identity) for a session not trained on."""
        return torch.tensor([self._index.get(s, -1) for s in sessions], dtype=torch.long)

    def matrices(self) -> torch.Tensor:
        """(S, C, C) row-stochastic T_s, the anchor's the identity."""
        eye = torch.eye(self.n_classes)
        return torch.where(self._anchor_mask, eye, torch.softmax(self.logits, dim=2))

    def log_probs(self, logits: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """log p(label | x, s) for TCN `logits` (N, C) and session rows `index` (N,)."""
        t = torch.cat([self.matrices(), torch.eye(self.n_classes)[None]])
        rows = torch.where(index < 0, len(self.names), index)
        q = torch.bmm(torch.softmax(logits, dim=1)[:, None, :], t[rows]).squeeze(1)
        return torch.log(q + LOG_EPS)

    def to_dict(self) -> dict:
        """JSON-able {"anchor", "transitions": {session: C x C rows}} (anchor left out)."""
        with torch.no_grad():
            m = self.matrices().numpy().astype(float)
        return {"anchor": self.anchor,
                "transitions": {s: m[i].tolist() for i, s in enumerate(self.names)
                                if s != self.anchor}}


def check_transitions(doc, n_classes: int, where: str) -> dict:
    """`doc` (a `to_dict` result) validated: C x C finite non-negative rows summing to 1."""
    if not isinstance(doc, dict) or not isinstance(doc.get("transitions"), dict):
        raise ValueError(f"{where}: expected {{'anchor': ..., 'transitions': {{session: "
                         "matrix}}}}")
    for name, m in doc["transitions"].items():
        a = np.asarray(m, dtype=float)
        if a.shape != (n_classes, n_classes) or not np.isfinite(a).all() or (a < 0).any() \
                or not np.allclose(a.sum(1), 1.0, atol=1e-5):
            raise ValueError(f"{where}: session {name!r}: not a {n_classes}x{n_classes} "
                             "row-stochastic matrix")
    anchor = doc.get("anchor")
    if not isinstance(anchor, str) or not anchor or anchor in doc["transitions"]:
        raise ValueError(f"{where}: 'anchor' = {anchor!r}: expected the name of the session "
                         "whose scale the TCN's classes are on (one without a map of its own)")
    return doc


def apply(probs: np.ndarray, doc: dict | None, sessions) -> np.ndarray:
    """Map (N, C) class probabilities to each series' session labels (`doc` None or a session
    it does not list: unchanged, the anchor's scale)."""
    if doc is None or sessions is None:
        return probs
    out = np.array(probs, dtype=np.float64, copy=True)
    names = np.asarray(sessions, dtype=object)
    for name, m in doc["transitions"].items():
        rows = np.flatnonzero(names == name)
        if rows.size:
            out[rows] = out[rows] @ np.asarray(m, dtype=np.float64)
    return out
