"""`PerceptionSystem`: the TCN classifier as a Drake LeafSystem, run once per completed stroke.

Input `tactile.stroke` (abstract `twin.ports.StrokeSeries`, counts (T, 3); any other value is a
TypeError at the first poll); outputs
`perception.status` = [stroke_seq, z] (z in -n..n; seq 0 = no stroke classified yet) and
`perception.probabilities` = p(class) for statuses -n..n (zeros before the first stroke).

`session` (scenario `perception.session`): the recording session whose labels a model trained
with session transitions (the session among its training data) reports the strokes in;
"" = its anchor session's scale. A session the model has no map for is an error at construction.

Event-driven by the stroke's sequence number: a periodic discrete update (every `poll_period`
s, default 10 ms = 10 plant steps; the scenario refuses less than one) compares the stroke's seq
with the last classified one and runs the TCN only when it increased; otherwise it reports "did
nothing". So the network runs once per completed stroke and never per physics step, at the cost
of one cheap comparison per poll and up to one poll of latency. (An event on an input change
needs a C++ `DoCalcNextUpdateTime` override, as Drake's LCM subscriber has; pydrake's
LeafSystem never calls a Python one.) The result lives in the discrete state
[seq, z, p_-n..p_n].
"""

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from perception.data import MAX_BAD_FRACTION, PLAUSIBLE_COUNTS, repaired_in_memory
from twin.ports import TACTILE_STROKE, StrokeSeries

PERCEPTION_STATUS = "perception.status"  # vector 2: [stroke_seq, z]
PERCEPTION_PROBABILITIES = "perception.probabilities"  # vector 2n+1: p(z = -n..n)
DEFAULT_POLL_PERIOD = 0.01  # s


class PerceptionFailed(Exception):
    """The classifier raised while reading a stroke (deliberately not a RuntimeError)."""


class StrokeNotPerceived(ValueError):
    """A stroke the classifier must not read (its message names the stroke seq and why)."""


def stroke_peak(counts) -> float:
    """The largest |[x y z]| of a zeroed stroke (counts; 0 for an empty one)."""
    norms = np.linalg.norm(np.asarray(counts, dtype=np.float64).reshape(-1, 3), axis=1)
    norms = norms[np.isfinite(norms)]  # (NaN samples show no contact: all-NaN peaks at 0)
    return float(norms.max()) if norms.size else 0.0


def no_contact(seq: int, counts, min_peak_counts: float) -> str:
    """Why stroke `seq` saw no contact ("" when its zeroed counts reach `min_peak_counts`, or
    the check is off: 0): rest noise, perceived, reads as M and the memory stops falsely. One
    rule for the hardware driver and the simulated station's perception."""
    if not min_peak_counts > 0 or (peak := stroke_peak(counts)) >= min_peak_counts:
        return ""
    return (f"stroke {seq} saw no contact: its largest |counts| is {peak:.1f}, below "
            f"hardware.min_stroke_peak_counts = {min_peak_counts:g} (every published stroke "
            "peaks at 55 or more)")


