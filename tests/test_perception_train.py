import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_run import run_cli as _run_cli
from hang_guard import fail_if_blocked

from perception import data as D
from perception.evaluate import (
    confusion_matrix,
    evaluate,
    macro_f1,
    per_class_accuracy,
    per_class_precision_f1,
)
from perception.export import MatrixError, load_matrix, perception_matrix, write_matrix
from perception.model import Classifier, ModelError, load_model, load_tcn, save_tcn
from perception.tcn import TcnConfig
from perception.train import TrainConfig, augment, train

SMALL = dict(channels=[16, 16], dilations=[1, 2], kernel_size=3, dropout=0.0, length=24)


# A one-epoch CLI training of the final weights, for tests of what the command writes.
QUICK_TRAIN = ["--epochs", "1", "--threads", "1", "--quiet", "--select", "last"]

def _toy(n_per_class=12, length=24, seed=0):
    """Separable toy series: class k ramps channel x with slope k and channel y with -k."""
    rng = np.random.default_rng(seed)
    series, labels = [], []
    t = np.arange(length)
    for k in range(-3, 4):
        for _ in range(n_per_class):
            s = np.stack([k * t * 1.0, -k * t * 0.5, np.full(length, 0.3 * k)], axis=1)
            series.append(s + rng.normal(0, 0.5, size=s.shape))
            labels.append(k)
    return np.array(series, dtype=np.float32), np.array(labels)


def _dataset(series, labels):
    return D.Dataset(series=series, labels=labels, files=[f"{i}.txt" for i in range(len(labels))],
                     lengths=np.full(len(labels), series.shape[1]),
                     padded=np.zeros(len(labels), bool),
                     hashes=[D.series_hash(s) for s in series])


def _fast_cfg(**kw):
    base = dict(epochs=50, patience=50, lr=1e-2, batch_size=16, gain_jitter=0.0,
                offset_jitter=0.0, noise_std=0.0, max_shift=0, seed=1)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def toy_result():
    torch.set_num_threads(1)
    x, y = _toy()
    ds = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.25, seed=0)
    return ds, tr, va, train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), _fast_cfg())


def test_tiny_training_learns_a_separable_problem(toy_result):
    ds, tr, va, result = toy_result
    clf = Classifier(result.model)
    z, probs = clf.predict(ds.series[va])
    assert (z == ds.labels[va]).mean() >= 0.9
    assert probs.shape == (len(va), 7)
    np.testing.assert_allclose(probs.sum(1), 1, rtol=1e-5)
    assert result.history[-1].train_loss < result.history[0].train_loss
    assert 1 <= result.best_epoch <= len(result.history)


def test_early_stopping_keeps_the_best_epochs_weights_and_stops_patience_epochs_after():
    """What `select = best` promises: the returned (and saved) weights are those of the epoch
    with the best validation macro-F1, ties to the lower validation loss (on the toy macro-F1
    reaches 1 and stays, so the tie-break picks the epoch), and training stops `patience`
    epochs after it; the card's best epoch and validation confusion are that epoch's."""
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=6)
    ds = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.3, seed=0)
    valid = ds.subset(va)
    cfg = TrainConfig(epochs=80, patience=4, lr=3e-2, batch_size=16, seed=1)
    res = train(ds.subset(tr), valid, TcnConfig(**SMALL), cfg)
    h = res.history
    assert len(h) < cfg.epochs  # (the fixture's point: early stopping did stop it)
    keys = [(r.val_macro_f1, -r.val_loss) for r in h]
    assert res.best_epoch == keys.index(max(keys)) + 1
    assert len(h) == res.best_epoch + cfg.patience
    assert h[res.best_epoch - 1].val_loss != h[-1].val_loss  # (else the next check is empty)
    _, probs = Classifier(res.model).predict(valid.series)
    loss = -np.mean(np.log(probs[np.arange(len(valid)), valid.labels + 3]))
    assert loss == pytest.approx(h[res.best_epoch - 1].val_loss, rel=1e-4)
    assert np.array_equal(evaluate(Classifier(res.model), valid)["confusion"], res.val_confusion)


def test_ema_decay_scores_and_keeps_the_averaged_weights():
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=4)
    ds = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.3, seed=0)
    kw = dict(epochs=3, lr=1e-2, batch_size=16, seed=1, select="last")
    plain = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), TrainConfig(**kw))
    ema = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL),
                TrainConfig(ema_decay=0.9, **kw))
    averaged = ema.model.state_dict()
    assert any(not torch.equal(v, averaged[k]) for k, v in plain.model.state_dict().items())
    assert [r.train_loss for r in plain.history] == [r.train_loss for r in ema.history]
    assert plain.history[-1].val_loss != ema.history[-1].val_loss  # scored: the average


def test_training_is_deterministic_with_the_seed():
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=6)
    ds = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.3, seed=0)
    cfg = _fast_cfg(epochs=5, patience=5, noise_std=0.5, max_shift=2, gain_jitter=0.05)
    a = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), cfg)
    b = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), cfg)
    c = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), _fast_cfg(
        epochs=5, patience=5, noise_std=0.5, max_shift=2, gain_jitter=0.05, seed=2))
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    assert any(not torch.equal(v, c.model.state_dict()[k]) for k, v in
               a.model.state_dict().items())


def test_training_leaves_the_callers_torch_rng_and_settings_as_they_were():
    """train() seeded the global torch RNG and switched deterministic algorithms on for good:
    a notebook's own seed was overwritten and its non-deterministic ops raised afterwards."""
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=4)
    ds = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.3, seed=0)
    before = torch.are_deterministic_algorithms_enabled()
    torch.manual_seed(1234)
    expected = torch.rand(3)
    torch.manual_seed(1234)
    first = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), _fast_cfg(epochs=2))
    np.testing.assert_array_equal(torch.rand(3).numpy(), expected.numpy())
    assert torch.are_deterministic_algorithms_enabled() == before
    torch.manual_seed(99)  # another caller state: the same model (seeded by cfg.seed alone)
    second = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), _fast_cfg(epochs=2))
    for k, v in first.model.state_dict().items():
        assert torch.equal(v, second.model.state_dict()[k]), k


def test_save_load_round_trip_identical_outputs(toy_result, tmp_path):
    ds, _, _, result = toy_result
    save_tcn(result.model, tmp_path / "m")
    assert (tmp_path / "m" / "model.safetensors").is_file()
    loaded = load_tcn(tmp_path / "m")
    x = torch.from_numpy(ds.series[:10])
    with torch.no_grad():
        assert torch.equal(loaded(x), result.model(x))
    z1, p1 = Classifier(result.model).predict(ds.series)
    z2, p2 = load_model(tmp_path / "m").predict(ds.series)
    assert np.array_equal(z1, z2) and np.array_equal(p1, p2)


def test_the_same_weights_saved_again_give_the_same_bytes(toy_result, tmp_path):
    # safetensors orders its metadata map differently from one save to the next (5 of 6
    # saves differed): the header is rewritten in key order, and the file still loads.
    import safetensors

    _, _, _, result = toy_result
    members = [result.model, result.model]
    files = []
    for i in range(6):
        save_tcn(members, tmp_path / f"m{i}")
        files.append((tmp_path / f"m{i}" / "model.safetensors").read_bytes())
    assert all(f == files[0] for f in files)
    size = int.from_bytes(files[0][:8], "little")
    assert size % 8 == 0
    with safetensors.safe_open(str(tmp_path / "m0" / "model.safetensors"), "pt") as f:
        assert sorted(f.metadata()) == ["config", "format", "members", "session_transitions"]
        assert torch.equal(f.get_tensor(next(iter(f.keys()))),
                           dict(result.model.state_dict())[next(iter(f.keys())).split(".", 1)[1]])
    assert len(load_model(tmp_path / "m0").models) == 2


