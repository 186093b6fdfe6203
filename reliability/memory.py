"""Policies of Algorithm 1 behind one small protocol: the study's memory module, its no-memory
baseline, and a Bayes-optimal stopping rule.

A policy is driven the same way by the matrix tier (`reliability.algorithm1`), the exact analysis
(`reliability.analysis`), the `MemorySystem` LeafSystem and the study runner:

    b = policy.initial_belief()
    u = 0
    for i in range(policy.max_iterations):
        ...insert, perceive z...
        b, s_hat, gamma, zero_mass = policy.step(b, u, z)   # shift by u, then update with z
        if policy.should_stop(s_hat, gamma, belief=b, iteration=i): break
        u = policy.next_action(s_hat, belief=b)

`step`, `next_action` and `should_stop` accept one belief or a batch (B, 2n+1) with arrays of u, z,
ŝ, γ. `iteration` is 0-based (the iteration whose stroke was just perceived).
"""

import json
import math
import re
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from reliability import filter as bf


@runtime_checkable
class Policy(Protocol):
    name: str
    n: int
    max_iterations: int

    def initial_belief(self, batch=None) -> np.ndarray: ...

    def step(self, belief, u, z): ...

    def next_action(self, s_hat, belief=None): ...

    def should_stop(self, s_hat, gamma, belief=None, iteration=None): ...


def _check_gamma(gamma_target):
    if not (isinstance(gamma_target, (int, float, np.floating)) and 0.0 < gamma_target < 1.0):
        raise bf.FilterError(f"gamma_target = {gamma_target!r} must lie in (0, 1)")


def _check_k(max_iterations):
    if not (isinstance(max_iterations, (int, np.integer)) and max_iterations >= 1):
        raise bf.FilterError(f"max_iterations = {max_iterations!r} must be an integer >= 1")


class MemoryModule:
    """The study's memory module: Bayes filter, u = -ŝ, stop when ŝ = 0 and γ >= γ_target.

    `kernel` (from `filter.transition_kernel`) replaces the pure shift of Eq. 1 when the actions
    carry a lateral positioning error. `next_action` is -ŝ, which lies in -n..n because ŝ does.
    """

    name = "with_memory"

    def __init__(self, matrix, gamma_target: float = 0.999, max_iterations: int = 10,
                 n: int = 3, kernel=None, name=None, boundary: str = "drop"):
        self.matrix = bf.validate_matrix(matrix)
        if self.matrix.shape[0] != 2 * n + 1:
            raise bf.FilterError(
                f"perception matrix is {self.matrix.shape[0]}x{self.matrix.shape[0]} but n = {n} "
                f"needs {2 * n + 1}x{2 * n + 1}")
        _check_gamma(gamma_target)
        _check_k(max_iterations)
        self.n = int(n)
        self.gamma_target = float(gamma_target)
        self.max_iterations = int(max_iterations)
        if kernel is not None and kernel.shape != (4 * n + 1, 2 * n + 1, 2 * n + 1):
            raise bf.FilterError(f"transition kernel shape {kernel.shape} does not fit n = {n}")
        self.kernel = kernel
        if boundary not in bf.BOUNDARIES:
            raise bf.FilterError(f"boundary = {boundary!r} must be one of {bf.BOUNDARIES}")
        self.boundary = boundary
        if name is not None:
            self.name = name

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_scenario(cls, scenario, **kwargs):
        """Settings from `scenario.memory` and `scenario.regions` (the study's counts by default)."""
        m, r = scenario.memory, scenario.regions
        if m.boundary not in bf.BOUNDARIES:
            raise bf.FilterError(f"scenario field `memory.boundary` = {m.boundary!r}: must be "
                                 f"one of {bf.BOUNDARIES}")
        matrix = matrix_from_config(m, r.n)
        kernel = None
        if m.actuation_sigma_mm > 0:
            kernel = bf.transition_kernel(r.n, r.width_mm, m.actuation_sigma_mm, r.edges_mm,
                                          clip=m.boundary == "clip")
        return cls(matrix, gamma_target=m.gamma_target, max_iterations=m.max_iterations, n=r.n,
                   kernel=kernel, boundary=m.boundary, **kwargs)

    # -- the protocol ------------------------------------------------------------------------
    def initial_belief(self, batch=None) -> np.ndarray:
        return bf.uniform_belief(self.n, batch)

    def step(self, belief, u, z):
        """Shift by the executed action u, update with the perception z: (P, ŝ, γ, zero_mass)."""
        predicted = bf.predict(belief, u, self.kernel, self.boundary)
        post, zero = bf.update(predicted, z, self.matrix)
        s_hat, gamma = bf.estimate(post)
        return post, s_hat, gamma, zero

    def next_action(self, s_hat, belief=None):
        s = np.asarray(s_hat)
        if s.ndim == 0:
            return -int(s)
        return -s.astype(np.int64)

    def should_stop(self, s_hat, gamma, belief=None, iteration=None):
        s, g = np.asarray(s_hat), np.asarray(gamma)
        stop = (s == 0) & (g >= self.gamma_target)
        return bool(stop) if stop.ndim == 0 else stop

    def describe(self) -> dict:
        return {"policy": self.name, "gamma_target": self.gamma_target,
                "max_iterations": self.max_iterations, "n": self.n,
                "actuation_kernel": self.kernel is not None, "boundary": self.boundary}


