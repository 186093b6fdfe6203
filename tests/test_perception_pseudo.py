"""Self-training (`perception.pseudo`, `perception train --unlabeled --pseudo-threshold`)."""

import json

import numpy as np
import pytest
import torch
from cli_run import run_cli as _run_cli
from test_perception_train import _toy

from perception import data as D
from perception.cv import cross_validate
from perception.data import channel_stats
from perception.pseudo import check_threshold, pseudo_label, self_train
from perception.tcn import TcnConfig
from perception.train import TrainConfig

SMALL = dict(channels=[8, 8], dilations=[1, 2], kernel_size=3, dropout=0.0, length=24)


def _dataset(series, labels=None, prefix="s"):
    return D.Dataset(series=series, labels=labels,
                     files=[f"{prefix}{i}.txt" for i in range(len(series))],
                     lengths=np.full(len(series), series.shape[1]),
                     padded=np.zeros(len(series), bool),
                     hashes=[D.series_hash(s) for s in series])


def _cfg(**kw):
    base = dict(epochs=40, lr=1e-2, batch_size=16, select="last", seed=2)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def toy():
    torch.set_num_threads(1)
    x, y = _toy(4, seed=0)
    labelled = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.25, seed=0)
    ux, uy = _toy(6, seed=1)
    # the last unlabelled series is a copy of a validation series: it must never train
    ux = np.concatenate([ux, x[va[:1]]])
    unlabeled = _dataset(ux, prefix="u")
    return labelled.subset(tr), labelled.subset(va), unlabeled, uy


@pytest.mark.parametrize("bad", [0, 0.0, -0.5, 1.5, float("nan"), float("inf"), "high", None])
def test_threshold_outside_0_1_is_refused_with_its_value(bad):
    with pytest.raises(ValueError, match="pseudo-label threshold"):
        check_threshold(bad)
    assert check_threshold(1) == 1.0 and check_threshold("0.9") == 0.9


def test_self_training_uses_the_confident_unlabelled_series(toy):
    train_set, valid_set, unlabeled, uy = toy
    st = self_train(train_set, valid_set, TcnConfig(normalize=True, **SMALL), _cfg(), 1,
                    unlabeled, 0.6)
    pl = st.pseudo
    assert pl.excluded == 1 and pl.offered == len(unlabeled) - 1
    # the copy of the validation series is not among the pseudo-labelled ones
    assert valid_set.hashes[0] not in set(pl.dataset.hashes)
    assert 0 < len(pl.dataset) <= pl.offered and sum(pl.class_counts) == len(pl.dataset)
    assert pl.mean_confidence >= 0.6
    # pseudo-labels of this separable toy are mostly the true classes
    truth = dict(zip(unlabeled.hashes, uy.tolist(), strict=False))
    right = np.mean([truth[h] == lbl for h, lbl in zip(pl.dataset.hashes, pl.dataset.labels,
                                                       strict=True)])
    assert right >= 0.9
    # the student trained on labelled + pseudo-labelled series: its normalisation statistics are
    # those of the grown set, not of the labelled training side alone
    grown = np.concatenate([train_set.series, pl.dataset.series])
    student_mean = st.students[0].model.config.channel_mean
    np.testing.assert_allclose(student_mean, channel_stats(grown)[0], rtol=1e-6)
    assert not np.allclose(student_mean, st.teachers[0].model.config.channel_mean)
    # a threshold of 1 keeps (almost) nothing: fewer pseudo-labels than at 0.6
    strict = pseudo_label([t.model for t in st.teachers], unlabeled, 1.0,
                          exclude_hashes=valid_set.hashes)
    assert len(strict.dataset) < len(pl.dataset)


def test_self_training_refuses_labelled_pool(toy):
    train_set, valid_set, _, _ = toy
    with pytest.raises(ValueError, match="unlabelled set"):
        self_train(train_set, valid_set, TcnConfig(**SMALL), _cfg(epochs=1), 1, train_set, 0.9)