def test_a_last_step_that_breaks_the_network_saves_nothing(toy_result, monkeypatch):
    # One optimiser step per epoch, and that step leaves finite weights whose output overflows:
    # the training loss (taken before the step) is finite, the network is not a model.
    ds, tr, va, _ = toy_result
    from perception.train import TrainingDiverged

    step = torch.optim.AdamW.step

    def overflowing_step(self, *a, **kw):
        out = step(self, *a, **kw)
        with torch.no_grad():
            for w in self.param_groups[0]["params"]:
                w.fill_(1e20)  # finite weights; two layers of them overflow float32
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", overflowing_step)
    with pytest.raises(TrainingDiverged, match="epoch 1: the network's output on the "
                                               "validation series is not finite"):
        train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL),
              _fast_cfg(epochs=1, batch_size=1000, select="last"))


@pytest.mark.parametrize("field,value", [("lr", float("inf")), ("lr", 1e39), ("noise_std", float("nan")),
                                         ("weight_decay", float("nan")), ("mixup", float("inf")),
                                         ("label_smoothing", 1.5)])
def test_non_finite_training_options_are_refused(field, value):
    with pytest.raises(ValueError, match=f"training option {field}"):
        _fast_cfg(**{field: value}).validate()


def test_a_diverged_training_saves_nothing_and_nan_weights_never_load(toy_result, tmp_path):
    from perception.train import TrainingDiverged

    ds, tr, va, result = toy_result
    with pytest.raises(TrainingDiverged, match="diverged at epoch"):
        train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), _fast_cfg(lr=1e5, epochs=3))
    import copy

    bad = copy.deepcopy(result.model)
    with torch.no_grad():
        next(bad.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match="non-finite weights"):
        save_tcn(bad, tmp_path / "nan")
    assert not (tmp_path / "nan" / "model.safetensors").exists()
    # A weights file with NaN written by other means is refused when loaded.
    save_tcn(result.model, tmp_path / "m2")
    from safetensors.torch import load_file, save_file

    w = tmp_path / "m2" / "model.safetensors"
    state = load_file(str(w))
    key = next(iter(state))
    state[key] = torch.full_like(state[key], float("nan"))
    save_file(state, str(w), metadata={"format": "pt"})
    with pytest.raises(ModelError, match="non-finite weights"):
        load_tcn(tmp_path / "m2")


def test_classifier_accepts_single_series_and_ragged_lists(toy_result):
    ds, _, _, result = toy_result
    clf = Classifier(result.model)
    z_all, p_all = clf.predict(ds.series[:3])
    z0, p0 = clf.predict(ds.series[0])
    assert z0.shape == (1,) and z0[0] == z_all[0]
    longer = np.concatenate([ds.series[1], np.zeros((5, 3), np.float32)])
    with_nan = ds.series[2].copy()
    with_nan[5] = np.nan
    with pytest.warns(UserWarning, match=r"series 2: repaired 1 NaN/inf sample"):
        z, p = clf.predict([ds.series[0], longer, with_nan])
    assert np.array_equal(z, z_all)
    np.testing.assert_allclose(p[:2], p_all[:2], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(N, T, 3\), got \(2, 24, 4\)"):
        clf.predict(np.zeros((2, 24, 4)))
    with pytest.raises(ValueError, match=r"series 1: shape \(5,\)"):
        clf.predict([ds.series[0], np.zeros(5)])
    # The loader's NaN policy holds in memory too: more than 10 % bad samples is an error
    # naming the series, whatever the input form.
    mostly_nan = ds.series[1].copy()
    mostly_nan[: len(mostly_nan) // 2] = np.nan
    for batch in ([ds.series[0], mostly_nan], np.stack([ds.series[0], mostly_nan])):
        with pytest.raises(ValueError, match=r"series 1: \d+ of \d+ samples are NaN/inf"):
            clf.predict(batch)


def test_load_model_errors(tmp_path, monkeypatch):
    with pytest.raises(ModelError, match="model folder not found"):
        load_model(tmp_path / "nothing")
    # a relative one (a scenario's perception.model_dir) says where it was looked for
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ModelError, match=r"^M2: model folder not found \(a relative path, read "
                                         r"from the working directory .+\)$"):
        load_model("M2")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelError, match="weights not found"):
        load_model(tmp_path / "empty")


def test_confusion_and_scores():
    conf = confusion_matrix([0, 0, 1, 2, 2, 2], [0, 1, 1, 2, 2, 0], 3)
    assert conf.tolist() == [[1, 1, 0], [0, 1, 0], [1, 0, 2]]
    np.testing.assert_allclose(per_class_accuracy(conf), [0.5, 1.0, 2 / 3])
    f1 = [2 * 1 / (2 + 2), 2 * 1 / (1 + 2), 2 * 2 / (3 + 2)]
    assert macro_f1(conf) == pytest.approx(np.mean(f1))
    precision, per_f1 = per_class_precision_f1(conf)
    np.testing.assert_allclose(precision, [1 / 2, 1 / 2, 2 / 2])
    np.testing.assert_allclose(per_f1, f1)
    # A class never predicted has no precision; one neither true nor predicted no F1.
    precision, per_f1 = per_class_precision_f1(confusion_matrix([0, 1], [0, 0], 3))
    assert precision[0] == 0.5 and np.isnan(precision[1]) and np.isnan(precision[2])
    assert per_f1[1] == 0.0 and np.isnan(per_f1[2])
    with pytest.raises(ValueError, match="outside"):
        confusion_matrix([3], [0], 3)


def test_macro_f1_leaves_out_a_class_predicted_but_never_true():
    """Macro-F1 is the mean over the classes present in the truth: class 2, predicted once
    and never true, has F1 0 but is left out, (2/3 + 1) / 2, not (2/3 + 1 + 0) / 3."""
    conf = confusion_matrix([0, 0, 1], [0, 2, 1], 3)
    assert conf.tolist() == [[1, 0, 1], [0, 1, 0], [0, 0, 0]]
    assert macro_f1(conf) == pytest.approx((2 / 3 + 1) / 2)  # 0.8333
    assert np.isnan(macro_f1(np.zeros((3, 3), dtype=int)))  # no class present at all