class NoMemoryPolicy(MemoryModule):
    """The study's baseline: ŝ = z, γ = nan, u = -z, stop at the first z = 0.

    Its "belief" is the one-hot vector at z (so a belief output still means something).
    """

    name = "without_memory"

    def step(self, belief, u, z):
        za = bf._check_perceptions(z, self.n)
        ua = bf._check_actions(u, self.n)
        size = 2 * self.n + 1
        b = np.asarray(belief)
        # Batch sizes the inputs state: a (B, 2n+1) belief, one action per belief.
        batch = {x.shape[0] for x, batched in ((b, b.ndim == 2), (ua, ua.ndim == 1)) if batched}
        if za.ndim == 0 and batch:
            # One perception for a batch (as MemoryModule.step takes it): one per belief.
            za = np.full(min(batch), int(za))
        if batch and (za.ndim != 1 or batch != {za.shape[0]}):
            raise bf.FilterError(f"{za.shape} perceptions for beliefs of shape {b.shape} and "
                                 f"actions of shape {ua.shape}")
        if za.ndim == 0:
            out = np.zeros(size)
            out[int(za) + self.n] = 1.0
            return out, int(za), math.nan, False
        out = np.zeros((za.shape[0], size))
        out[np.arange(za.shape[0]), za + self.n] = 1.0
        return out, za.copy(), np.full(za.shape[0], np.nan), np.zeros(za.shape[0], dtype=bool)

    def should_stop(self, s_hat, gamma, belief=None, iteration=None):
        s = np.asarray(s_hat)
        return bool(s == 0) if s.ndim == 0 else (s == 0)


_SHARED_MEMOS: dict = {}


