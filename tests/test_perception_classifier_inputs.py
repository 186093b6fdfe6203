"""The Classifier as a Python user drives it: its batch size, torch inputs of any dtype or in
an autograd graph, members of another Classifier, pickling (spawned workers), torch's default
dtype."""

import pickle

import numpy as np
import pytest
import torch

from perception.model import Classifier, load_members, load_model


@pytest.fixture(scope="module")
def clf():
    return load_model()


@pytest.fixture(scope="module")
def series():
    return np.random.default_rng(5).normal(0, 60, (10, 66, 3))


@pytest.mark.parametrize("size", [0, -1, 1.5, True, "64"])
def test_a_batch_size_below_one_or_not_an_integer_is_refused(size):
    """-1 gave no predictions at all for ten series (an empty range of chunks), 0 a bare
    'range() arg 3 must not be zero'."""
    with pytest.raises(ValueError, match="batch_size = .*: must be an integer >= 1"):
        Classifier(load_members(), batch_size=size)


def test_a_batch_size_of_one_gives_the_same_predictions(clf, series):
    one = Classifier(load_members(), batch_size=1)
    np.testing.assert_allclose(one.predict(series)[1], clf.predict(series)[1], atol=1e-6)


def test_tensors_in_a_graph_or_of_any_dtype_are_read(clf, series):
    """A tensor that requires grad was "Can't call numpy() on Tensor that requires grad", a
    bfloat16 one "Got unsupported ScalarType BFloat16" (alone or in a list)."""
    z, p = clf.predict(series)
    grad = torch.tensor(series, dtype=torch.float32, requires_grad=True)
    np.testing.assert_allclose(clf.predict(grad)[1], p, atol=1e-6)
    half = torch.tensor(series).to(torch.bfloat16)
    z_half, _ = clf.predict(half)
    z_list, _ = clf.predict(list(half))
    np.testing.assert_array_equal(z_half, z_list)
    expect = clf.predict(half.to(torch.float64).numpy())[0]
    np.testing.assert_array_equal(z_half, expect)


def test_a_classifier_of_another_classifiers_members_reads_the_same(clf, series):
    """Its members are plain-weight inference copies: building from one (say, to score one
    member alone) was a long state-dict error about missing weight-norm keys."""
    again = Classifier(clf.models)
    np.testing.assert_allclose(again.predict(series)[1], clf.predict(series)[1], atol=1e-6)
    single = Classifier(clf.models[2])
    expect = torch.softmax(clf.models[2](torch.tensor(series, dtype=torch.float32)), -1)
    np.testing.assert_allclose(single.predict(series)[1], expect.detach().numpy(), atol=1e-5)


def test_a_classifier_pickles_for_a_spawned_worker(clf, series):
    """weight norm's load hook (a local function) stayed on the inference copies: 'Can't pickle
    local object weight_norm.<locals>._weight_norm_compat_hook'."""
    back = pickle.loads(pickle.dumps(clf))
    z, p = back.predict(series)
    z0, p0 = clf.predict(series)
    np.testing.assert_array_equal(z, z0)
    np.testing.assert_allclose(p, p0, atol=0)


def test_a_float64_default_dtype_loads_and_reads_the_same(clf, series):
    """With torch.set_default_dtype(torch.float64) load_model failed ('expected scalar type
    Float but found Double'): the inference paths build in float32 whatever the default."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        other = load_model()
        z, p = other.predict(series)
    finally:
        torch.set_default_dtype(previous)
    np.testing.assert_allclose(p, clf.predict(series)[1], atol=1e-6)


def test_a_series_over_twice_the_models_length_is_refused_by_index(clf):
    """predict checked the loader's floor (half of T) but not its ceiling (twice T): a stroke
    recorded at twice the rate was read by its first 66 samples, the ones before contact. Now
    a ValueError naming the series, as the floor's, from an array, a tensor or a list; 2T
    samples are still read."""
    rng = np.random.default_rng(7)
    T = clf.config.length
    over = rng.normal(0, 60, (2, 2 * T + 1, 3))
    why = rf"{2 * T + 1} samples, at most {2 * T} accepted \(twice the model's {T} samples"
    for batch in (over, torch.tensor(over), list(over)):
        with pytest.raises(ValueError, match=rf"series 0: {why}"):
            clf.predict(batch)
    with pytest.raises(ValueError, match=rf"series 1: {why}"):
        clf.prepare([rng.normal(0, 60, (T, 3)), over[0]])
    z, _ = clf.predict(over[:, :2 * T])
    assert z.shape == (2,)
    assert clf.predict([over[0, :2 * T], over[1, :T]])[0].shape == (2,)


def test_the_range_warning_reads_the_whole_series(clf):
    """The loader and classify_stroke check the whole series for counts beyond any reading;
    prepare looked at the first T samples only, so 2e4 counts at sample 68 of a 70-sample
    series said nothing, on the fast path (one length) and the slow one (mixed lengths)."""
    import warnings

    from perception.data import RangeWarning

    rng = np.random.default_rng(8)
    T = clf.config.length
    series = rng.normal(0, 60, (2, T + 4, 3))
    series[1, T + 2, 1] = 2e4  # past the window the model reads
    for batch in (series, list(series), [series[0, :T], series[1]]):
        with pytest.warns(RangeWarning, match=r"series 1: samples up to 2e\+04 counts, far "
                                              "beyond any sensor reading"):
            clf.prepare(batch)
    with warnings.catch_warnings():  # (the loader's series: it warned already)
        warnings.simplefilter("error")
        clf.prepare(series, warn=False)
        clf.prepare(list(series[:1]))