@pytest.mark.parametrize("failure", ["full disk", "interrupt"])
def test_a_heatmap_that_cannot_be_written_leaves_the_earlier_one(tmp_path, monkeypatch,
                                                                  failure):
    """write_heatmap saved straight onto --heatmap: a full disk (or a Ctrl-C) while saving
    left a cut PNG in place of the earlier one."""
    import errno

    from matplotlib.figure import Figure

    from perception.evaluate import write_heatmap

    png = tmp_path / "conf.png"
    write_heatmap(np.eye(7, dtype=int) * 5, png, title="earlier")
    earlier = png.read_bytes()
    assert earlier.startswith(b"\x89PNG")
    real_savefig = Figure.savefig

    def savefig(self, fname, **kwargs):  # half the file written, then the failure
        if isinstance(fname, (str, Path)):
            with open(fname, "wb") as f:
                f.write(earlier[:100])
        else:
            fname.write(earlier[:100])
        if failure == "interrupt":
            raise KeyboardInterrupt
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", savefig)
    if failure == "interrupt":
        with pytest.raises(KeyboardInterrupt):
            write_heatmap(np.eye(7, dtype=int) * 6, png)
    else:
        with pytest.raises(OSError) as e:
            write_heatmap(np.eye(7, dtype=int) * 6, png)
        assert e.value.errno == errno.ENOSPC and e.value.filename == str(png)
    assert png.read_bytes() == earlier
    assert sorted(p.name for p in tmp_path.iterdir()) == ["conf.png"]  # no temporary left
    monkeypatch.setattr(Figure, "savefig", real_savefig)
    svg = tmp_path / "new" / "conf.svg"  # the format of the name, the folders made
    write_heatmap(np.eye(7, dtype=int) * 6, svg)
    assert b"<svg" in svg.read_bytes()


def test_perception_matrix_rows_normalised(tmp_path):
    conf = np.diag([5, 4, 3, 2, 3, 4, 5])
    conf[1, 2] = 1
    doc = perception_matrix(conf, model="m")
    p = np.array(doc["probabilities"])
    np.testing.assert_allclose(p.sum(1), 1)
    assert p[1, 2] == pytest.approx(0.2) and doc["n_series"] == int(conf.sum())
    assert doc["statuses"] == list(range(-3, 4))
    write_matrix(doc, tmp_path / "pm.json")
    assert load_matrix(tmp_path / "pm.json")["counts"] == conf.tolist()
    conf[3] = 0
    with pytest.raises(MatrixError, match=r"true status \[0\]"):
        perception_matrix(conf)
    assert np.allclose(np.array(perception_matrix(conf, smoothing=1)["probabilities"])[3], 1 / 7)
    bad = dict(doc, probabilities=[[1.0] * 7] * 7)
    write_matrix(bad, tmp_path / "bad.json")
    with pytest.raises(MatrixError, match="row for status -3 sums to 7"):
        load_matrix(tmp_path / "bad.json")


def test_perception_matrix_refuses_what_is_no_odd_square_of_counts():
    """The confusion must be a square odd-sized matrix (statuses -n..n) of non-negative
    integer counts: a 6x6, a count of -1 and one of 2.5 are refused; a count a rounding away
    from an integer (4.999999999) is that integer."""
    for bad, why in ((np.eye(6, dtype=int) * 3 + 1, "square odd-sized matrix"),
                     (np.eye(7, dtype=int) * 5 - np.eye(7, k=1, dtype=int),
                      "non-negative integers"),
                     (np.eye(7) * 5 + np.eye(7, k=1) * 2.5, "non-negative integers")):
        with pytest.raises(MatrixError, match=why):
            perception_matrix(bad)
    doc = perception_matrix(np.eye(7) * (5 - 1e-9))
    assert doc["counts"] == (np.eye(7, dtype=int) * 5).tolist() and doc["n_series"] == 35


def test_load_matrix_refuses_a_document_that_is_no_p_of_z_given_s(tmp_path):
    """load_matrix checks statuses -n..n in order, finite non-negative probabilities whose
    rows sum to 1 (within 1e-6: a row of 0.995 is refused) and counts of the same k x k."""
    good = perception_matrix(np.diag([5, 4, 3, 2, 3, 4, 5]))
    write_matrix(good, tmp_path / "good.json")
    assert load_matrix(tmp_path / "good.json")["statuses"] == list(range(-3, 4))
    probs = np.array(good["probabilities"])
    negative = probs.copy()
    negative[0, :2] = [1.5, -0.5]  # (still sums to 1)
    short = probs.copy()
    short[2, 2] = 0.995
    cases = {"order": (dict(good, statuses=[3, 2, 1, 0, -1, -2, -3]), r"`statuses` must be "
                       r"\[-n\.\.n\]"),
             "negative": (dict(good, probabilities=negative.tolist()), "finite and >= 0"),
             "counts": (dict(good, counts=np.eye(5, dtype=int).tolist()),
                        r"`counts` must be 7x7, got shape \(5, 5\)"),
             "sum": (dict(good, probabilities=short.tolist()),
                     "row for status -1 sums to 0.995, not 1")}
    for name, (doc, why) in cases.items():
        write_matrix(doc, tmp_path / f"{name}.json")
        with pytest.raises(MatrixError, match=why):
            load_matrix(tmp_path / f"{name}.json")


def test_cli_train_evaluate_export(tmp_path, capsys):
    x, y = _toy(n_per_class=8, length=70, seed=3)
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist())
    model = tmp_path / "model"
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model),
                             "--seed", "3", "--epochs", "3", "--threads", "1", "--quiet",
                             "--json"], capsys)
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["n_validation"] + summary["n_train"] == 56 and summary["seed"] == 3
    for name in ("model.safetensors", "config.json", "training_curve.csv",
                 "validation_confusion.json", "split.json", "MODEL_CARD.md"):
        assert (model / name).is_file(), name
    assert "--seed 3" in (model / "MODEL_CARD.md").read_text()
    # The folder's JSON is strict (bare NaN is not JSON): a class without validation series.
    one = D.write_folder(tmp_path / "one_r3", list(x[:48]) + [x[-1]], y[:48].tolist() + [3])
    rc, out, err = _run_cli(["perception", "train", "--data", str(one), "--out",
                             str(tmp_path / "m_one"), "--seed", "3", "--epochs", "1",
                             "--select", "last", "--threads", "1", "--quiet"], capsys)
    assert rc == 0, err

    def no_nan(token):
        raise AssertionError(f"non-standard JSON constant {token}")

    for name in ("validation_confusion.json", "training.json"):
        json.loads((tmp_path / "m_one" / name).read_text(), parse_constant=no_nan)
    assert "none held out" in (tmp_path / "m_one" / "MODEL_CARD.md").read_text()
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model)],
                            capsys)
    assert rc == 2 and "--force" in err

    png = tmp_path / "figures" / "new" / "conf.png"  # folders made, as `export` makes them
    rc, out, err = _run_cli(["perception", "evaluate", "--data", str(folder), "--model",
                             str(model), "--json", "--heatmap", str(png), "--split",
                             "validation"], capsys)
    assert rc == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    assert list(res)[:4] == ["n", "accuracy", "confusion", "repaired_nan"]
    assert res["n"] == summary["n_validation"]
    assert np.array(res["confusion"]).sum() == res["n"]
    assert png.stat().st_size > 1000
    assert res["in_training_split"] == 0 and "training split" not in err
    # The whole folder: the series the model trained on are counted and noted.
    rc, out, err = _run_cli(["perception", "evaluate", "--data", str(folder), "--model",
                             str(model), "--json"], capsys)
    res = json.loads(out.strip().splitlines()[-1])
    assert rc == 0 and res["n"] == 56 and res["in_training_split"] == summary["n_train"]
    assert f"note: {summary['n_train']} of the 56 series were in this model's training" in err
    pm = tmp_path / "pm.json"
    rc, out, err = _run_cli(["perception", "export", "--data", str(folder), "--model",
                             str(model), "--out", str(pm)], capsys)
    assert rc == 0, err
    doc = load_matrix(pm)
    assert doc["n_series"] == 56 and np.array(doc["counts"]).shape == (7, 7)

    rc, out, err = _run_cli(["perception", "evaluate", "--data", str(tmp_path / "nope"),
                             "--model", str(model)], capsys)
    assert rc == 2 and "data folder not found" in err