class BayesStopPolicy(MemoryModule):
    """Bayes-optimal stopping for the memory module's greedy actuator (a finite-horizon POMDP).

    The filter and the action u = -ŝ are the study's. The stop rule is not a fixed threshold:
    after each stroke it compares, under the filter's own model (p(z|s), Eq. 1 or the kernel),
    the expected cost of stopping now, λ·(1 - P(M)), with that of inserting again, 1 + E_z[V],
    where V is the optimal cost-to-go with the strokes left before the cap K. At the cap the
    choice is stop (λ·(1 - P(M))) or give up (μ, a "no stop"). Costs: one insertion = 1, a false
    stop = λ (default 1/(1 - γ_target), so a lone last stroke stops exactly at γ_target), a no
    stop = μ (default 1). Solved exactly by dynamic programming over the perception tree; branches
    whose probability is below `prune` (1e-12) are left out of the expectation (their share of any
    cost is < prune·(K + λ + μ)).
    """

    name = "bayes_stop"

    def __init__(self, matrix, gamma_target: float = 0.999, max_iterations: int = 10,
                 n: int = 3, kernel=None, name=None, boundary: str = "drop",
                 false_stop_cost=None, no_stop_cost: float = 1.0, prune: float = 1e-12):
        super().__init__(matrix, gamma_target, max_iterations, n, kernel, name, boundary)
        lam = 1.0 / (1.0 - self.gamma_target) if false_stop_cost is None else false_stop_cost
        if not (math.isfinite(lam) and lam > 0):
            raise bf.FilterError(f"false_stop_cost = {lam!r} must be a finite number > 0")
        if not (math.isfinite(no_stop_cost) and no_stop_cost >= 0):
            raise bf.FilterError(f"no_stop_cost = {no_stop_cost!r} must be a finite number >= 0")
        self.false_stop_cost = float(lam)
        # λ·(1 - P(M)) as (1 - P(M))/(1 - γ_target) when λ is the default: λ = 1/(1 - γ) is
        # rounded, so λ·(1 - P(M)) at P(M) = γ_target is 1 only to an ulp. The quotient is 1
        # exactly there and monotone (1 - P(M) is exact for P(M) >= 1/2), so at the cap
        # P(M) >= γ_target <=> stop cost <= μ = 1, the threshold rule's own test.
        self._stop_divisor = 1.0 - self.gamma_target if false_stop_cost is None else None
        self.no_stop_cost = float(no_stop_cost)
        self.prune = float(prune)
        # Continue costs are a pure function of the model, the costs and the (rounded) belief:
        # policies built alike (one per study unit, say) share them within the process. Only
        # decisions' own roots are kept, each computed from its key's belief: an entry does
        # not depend on what the process decided before (an inner node's value, pruned
        # relative to another root, would have: a stop could then depend on the unit order,
        # and so on the number of workers). The price, measured: `reliability analyze --policy
        # bayes_stop --sigma 0.1` 144 s against 86 s with inner nodes kept; at σ = 0 (the
        # default) a decision takes ~5 ms either way.
        key = (self.matrix.tobytes(), self.false_stop_cost, self._stop_divisor,
               self.no_stop_cost, self.prune,
               self.max_iterations, self.boundary,
               None if self.kernel is None else np.asarray(self.kernel).tobytes())
        self._memo = _SHARED_MEMOS.setdefault(key, {})

    def describe(self) -> dict:
        d = super().describe()
        d.update(false_stop_cost=self.false_stop_cost, no_stop_cost=self.no_stop_cost)
        return d

    def stop_cost(self, p_m):
        """The expected cost of stopping now, λ·(1 - P(M)), for P(M) (a number or an array)."""
        miss = 1.0 - np.asarray(p_m, dtype=float)
        if self._stop_divisor is not None:
            return miss / self._stop_divisor
        return self.false_stop_cost * miss

    @staticmethod
    def _key(belief, remaining):
        return (remaining, np.round(np.asarray(belief, dtype=float), 12).tobytes())

    def _continue_cost(self, belief, remaining):
        """1 + E_z[V_{remaining-1}(b')] for one belief, strokes `remaining` >= 1 left.

        The tree is expanded level by level (level j: beliefs after j more strokes); equal
        beliefs of a level are merged, so its size is the number of distinct beliefs.
        """
        b = np.asarray(belief, dtype=float)[None, :]
        w = np.ones(1)
        levels = []
        for _depth in range(remaining):
            s_hat, _ = bf.estimate(b)
            pred = bf.predict(b, -s_hat, self.kernel, self.boundary)
            mass = pred.sum(axis=1, keepdims=True)
            pred = np.where(mass > 0, pred / np.where(mass > 0, mass, 1.0), 0.0)
            pz = pred @ self.matrix  # (N, S): predictive p(z | history)
            parent, zi = np.nonzero((pz * w[:, None]) > self.prune)
            p = pz[parent, zi]
            child = pred[parent] * self.matrix.T[zi] / p[:, None]
            first, inv = bf.unique_rows(np.round(child, 12))
            child_u = child[first]
            w_u = np.bincount(inv, weights=w[parent] * p, minlength=first.size)
            levels.append((parent, p, inv, child_u, w_u))
            b, w = child_u, w_u
            if b.shape[0] == 0:
                break
        # Back up: at the cap the choice is stop or give up, above it min(stop, continue).
        value = None
        for depth in range(len(levels) - 1, -1, -1):
            parent, p, inv, child_u, w_u = levels[depth]
            stop = self.stop_cost(child_u[:, self.n])
            left = remaining - depth - 1  # strokes left after this child's stroke
            if left == 0:
                v = np.minimum(stop, self.no_stop_cost)
            elif value is None:  # the tree ended early (every branch pruned): stop is the bound
                v = stop
            else:
                v = np.minimum(stop, value)
            n_parent = 1 if depth == 0 else levels[depth - 1][3].shape[0]
            tot = np.bincount(parent, weights=p, minlength=n_parent)
            acc = np.bincount(parent, weights=p * v[inv], minlength=n_parent)
            # Renormalise over the kept branches (pruned ones carry < prune of the mass).
            value = 1.0 + np.where(tot > 0, acc / np.where(tot > 0, tot, 1.0), 0.0)
        return float(value[0]) if value is not None else 1.0 + self.no_stop_cost

    def stop_decision(self, belief, iteration) -> bool:
        remaining = self.max_iterations - int(iteration) - 1
        b = np.asarray(belief, dtype=float)
        stop_cost = float(self.stop_cost(b[self.n]))
        if remaining <= 0:
            # A tie stops (as `stop_cost <= cont` below): with the default costs, exactly when
            # P(M) >= γ_target, the threshold rule's own test.
            return bool(stop_cost <= self.no_stop_cost)
        key = self._key(b, remaining)
        cont = self._memo.get(key)
        if cont is None:  # (from the key's belief: equal keys, equal costs, whichever came first)
            cont = self._continue_cost(np.frombuffer(key[1]), remaining)
            self._memo[key] = cont
        return bool(stop_cost <= cont)

    def should_stop(self, s_hat, gamma, belief=None, iteration=None):
        if belief is None or iteration is None:
            raise bf.FilterError("bayes_stop needs the belief and the iteration to decide a stop")
        b = np.asarray(belief, dtype=float)
        if b.ndim == 1:
            return self.stop_decision(b, iteration)
        if b.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        it = np.broadcast_to(np.asarray(iteration), (b.shape[0],))
        # A batch repeats few distinct beliefs: decide each (belief, iteration) once.
        key = np.concatenate([it[:, None].astype(float), np.round(b, 12)], axis=1)
        first, inv = bf.unique_rows(key)
        decided = np.array([self.stop_decision(b[i], it[i]) for i in first], dtype=bool)
        return decided[inv]


