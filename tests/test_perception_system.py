import numpy as np
import pytest
import torch

pydrake = pytest.importorskip("pydrake")

from pydrake.common.value import AbstractValue  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder, LeafSystem  # noqa: E402

from perception.data import RepairWarning  # noqa: E402
from perception.model import Classifier, ModelError  # noqa: E402
from perception.system import (  # noqa: E402
    PERCEPTION_PROBABILITIES,
    PERCEPTION_STATUS,
    PerceptionSystem,
    StrokeNotPerceived,
    classify_stroke,
)
from perception.tcn import Tcn, TcnConfig  # noqa: E402
from twin.ports import TACTILE_STROKE, StrokeSeries  # noqa: E402


class CountingClassifier:
    """Wraps a Classifier and counts the strokes it was asked about."""

    def __init__(self, inner):
        self.inner = inner
        self.calls = 0

    @property
    def n(self):
        return self.inner.n

    def predict(self, batch):
        self.calls += 1
        return self.inner.predict(batch)


def _strokes():
    rng = np.random.default_rng(0)
    return [StrokeSeries(seq=i + 1, counts=rng.normal(0, 80, size=(60 + 4 * i, 3)),
                         t_start=0.1 * i, t_end=0.1 * i + 0.05) for i in range(3)]


class StrokeSource(LeafSystem):
    """Publishes stroke k (seq k+1) from time 0.1 k + 0.05 on; seq 0 before."""

    def __init__(self, strokes):
        super().__init__()
        self._strokes = strokes
        self.DeclareAbstractOutputPort(TACTILE_STROKE, lambda: AbstractValue.Make(StrokeSeries()),
                                       self._CalcStroke)

    def _CalcStroke(self, context, output):
        t = context.get_time()
        k = int(np.floor((t - 0.05) / 0.1))
        output.set_value(self._strokes[min(k, 2)] if k >= 0 else StrokeSeries())


def _random_tcn():
    torch.manual_seed(0)
    model = Tcn(TcnConfig())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return model.eval()


@pytest.fixture(scope="module")
def classifier():
    return Classifier(_random_tcn())


def test_classifies_once_per_stroke_and_matches_the_pure_function(classifier):
    strokes = _strokes()
    counting = CountingClassifier(classifier)
    builder = DiagramBuilder()
    src = builder.AddSystem(StrokeSource(strokes))
    perc = builder.AddSystem(PerceptionSystem(counting, poll_period=0.001))
    builder.Connect(src.get_output_port(), perc.get_input_port())
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = perc.GetMyContextFromRoot(sim.get_mutable_context())
    assert perc.GetOutputPort(PERCEPTION_STATUS).Eval(ctx).tolist() == [0.0, 0.0]
    assert not perc.GetOutputPort(PERCEPTION_PROBABILITIES).Eval(ctx).any()
    seen = []
    for t in (0.03, 0.09, 0.12, 0.2, 0.27, 0.4):
        sim.AdvanceTo(t)
        seen.append(perc.GetOutputPort(PERCEPTION_STATUS).Eval(ctx).copy())
    # ~400 polls, three strokes: the network ran three times
    assert counting.calls == 3
    assert [s[0] for s in seen] == [0, 1, 1, 2, 3, 3]
    for stroke in strokes:
        z, probs = classify_stroke(classifier, stroke)
        if stroke.seq == 3:
            np.testing.assert_allclose(
                perc.GetOutputPort(PERCEPTION_PROBABILITIES).Eval(ctx), probs, rtol=1e-6)
            assert seen[-1][1] == z
        assert -3 <= z <= 3 and probs.shape == (7,)
    assert seen[1][1] == classify_stroke(classifier, strokes[0])[0]


def test_result_lives_in_the_context(classifier):
    """A system keeping its result on `self` (and serving the status from there) passed the
    earlier form of this test: it only evaluated an update, which writes no context."""
    perc = PerceptionSystem(classifier)
    ctx, other = perc.CreateDefaultContext(), perc.CreateDefaultContext()
    stroke = _strokes()[0]
    perc.get_input_port().FixValue(ctx, AbstractValue.Make(stroke))
    perc.get_input_port().FixValue(other, AbstractValue.Make(StrokeSeries()))
    assert ctx.get_discrete_state_vector().get_value()[0] == 0
    before = ctx.Clone()
    ctx.SetDiscreteState(perc.EvalUniquePeriodicDiscreteUpdate(ctx))
    status = perc.get_status_output_port()
    assert status.Eval(ctx)[0] == 1  # seq 1 perceived, in this context
    # the other context, and a clone taken before the stroke, never saw it
    np.testing.assert_array_equal(status.Eval(other), [0, 0])
    assert status.Eval(before)[0] == 0


