"""Training-recipe options added for the accuracy study: mixup (TrainConfig.mixup)."""

import numpy as np
import pytest
import torch

from perception import data as D
from perception.model import Classifier
from perception.tcn import TcnConfig
from perception.train import TrainConfig, train

SMALL = dict(channels=[16, 16], dilations=[1, 2], kernel_size=3, dropout=0.0, length=24)


def _toy(n_per_class=10, length=24, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(length)
    series = [np.stack([k * t * 1.0, -k * t * 0.5, np.full(length, 0.3 * k)], axis=1)
              + rng.normal(0, 0.5, size=(length, 3)) for k in range(-3, 4)
              for _ in range(n_per_class)]
    labels = np.repeat(np.arange(-3, 4), n_per_class)
    x = np.array(series, dtype=np.float32)
    return D.Dataset(series=x, labels=labels, files=[f"{i}.txt" for i in range(len(x))],
                     lengths=np.full(len(x), length), padded=np.zeros(len(x), bool),
                     hashes=[D.series_hash(s) for s in x])


@pytest.mark.parametrize("bad", [-0.1, -1.0])
def test_negative_mixup_is_refused(bad):
    with pytest.raises(ValueError, match=f"mixup = {bad}"):
        TrainConfig(mixup=bad).validate()


def test_mixup_trains_deterministically_and_changes_the_run():
    torch.set_num_threads(1)
    ds = _toy()
    tr, va = D.stratified_split(ds.labels, 0.25, seed=0)
    base = dict(epochs=60, lr=1e-2, batch_size=16, select="last", seed=3)
    runs = [train(ds.subset(tr), ds.subset(va), TcnConfig(normalize=True, **SMALL), TrainConfig(mixup=m, **base))
            for m in (0.4, 0.4, 0.0)]
    a, b, plain = (r.history for r in runs)
    assert [h.train_loss for h in a] == [h.train_loss for h in b]  # same seed, same run
    assert [h.train_loss for h in a] != [h.train_loss for h in plain]  # mixup is applied
    assert a[-1].train_loss < 0.7 * a[0].train_loss
    # blended series of ordered classes are ambiguous (a +3/-3 blend looks like M), so mixup
    # learns this toy more slowly than plain training, but far above chance (1/7)
    z, _ = Classifier(runs[0].model).predict(ds.series[va])
    assert (z == ds.labels[va]).mean() >= 0.5
    z, _ = Classifier(runs[2].model).predict(ds.series[va])
    assert (z == ds.labels[va]).mean() >= 0.9