def classify_stroke(classifier, stroke: StrokeSeries, *,
                    max_bad_fraction: float = MAX_BAD_FRACTION, session: str = "",
                    min_peak_counts: float = 0.0):
    """(z, probs) of one stroke with the loader's policy: NaN samples repaired (and counted in a
    `RepairWarning`); too many, fewer than half the model's T samples or more than twice them
    (the model would read under half: a faster sample rate), a malformed series, one
    with a sample beyond `perception.data.PLAUSIBLE_COUNTS` (no sensor reading: a unit mix-up
    or a garbled stream), or (with `min_peak_counts` > 0) one whose zeroed counts never reach
    that magnitude (no contact: rest noise reads as M) raise StrokeNotPerceived naming the
    stroke seq. `session`: the recording session whose labels to report in
    (`perception.session`; "" = the model's anchor scale).

    The range check refuses where the loader only warns (a `RangeWarning`): a file's class is
    read for a report, a live stroke's z may stop the episode, and the network's answer far
    beyond its training data means nothing. The threshold, 1e4 counts, is 16x the largest
    published sample (606.5 counts over the 1538 files) and 12x the largest twin stroke seen
    (799 counts in 3500 surrogate and 758 in 21 physics strokes, with domain randomisation);
    on the rig the driver's FORCE_LIMIT (1500 counts at the defaults) trips first."""
    counts = np.asarray(stroke.counts, dtype=np.float64)
    config = getattr(classifier, "config", None)
    # The loader's floor (`perception.data.load_folders`: half the model's T): a shorter series
    # would be mostly padding, read with confidence as whatever its last sample resembles.
    shortest, why = (max(1, config.length // 2), f" (half the model's {config.length} samples)") \
        if config is not None else (1, "")
    if counts.ndim != 2 or counts.shape[1] != 3 or counts.shape[0] < shortest:
        raise StrokeNotPerceived(f"stroke {stroke.seq}: counts shape {counts.shape}, expected "
                                 f"(T, 3) with T >= {shortest}{why}")
    # And its ceiling (twice T): a stroke at twice the sample rate streams for its duration,
    # so the host's rate checks pass it, and was read by its first T samples, the ones before
    # contact: a false stop in a HIL episode, without a word.
    if config is not None and counts.shape[0] > 2 * config.length:
        raise StrokeNotPerceived(
            f"stroke {stroke.seq}: {counts.shape[0]} samples, at most {2 * config.length} "
            f"accepted (the ceiling is twice the model's series length T = {config.length}: "
            f"it reads only the first {config.length} samples, under half of this stroke; "
            "sampled at a higher rate than the model's recordings?)")
    # The loader's 10 % limit holds for the whole series and for the samples the model reads
    # (its first T): a long stroke must not hide a mostly made-up window under good samples.
    try:
        counts = repaired_in_memory(counts, f"stroke {stroke.seq}", max_bad_fraction, warn=True,
                                    window=config.length if config is not None else None)
    except ValueError as e:
        raise StrokeNotPerceived(str(e)) from None
    # Over the whole stroke, as the loader's warning for a file (a sample beyond the window the
    # model reads is the same stream's fault); the classifier's own warning named the batch
    # index ("series 0"), not the stroke, and let its meaningless z through.
    if (peak := float(np.abs(counts).max(initial=0.0))) > PLAUSIBLE_COUNTS:
        raise StrokeNotPerceived(f"stroke {stroke.seq}: samples up to {peak:.3g} counts, far "
                                 "beyond any sensor reading (the recordings peak at 607; "
                                 f"over {PLAUSIBLE_COUNTS:g} is not one): a unit mix-up or a "
                                 "garbled stream? Its class would mean nothing: look at "
                                 "sensor.gain and the stream's units")
    if why := no_contact(stroke.seq, counts, min_peak_counts):
        raise StrokeNotPerceived(f"{why}: look at sensor.gain, lsb and saturation")
    # A live stroke names no recording session of its own: a model trained with session
    # transitions (perception/sessions.py) reads it on its anchor session's scale unless the
    # scenario names the session the setup is in.
    from perception.model import ModelError, OutputNotFinite

    try:
        z, probs = (classifier.predict([counts], sessions=[session]) if session
                    else classifier.predict([counts]))
    except OutputNotFinite as e:
        # argmax of NaN would read as L3. A stroke far beyond any reading is this stroke's fault
        # (the episode ends on it; refused above already, for a Classifier); a model broken on
        # ordinary readings would fault every episode of a study: an error that stops it.
        text = f"stroke {stroke.seq}: {str(e).partition(': ')[2]}"
        raise (StrokeNotPerceived(text) if e.implausible_input else ModelError(text)) from None
    return int(z[0]), probs[0].astype(np.float64)


class PerceptionSystem(LeafSystem):
    """Classifies each new stroke on `tactile.stroke`; see the module docstring."""

    def __init__(self, classifier=None, *, model_dir=None, poll_period: float = None,
                 session: str = "", min_peak_counts: float = 0.0):
        super().__init__()
        self._min_peak_counts = float(min_peak_counts)
        if classifier is None:
            from perception.model import load_model

            classifier = load_model(model_dir)
        # Only a named session needs a real Classifier (duck-typed stand-ins have no maps).
        self._session = ""
        if session:
            check = getattr(classifier, "check_session", None)
            if check is None:
                raise ValueError(f"perception.session = {session!r}: the classifier "
                                 f"{type(classifier).__name__} has no session label maps")
            self._session = check(session, "perception.session")
        poll_period = DEFAULT_POLL_PERIOD if poll_period is None else float(poll_period)
        if not poll_period > 0:
            raise ValueError(f"poll_period must be > 0 s, got {poll_period}")
        self._classifier = classifier  # immutable after construction (weights only)
        self._n = classifier.n
        k = 2 * self._n + 1
        self._stroke = self.DeclareAbstractInputPort(TACTILE_STROKE,
                                                     AbstractValue.Make(StrokeSeries()))
        # [seq, z, p_-n .. p_n]
        self._state = self.DeclareDiscreteState(np.zeros(2 + k))
        self._status = self.DeclareVectorOutputPort(
            PERCEPTION_STATUS, BasicVector(2), self._CalcStatus,
            prerequisites_of_calc={self.xd_ticket()})
        self._probs = self.DeclareVectorOutputPort(
            PERCEPTION_PROBABILITIES, BasicVector(k), self._CalcProbabilities,
            prerequisites_of_calc={self.xd_ticket()})
        self.DeclarePeriodicDiscreteUpdateEvent(poll_period, 0.0, self._DoClassify)

    @classmethod
    def from_scenario(cls, scenario, classifier=None):
        cfg = scenario.perception
        return cls(classifier, model_dir=cfg.model_dir or None,
                   poll_period=getattr(cfg, "poll_period", DEFAULT_POLL_PERIOD),
                   session=cfg.session,
                   min_peak_counts=scenario.hardware.min_stroke_peak_counts)

    @property
    def classifier(self):
        return self._classifier

    def get_stroke_input_port(self):
        return self._stroke

    def get_status_output_port(self):
        return self._status

    def get_probabilities_output_port(self):
        return self._probs

    def _DoClassify(self, context, discrete_state):
        stroke = self._stroke.Eval(context)  # (unconnected: Drake's "not connected" error)
        if not isinstance(stroke, StrokeSeries):
            # The port is Value[object] in pydrake: a bare array or any object is accepted by
            # Connect/FixValue and failed here as an AttributeError on `.seq`. A wiring bug,
            # not this stroke's fault (StrokeNotPerceived would end one episode and go on).
            kind = type(stroke)
            kind = kind.__qualname__ if kind.__module__ == "builtins" else \
                f"{kind.__module__}.{kind.__qualname__}"
            raise TypeError(f"perception: input {TACTILE_STROKE} is a {kind}, expected a "
                            "twin.ports.StrokeSeries")
        last_seq = context.get_discrete_state(self._state).get_value()[0]
        seq = float(stroke.seq)
        if not (math.isfinite(seq) and seq == round(seq)):
            # NaN compares false with the last number: the network would run on every poll
            raise StrokeNotPerceived(f"{TACTILE_STROKE}: stroke sequence number {seq:g} is not "
                                     "a whole number")
        if seq <= last_seq:
            return EventStatus.DidNothing()
        try:
            z, probs = classify_stroke(self._classifier, stroke, session=self._session,
                                       min_peak_counts=self._min_peak_counts)
        except RuntimeError as e:
            # A classifier that fails (a torch shape error is a RuntimeError) is a bug, not a
            # diverged simulation, which is what an episode records a RuntimeError as.
            raise PerceptionFailed(f"stroke {stroke.seq}: the classifier "
                                   f"{type(self._classifier).__name__} failed: {e}") from e
        discrete_state.get_mutable_vector(self._state).SetFromVector(
            np.concatenate([[float(stroke.seq), float(z)], probs]))
        return EventStatus.Succeeded()

    def _CalcStatus(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[:2])

    def _CalcProbabilities(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[2:])