POLICIES = {
    "with_memory": MemoryModule,
    "without_memory": NoMemoryPolicy,
    "bayes_stop": BayesStopPolicy,
}


def make_policy(name: str, matrix, **kwargs):
    """A policy by name (POLICIES); kwargs go to its constructor."""
    if name not in POLICIES:
        raise bf.FilterError(f"unknown policy {name!r} (known: {', '.join(POLICIES)})")
    return POLICIES[name](matrix, **kwargs)


def policy_from_scenario(name: str, scenario, **kwargs):
    """A policy by name with the settings of `scenario.memory` / `scenario.regions`."""
    if name not in POLICIES:
        raise bf.FilterError(f"unknown policy {name!r} (known: {', '.join(POLICIES)})")
    return POLICIES[name].from_scenario(scenario, **kwargs)


# --- perception counts files ------------------------------------------------------------------
# Keys a counts JSON may hold: what the project writes with counts or probabilities in it —
# `perception export`'s document (and its --json line), `perception evaluate --json`'s line and
# `perception train`'s validation_confusion.json (whose "confusion" is the same counts). Any
# other key is refused: a misspelt "alpha" or "smoothing" would otherwise be ignored in silence.
# (`in_training_split`: how many of the counted series the model trained on, which the memory
# does not read; `perception.selection` warns of an optimistic p(z|s) where it is > 0.)
_EXPORT_KEYS = {"statuses", "counts", "probabilities", "n_series", "model", "smoothing",
                "accuracy", "source", "data", "split", "out", "best_epoch", "member_accuracy",
                "model_sha256", "in_training_split"}
_EVALUATE_KEYS = {"n", "accuracy", "confusion", "repaired_nan", "statuses", "per_class_accuracy",
                  "per_class_precision", "per_class_f1", "macro_f1", "padded", "duplicates_dropped", "identical_files",
                  "identical_label_conflicts", "by_session", "misclassified", "model", "split",
                  "in_training_split", "sessions_not_trained_on"}


class _DuplicateKey(ValueError):
    pass


