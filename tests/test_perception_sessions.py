"""Per-session label-transition matrices (perception.sessions, --session-transitions)."""

import json

import numpy as np
import pytest
import torch
from test_perception_train import SMALL, _dataset, _run_cli, _toy

from perception import data as D
from perception.model import TRANSITIONS_NAME, Classifier, ModelError, load_model, save_tcn
from perception.sessions import SessionTransitions, apply
from perception.tcn import TcnConfig
from perception.train import TrainConfig, train


def _shifted_sessions(seed=0):
    """Session 240601 labels the toy classes as they are; 240602 (fewer series) labels the same
    strokes one status higher, as if its reference edge sat one region over."""
    x, k = _toy(n_per_class=30, seed=seed)
    keep = k < 3  # physical classes -3..2, so the shifted labels stay in -3..3
    x, k = x[keep], k[keep]
    rng = np.random.default_rng(seed)
    in_b = rng.random(len(k)) < 0.4
    labels = np.where(in_b, k + 1, k)
    ds = _dataset(x, labels)
    ds.files = [f"rec/{'240602' if b else '240601'}-{i}.txt" for i, b in enumerate(in_b)]
    return ds, k, in_b


def test_layer_anchor_identity_and_unknown_sessions():
    layer = SessionTransitions(["b", "a", "b", "c", "b", "a"], 7)
    assert layer.anchor == "b" and layer.names == ["a", "b", "c"]
    m = layer.matrices().detach().numpy()
    assert np.allclose(m[1], np.eye(7)) and np.allclose(m.sum(2), 1.0)
    assert not np.allclose(m[0], np.eye(7))  # near, not at, the identity
    logits = torch.randn(3, 7)
    idx = layer.index(["b", "zz", "a"])
    assert idx.tolist() == [1, -1, 0]
    lp = layer.log_probs(logits, idx)
    plain = torch.log(torch.softmax(logits, 1) + 1e-8)
    assert torch.allclose(lp[:2], plain[:2], atol=1e-6)  # anchor and unknown: identity
    assert not torch.allclose(lp[2], plain[2])
    doc = layer.to_dict()
    assert doc["anchor"] == "b" and sorted(doc["transitions"]) == ["a", "c"]
    p = np.full((2, 7), 1 / 7)
    assert np.allclose(apply(p, doc, ["zz", "b"]), p)  # sessions it does not list: unchanged


def test_training_learns_each_sessions_labels_on_one_scale(tmp_path):
    torch.set_num_threads(1)
    ds, physical, in_b = _shifted_sessions()
    tr, va = D.stratified_split(ds.labels, 0.3, seed=0)
    cfg = TrainConfig(epochs=60, lr=3e-2, batch_size=16, seed=3, select="last",
                      session_transitions=True)
    res = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL), cfg)
    plain = train(ds.subset(tr), ds.subset(va), TcnConfig(**SMALL),
                  TrainConfig(epochs=60, lr=3e-2, batch_size=16, seed=3, select="last"))
    t = res.model.session_transitions
    assert t["anchor"] == "240601" and list(t["transitions"]) == ["240602"]
    clf = Classifier(res.model)
    v = ds.subset(va)
    z_mapped, _ = clf.predict(v.series, sessions=v.sessions())
    z_clean, _ = clf.predict(v.series)  # no session: the anchor's scale = the physical class
    assert (z_mapped == v.labels).mean() > 0.9
    assert (z_clean == physical[va]).mean() > 0.9
    b = in_b[va]
    z_plain, _ = Classifier(plain.model).predict(v.series)
    assert (z_mapped[b] == v.labels[b]).mean() > (z_plain[b] == v.labels[b]).mean() + 0.3
    # Saved beside the weights, loaded back: the same session-mapped predictions.
    save_tcn(res.model, tmp_path / "m")
    assert (tmp_path / "m" / TRANSITIONS_NAME).is_file()
    z2, p2 = load_model(tmp_path / "m").predict(v.series, sessions=v.sessions())
    assert np.array_equal(z2, z_mapped)
    from perception.evaluate import evaluate

    assert evaluate(load_model(tmp_path / "m"), v)["accuracy"] == (z_mapped == v.labels).mean()
    # Overwriting with a model trained without transitions drops the stale file.
    save_tcn(plain.model, tmp_path / "m")
    assert not (tmp_path / "m" / TRANSITIONS_NAME).exists()