def test_default_model_on_train_valid_set(published_data):
    clf = load_model()
    ds = D.load_folder(published_data / "train_valid_set", clf.config.length)
    res = evaluate(clf, ds)
    assert res["n"] == 145
    assert np.array(res["confusion"]).shape == (7, 7)
    assert res["statuses"] == list(range(-3, 4))
    assert all(row > 0 for row in np.array(res["confusion"]).sum(1))
    assert res["accuracy"] > 0.8  # most of this set was trained on


def test_default_model_shipped_files():
    from perception.model import default_model_dir

    d = default_model_dir()
    for name in ("model.safetensors", "config.json", "MODEL_CARD.md", "perception_matrix.json",
                 "validation_confusion.json", "training_curve.csv", "split.json"):
        assert (d / name).is_file(), name
    doc = load_matrix(d / "perception_matrix.json")
    # p(z|s) comes from the training command's out-of-fold CV (`perception export --from-cv`).
    cv = json.loads((d / "training.json").read_text())["cv"]
    assert doc["counts"] == cv["ensemble_confusion"] and "cross-validation" in doc["source"]
    # The new-session p(z|s) is the leave-one-session-out CV of the same recipe.
    sessions = json.loads((d / "training.json").read_text())["cv_sessions"]
    assert sessions["split"] == "session" and sessions["n"] == doc["n_series"]
    new = load_matrix(d / "perception_matrix_new_session.json")
    assert new["counts"] == sessions["ensemble_confusion"]
    assert "leave-one-session-out" in new["source"]
    assert sum(r["n_valid"] for r in sessions["rows"]) == sessions["n"]
    assert (d / "model.safetensors").stat().st_size < 1_000_000
    # The per-series out-of-fold predictions add up to the CV confusions p(z|s) is built from.
    for name, report in (("cv_predictions.csv", cv), ("cv_sessions_predictions.csv", sessions)):
        assert report["predictions_file"] == name
        with open(d / name, newline="") as fh:
            rows = list(csv.DictReader(fh))
        conf = np.zeros((7, 7), dtype=int)
        for row in rows:
            conf[int(row["true"]) + 3, int(row["predicted"]) + 3] += 1
            assert not Path(row["file"]).is_absolute(), row["file"]  # no machine paths shipped
        assert conf.tolist() == report["ensemble_confusion"], name


def test_default_model_validation_split_reproduces_its_card(published_data, capsys):
    from perception.model import default_model_dir

    d = default_model_dir()
    saved = json.loads((d / "validation_confusion.json").read_text())
    rc, out, err = _run_cli(["perception", "evaluate", "--data",
                             str(published_data / "train_valid_set"), "--data",
                             str(published_data / "offset_sweep"), "--split", "validation",
                             "--json"], capsys)
    assert rc == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    assert res["n"] == saved["n"]
    assert res["confusion"] == saved["confusion"]


def test_cli_synthetic_data_joins_training_only(tmp_path, capsys):
    x, y = _toy(n_per_class=6, length=70, seed=4)
    real = D.write_folder(tmp_path / "real", list(x), y.tolist())
    xs, ys = _toy(n_per_class=3, length=70, seed=5)
    # one synthetic series is a copy of a real one: it must not train if that one validates
    syn = D.write_folder(tmp_path / "syn", list(xs) + list(x), ys.tolist() + y.tolist(),
                         names=[f"s{i}.txt" for i in range(len(ys) + len(y))])
    model = tmp_path / "m"
    rc, out, err = _run_cli(["perception", "train", "--data", str(real), "--synthetic", str(syn),
                             "--out", str(model), "--seed", "0", "--epochs", "2", "--threads",
                             "1", "--quiet", "--json"], capsys)
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    split = json.loads((model / "split.json").read_text())
    assert all("/real/" in item["file"] for item in split["validation"])
    val_hashes = {item["sha1"] for item in split["validation"]}
    assert not val_hashes & {item["sha1"] for item in split["train"]}
    # real training series + the synthetic series that copy no recording, each counted once
    n_real_train = len(y) - summary["n_validation"]
    assert summary["n_train"] == n_real_train + len(ys)
    assert summary["duplicates_dropped"] == summary["synthetic_duplicates_dropped"] == len(y)
    assert f"({len(y)} duplicate(s) dropped, {len(y)} of them twin series)" in \
        (model / "MODEL_CARD.md").read_text()
    assert "--synthetic" in summary["command"]
    # a second twin folder repeating the first: its copies are counted too
    D.write_folder(tmp_path / "syn2", list(xs), ys.tolist())
    rc, out, err = _run_cli(["perception", "train", "--data", str(real), "--synthetic", str(syn),
                             "--synthetic", str(tmp_path / "syn2"), "--out", str(model),
                             "--seed", "0", "--epochs", "1", "--threads", "1", "--quiet",
                             "--json", "--force"], capsys)
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["n_train"] == n_real_train + len(ys)
    assert summary["synthetic_duplicates_dropped"] == len(y) + len(ys)
    # a twin copy of a recording under another label: named, not trained on
    D.write_folder(tmp_path / "syn3", [x[0]], [int(y[0]) + 1 if y[0] < 3 else 2],
                   names=["odd.txt"])
    rc, out, err = _run_cli(["perception", "train", "--data", str(real), "--synthetic",
                             str(tmp_path / "syn3"), "--out", str(tmp_path / "m3"), "--seed",
                             "0", "--epochs", "1", "--threads", "1", "--quiet"], capsys)
    assert rc == 2 and "odd.txt: labelled" in err and "identical to" in err, err


def test_evaluate_reports_accuracy_per_recording_session():
    from perception.evaluate import format_report

    class Fixed:  # predicts status +1 for every series
        n = 3

        def predict(self, series, sessions=None):
            z = np.ones(len(series), dtype=np.int64)
            return z, np.full((len(series), 7), 1 / 7)

    x, _ = _toy(n_per_class=1)
    labels = np.array([1, 1, 1, 0, 0, 1, -1])  # 240601: 3/3 right, 240602: 1/4 right
    ds = _dataset(x, labels)
    ds.files = [f"d/24060{1 if i < 3 else 2}-{i}.txt" for i in range(7)]
    res = evaluate(Fixed(), ds)
    assert res["by_session"] == {
        "240601": {"n": 3, "accuracy": 1.0, "map": "single scale", "named_by": ["file name"]},
        "240602": {"n": 4, "accuracy": 0.25, "map": "single scale", "named_by": ["file name"]}}
    assert ("per recording session (series, labels read in): 240601 100.0 % (3, single scale), "
            "240602 25.0 % (4, single scale)") in format_report(res)


def test_evaluate_lists_the_misclassified_series_and_counts_padded_and_repaired():
    """`misclassified`: each series read wrong (file, true, predicted status, p = the largest
    probability, the predicted status's); `padded`: the series padded to T; `repaired_nan`:
    the NaN samples repaired over the set (not the series that had any)."""

    class Fixed:  # predicts status +1 for every series, p(+1) = 0.6
        n = 3

        def predict(self, series, sessions=None):
            probs = np.tile([0.05, 0.05, 0.1, 0.1, 0.6, 0.05, 0.05], (len(series), 1))
            return np.ones(len(series), dtype=np.int64), probs

    x, _ = _toy(n_per_class=1)
    ds = _dataset(x[:4], np.array([1, 1, 0, -1]))
    ds.files = [f"d/240601-{i}.txt" for i in range(4)]
    ds.padded = np.array([False, True, False, True])
    ds.repaired = np.array([3, 0, 0, 0])
    ds.repaired_nan = 3  # three samples, all in one series
    res = evaluate(Fixed(), ds)
    assert res["accuracy"] == 0.5
    assert res["misclassified"] == [
        {"file": "d/240601-2.txt", "true": 0, "predicted": 1, "p": pytest.approx(0.6)},
        {"file": "d/240601-3.txt", "true": -1, "predicted": 1, "p": pytest.approx(0.6)}]
    assert res["padded"] == 2 and res["repaired_nan"] == 3