def _no_duplicate_keys(pairs):
    seen = {}
    for key, value in pairs:
        if key in seen:
            raise _DuplicateKey(repr(key))
        seen[key] = value
    return seen


def read_counts_text(path) -> str:
    """The text of the counts file `path`, as `load_counts_file` (and `perception.selection`'s
    notes on it) read it: UTF-8, with or without a BOM (an editor's "UTF-8 with BOM"), of a
    regular file (symlinks followed), which os.stat checks before it is opened (a FIFO blocked
    the open for ever). Errors name the file: FileNotFoundError (nothing there),
    IsADirectoryError (a folder), FilterError (another kind of file, a path the system cannot
    follow, a symlink loop say, or text that is no UTF-8)."""
    import codecs

    from perception.data import FileProblem, path_note, regular_file_stat

    p = Path(path)
    give = "give a perception export JSON or a CSV of counts"
    try:
        there = regular_file_stat(p) is not None
    except FileProblem as e:
        if e.is_folder:
            raise IsADirectoryError(f"counts file {p} is a folder ({give})") from None
        # (mode None, a symlink loop say: worded as the CLI words an OSError of a path)
        raise bf.FilterError(f"{p}: {e.text}" if e.mode is None
                             else f"counts file {p}: {e.text}: {give}") from None
    except ValueError:  # (os.stat's "embedded null byte")
        raise bf.FilterError(f"counts file {str(p)!r}: holds a NUL character, which no path "
                             "can") from None
    if not there:
        raise FileNotFoundError(f"counts file not found: {p}{path_note(p)}") from None
    raw = p.read_bytes()
    start = len(codecs.BOM_UTF8) if raw.startswith(codecs.BOM_UTF8) else 0
    try:
        return raw[start:].decode("utf-8")
    except UnicodeDecodeError as e:  # (at the file's byte, the BOM counted)
        raise bf.FilterError(f"{p}: not UTF-8 text ({e.reason} at byte {start + e.start}): not "
                             "a counts file") from None


def _counts_json(text: str, p: Path):
    """The JSON value of counts file `p`'s `text`; FilterError naming the file and line where
    it is no JSON, or holds a key twice. Lines end at \r\n, \r or \n, as the CSV's
    (`perception.data.split_lines`): json numbers its lines by \n alone, and a CR-only file's every error was
    on "line 1" (a raw CR is JSON whitespace, or invalid inside a string either way)."""
    try:
        return json.loads(text.replace("\r\n", "\n").replace("\r", "\n"),
                          object_pairs_hook=_no_duplicate_keys)
    except RecursionError:  # (json's parser recurses per level: 200,000 '[' was a traceback)
        raise bf.FilterError(f"{p}: nested too deeply to be a counts file") from None
    except json.JSONDecodeError as e:
        raise bf.FilterError(f"{p}: line {e.lineno}: not valid JSON ({e.msg})") from None
    except _DuplicateKey as e:
        raise bf.FilterError(f"{p}: key {e} given twice (JSON keeps only the last: which "
                             "matrix was meant?)") from None
    except ValueError:
        # json reads an integer through int(), which refuses more than
        # sys.get_int_max_str_digits() (4300) digits: far beyond any count (MAX_COUNT).
        import sys

        raise bf.FilterError(f"{p}: a number of more than {sys.get_int_max_str_digits()} "
                             "digits: not a counts file") from None


def read_counts_document(path):
    """The JSON value of the counts file `path` (a dict for an export; any JSON value), read
    as `load_counts_file` reads it (`read_counts_text`; a key given twice refused): the one
    reader of the document for the memory and for `perception.selection`'s notes on it (which
    once parsed it on their own, without the BOM: a file the memory used was unreadable to
    them, and their warnings were dropped). Errors as `read_counts_text`'s, and FilterError for
    text that is no JSON (a CSV of counts)."""
    return _counts_json(read_counts_text(path), Path(path))