def test_a_stroke_number_that_is_no_whole_number_is_refused(classifier):
    """A NaN number compares false with the last one: the network ran on every poll and the
    NaN went on to the memory."""
    for seq in (float("nan"), 1.5):
        perc = PerceptionSystem(classifier)
        ctx = perc.CreateDefaultContext()
        stroke = _strokes()[0]
        stroke.seq = seq
        perc.get_input_port().FixValue(ctx, AbstractValue.Make(stroke))
        with pytest.raises(StrokeNotPerceived, match=f"stroke sequence number {seq:g} is not "
                                                     "a whole number"):
            perc.EvalUniquePeriodicDiscreteUpdate(ctx)


def test_too_many_nan_in_a_stroke_is_an_error(classifier):
    counts = np.random.default_rng(1).normal(size=(66, 3))
    counts[:10] = np.nan
    with pytest.raises(ValueError, match="stroke 7: 10 of 66 samples are NaN"):
        classify_stroke(classifier, StrokeSeries(seq=7, counts=counts))
    counts[:10] = 0.0
    counts[20, 1] = np.nan
    with pytest.warns(RepairWarning, match=r"stroke 7: repaired 1 NaN/inf sample\(s\) of 66"):
        z, probs = classify_stroke(classifier, StrokeSeries(seq=7, counts=counts))
    assert np.isfinite(probs).all()
    with pytest.raises(ValueError, match=r"stroke 2: counts shape \(0, 3\)"):
        classify_stroke(classifier, StrokeSeries(seq=2))


def test_the_nan_limit_holds_for_the_samples_the_model_reads(classifier):
    """As the loader: 10 NaN among the first 66 of a 132-sample stroke (the longest one read)
    are too many for the window the model reads, though few for the whole stroke (accepted
    live, refused from a file, before)."""
    counts = np.random.default_rng(2).normal(size=(132, 3))
    counts[10:20] = np.nan
    with pytest.raises(ValueError, match=r"stroke 4: 10 of the first 66 samples \(the ones the "
                                         r"model reads\) are NaN/inf"):
        classify_stroke(classifier, StrokeSeries(seq=4, counts=counts))
    counts[10:16] = 0.0  # 4 of the first 66: repaired
    with pytest.warns(RepairWarning, match=r"stroke 4: repaired 4 NaN/inf sample\(s\) of 132"):
        classify_stroke(classifier, StrokeSeries(seq=4, counts=counts))


def test_a_stroke_longer_than_the_loaders_ceiling_is_not_perceived(classifier):
    """A recording at twice the sensor rate (138 samples, streamed at the rate so the host's
    rate checks passed it) was read by its first 66 samples, all before contact: a false stop
    in HIL, exit 0, no word. The loader refuses a file over twice T; so does a live stroke,
    through the system as through the function; 132 samples are still read."""
    stroke = np.full((138, 3), 50.0)
    with pytest.raises(StrokeNotPerceived, match=r"stroke 9: 138 samples, at most 132 accepted "
                                                 r"\(the ceiling is twice the model's series "
                                                 r"length T = 66: it reads only the first 66"):
        classify_stroke(classifier, StrokeSeries(seq=9, counts=stroke))
    system = PerceptionSystem(classifier)
    context = system.CreateDefaultContext()
    system.get_stroke_input_port().FixValue(context, StrokeSeries(seq=9, counts=stroke[:133]))
    with pytest.raises(StrokeNotPerceived, match=r"stroke 9: 133 samples, at most 132"):
        system.EvalUniquePeriodicDiscreteUpdate(context)
    z, probs = classify_stroke(classifier, StrokeSeries(seq=9, counts=stroke[:132]))
    assert -3 <= z <= 3 and np.isfinite(probs).all()


def test_a_stroke_shorter_than_the_loaders_floor_is_an_error(classifier):
    """A 1-sample stroke padded to 66 was read with confidence; the file loader refuses
    series under half the model's T, and so does a live stroke."""
    for rows in (1, 10, 32):
        with pytest.raises(ValueError, match=rf"stroke 3: counts shape \({rows}, 3\), expected "
                                             r"\(T, 3\) with T >= 33 \(half the model's 66"):
            classify_stroke(classifier, StrokeSeries(seq=3, counts=np.ones((rows, 3))))
    z, _ = classify_stroke(classifier, StrokeSeries(seq=3, counts=np.ones((33, 3))))
    assert -3 <= z <= 3