def test_a_twin_dataset_in_the_data_slot_is_refused_and_unstamped_synthetic_is_warned(
        tmp_path, capsys):
    """A twin folder passed as --data was validated on and carded as 'real series never
    trained on'; recordings passed as --synthetic were carded as twin series."""
    x, y = _toy(n_per_class=6, length=70, seed=4)
    twin = D.write_folder(tmp_path / "twin", list(x), y.tolist())
    (twin / "offsets.csv").write_text(f"{D.TWIN_DATASET_STAMP}: seed 0, engine surrogate\n"
                                      "file,label,offset_mm\n")
    assert D.is_twin_dataset(twin)
    base = ["perception", "train", "--out", str(tmp_path / "m"), "--epochs", "1", "--threads",
            "1", "--quiet"]
    rc, _, err = _run_cli(base + ["--data", str(twin)], capsys)
    assert rc == 2 and f"--data {twin} is a twin dataset" in err and "--synthetic" in err
    assert not (tmp_path / "m").exists()
    plain = D.write_folder(tmp_path / "plain", list(x), y.tolist())
    rc, _, err = _run_cli(base + ["--synthetic", str(plain)], capsys)
    assert rc == 0, err
    # one project warning line (it printed Python's format, with a source line)
    assert f"ffc-twin: warning: --synthetic {plain} has no offsets.csv from `ffc-twin dataset " \
           "generate`" in err and "UserWarning" not in err
    # a folder that is not there: its own error, and no warning about its offsets.csv
    rc, _, err = _run_cli(base + ["--synthetic", str(tmp_path / "nope"), "--force"], capsys)
    assert rc == 2 and "data folder not found" in err and "offsets.csv" not in err, err
    # --cv-sessions on one session (a twin folder) fails before any cross-validation runs
    rc, out, err = _run_cli(base + ["--synthetic", str(twin), "--select", "last", "--cv", "2",
                                    "--cv-sessions", "--force"], capsys)
    assert rc == 2 and "--cv-sessions: leave-one-session-out needs at least two" in err
    assert "cross-validating" not in out and "fold" not in out


def test_card_paths_stay_readable(tmp_path, monkeypatch):
    """Cards name data below or beside the working folder relatively (`../shared/...`, as the
    shipped card does) and anything further away as given (`/tmp/x`, never `../../tmp/x`)."""
    from perception.train import _portable

    work = tmp_path / "a" / "repo"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    assert _portable(work / "d" / "x.txt") == "d/x.txt"
    assert _portable(tmp_path / "a" / "shared" / "x.txt") == "../shared/x.txt"
    assert _portable(tmp_path / "far" / "x.txt") == str(tmp_path / "far" / "x.txt")


def test_a_time_shift_shows_the_series_own_later_samples():
    # One 80-sample ramp: window = its first 16, tail = the next 16 (TAIL_SAMPLES).
    ramp = np.arange(80 * 3, dtype=np.float32).reshape(80, 3)
    window, tail = ramp[None, :16].repeat(200, 0), ramp[None, 16:32].repeat(200, 0)
    cfg = TrainConfig(max_shift=5)
    out = augment(window, cfg, np.random.default_rng(0), tail)
    seen = set()
    for o in out:
        start = int(o[-1, 0] // 3) - 15  # the ramp's sample index at the window's end
        if start >= 0:  # a later start: exactly the ramp's samples start..start+15
            np.testing.assert_array_equal(o, ramp[start:start + 16])
        else:  # an earlier one: the first sample held for -start samples, then the ramp
            np.testing.assert_array_equal(o, np.concatenate([ramp[:1].repeat(-start, 0),
                                                             ramp[:16 + start]]))
        seen.add(start)
    assert seen == set(range(-5, 6))
    # a tail shorter than the shift (or none): past the kept samples the last one is held
    short = augment(window, cfg, np.random.default_rng(0), tail[:, :2])
    none = augment(window, cfg, np.random.default_rng(0))
    for o, s, n in zip(out, short, none, strict=True):
        start = int(o[-1, 0] // 3) - 15
        if start > 2:
            np.testing.assert_array_equal(s, np.concatenate([ramp[start:18], ramp[17:18].repeat(
                start - 2, 0)]))
        if start > 0:
            np.testing.assert_array_equal(n, np.concatenate([ramp[start:16], ramp[15:16].repeat(
                start, 0)]))
        else:
            np.testing.assert_array_equal(s, o)
            np.testing.assert_array_equal(n, o)


def test_training_reports_padded_and_repaired_series(tmp_path, capsys):
    x, y = _toy(n_per_class=4, length=70, seed=6)
    series = [s[:60] if i % 5 == 0 else s for i, s in enumerate(x)]  # 6 of 28 shorter than T
    folder = D.write_folder(tmp_path / "rec", series, y.tolist())
    lines = (folder / "00001.txt").read_text().splitlines()
    lines[7] = "nan 1.0 2.0"
    (folder / "00001.txt").write_text("\n".join(lines) + "\n")
    model = tmp_path / "m"
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model),
                             "--seed", "0", "--epochs", "1", "--threads", "1", "--quiet",
                             "--json"], capsys)
    assert rc == 0, err
    assert "note: 6 series shorter than T = 66 samples (perception.length), padded" in out
    summary = json.loads(out.strip().splitlines()[-1])
    assert (summary["padded"], summary["repaired_nan"]) == (6, 1)
    assert "(6 of the 28 padded; 1 NaN/inf\n  sample(s) repaired" in \
        (model / "MODEL_CARD.md").read_text()


def test_a_training_side_of_one_status_is_refused(tmp_path, capsys):
    """A folder of one status trained in silence and headlined 'validation accuracy 100.00 %
    (4/4), macro-F1 1.0000'."""
    x, y = _toy(n_per_class=6, length=70, seed=4)
    one = D.write_folder(tmp_path / "one", list(x[y == -3]), y[y == -3].tolist())
    rc, out, err = _run_cli(["perception", "train", "--data", str(one), "--out",
                             str(tmp_path / "a" / "b" / "m"), *QUICK_TRAIN], capsys)
    assert rc == 2 and "training on" not in out
    assert f"ffc-twin: error: {one}: the training side holds status -3 (L3) only; a " \
        "classifier needs series of two or more of the statuses -3..3" in err
    # nor its lock, nor the parents the lock made (they were left behind, empty)
    assert not (tmp_path / "a").exists()