def load_counts_file(path, n: int = 3):
    r"""(matrix_source, kind) from a `perception export` JSON or a plain (2n+1)² CSV of counts.

    Returns ("counts", array) or ("probabilities", array); errors name the file and the line.
    Counts must be whole numbers >= 0. An export's own `smoothing` (the pseudo-counts it added
    to every cell of its probabilities) is applied to its counts, so the memory reads the
    matrix the file states (memory.alpha then adds its own on top); a file whose counts and
    probabilities disagree is refused. The file is read by `read_counts_text` (a regular file,
    UTF-8 with or without a BOM); a CSV's lines end at \r\n, \r or \n.
    """
    p = Path(path)
    text = read_counts_text(p)
    size = 2 * n + 1
    if p.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        data = _counts_json(text, p)
        if not isinstance(data, dict):
            raise bf.FilterError(f"{p}: expected a JSON object with 'counts' or 'probabilities'")
        if data.get("counts") is not None and data.get("confusion") is not None and \
                data["counts"] != data["confusion"]:
            raise bf.FilterError(f"{p}: 'counts' and 'confusion' (the same counts under "
                                 "`perception evaluate`'s name) disagree")
        unknown = sorted(set(data) - _EXPORT_KEYS - _EVALUATE_KEYS)
        if unknown:
            raise bf.FilterError(f"{p}: unknown key(s) {unknown} (a counts file holds "
                                 "`perception export`'s keys: counts, probabilities, statuses, "
                                 "smoothing, ...; memory settings go in the scenario)")
        seen = data.get("in_training_split")
        if seen is not None and (isinstance(seen, bool) or not isinstance(seen, int)
                                 or seen < 0):
            # (a value that is no count would hide the warning of an optimistic p(z|s))
            raise bf.FilterError(f"{p}: 'in_training_split' = {bf.short_repr(seen)} must be a "
                                 "whole number >= 0 (how many of the counted series the model "
                                 "trained on)")
        statuses = data.get("statuses")
        if statuses is not None and (not isinstance(statuses, list)
                                     or statuses != list(range(-n, n + 1))):
            raise bf.FilterError(f"{p}: 'statuses' = {statuses} must be {list(range(-n, n + 1))}")
        smoothing = data.get("smoothing", 0.0)
        # Bounded as the counts are (it is added to every one): 1e308 would overflow a row's sum.
        # (Compared, not math.isfinite'd: that overflows on a JSON integer of 400 digits; NaN
        # and inf fail the comparison.)
        if isinstance(smoothing, bool) or not isinstance(smoothing, (int, float)) or \
                not 0 <= smoothing <= MAX_COUNT:
            raise bf.FilterError(f"{p}: 'smoothing' = {bf.short_repr(smoothing)} must be a "
                                 f"number in [0, {MAX_COUNT:.0e}] (pseudo-counts added to every "
                                 "count)")
        probs = data.get("probabilities")
        # "confusion" is `perception evaluate`'s name for the same counts (rows = true status).
        for key in ("counts", "confusion"):
            if data.get(key) is not None:
                counts = _counts_of(data[key], f"{p}: '{key}'", size)
                if probs is not None:
                    stated = _matrix_of(probs, f"{p}: 'probabilities'", size)
                    smoothed = counts + smoothing
                    rows = smoothed.sum(axis=1, keepdims=True)
                    with np.errstate(invalid="ignore", divide="ignore"):
                        implied = smoothed / rows
                    if not np.allclose(np.where(rows > 0, implied, stated), stated, atol=1e-6):
                        raise bf.FilterError(
                            f"{p}: its '{key}' and 'probabilities' disagree (the probabilities "
                            f"are not the counts + smoothing {smoothing:g}, row-normalised)")
                return "counts", counts + smoothing
        if probs is not None:
            return "probabilities", _matrix_of(probs, f"{p}: 'probabilities'", size)
        raise bf.FilterError(f"{p}: has neither 'counts' (or 'confusion') nor 'probabilities'")
    # The series loader's number syntax: float() alone also takes "7_2" and full-width digits.
    from perception.data import parse_number, split_lines

    rows = []
    # (lines end at \r\n, \r or \n, the series' and index's rule: str.splitlines also broke
    # at a form feed a comment held)
    for lineno, line in enumerate(split_lines(text), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in line.replace(";", ",").split(",")]
        try:
            rows.append([parse_number(c) for c in cells])
        except ValueError:
            if not rows and lineno == 1 and not _NUMBERS_ONLY.fullmatch(line.strip()) and \
                    not any(_loose_number(c) for c in cells):
                continue  # a header line (a "7_2" in it makes it a garbled first row)
            raise bf.FilterError(f"{p}: line {lineno}: not a row of comma-separated numbers: "
                                 f"{line!r}") from None
        if len(rows[-1]) != size:
            raise bf.FilterError(
                f"{p}: line {lineno}: {len(rows[-1])} values, expected {size} (2n+1, n = {n})")
    return "counts", _counts_of(rows, str(p), size)


