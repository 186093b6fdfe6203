"""Ensembles of TCNs (stacked fast path, save/load, averaging), k-fold CV, --ensemble/--cv CLI."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_perception_train import SMALL, _dataset, _run_cli, _toy

from perception import data as D
from perception.cv import cross_validate, member_seed
from perception.model import Classifier, ModelError, load_members, load_model, load_tcn, save_tcn
from perception.tcn import LastStepEnsemble, Tcn, TcnConfig
from perception.train import TrainConfig, train


def _members(k=3, normalize=False, **cfg):
    out = []
    for s in range(k):
        torch.manual_seed(100 + s)
        m = Tcn(TcnConfig(normalize=normalize, channel_mean=[1.0, -2.0, 3.0],
                          channel_std=[10.0, 20.0, 5.0], **cfg))
        with torch.no_grad():  # move away from the tiny init so members differ visibly
            for p in m.parameters():
                p.add_(0.2 * torch.randn_like(p))
        m.eval()
        out.append(m)
    return out


def _softmax(z):
    e = np.exp(z - z.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


@pytest.mark.parametrize("normalize", [False, True])
def test_stacked_fast_path_matches_each_full_member(normalize):
    members = _members(3, normalize)
    fast = LastStepEnsemble(members)
    x = torch.randn(6, 66, 3) * 40
    with torch.no_grad():
        full = torch.stack([m(x) for m in members])
        got = fast(x)
    assert got.shape == (3, 6, 7)
    assert torch.allclose(got, full, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(full[0], full[1])  # members really differ


@pytest.mark.parametrize("length", [66, 30])
def test_strided_taps_equal_the_index_gather(length):
    """The strided-view gather (taps contiguous at a fixed step) gives what the index gather
    does, to float rounding; a net shorter than its receptive field pads and takes the index path."""
    from perception.tcn import LastStepTcn

    members = _members(3, True, length=length)
    x = torch.randn(9, length, 3) * 40
    for fast in (LastStepEnsemble(members), LastStepTcn(members[0])):
        if length == 66:
            assert all(v is not None for v in fast._regular.values())
        slow = type(fast)(members) if isinstance(fast, LastStepEnsemble) else \
            LastStepTcn(members[0])
        slow._regular = {k: None for k in slow._regular}
        slow._plan = None
        with torch.no_grad():
            got, ref = fast(x), slow(x)
            full = torch.stack([m(x) for m in members])
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-5)  # float rounding only
        expect = full if isinstance(fast, LastStepEnsemble) else full[0]
        assert torch.allclose(got, expect, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("normalize", [False, True])
def test_planned_path_with_a_reused_workspace_matches_the_general_path(normalize):
    """The planned path (normalisation folded into the first block, shared first-block
    matmul, slices, workspace tensors) gives the general path's logits to float rounding,
    whatever the batch sizes a workspace sees in turn and on either side of inference_mode."""
    from perception.tcn import Workspace

    members = _members(3, normalize)
    fast = LastStepEnsemble(members)
    assert fast._plan is not None
    ws = Workspace()
    rng = torch.Generator().manual_seed(3)
    for n, mode in [(6, "inference"), (1, "inference"), (6, "no_grad"), (130, "inference"),
                    (6, "inference"), (2, "no_grad")]:
        x = torch.randn(n, 66, 3, generator=rng) * 40
        ctx = torch.inference_mode() if mode == "inference" else torch.no_grad()
        with ctx:
            got = fast(x, ws)
            ref = fast._forward_general(x)
            full = torch.stack([m(x) for m in members])
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-4)
        assert torch.allclose(got, full, atol=1e-4, rtol=1e-4)
    assert len(ws._sets) == Workspace.KEEP  # the two most recent batch sizes only


@pytest.mark.parametrize("cfg", [
    dict(channels=[8, 8, 16], dilations=[1, 2, 4]),  # a later block without downsample
    dict(channels=[4, 4], dilations=[1, 1], kernel_size=2, in_channels=2,
         channel_mean=[5.0, -3.0], channel_std=[7.0, 30.0]),
    dict(channels=[16, 32], dilations=[1, 3], kernel_size=3, n_classes=3),
    dict(channels=[8], dilations=[1], kernel_size=5, length=9),  # T = the receptive field
])
@pytest.mark.parametrize("normalize", [False, True])
def test_planned_path_matches_members_beyond_the_study_net(cfg, normalize):
    """The deferred biases (each matmul without its bias, applied by the next clamp) give
    every member's logits for other shapes too: identity residuals, other kernels, T at the
    receptive field, a remainder batch after a full one in one workspace."""
    from perception.tcn import Workspace

    cfg = dict(cfg)
    c_in = cfg.pop("in_channels", 3)
    mean, std = cfg.pop("channel_mean", [1.0, -2.0, 3.0]), cfg.pop("channel_std", [10.0, 20.0, 5.0])
    members = []
    for s in range(3):
        torch.manual_seed(200 + s)
        m = Tcn(TcnConfig(in_channels=c_in, normalize=normalize, channel_mean=mean,
                          channel_std=std, **cfg))
        with torch.no_grad():
            for p in m.parameters():
                p.add_(0.3 * torch.randn_like(p))  # biases well away from zero
        m.eval()
        members.append(m)
    fast = LastStepEnsemble(members)
    assert fast._plan is not None
    ws = Workspace()
    for n in (33, 5, 1):
        x = torch.randn(n, fast.length, c_in) * 40
        with torch.inference_mode():
            got = fast(x, ws)
            full = torch.stack([m(x) for m in members])
        assert got.shape == full.shape
        torch.testing.assert_close(got, full, rtol=1e-4, atol=1e-4 * float(full.abs().max()))


@pytest.mark.parametrize("which", ["default_model", "twin_model"])
def test_planned_path_keeps_float32_rounding_on_the_shipped_models(which):
    """Against a float64 reference, the planned path is as close as the general one: biases
    deferred through the whole net grew to ~100 against logits of ~10 (the twin model's worst
    series 5.8e-6 relative, 10x the general path's); each downsample now adds its block's."""
    import copy

    from perception.model import default_model_dir

    clf = load_model(default_model_dir().parent / which)  # (both are shipped: a missing one fails)
    x = torch.from_numpy(np.random.default_rng(1).normal(0, 80, (300, 66, 3)).astype(np.float32))
    with torch.inference_mode():
        ref = torch.stack([copy.deepcopy(m).double()(x.double()) for m in clf.models])

        def worst(logits):
            return float(((logits.double() - ref).abs().amax(-1) / ref.abs().amax(-1)).max())

        planned, general = worst(clf.fast(x)), worst(clf.fast._forward_general(x))
    assert clf.fast._plan is not None
    assert planned < max(3 * general, 1e-6), (planned, general)


def test_planned_path_is_not_taken_where_it_would_be_wrong():
    """Shorter than the receptive field (causal padding) or no first-block downsample: the
    general path, still exact."""
    short = LastStepEnsemble(_members(2, True, length=30))
    assert short._plan is None
    same = _members(2, True, channels=[3, 32, 64])
    no_ds = LastStepEnsemble(same)
    assert no_ds._plan is None
    x = torch.randn(4, 66, 3) * 40
    with torch.no_grad():
        torch.testing.assert_close(no_ds(x), torch.stack([m(x) for m in same]),
                                   rtol=1e-4, atol=1e-4)


def test_ensemble_rejects_members_with_other_configs():
    a = Tcn(TcnConfig())
    b = Tcn(TcnConfig(kernel_size=3))
    with pytest.raises(ValueError, match="member 1"):
        LastStepEnsemble([a, b])


def test_classifier_averages_member_probabilities():
    members = _members(3, True)
    clf = Classifier(members)
    x = (np.random.default_rng(0).normal(0, 40, size=(5, 66, 3))).astype(np.float32)
    z, probs = clf.predict(x)
    with torch.no_grad():
        want = np.mean([_softmax(m(torch.from_numpy(x)).numpy().astype(np.float64))
                        for m in members], axis=0)
    assert clf.members == 3
    np.testing.assert_allclose(probs, want, atol=1e-5)
    np.testing.assert_array_equal(z, want.argmax(1) - 3)
    np.testing.assert_allclose(_softmax(clf.logits(x).astype(np.float64)), want, atol=1e-5)
    # batch chunking gives the same answer
    clf.batch_size = 2
    np.testing.assert_allclose(clf.predict(x)[1], probs, atol=1e-6)


def test_ensemble_save_load_round_trip(tmp_path):
    members = _members(3, True)
    save_tcn(members, tmp_path / "ens")
    loaded = load_members(tmp_path / "ens")
    assert len(loaded) == 3
    x = torch.randn(4, 66, 3) * 30
    with torch.no_grad():
        for a, b in zip(members, loaded, strict=True):
            assert torch.equal(a(x), b(x))
    clf = load_model(tmp_path / "ens")
    np.testing.assert_allclose(clf.predict(x.numpy())[1], Classifier(members).predict(x.numpy())[1],
                               atol=1e-6)
    with pytest.raises(ModelError, match="ensemble of 3"):
        load_tcn(tmp_path / "ens")
    # a single model still saves/loads in the plain format
    save_tcn(members[0], tmp_path / "one")
    assert load_model(tmp_path / "one").members == 1


def test_save_refuses_members_with_other_configs(tmp_path):
    a = Tcn(TcnConfig(normalize=True, channel_mean=[0.0, 0.0, 0.0]))
    b = Tcn(TcnConfig(normalize=True, channel_mean=[1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="member 1"):
        save_tcn([a, b], tmp_path / "bad")


def test_bad_ensemble_file_is_a_clear_error(tmp_path):
    from safetensors.torch import save_file

    members = _members(2)
    save_tcn(members, tmp_path / "m")
    state = {f"member{j}.{k}": v.contiguous() for j, m in enumerate(members)
             for k, v in m.state_dict().items()}
    state["member7.head.bias"] = state.pop("member1.head.bias")
    save_file(state, str(tmp_path / "m" / "model.safetensors"), metadata={"members": "2"})
    with pytest.raises(ModelError, match="member7"):
        load_members(tmp_path / "m")
    save_file({}, str(tmp_path / "m" / "model.safetensors"), metadata={"members": "x"})
    with pytest.raises(ModelError, match="members"):
        load_members(tmp_path / "m")


def test_stratified_kfold_covers_every_series_once():
    labels = np.repeat(np.arange(-3, 4), [10, 9, 8, 7, 6, 5, 4])
    folds = D.stratified_kfold(labels, 4, seed=3)
    seen = np.concatenate([va for _, va in folds])
    assert sorted(seen.tolist()) == list(range(len(labels)))
    for tr, va in folds:
        assert not set(tr) & set(va) and len(tr) + len(va) == len(labels)
        for c in range(-3, 4):
            share = np.sum(labels[va] == c)
            assert abs(share - np.sum(labels == c) / 4) <= 1
    again = D.stratified_kfold(labels, 4, seed=3)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(folds, again, strict=True))
    with pytest.raises(ValueError, match="folds"):
        D.stratified_kfold(labels, 1, seed=0)


def test_select_last_keeps_the_final_epoch():
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=6)
    ds = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.25, seed=0)
    cfg = TrainConfig(epochs=4, patience=1, lr=1e-2, batch_size=16, seed=2, select="last")
    res = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), cfg)
    assert res.best_epoch == 4 and len(res.history) == 4  # no early stop, last weights
    with pytest.raises(ValueError, match="select"):
        TrainConfig(select="median").validate()


def test_cross_validate_reports_members_and_ensemble():
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=9)
    ds = _dataset(x, y)
    cfg = TrainConfig(epochs=50, lr=1e-2, batch_size=16, seed=1, select="last")
    rep = cross_validate(ds, TcnConfig(**SMALL), cfg, folds=3, members=2)
    assert len(rep["rows"]) == 3 and all(len(r["member_accuracy"]) == 2 for r in rep["rows"])
    assert sum(r["n_valid"] for r in rep["rows"]) == len(y)
    assert np.array(rep["ensemble_confusion"]).sum() == len(y)
    assert np.array(rep["single_confusion"]).sum() == 2 * len(y)
    assert rep["single_mean"] > 0.7  # separable toy problem
    # One out-of-fold row per series; they add up to the pooled ensemble confusion.
    pred = rep["predictions"]
    assert sorted(row["file"] for row in pred) == sorted(ds.files)
    conf = np.zeros((7, 7), dtype=int)
    for row in pred:
        assert row["fold"] in (0, 1, 2) and sum(row["p"]) == pytest.approx(1.0)
        assert row["predicted"] == int(np.argmax(row["p"])) - 3
        conf[row["true"] + 3, row["predicted"] + 3] += 1
    assert conf.tolist() == rep["ensemble_confusion"]
    for r in rep["rows"]:
        in_fold = [row for row in pred if row["fold"] == r["fold"]]
        assert len(in_fold) == r["n_valid"]
        assert np.mean([row["predicted"] == row["true"] for row in in_fold]) == pytest.approx(
            r["ensemble_accuracy"])
    from perception.cv import misread

    assert len(misread(rep)) == len(y) - np.trace(conf)
    json.dumps(rep)
    assert "ensemble_confusion_by_repeat" not in rep  # one repeat: the pooled counts are it
    with pytest.raises(ValueError, match="select"):
        cross_validate(ds, TcnConfig(**SMALL), TrainConfig(select="best"), folds=3)
    # every part of a member's identity changes its seed (a chained != never compared the
    # first with the third: a seed blind to the fold passed)
    seeds = [member_seed(1, 0), member_seed(1, 1), member_seed(1, 0, fold=1),
             member_seed(1, 0, repeat=1), member_seed(2, 0)]
    assert len(set(seeds)) == len(seeds)


def test_each_repeat_draws_new_folds_and_the_report_pools_its_figures():
    """--cv-repeats is worth its time only when each repeat splits the data anew; the spread
    and the per-folder accuracy pool every member of every fold of every repeat."""
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=4)
    cfg = TrainConfig(epochs=2, lr=1e-2, batch_size=16, seed=1, select="last")
    rep = cross_validate(_dataset(x, y), TcnConfig(**SMALL), cfg, folds=2, repeats=2, members=2)
    fold = {(r["repeat"], r["file"]): r["fold"] for r in rep["predictions"]}
    files = sorted({r["file"] for r in rep["predictions"]})
    assert [fold[0, f] for f in files] != [fold[1, f] for f in files]
    accs = [a for r in rep["rows"] for a in r["member_accuracy"]]
    assert len(accs) == 2 * 2 * 2
    assert rep["single_std"] == pytest.approx(np.std(accs))
    assert rep["ensemble_std"] == pytest.approx(
        np.std([r["ensemble_accuracy"] for r in rep["rows"]]))
    (folder,) = rep["by_folder"].values()
    pooled = sum(a * r["n_valid"] for r in rep["rows"] for a in r["member_accuracy"])
    assert folder["single_accuracy"] == pytest.approx(pooled / (2 * 2 * len(y)))


def test_train_members_refuses_no_members():
    x, y = _toy(n_per_class=2)
    ds = _dataset(x, y)
    from perception.cv import train_members

    with pytest.raises(ValueError, match="members must be >= 1"):
        train_members(ds, ds, TcnConfig(**SMALL), TrainConfig(epochs=1, select="last"), 0)


def test_repeated_cross_validation_keeps_each_repeats_confusion():
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=4)
    cfg = TrainConfig(epochs=3, lr=1e-2, batch_size=16, seed=1, select="last")
    rep = cross_validate(_dataset(x, y), TcnConfig(**SMALL), cfg, folds=2, repeats=2, members=1)
    by_repeat = np.array(rep["ensemble_confusion_by_repeat"])
    assert by_repeat.shape == (2, 7, 7) and (by_repeat.sum(axis=(1, 2)) == len(y)).all()
    assert by_repeat.sum(axis=0).tolist() == rep["ensemble_confusion"]


def test_cli_train_ensemble_with_cv(tmp_path, capsys):
    x, y = _toy(n_per_class=6, length=70, seed=3)
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist())
    model = tmp_path / "model"
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model),
                             "--seed", "3", "--epochs", "2", "--select", "last", "--ensemble",
                             "2", "--cv", "2", "--threads", "1", "--quiet", "--json"], capsys)
    assert rc == 0, err
    assert "2-fold stratified CV" in out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["members"] == 2 and len(summary["member_val_accuracy"]) == 2
    assert summary["cv"]["folds"] == 2 and summary["train_config"]["select"] == "last"
    assert load_model(model).members == 2
    card = (model / "MODEL_CARD.md").read_text()
    assert "--ensemble 2" in card and "Ensemble of 2" in card and "Cross-validation" in card
    curve = (model / "training_curve.csv").read_text().splitlines()
    assert curve[0].startswith("member,epoch") and len(curve) == 1 + 2 * 2
    # Out-of-fold predictions: in a CSV beside training.json, not inside it.
    assert "predictions" not in summary["cv"]
    assert summary["cv"]["predictions_file"] == "cv_predictions.csv"
    assert "cv_predictions.csv" in card and "misread out of fold" in card
    with open(model / "cv_predictions.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(y)
    assert list(rows[0]) == ["file", "session", "repeat", "fold", "true", "predicted",
                             "p_-3", "p_-2", "p_-1", "p_+0", "p_+1", "p_+2", "p_+3"]
    conf = np.zeros((7, 7), dtype=int)
    for row in rows:
        conf[int(row["true"]) + 3, int(row["predicted"]) + 3] += 1
    assert {Path(row["file"]).name for row in rows} == {f"{i:05d}.txt" for i in range(len(y))}
    assert conf.tolist() == summary["cv"]["ensemble_confusion"]
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out",
                             str(tmp_path / "m2"), "--cv", "3"], capsys)
    assert rc == 2 and "--select last" in err
    with pytest.raises(SystemExit) as exc:  # (refused by its argparse type, 1..100)
        _run_cli(["perception", "train", "--data", str(folder), "--out",
                  str(tmp_path / "m3"), "--ensemble", "0"], capsys)
    assert exc.value.code == 2 and "argument --ensemble" in capsys.readouterr().err


def test_session_of_reads_the_published_date_prefix_else_the_folder():
    assert D.session_of("/data/offset_sweep/240623-105.txt") == "240623"
    assert D.session_of("240621-7.txt") == "240621"
    assert D.session_of("/data/run_b/00012.txt") == "run_b"  # not a published name
    assert D.session_of("/data/x/2406231-5.txt") == "x"  # 7 digits: not a date prefix
    folds = D.session_folds(["a/240623-1.txt", "a/240624-1.txt", "b/240623-2.txt"])
    assert [(s, tr.tolist(), va.tolist()) for s, tr, va in folds] == [
        ("240623", [1], [0, 2]), ("240624", [0, 2], [1])]
    with pytest.raises(ValueError, match="at least two recording sessions"):
        D.session_folds(["a/240623-1.txt", "b/240623-2.txt"])


def test_recording_number_reads_the_published_name_only():
    assert D.recording_number("/data/offset_sweep/240623-105.txt") == 105
    assert D.recording_number("240621-7.txt") == 7
    assert D.recording_number("/data/run_b/00012.txt") is None
    assert D.recording_number("/data/x/2406231-5.txt") is None


def test_label_change_split_counts_errors_near_a_change_in_recording_order():
    from perception.cv import label_change_split

    def row(f, true, pred):
        return {"file": f, "session": D.session_of(f), "true": true, "predicted": pred}

    # Session 240601: a block of -1 (recordings 1..10), then +1 (14..23). Within 5 recordings
    # of the other label: 9, 10 and 14, 15. Session 240602's lone stroke at 12 is another
    # session, so it makes nothing in 240601 near a change; an unnumbered name is left out.
    rows = [row(f"a/240601-{k}.txt", -1, -1) for k in range(1, 11)]
    rows += [row(f"a/240601-{k}.txt", 1, 1) for k in range(14, 24)]
    rows += [row("b/240602-12.txt", 3, 3), row("c/run-x.txt", 0, 2)]
    for k in (0, 9, 10):  # misread 240601-1 (far), 240601-10 and 240601-14 (near)
        rows[k]["predicted"] = 0
    assert label_change_split(rows, window=5) == {"window": 5, "near": [2, 4], "far": [1, 17]}
    # With a window of 3 the closest strokes of two labels (10 and 14) are too far apart.
    assert label_change_split(rows, window=3) == {"window": 3, "near": [0, 0], "far": [3, 21]}
    assert label_change_split([row("c/run-x.txt", 0, 0)]) is None


def test_cross_validate_by_session_holds_each_session_out_whole():
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=9)
    ds = _dataset(x, y)
    # Three sessions dealt round-robin over the series (folds is then ignored; repeats other
    # than 1 are refused: tests/test_perception_train_options.py).
    day = np.array(["240601", "240602", "240603"])[np.arange(len(y)) % 3]
    ds.files = [f"rec/{d}-{i}.txt" for i, d in enumerate(day)]
    cfg = TrainConfig(epochs=50, lr=1e-2, batch_size=16, seed=1, select="last")
    rep = cross_validate(ds, TcnConfig(**SMALL), cfg, folds=99, members=1, by_session=True)
    assert rep["split"] == "session" and rep["folds"] == 3 and rep["repeats"] == 1
    assert [r["session"] for r in rep["rows"]] == ["240601", "240602", "240603"]
    for r in rep["rows"]:
        assert r["n_valid"] == int((day == r["session"]).sum())
        assert r["n_train"] == len(y) - r["n_valid"]
        assert sum(r["valid_class_counts"]) == r["n_valid"]
        assert np.array(r["ensemble_confusion"]).sum() == r["n_valid"]
    pooled = sum(r["ensemble_accuracy"] * r["n_valid"] for r in rep["rows"]) / len(y)
    assert rep["ensemble_pooled"] == pytest.approx(pooled)
    assert rep["ensemble_pooled"] > 0.7  # the toy classes do not depend on the session
    from perception.cv import format_cv

    text = format_cv(rep)
    assert "leave-one-session-out CV (3 sessions)" in text and "session 240603" in text
    assert "within 5 recordings of a change of label" in text  # the names are numbered
    json.dumps(rep)


def test_cli_train_cv_sessions_stores_the_report(tmp_path, capsys):
    x, y = _toy(n_per_class=4, length=70, seed=3)
    names = [f"24060{1 + i % 2}-{i}.txt" for i in range(len(y))]
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist(), names=names)
    model = tmp_path / "model"
    argv = ["perception", "train", "--data", str(folder), "--out", str(model), "--seed", "3",
            "--epochs", "2", "--cv-sessions", "--threads", "1", "--quiet", "--json"]
    rc, out, err = _run_cli(argv, capsys)
    assert rc != 0 and "--cv-sessions needs --select last" in err
    rc, out, err = _run_cli(argv + ["--select", "last"], capsys)
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert [r["session"] for r in summary["cv_sessions"]["rows"]] == ["240601", "240602"]
    assert "--cv-sessions" in summary["command"]
    card = (model / "MODEL_CARD.md").read_text()
    assert "## A new recording session" in card and "session 240602" in card
    with open(model / "cv_sessions_predictions.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["fold"] for r in rows) == sorted(D.session_of(n) for n in names)
    assert all(r["fold"] == r["session"] for r in rows)  # each held out in its own session



def test_cli_train_cv_blocks_stores_the_report(tmp_path, capsys):
    """--cv-blocks: a second CV of the recipe on `perception.data.blocked_kfold`'s folds (each
    run of one session and label cut into consecutive parts), as training.json's `cv_blocks`."""
    x, y = _toy(n_per_class=4, length=70, seed=3)
    # Two sessions, each label's strokes numbered in one run (the published sweeps' blocks).
    names = [f"24060{1 + i % 2}-{i}.txt" for i in range(len(y))]
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist(), names=names)
    model = tmp_path / "model"
    argv = ["perception", "train", "--data", str(folder), "--out", str(model), "--seed", "3",
            "--epochs", "1", "--select", "last", "--cv-blocks", "--threads", "1", "--quiet",
            "--json"]
    rc, out, err = _run_cli(argv, capsys)
    assert rc == 2 and "--cv-blocks needs --cv FOLDS" in err and not model.exists()
    rc, out, err = _run_cli(argv + ["--cv", "2"], capsys)
    assert rc == 0, err
    assert "2-fold blocked CV" in out
    summary = json.loads(out.strip().splitlines()[-1])
    blocks = summary["cv_blocks"]
    assert blocks["split"] == "blocks" and blocks["folds"] == 2 and blocks["n"] == len(y)
    assert blocks["contains_validation_series"] == summary["n_validation"]
    assert blocks["synthetic_excluded"] == 0
    assert "--cv-blocks" in summary["command"] and summary["cv"]["split"] == "stratified"
    card = (model / "MODEL_CARD.md").read_text()
    assert "## Strokes away from the trained ones (blocked CV, the same recipe)" in card
    assert "2-fold blocked CV (runs of one session and label" in card
    assert blocks["predictions_file"] == "cv_blocks_predictions.csv"
    with open(model / "cv_blocks_predictions.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    # Each series held out in the fold the fixed rule gives it.
    ds = D.load_folder(folder, 70)
    fold_of = {}
    for f, (_, va) in enumerate(D.blocked_kfold(ds.files, ds.labels, 2)):
        fold_of.update({Path(ds.files[i]).name: f for i in va})
    assert {Path(r["file"]).name: int(r["fold"]) for r in rows} == fold_of
    rc, out, err = _run_cli(["perception", "export", "--from-cv", "blocks", "--model",
                             str(model), "--out", str(tmp_path / "pm.json")], capsys)
    assert rc == 0, err
    doc = json.loads((tmp_path / "pm.json").read_text())
    assert doc["counts"] == blocks["single_confusion"] and "blocked" in doc["source"]

def test_bench_perception_counts_parameters_as_the_card_does(capsys):
    from perception.model import default_model_dir
    from studies.bench.perception import main as bench

    figures = bench(["--repeats", "5", "--batches", "1", "--json"])
    summary = json.loads((default_model_dir() / "training.json").read_text())
    assert figures["parameters"] == summary["parameters"]  # the card's figure
    assert figures["inference_weights"] < figures["parameters"]  # weight norm's g folded in
    assert f"{summary['parameters']:,} parameters" in capsys.readouterr().out


def test_predict_applies_the_loaders_policy_to_raw_series():
    """predict promised the loader's policy but read a 1-sample series (padded to T) with
    confidence, repaired 30 % NaN in the window it reads in silence and said nothing of counts
    a million times a sensor's: now the loader's floor, window limit and warnings."""
    import warnings

    clf = Classifier(_members(1)[0])
    T = clf.config.length
    rng = np.random.default_rng(3)
    with pytest.raises(ValueError, match=rf"series 1: shape \(1, 3\), expected \(L, 3\) with "
                                         rf"L >= {T // 2} \(half the model's {T} samples\)"):
        clf.predict([rng.normal(size=(T, 3)), rng.normal(size=(1, 3))])
    long = rng.normal(size=(3 * T, 3))
    long[5:5 + T // 5] = np.nan  # 20 % of the window, under 10 % of the whole series
    with pytest.raises(ValueError, match=rf"series 0: {T // 5} of the first {T} samples \(the "
                                         r"ones the model reads\) are NaN/inf"):
        clf.predict(long)
    tail = rng.normal(size=(3 * T, 3))
    tail[T:] = np.nan  # the window is clean, the series two-thirds NaN: refused, alone too
    for batch in (tail[None], [tail], [tail, tail[:T]]):
        with pytest.raises(ValueError, match=rf"series 0: {2 * T} of {3 * T} samples are NaN"):
            clf.predict(batch)
    one = rng.normal(size=(T, 3))
    one[4] = np.nan
    with pytest.warns(D.RepairWarning, match=r"series 0: repaired 1 NaN/inf sample"):
        clf.predict(one)
    huge = rng.normal(size=(3, T, 3)) * 300
    huge[1] *= 1e4
    with pytest.warns(D.RangeWarning, match=r"series 1: samples up to .* far beyond any sensor"):
        clf.predict(huge)
    with warnings.catch_warnings():  # ordinary counts: no warning; loaded ones: the loader's
        warnings.simplefilter("error")
        clf.predict(rng.normal(size=(2, T, 3)) * 300)
        clf.predict(huge, warn=False)


def test_evaluate_leaves_the_range_warning_to_the_loader():
    """The loader warns of a file's implausible counts naming the file; evaluate's predict
    warned again, naming a batch index (every evaluate and bank run printed it twice)."""
    import warnings

    from perception.evaluate import evaluate

    clf = Classifier(_members(1)[0])
    x, y = _toy(length=clf.config.length)
    x[3] *= 1e5
    with warnings.catch_warnings():
        warnings.simplefilter("error", D.RangeWarning)
        evaluate(clf, _dataset(x, y))


def test_classifier_threads_each_have_their_own_workspace():
    """Concurrent predict calls on one Classifier (a workspace per thread) read what one
    thread alone reads."""
    from concurrent.futures import ThreadPoolExecutor

    clf = Classifier(_members(3, True), batch_size=8)
    rng = np.random.default_rng(1)
    batches = [rng.normal(0, 40, size=(n, 66, 3)).astype(np.float32) for n in (13, 5, 21, 8)]
    alone = [clf.predict(b)[1] for b in batches]
    with ThreadPoolExecutor(max_workers=4) as pool:
        for _ in range(5):
            got = list(pool.map(lambda b: clf.predict(b)[1], batches))
            for g, a in zip(got, alone, strict=True):
                np.testing.assert_array_equal(g, a)


def test_a_classifier_deep_copies_without_its_workspaces():
    """copy.deepcopy of a Classifier failed once it held a threading.local."""
    import copy

    clf = Classifier(_members(2, True))
    x = np.random.default_rng(2).normal(0, 40, size=(3, 66, 3)).astype(np.float32)
    want = clf.predict(x)[1]
    np.testing.assert_array_equal(copy.deepcopy(clf).predict(x)[1], want)


def test_a_large_mean_to_std_ratio_takes_the_general_path():
    """The folded normalisation's rounding grows with |mean| / std (2.8e-3 at 1e4 against
    1e-6 normalising first): such members are not planned."""
    members = []
    for s in range(2):
        torch.manual_seed(s)
        members.append(Tcn(TcnConfig(normalize=True, channel_mean=[1e4, 0.0, 0.0],
                                     channel_std=[1.0, 1.0, 1.0])).eval())
    assert LastStepEnsemble(members)._plan is None
    assert LastStepEnsemble(_members(2, True))._plan is not None