def test_a_network_output_that_is_not_finite_is_refused(classifier):
    """argmax over NaN probabilities reads status -3: an error instead."""
    huge = np.full((66, 3), 3e38)  # a float32 number, overflows inside the network
    with pytest.raises(ValueError, match=r"series 0: the network's output is not finite"):
        classifier.predict(huge)
    # A named fault of the stroke (a simulated episode ends with it), not a traceback: refused
    # for its range before the network runs.
    with pytest.raises(StrokeNotPerceived, match=r"stroke 4: samples up to 3e\+38 counts, far "
                                                 "beyond any sensor reading"):
        classify_stroke(classifier, StrokeSeries(seq=4, counts=huge))
    # Ordinary readings through a broken (diverged) model: the model is named, not the data.
    broken = _random_tcn()
    with torch.no_grad():
        for w in broken.parameters():
            w.fill_(1e20)
    with pytest.raises(ModelError, match="ordinary readings: the model itself is broken"):
        classify_stroke(Classifier(broken), StrokeSeries(seq=5, counts=np.full((66, 3), 50.0)))


def test_a_stroke_beyond_any_sensor_reading_is_not_perceived(classifier):
    """2e4 counts (the recordings peak at 607, the twin's strokes stay under 800) was
    perceived and published (z = 0, M: a stop), with a RangeWarning naming "series 0", the
    batch index, not the stroke. Refused now, naming the stroke; under PLAUSIBLE_COUNTS the
    same stroke is read, without a warning."""
    import warnings

    from perception.data import PLAUSIBLE_COUNTS

    system = PerceptionSystem(classifier)
    context = system.CreateDefaultContext()
    for where in (slice(None), slice(68, 69)):  # all of it, or one sample past the 66 read
        counts = np.full((70, 3), 50.0)
        counts[where] = 2e4
        system.get_stroke_input_port().FixValue(context, StrokeSeries(seq=7, counts=counts))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with pytest.raises(StrokeNotPerceived, match=r"stroke 7: samples up to 2e\+04 counts, "
                                                         "far beyond any sensor reading"):
                system.EvalUniquePeriodicDiscreteUpdate(context)
        assert not caught, [str(w.message) for w in caught]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        z, probs = classify_stroke(classifier, StrokeSeries(
            seq=8, counts=np.full((66, 3), PLAUSIBLE_COUNTS)))
    assert -3 <= z <= 3 and np.isfinite(probs).all()


def test_bad_poll_period(classifier):
    from twin.scenario import LoadScenario, ScenarioError

    with pytest.raises(ValueError, match="poll_period"):
        PerceptionSystem(classifier, poll_period=0.0)
    # Polls below a plant step would check several times per physics step for nothing.
    with pytest.raises(ScenarioError, match=r"perception\.poll_period` = 0\.0005: must be >= "
                                            r"plant_config\.time_step = 0\.001 s"):
        LoadScenario(data="Default:\n  perception: {poll_period: 0.0005}\n",
                     scenario_name="Default")


def test_named_session_reads_strokes_in_its_labels(classifier):
    """perception.session picks the model's map for live strokes; one it has none for fails at
    construction, naming the field and the sessions it knows."""
    tcn = _random_tcn()
    shift = np.roll(np.eye(7), 1, axis=1)  # the session labels every class one region higher
    shift[-1] = np.eye(7)[-1]
    tcn.session_transitions = {"anchor": "240623", "transitions": {"240701": shift.tolist()}}
    mapped = Classifier(tcn)
    assert mapped.known_sessions() == {"240623", "240701"}
    stroke = _strokes()[0]
    _, p_anchor = classify_stroke(mapped, stroke)
    z, p = classify_stroke(mapped, stroke, session="240701")
    np.testing.assert_allclose(p, p_anchor @ shift, rtol=1e-5, atol=1e-7)
    assert z == int(np.argmax(p_anchor @ shift)) - 3
    for session, expect in (("240701", z), ("240623", int(np.argmax(p_anchor)) - 3)):
        perc = PerceptionSystem(mapped, session=session)
        ctx = perc.CreateDefaultContext()
        perc.get_input_port().FixValue(ctx, AbstractValue.Make(stroke))
        assert perc.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector().get_value()[1] == expect
    # A ModelError: the CLI's one-line user error (`hil run` printed a traceback).
    with pytest.raises(ModelError, match=r"perception.session = '240702'.*known: 240623, 240701"):
        PerceptionSystem(mapped, session="240702")
    with pytest.raises(ValueError, match=r"known: none \(no session maps\)"):
        PerceptionSystem(classifier, session="240701")
    with pytest.raises(ValueError, match="CountingClassifier has no session label maps"):
        PerceptionSystem(CountingClassifier(classifier), session="240701")