def test_the_student_is_seeded_apart_from_its_teacher(toy, monkeypatch):
    """Documented independence: the student members take their own seeds (STUDENT_SEED_OFFSET),
    not the teacher's, so they do not restart from the teacher's initial weights."""
    import perception.train as T

    train_set, valid_set, unlabeled, _ = toy
    seeds, real = [], T.train

    def recording(*a, **kw):
        seeds.append(a[3].seed)
        return real(*a, **kw)

    monkeypatch.setattr(T, "train", recording)
    self_train(train_set, valid_set, TcnConfig(**SMALL), _cfg(epochs=1), 2, unlabeled, 0.6)
    assert len(seeds) == 4 and len(set(seeds)) == 4  # 2 teachers, 2 students


def test_cross_validation_runs_self_training_inside_each_fold(toy):
    train_set, valid_set, unlabeled, _ = toy
    x = np.concatenate([train_set.series, valid_set.series])
    y = np.concatenate([train_set.labels, valid_set.labels])
    ds = _dataset(x, y)
    cfg = _cfg(epochs=5)
    with pytest.raises(ValueError, match="both an unlabelled set and a pseudo-label threshold"):
        cross_validate(ds, TcnConfig(**SMALL), cfg, folds=2, unlabeled=unlabeled)
    rep = cross_validate(ds, TcnConfig(**SMALL), cfg, folds=2, unlabeled=unlabeled,
                         pseudo_threshold=0.2)
    assert rep["pseudo_threshold"] == 0.2 and len(rep["rows"]) == 2
    for row in rep["rows"]:
        # the copy of a labelled series is dropped in every fold (it is held out in one)
        assert row["pseudo"]["excluded"] == 1
        assert row["pseudo"]["offered"] == len(unlabeled) - 1
        assert 0 <= row["pseudo"]["kept"] <= row["pseudo"]["offered"]
        assert sum(row["pseudo"]["class_counts"]) == row["pseudo"]["kept"]
        assert 0 <= row["teacher_accuracy"] <= 1


def test_cli_unlabeled_options(tmp_path, capsys):
    x, y = _toy(6, length=70, seed=3)
    folder = D.write_folder(tmp_path / "lab", list(x), y.tolist())
    ux, _ = _toy(3, length=70, seed=4)
    unl = D.write_folder(tmp_path / "unl", list(ux), [0] * len(ux))
    (unl / "index.txt").unlink()  # an unlabelled folder: series files only
    base = ["perception", "train", "--data", str(folder), "--out", str(tmp_path / "m"),
            "--epochs", "2", "--threads", "1", "--quiet"]
    rc, _, err = _run_cli(base + ["--unlabeled", str(unl)], capsys)
    assert rc == 2 and "--unlabeled needs --pseudo-threshold" in err
    rc, _, err = _run_cli(base + ["--pseudo-threshold", "0.9"], capsys)
    assert rc == 2 and "--pseudo-threshold needs --unlabeled" in err
    for bad in ("0", "1.5", "nan"):
        rc, _, err = _run_cli(base + ["--unlabeled", str(unl), "--pseudo-threshold", bad], capsys)
        assert rc == 2 and "--pseudo-threshold" in err and bad in err, (bad, err)
    rc, _, err = _run_cli(base + ["--unlabeled", str(tmp_path / "nope"), "--pseudo-threshold",
                                  "0.5"], capsys)
    assert rc == 2 and "nope" in err
    rc, out, err = _run_cli(base + ["--unlabeled", str(unl), "--pseudo-threshold", "0.15",
                                    "--select", "last", "--json"], capsys)
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    st = summary["self_training"]
    # 0.15 > 1/7: a two-epoch teacher may still be unsure of some; never more than offered
    assert st["threshold"] == 0.15 and st["n_unlabeled"] == len(ux)
    assert 0 <= st["kept"] <= st["offered"] == len(ux)
    # n_train counts the labelled training side; the pseudo-labelled series are counted apart
    assert summary["n_train"] == len(y) - summary["n_validation"]
    assert "--unlabeled" in summary["command"] and "--pseudo-threshold 0.15" in summary["command"]
    card = (tmp_path / "m" / "MODEL_CARD.md").read_text()
    assert "Self-training" in card and f"the {st['kept']} with top probability" in card