def test_a_status_with_no_training_series_is_warned_and_recorded(tmp_path, capsys):
    x, y = _toy(n_per_class=6, length=70, seed=4)
    keep = (y != 0) & (y != 3)
    data = D.write_folder(tmp_path / "no_m", list(x[keep]), y[keep].tolist())
    model = tmp_path / "m"
    rc, out, err = _run_cli(["perception", "train", "--data", str(data), "--out", str(model),
                             *QUICK_TRAIN], capsys)
    assert rc == 0, err
    assert f"ffc-twin: warning: {data}: no training series of status(es) +0 (M), +3 (R3): the " \
        "model is trained on 5 of the 7 statuses and never reads the others" in err
    assert json.loads((model / "training.json").read_text())["missing_statuses"] == [0, 3]
    card = (model / "MODEL_CARD.md").read_text()
    accuracy = card[card.index("## Validation"):card.index("| status |")]
    assert "Trained and validated on 5 of 7 classes; no training series of +0 (M), +3 (R3)" \
        in accuracy
    # all statuses present: no such line, nothing missing recorded
    full = D.write_folder(tmp_path / "full", list(x), y.tolist())
    rc, out, err = _run_cli(["perception", "train", "--data", str(full), "--out", str(model),
                             *QUICK_TRAIN, "--force"], capsys)
    assert rc == 0 and "warning" not in err, err
    assert json.loads((model / "training.json").read_text())["missing_statuses"] == []
    assert "classes; no training series" not in (model / "MODEL_CARD.md").read_text()


def test_a_validation_split_without_statuses_the_model_trains_is_warned(tmp_path, capsys):
    """--data of one status with --synthetic of all seven trained (two statuses on the training
    side) and validated on that one status alone, headlining 100 % in silence."""
    x, y = _toy(n_per_class=6, length=70, seed=4)
    real = D.write_folder(tmp_path / "real", list(x[y == -3]), y[y == -3].tolist())
    xs, ys = _toy(n_per_class=3, length=70, seed=5)
    syn = D.write_folder(tmp_path / "syn", list(xs), ys.tolist(),
                         names=[f"s{i}.txt" for i in range(len(ys))])
    model = tmp_path / "m"
    rc, out, err = _run_cli(["perception", "train", "--data", str(real), "--synthetic", str(syn),
                             "--out", str(model), *QUICK_TRAIN], capsys)
    assert rc == 0, err
    assert (f"ffc-twin: warning: {real}: the validation split holds no series of status(es) -2 "
            "(L2), -1 (L1), +0 (M), +1 (R1), +2 (R2), +3 (R3), which the model is trained on"
            in err), err
    # ... and recorded, as a status with no training series is
    summary = json.loads((model / "training.json").read_text())
    assert summary["missing_statuses"] == [] and summary["unvalidated_statuses"] == [
        -2, -1, 0, 1, 2, 3]
    card = (model / "MODEL_CARD.md").read_text()
    accuracy = card[card.index("## Validation"):card.index("| status |")]
    assert "Trained on 7 and validated on 1 of 7 classes; no validation series of -2 (L2), " \
        "-1 (L1), +0 (M), +1 (R1), +2 (R2), +3 (R3): the figures cover the classes " \
        "validated." in accuracy, accuracy
    # a validation split of every status trained: no such warning
    rc, out, err = _run_cli(["perception", "train", "--data", str(syn), "--out", str(model),
                             *QUICK_TRAIN, "--force"], capsys)
    assert rc == 0 and "validation split holds no series" not in err, err
    assert json.loads((model / "training.json").read_text())["unvalidated_statuses"] == []
    assert "classes; no" not in (model / "MODEL_CARD.md").read_text()


def _twin_folder(folder, x, y, width_mm, edges_mm=(-0.419, 0.419), seed=0):
    """A twin dataset as `dataset generate` writes it: the series, and offsets.csv with each
    label's offset drawn uniformly in its region of width `width_mm`."""
    from twin.regions import region_interval

    rng = np.random.default_rng(seed)
    folder = D.write_folder(folder, list(x), y.tolist())
    names = [line.split()[0] for line in (folder / "index.txt").read_text().splitlines()]
    rows = [f"{name},{int(k)},{rng.uniform(*region_interval(int(k), edges_mm, width_mm)):.6f}"
            for name, k in zip(names, y, strict=True)]
    (folder / "offsets.csv").write_text(f"{D.TWIN_DATASET_STAMP}: seed 0, engine surrogate\n"
                                        "file,label,offset_mm\n" + "\n".join(rows) + "\n")
    return folder


def test_the_width_the_labels_mean_is_recorded_and_read(tmp_path, capsys):
    """A model's statuses mean regions as wide as its training labels' (the shipped ones: the
    published δ = 0.5 mm); training.json records it, so a scenario of another
    regions.width_mm is warned of (twin.scenario_fit.label_width_fit)."""
    import math

    from perception.model import PUBLISHED_WIDTH_MM, label_width_mm
    from perception.train import (
        folder_label_width,
        offsets_width_bounds,
        stamped_label_width,
    )

    x, y = _toy(n_per_class=6, length=70, seed=4)
    narrow = _twin_folder(tmp_path / "narrow", x, y, 0.2)
    lo, hi = offsets_width_bounds(narrow)
    assert lo <= 0.2 <= hi < 0.5
    assert folder_label_width(narrow, 0.5) == 0.2  # (the scenario's 0.5 fits no bound)
    assert folder_label_width(_twin_folder(tmp_path / "wide", x, y, 0.5), 0.2) == 0.5
    plain = D.write_folder(tmp_path / "plain", list(x), y.tolist())
    assert offsets_width_bounds(plain) is None and folder_label_width(plain, 0.2) == 0.5
    base = ["perception", "train", *QUICK_TRAIN]
    model = tmp_path / "m"
    rc, out, err = _run_cli(base + ["--synthetic", str(narrow), "--out", str(model)], capsys)
    assert rc == 0, err
    assert "note: the labels are regions δ = 0.2 mm wide" in out
    doc = json.loads((model / "training.json").read_text())
    assert doc["label_width_mm"] == 0.2 and doc["label_widths_mm"] == {str(narrow): 0.2}
    assert "- Labels: statuses are regions δ = 0.2 mm wide" in (model / "MODEL_CARD.md").read_text()
    assert label_width_mm(model) == load_model(model).label_width_mm == 0.2
    # the width the stamp line names (dataset generate writes it) is taken as it stands, over
    # the bounds and the scenario's width
    stamped = _twin_folder(tmp_path / "stamped", x, y, 0.5)
    text = (stamped / "offsets.csv").read_text()
    (stamped / "offsets.csv").write_text(text.replace("engine surrogate",
                                                      "engine surrogate, regions.width_mm 0.45", 1))
    assert stamped_label_width(stamped) == 0.45 == folder_label_width(stamped, 0.5)
    assert stamped_label_width(narrow) is None and stamped_label_width(plain) is None
    # recordings with twin series of another width: said, recorded as no one width
    rc, out, err = _run_cli(base + ["--data", str(plain), "--synthetic", str(narrow), "--out",
                                    str(model), "--force"], capsys)
    assert rc == 0, err
    assert (f"ffc-twin: warning: the training folders' labels are regions of different widths "
            f"({plain}: 0.5 mm, {narrow}: 0.2 mm)") in err
    doc = json.loads((model / "training.json").read_text())
    assert doc["label_width_mm"] is None
    assert math.isnan(label_width_mm(model))
    # a training.json without the field (older models, the shipped ones): the published δ
    del doc["label_width_mm"]
    (model / "training.json").write_text(json.dumps(doc))
    assert label_width_mm(model) == PUBLISHED_WIDTH_MM == 0.5
    assert label_width_mm(None) == 0.5  # (perception/default_model)
    (model / "training.json").write_text(json.dumps(dict(doc, label_width_mm="wide")))
    with pytest.raises(ModelError, match=r"training\.json: label_width_mm = 'wide': must be a "
                                         r"positive number of mm"):
        load_model(model)