def test_scenario_session_reaches_the_system(classifier):
    from pydrake.common.yaml import yaml_load_typed

    from twin.scenario import Scenario

    scenario = yaml_load_typed(schema=Scenario, data="perception: {session: '240701'}")
    assert scenario.perception.session == "240701"
    with pytest.raises(ValueError, match="perception.session = '240701'"):
        PerceptionSystem.from_scenario(scenario, classifier)


def test_prepare_takes_the_same_series_whatever_the_container(classifier):
    """The batch fast path (one cut and cast) gives what the per-series repair policy gives,
    and an array with a number beyond float32 is repaired like a list, not cast to inf."""
    rng = np.random.default_rng(3)
    raw = [rng.normal(0, 60, size=(70, 3)) for _ in range(5)]
    ragged = raw + [rng.normal(0, 60, size=(61, 3))]  # ragged: every series on its own
    fast = classifier.prepare(raw)
    np.testing.assert_array_equal(fast, classifier.prepare(ragged)[:5])
    np.testing.assert_array_equal(fast, classifier.prepare(np.stack(raw)))
    np.testing.assert_array_equal(fast[0], raw[0][:66].astype(np.float32))
    bad = np.stack(raw)
    bad[2, 10, 1] = 1e39
    out = classifier.prepare(bad)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out, classifier.prepare(list(bad)))
    assert out[2, 10, 1] == np.float32(0.5 * (bad[2, 9, 1] + bad[2, 11, 1]))


def test_a_stroke_input_that_is_no_stroke_series_is_a_type_error(classifier):
    """The port is Value[object]: a bare (T, 3) array was accepted and failed in the poll as
    an AttributeError on `.seq`, naming neither the port nor the type it wants."""
    for value, kind in ((np.zeros((70, 3)), "numpy.ndarray"), ({"seq": 1}, "dict")):
        perc = PerceptionSystem(classifier)
        ctx = perc.CreateDefaultContext()
        perc.get_input_port().FixValue(ctx, value)
        with pytest.raises(TypeError, match=f"perception: input {TACTILE_STROKE} is a {kind}, "
                                            "expected a twin.ports.StrokeSeries"):
            Simulator(perc, ctx).AdvanceTo(0.02)


@pytest.mark.parametrize("from_scenario", [False, True])
def test_a_stroke_that_saw_no_contact_is_not_perceived(classifier, from_scenario):
    """In the simulated twin the system's own check is the only guard against classifying a
    stroke of rest noise (probably as M: a false stop); the scenario's
    hardware.min_stroke_peak_counts reaches it. With the check off (0) the stroke is classified."""
    from twin.scenario import LoadScenario

    scenario = LoadScenario()
    assert scenario.hardware.min_stroke_peak_counts > 5
    system = PerceptionSystem.from_scenario(scenario, classifier) if from_scenario \
        else PerceptionSystem(classifier, min_peak_counts=30.0)
    noise = np.random.default_rng(0).normal(0, 1.0, size=(classifier.config.length, 3))
    ctx = system.CreateDefaultContext()
    system.get_stroke_input_port().FixValue(
        ctx, AbstractValue.Make(StrokeSeries(seq=1, counts=noise)))
    with pytest.raises(StrokeNotPerceived, match="stroke 1 saw no contact"):
        system.EvalUniquePeriodicDiscreteUpdate(ctx)
    off = PerceptionSystem(classifier, min_peak_counts=0.0)
    ctx = off.CreateDefaultContext()
    off.get_stroke_input_port().FixValue(
        ctx, AbstractValue.Make(StrokeSeries(seq=1, counts=noise)))
    ctx.SetDiscreteState(off.EvalUniquePeriodicDiscreteUpdate(ctx))
    assert off.get_status_output_port().Eval(ctx)[0] == 1  # (the stroke number, then z)
