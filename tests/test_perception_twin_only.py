"""Twin-only training: `perception train --synthetic D` (no recordings) validates on twin series."""

import json

import numpy as np

from perception.data import write_folder
from twin.cli import main


def _toy_twin_folder(path, per_class=6, length=66, seed=0):
    rng = np.random.default_rng(seed)
    series, labels = [], []
    for s in range(-3, 4):
        for _ in range(per_class):
            x = np.zeros((length, 3))
            x[:, 1] = 20.0 * s + rng.normal(0, 1, length)
            x[:, 0] = rng.normal(0, 1, length)
            series.append(x)
            labels.append(s)
    write_folder(path, series, labels)
    return path


def test_train_on_twin_series_only(tmp_path, capsys):
    d = _toy_twin_folder(tmp_path / "twin")
    out = tmp_path / "model"
    rc = main(["perception", "train", "--synthetic", str(d), "--out", str(out), "--seed", "0",
               "--epochs", "4", "--patience", "4", "--threads", "1", "--quiet", "--json"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "twin series" in text
    summary = json.loads(text.strip().splitlines()[-1])
    assert summary["n_validation"] > 0 and summary["n_train"] > 0
    assert (out / "model.safetensors").is_file()


def test_train_without_any_data_is_an_error(tmp_path, capsys):
    assert main(["perception", "train", "--out", str(tmp_path / "m")]) == 2
    assert "--synthetic" in capsys.readouterr().err


def test_twin_only_duplicates_are_counted_as_twin_series(tmp_path, capsys):
    """One twin folder given twice: 42 duplicates dropped, all twin series, which training.json
    recorded as synthetic_duplicates_dropped 0."""
    d = _toy_twin_folder(tmp_path / "twin")
    out = tmp_path / "model"
    rc = main(["perception", "train", "--synthetic", str(d), "--synthetic", str(d), "--out",
               str(out), "--seed", "0", "--epochs", "1", "--select", "last", "--threads", "1",
               "--quiet", "--json"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "; 42 duplicate(s) dropped (42 synthetic);" in text
    summary = json.loads(text.strip().splitlines()[-1])
    assert summary["duplicates_dropped"] == summary["synthetic_duplicates_dropped"] == 42
    assert "(42 duplicate(s) dropped, 42 of them twin series)" in \
        (out / "MODEL_CARD.md").read_text()