def test_training_json_records_the_strokes_rate_scenario_and_versions(tmp_path, capsys, repo_root,
                                                                     monkeypatch):
    """training.json recorded neither the training series' length nor their sensor rate, the
    ffc-twin and drake versions, nor the scenario beyond a path inside `command`: a model of
    90 Hz strokes could not be told from one of the published 45 Hz ones
    (twin.scenario_fit.stroke_fit then held it to the published 58-75 samples)."""
    import hashlib

    from perception.train import (
        offsets_stamp,
        stamped_sample_rate,
        training_sample_rate,
        training_stroke_samples,
    )
    from twin.provenance import versions

    x, y = _toy(n_per_class=6, length=70, seed=4)
    series = [s[:62 + i % 9] for i, s in enumerate(x)]  # 62..70 samples
    twin = _twin_folder(tmp_path / "twin", series, y, 0.5)
    text = (twin / "offsets.csv").read_text()
    (twin / "offsets.csv").write_text(text.replace(
        "engine surrogate", "engine surrogate, regions.width_mm 0.5, sensor.sample_rate 90.0, "
        "ffc_twin_version 0.1.0, drake_version not installed", 1))
    assert offsets_stamp(twin) == {"seed": "0", "engine": "surrogate",
                                   "regions.width_mm": "0.5", "sensor.sample_rate": "90.0",
                                   "ffc_twin_version": "0.1.0", "drake_version": "not installed"}
    assert stamped_sample_rate(twin) == 90.0
    # the older stamp lines read as before, naming no rate; recordings name none either
    old = _twin_folder(tmp_path / "old", series, y, 0.5)
    plain = D.write_folder(tmp_path / "plain", series, y.tolist())
    assert offsets_stamp(old) == {"seed": "0", "engine": "surrogate"}
    assert stamped_sample_rate(old) is None and offsets_stamp(plain) is None
    assert training_sample_rate([twin, old]) == (None, {str(twin): 90.0, str(old): None})
    yaml = tmp_path / "s.yaml"
    yaml.write_text("R90:\n  sensor:\n    sample_rate: 90.0\n")
    model = tmp_path / "m"
    # given relative, recorded absolute: {file, name, sha256}, as simulate and hil run --json
    # record theirs (twin.provenance.scenario_record; training.json kept the path as given)
    monkeypatch.chdir(tmp_path)
    rc, out, err = _run_cli(["perception", "train", "--synthetic", str(twin), "--out",
                             str(model), *QUICK_TRAIN, "--scenario", "s.yaml",
                             "--scenario-name", "R90"], capsys)
    assert rc == 0, err
    doc = json.loads((model / "training.json").read_text())
    split = json.loads((model / "split.json").read_text())
    names = [line.split()[0] for line in (twin / "index.txt").read_text().splitlines()]
    on_train = {Path(item["file"]).name for item in split["train"]}
    trained = [len(s) for name, s in zip(names, series, strict=True) if name in on_train]
    assert len(trained) == doc["n_train"] and min(trained) < max(trained)
    assert doc["stroke_samples"] == {"min": min(trained), "max": max(trained)}
    assert training_stroke_samples(model) == (min(trained), max(trained))
    assert doc["sample_rate_hz"] == 90.0 and doc["sample_rates_hz"] == {str(twin): 90.0}
    assert doc["scenario"] == {"file": str(yaml.resolve()), "name": "R90",
                               "sha256": hashlib.sha256(yaml.read_bytes()).hexdigest()}
    assert {key: doc[key] for key in versions()} == versions()
    card = (model / "MODEL_CARD.md").read_text()
    assert f"ffc-twin {versions()['ffc_twin_version']}, drake " in card
    assert f"- Scenario: `R90` of `{yaml.resolve()}` (sha256 {doc['scenario']['sha256']})." \
        in card
    assert (f"- Strokes: the training series hold {min(trained)}-{max(trained)} samples, "
            "sampled at 90 Hz") in card
    # recordings (no rate said), the packaged scenario (its file's sha256)
    rc, out, err = _run_cli(["perception", "train", "--data", str(plain), "--out", str(model),
                             *QUICK_TRAIN, "--force"], capsys)
    assert rc == 0, err
    doc = json.loads((model / "training.json").read_text())
    from twin.scenario import default_scenario_file

    assert doc["sample_rate_hz"] is None and doc["sample_rates_hz"] == {str(plain): None}
    assert doc["scenario"] == {"file": None, "name": "Default", "sha256": hashlib.sha256(
        default_scenario_file().read_bytes()).hexdigest()}
    assert "at a sensor rate the data do not record" in (model / "MODEL_CARD.md").read_text()
    # a training.json without the range (the shipped models): None; a bad one: named
    assert training_stroke_samples(None) is None
    assert (repo_root / "perception" / "twin_model" / "training.json").is_file()
    assert training_stroke_samples(repo_root / "perception" / "twin_model") is None
    (model / "training.json").write_text(json.dumps(dict(doc, stroke_samples={"min": 9,
                                                                               "max": 3})))
    with pytest.raises(ModelError, match=r"training\.json: stroke_samples = .*whole numbers"):
        training_stroke_samples(model)


def test_training_on_series_over_twice_t_is_refused_naming_the_file(tmp_path, capsys):
    """Series longer than 2T (a 90 Hz stroke of ~136 samples at T = 66) trained a model on their
    first T samples, under half of each, which no command would then run on such strokes (the
    loaders refuse them): refused, the file named, nothing written."""
    x, y = _toy(n_per_class=6, length=140, seed=4)
    folder = D.write_folder(tmp_path / "long", list(x), y.tolist())
    model = tmp_path / "m"
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model),
                             *QUICK_TRAIN], capsys)
    assert rc == 2 and "Traceback" not in err
    assert err.startswith(f"ffc-twin: error: {folder}/") and ": 140 samples, at most 132" in err, err
    assert "training on" not in out and not model.exists()
    # at T = 70 (perception.length) the same series train
    yaml = tmp_path / "s.yaml"
    yaml.write_text("Default:\n  perception:\n    length: 70\n")
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model),
                             *QUICK_TRAIN, "--scenario", str(yaml)], capsys)
    assert rc == 0, err
    assert json.loads((model / "training.json").read_text())["stroke_samples"] == {
        "min": 140, "max": 140}