# A line of numbers separated by blanks is a mis-separated row, not a header.
_NUMBERS_ONLY = re.compile(r"[-+0-9.eE]+(?:\s+[-+0-9.eE]+)+")


def _loose_number(cell: str) -> bool:
    """A cell float() reads that the strict parser refuses ("7_2", full-width digits)."""
    from perception.data import parse_number

    try:
        float(cell)
    except ValueError:
        return False
    try:
        parse_number(cell)
    except ValueError:
        return True
    return False


# Counts are whole numbers as float64 holds them exactly (2^53 ~ 9e15); beyond, a row's sum
# loses the units and, near 1e308, overflows.
MAX_COUNT = 1e15


def _counts_of(value, where, size):
    """A square counts matrix of whole numbers >= 0 (a probability or a `true` where counts
    belong changes every figure)."""
    arr = _matrix_of(value, where, size, what="counts")
    finite = np.isfinite(arr)
    if (np.abs(arr[finite]) > MAX_COUNT).any():
        # the largest finite one: an inf beside it is named by its own check
        raise bf.FilterError(f"{where}: a count of {np.abs(arr[finite]).max():.3g}: counts "
                             f"are series read, at most {MAX_COUNT:.0e}")
    if finite.all() and (arr >= 0).all() and not np.allclose(arr, np.round(arr)):
        raise bf.FilterError(f"{where}: counts must be whole numbers (how many series were read "
                             "as each status); probabilities go under 'probabilities'")
    return arr


def _matrix_of(value, where, size, what: str = "values"):
    # JSON numbers only: "10" (a string) or true (a bool) where a number belongs is a file
    # written wrongly, which numpy would quietly convert.
    cells = np.ravel(np.asarray(value, dtype=object)) if isinstance(value, list) else [value]
    for v in cells:
        if isinstance(v, bool):
            raise bf.FilterError(f"{where}: {what} must be numbers, got true/false")
        if isinstance(v, str):
            raise bf.FilterError(f"{where}: {what} must be numbers, got the string {v!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except OverflowError:  # a JSON integer beyond float64 (10**400)
        raise bf.FilterError(f"{where}: a number too large for a {what} matrix") from None
    except (TypeError, ValueError):
        raise bf.FilterError(f"{where}: not a numeric matrix") from None
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise bf.FilterError(f"{where}: must be a square matrix, got shape {arr.shape}")
    if arr.shape[0] != size:
        raise bf.FilterError(f"{where}: is {arr.shape[0]}x{arr.shape[0]}, expected {size}x{size}")
    return arr


def matrix_from_file(path, alpha: float = 0.0, n: int = 3) -> np.ndarray:
    kind, arr = load_counts_file(path, n)
    try:
        if kind == "counts":
            return bf.matrix_from_counts(arr, alpha)
        if alpha > 0:
            raise bf.FilterError("alpha > 0 needs counts, the file gives only probabilities")
        return bf.validate_matrix(arr)
    except bf.FilterError as e:
        raise bf.FilterError(f"{path}: {e}") from None


# How `matrix_from_config` leads an error of the memory's counts file (twin.controller
# rewords it where the file is the perception model's own export, not the user's field).
COUNTS_FIELD_PREFIX = "memory.counts_file: "


def matrix_from_config(memory_config, n: int) -> np.ndarray:
    """p(z|s) for a MemoryConfig: its counts_file, else the study's counts, smoothed by alpha."""
    if memory_config.counts_file:
        try:
            return matrix_from_file(memory_config.counts_file, memory_config.alpha, n)
        except (OSError, bf.FilterError) as e:  # (the scenario's field, not only the file)
            raise type(e)(f"{COUNTS_FIELD_PREFIX}{e}") from None
    if n != 3:
        raise bf.FilterError(
            f"regions.n = {n} but the study's counts are 7x7: set memory.counts_file")
    return bf.matrix_from_counts(bf.STUDY_COUNTS, memory_config.alpha)