def test_bad_transitions_file_and_options(tmp_path):
    ds, _, _ = _shifted_sessions()
    res = train(ds, ds, TcnConfig(**SMALL), TrainConfig(epochs=1, seed=0, select="last",
                                                      session_transitions=True))
    save_tcn(res.model, tmp_path / "m")
    f = tmp_path / "m" / TRANSITIONS_NAME
    saved = f.read_text()
    # The maps are part of the model: the weights record them, so a folder that lost them
    # (every series would silently read on the anchor's scale) or changed them is refused.
    f.unlink()
    with pytest.raises(ModelError, match="session_transitions.json: missing, but the weights "
                                         ".*were trained with these session maps"):
        load_model(tmp_path / "m")
    f.mkdir()
    with pytest.raises(ModelError, match="session_transitions.json: cannot read"):
        load_model(tmp_path / "m")
    f.rmdir()
    doc = json.loads(saved)
    doc["members"][0]["transitions"]["240602"][0][0] = 5.0
    f.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="session_transitions.json: not the session maps the "
                                         "weights .* were saved with"):
        load_model(tmp_path / "m")
    f.write_text(saved)
    load_model(tmp_path / "m")
    # Weights saved before they recorded their maps: the file itself is checked.
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    w = str(tmp_path / "m" / "model.safetensors")
    with safe_open(w, framework="pt") as g:
        meta = {k: v for k, v in g.metadata().items() if k != "session_transitions"}
    save_file(load_file(w), w, metadata=meta)
    f.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="session_transitions.json.*240602.*row-stochastic"):
        load_model(tmp_path / "m")
    no_anchor = json.loads(saved)
    del no_anchor["members"][0]["anchor"]
    f.write_text(json.dumps(no_anchor))
    with pytest.raises(ModelError, match="session_transitions.json: member 0: 'anchor' = None"):
        load_model(tmp_path / "m")
    f.write_text("{not json")
    with pytest.raises(ModelError, match="session_transitions.json"):
        load_model(tmp_path / "m")
    with pytest.raises(ValueError, match="session_transitions"):
        TrainConfig(session_transitions=True, mixup=0.2).validate()
    clf = Classifier(res.model)
    with pytest.raises(ValueError, match="2 sessions for 3 series"):
        clf.predict(ds.series[:3], sessions=["a", "b"])


def test_cli_session_transitions_flag(tmp_path, capsys):
    x, y = _toy(n_per_class=4, length=70, seed=3)
    names = [f"24060{1 + i % 2}-{i}.txt" for i in range(len(y))]
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist(), names=names)
    model = tmp_path / "model"
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model),
                             "--seed", "3", "--epochs", "2", "--select", "last",
                             "--session-transitions", "--threads", "1", "--quiet", "--json"],
                            capsys)
    assert rc == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["train_config"]["session_transitions"] is True
    assert "--session-transitions" in summary["command"].split()
    assert (model / TRANSITIONS_NAME).is_file()
    card = (model / "MODEL_CARD.md").read_text()
    assert "Session transitions" in card and "`240601`" in card
    assert "`session_transitions.json` (the session label maps)" in card  # the Files: line


def test_cross_validation_scores_each_series_in_its_own_sessions_labels():
    """--cv with --session-transitions: the held-out fold is scored through the layer, each
    series in its own session's labels (scored on the anchor's scale, 240602's series, one
    status over, came out wrong)."""
    from perception.cv import cross_validate

    torch.set_num_threads(1)
    ds, _, in_b = _shifted_sessions()
    cfg = TrainConfig(epochs=60, lr=3e-2, batch_size=16, seed=3, select="last",
                      session_transitions=True)
    rep = cross_validate(ds, TcnConfig(**SMALL), cfg, folds=2)
    shifted = [r for r in rep["predictions"] if "240602" in r["file"]]
    assert len(shifted) == int(in_b.sum())
    assert np.mean([r["predicted"] == r["true"] for r in shifted]) > 0.8