def test_an_offsets_csv_that_is_no_regular_file_or_too_big_is_refused_not_read(
        tmp_path, capsys, monkeypatch):
    """A FIFO named offsets.csv in a --data/--synthetic folder hung `perception train` for ever
    (the stamp line's open blocks), and a sparse 2 GB one was read whole: refused, naming it,
    before any training (`perception.train._offsets_bytes`)."""
    import os
    import re

    import perception.data
    from perception.train import folder_label_width, offsets_stamp, offsets_width_bounds

    x, y = _toy(n_per_class=6, length=70, seed=4)
    plain = D.write_folder(tmp_path / "plain", list(x), y.tolist())
    os.mkfifo(plain / "offsets.csv")
    fifo = r"offsets\.csv: not a regular file \(a FIFO\)"
    with fail_if_blocked():
        for read in (offsets_stamp, offsets_width_bounds, lambda d: folder_label_width(d, 0.5)):
            with pytest.raises(D.DataError, match=fifo):
                read(plain)
        rc, out, err = _run_cli(["perception", "train", "--data", str(plain), "--out",
                                 str(tmp_path / "m"), *QUICK_TRAIN], capsys)
    assert rc == 2 and re.search(fifo, err), err
    assert not (tmp_path / "m" / "model.safetensors").exists()
    # one over the cap (perception.data.MAX_OFFSETS_BYTES), its stamp line intact: refused unread
    twin = _twin_folder(tmp_path / "twin", x, y, 0.5)
    size = (twin / "offsets.csv").stat().st_size
    monkeypatch.setattr(perception.data, "MAX_OFFSETS_BYTES", size - 1)
    for read in (offsets_stamp, offsets_width_bounds):
        with pytest.raises(D.DataError, match=rf"offsets\.csv: {size} bytes, over the "
                                              rf"{size - 1} bytes cap"):
            read(twin)
    monkeypatch.setattr(perception.data, "MAX_OFFSETS_BYTES", size)
    assert offsets_stamp(twin) == {"seed": "0", "engine": "surrogate"}
    # none at all, or a dangling link of that name: recordings, as before
    assert offsets_stamp(tmp_path / "none") is None
    os.remove(plain / "offsets.csv")
    os.symlink(tmp_path / "gone.csv", plain / "offsets.csv")
    assert offsets_stamp(plain) is None and offsets_width_bounds(plain) is None


def test_the_stroke_lengths_of_a_training_json_with_a_bom_are_read_and_a_bad_one_named(
        tmp_path):
    """training_stroke_samples read training.json as plain UTF-8 and took one with a BOM (an
    editor's "UTF-8 with BOM") for one recording nothing: the model's strokes were checked
    against the published 58-75 in silence. It reads past a BOM now; a training.json that is
    there but cannot be read (a FIFO, refused before it is opened; not UTF-8; no JSON; no
    object) is a ModelError naming it, as a malformed range was; none at all is None."""
    import os

    from perception.train import training_stroke_samples

    model = tmp_path / "m"
    model.mkdir()
    info = model / "training.json"
    assert training_stroke_samples(model) is None  # none there
    text = json.dumps({"n_train": 9, "stroke_samples": {"min": 120, "max": 124}})
    info.write_text(text)
    assert training_stroke_samples(model) == (120, 124)
    info.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert training_stroke_samples(model) == (120, 124)
    for raw, message in ((b'{"stroke_samples": ', r"training\.json:1: not valid JSON"),
                         (b"\xff{}", r"training\.json: not UTF-8 text"),
                         (b"[1, 2]", r"training\.json: a JSON list, not the object")):
        info.write_bytes(raw)
        with pytest.raises(ModelError, match=message + ".*put back the one `perception "
                                                       "train` wrote"):
            training_stroke_samples(model)
    info.unlink()
    os.mkfifo(info)
    with fail_if_blocked(), pytest.raises(ModelError, match=r"training\.json: cannot read it: not "
                                                            r"a regular file \(a FIFO\)"):
        training_stroke_samples(model)


def test_a_twin_datasets_offsets_csv_with_a_bom_is_still_a_twin_dataset(tmp_path):
    """offsets_stamp and offsets_width_bounds matched the stamp line without reading past a
    UTF-8 BOM (an editor saving offsets.csv "with BOM"): the twin dataset passed as recordings
    (no stamp, the published δ) where the stamp said otherwise."""
    from perception.train import folder_label_width, offsets_stamp, offsets_width_bounds

    x, y = _toy(n_per_class=6, length=70, seed=4)
    twin = _twin_folder(tmp_path / "twin", x, y, 0.25)
    stamp, bounds = offsets_stamp(twin), offsets_width_bounds(twin)
    assert stamp == {"seed": "0", "engine": "surrogate"} and bounds is not None
    assert folder_label_width(twin, 0.25) == 0.25
    offsets = twin / "offsets.csv"
    offsets.write_bytes(b"\xef\xbb\xbf" + offsets.read_bytes())
    assert offsets_stamp(twin) == stamp and offsets_width_bounds(twin) == bounds
    assert folder_label_width(twin, 0.25) == 0.25  # (not the published 0.5 of recordings)


def test_the_validation_caveat_says_what_holds_with_and_without_cv(tmp_path, capsys):
    """With --select last the card said "settings chosen by cross-validation ... an unbiased
    estimate ... (the cross-validation figure is the steadier one)" with no CV run at all, and,
    with --cv, that the validation split was never involved, though the CV (on every labelled
    series) held out each validation series too."""
    x, y = _toy(n_per_class=4, length=70, seed=3)
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist())
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out",
                             str(tmp_path / "plain"), *QUICK_TRAIN], capsys)
    assert rc == 0, err
    card = (tmp_path / "plain" / "MODEL_CARD.md").read_text()
    assert "cross-validation" not in card.lower() and "unbiased" not in card
    assert "The validation split chose no epoch" in card and "one split" in card
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out",
                             str(tmp_path / "cv"), "--cv", "2", *QUICK_TRAIN], capsys)
    assert rc == 0, err
    summary = json.loads((tmp_path / "cv" / "training.json").read_text())
    n_val = summary["n_validation"]
    assert summary["cv"]["contains_validation_series"] == n_val > 0
    assert summary["cv"]["synthetic_excluded"] == 0
    card = (tmp_path / "cv" / "MODEL_CARD.md").read_text()
    assert "unbiased" not in card and "settings chosen by cross-validation" not in card
    assert f"these {n_val} validation series included" in card
    assert "is no untouched hold-out" in card and "the estimate to quote" in card
    assert "## Cross-validation estimate (the same recipe, all labelled series)" in card


def test_a_cv_beside_synthetic_series_says_it_left_them_out(tmp_path, capsys):
    """--cv beside --synthetic runs on the --data series only: the card's heading said "the
    same recipe", training.json said nothing of it and `export --from-cv` wrote "of the training
    recipe" for a model that trained on twin series no CV model saw."""
    x, y = _toy(n_per_class=4, length=70, seed=4)
    real = D.write_folder(tmp_path / "real", list(x), y.tolist())
    xs, ys = _toy(n_per_class=1, length=70, seed=5)
    syn = D.write_folder(tmp_path / "syn", list(xs), ys.tolist(),
                         names=[f"s{i}.txt" for i in range(len(ys))])
    model = tmp_path / "m"
    rc, out, err = _run_cli(["perception", "train", "--data", str(real), "--synthetic", str(syn),
                             "--out", str(model), "--cv", "2", *QUICK_TRAIN], capsys)
    assert rc == 0, err
    assert f"not the {len(ys)} --synthetic series the model trains on" in out
    cv = json.loads((model / "training.json").read_text())["cv"]
    assert cv["synthetic_excluded"] == len(ys) and cv["n"] == len(y)
    card = (model / "MODEL_CARD.md").read_text()
    assert (f"## Cross-validation estimate (the recipe without its {len(ys)} synthetic series, "
            "all labelled recordings)") in card
    assert f"also trained on {len(ys)} synthetic series that no cross-validation model" in card
    pm = tmp_path / "pm.json"
    rc, out, err = _run_cli(["perception", "export", "--from-cv", "--model", str(model),
                             "--out", str(pm)], capsys)
    assert rc == 0, err
    assert f"the training recipe without its {len(ys)} synthetic series" in \
        load_matrix(pm)["source"]
