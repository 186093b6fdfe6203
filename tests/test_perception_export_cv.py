"""`perception export --from-cv`: p(z|s) from the training command's out-of-fold confusion."""

import json

import pytest

from twin.cli import main


def _model_with_cv(tmp_path, confusion, members=3):
    from perception.model import save_tcn
    from perception.tcn import Tcn, TcnConfig

    # The export records the weights' fingerprint, so the folder holds a (tiny) model too.
    d = save_tcn(Tcn(TcnConfig(channels=[4], dilations=[1])), tmp_path / "m")
    (d / "training.json").write_text(json.dumps({"cv": {
        "folds": 5, "members": members, "ensemble_mean": 0.9, "single_mean": 0.85,
        "ensemble_confusion": confusion, "single_confusion": confusion}}))
    return d


def test_from_cv_writes_row_normalised_counts(tmp_path):
    conf = [[9 if i == j else (1 if abs(i - j) == 1 else 0) for j in range(7)] for i in range(7)]
    m = _model_with_cv(tmp_path, conf)
    out = tmp_path / "pm.json"
    assert main(["perception", "export", "--from-cv", "--model", str(m), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["counts"] == conf and doc["n_series"] == sum(map(sum, conf))
    for row, probs in zip(conf, doc["probabilities"], strict=True):
        assert probs == pytest.approx([c / sum(row) for c in row])
    assert "cross-validation" in doc["source"]
    # The matrix's own accuracy (pooled over series); the folds' mean 0.9 is in the source.
    assert doc["accuracy"] == pytest.approx(63 / 75) and "mean over the folds 0.9000" in doc["source"]
    from perception.model import weights_fingerprint

    assert doc["model_sha256"] == weights_fingerprint(m)
    # Out-of-fold predictions: none by a model that trained on its series (recorded as 0).
    assert doc["in_training_split"] == 0


def test_from_cv_refuses_data_and_models_without_cv(tmp_path, capsys):
    m = tmp_path / "nocv"
    m.mkdir()
    (m / "training.json").write_text("{}")
    assert main(["perception", "export", "--from-cv", "--model", str(m), "--out",
                 str(tmp_path / "x.json")]) == 2
    assert "no cross-validation confusion" in capsys.readouterr().err
    m2 = _model_with_cv(tmp_path, [[1] * 7] * 7)
    assert main(["perception", "export", "--from-cv", "--model", str(m2), "--data", str(tmp_path),
                 "--out", str(tmp_path / "y.json")]) == 2
    assert "--from-cv takes no --data" in capsys.readouterr().err
    # --split would be silently ignored: the confusion covers every series held out.
    assert main(["perception", "export", "--from-cv", "--model", str(m2), "--split",
                 "validation", "--out", str(tmp_path / "y.json")]) == 2
    assert "--from-cv takes no --split validation" in capsys.readouterr().err
    # A hand-edited training.json: named, no traceback.
    for cv, why in ((None, "no cross-validation confusion in `cv`"),
                    ([], "no cross-validation confusion in `cv`"),
                    ({"members": 1, "single_confusion": [["a"] * 7] * 7},
                     "`cv.single_confusion` is not a matrix of counts"),
                    ({"members": 1, "single_confusion": [[0] * 7] * 7},
                     "`cv.single_confusion` is not a matrix of counts")):
        (m2 / "training.json").write_text(json.dumps({"cv": cv}))
        assert main(["perception", "export", "--from-cv", "--model", str(m2), "--out",
                     str(tmp_path / "y.json")]) == 2, cv
        assert why in capsys.readouterr().err, cv
    assert not (tmp_path / "y.json").exists()


def test_from_cv_counts_each_series_once_over_repeats(tmp_path, capsys):
    # --cv-repeats R pools every series R times; p(z|s) counts (the evidence memory.alpha's
    # pseudo-counts are weighed against) must hold each once: the first repeat's.
    first = [[8 if i == j else (1 if j == i + 1 else 0) for j in range(7)] for i in range(7)]
    second = [[9 if i == j else 0 for j in range(7)] for i in range(7)]
    pooled = [[a + b for a, b in zip(r1, r2, strict=True)]
              for r1, r2 in zip(first, second, strict=True)]
    m = _model_with_cv(tmp_path, pooled)
    info = json.loads((m / "training.json").read_text())
    info["cv"]["repeats"] = 2
    (m / "training.json").write_text(json.dumps(info))
    out = tmp_path / "r.json"
    args = ["perception", "export", "--from-cv", "--model", str(m), "--out", str(out)]
    assert main(args) == 2  # no per-repeat confusion recorded: not guessed
    assert "pools 2 CV repeats" in capsys.readouterr().err
    info["cv"]["ensemble_confusion_by_repeat"] = [first, second]
    (m / "training.json").write_text(json.dumps(info))
    assert main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["counts"] == first and doc["n_series"] == sum(map(sum, first))
    assert "the first of its 2 repeats" in doc["source"]


def test_export_without_data_or_cv_is_an_error(tmp_path, capsys):
    assert main(["perception", "export", "--out", str(tmp_path / "z.json")]) == 2
    assert "--data DIR is required" in capsys.readouterr().err


def test_from_cv_sessions_uses_the_leave_one_session_out_confusion(tmp_path, capsys):
    folds_conf = [[9 if i == j else 0 for j in range(7)] for i in range(7)]
    sess_conf = [[4 if i == j else (2 if j == i + 1 else 0) for j in range(7)] for i in range(7)]
    m = _model_with_cv(tmp_path, folds_conf)
    info = json.loads((m / "training.json").read_text())
    out = tmp_path / "s.json"
    assert main(["perception", "export", "--from-cv", "sessions", "--model", str(m), "--out",
                 str(out)]) == 2  # trained without --cv-sessions
    assert "no cross-validation confusion in `cv_sessions`" in capsys.readouterr().err
    info["cv_sessions"] = {"split": "session", "folds": 5, "members": 3,
                           "ensemble_mean": 0.5, "ensemble_confusion": sess_conf}
    (m / "training.json").write_text(json.dumps(info))
    assert main(["perception", "export", "--from-cv", "sessions", "--model", str(m), "--out",
                 str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["counts"] == sess_conf and "leave-one-session-out" in doc["source"]
    pooled = sum(sess_conf[i][i] for i in range(7)) / sum(map(sum, sess_conf))
    assert doc["accuracy"] == pytest.approx(pooled)  # pooled over series, not 0.5
    # An existing export is replaced only with --force (checked before any work).
    assert main(["perception", "export", "--from-cv", "--model", str(m), "--out",
                 str(out)]) == 2
    assert f"--out {out} exists; pass --force to overwrite it" in capsys.readouterr().err
    assert json.loads(out.read_text())["counts"] == sess_conf
    assert main(["perception", "export", "--from-cv", "--model", str(m), "--out",
                 str(out), "--force"]) == 0
    assert json.loads(out.read_text())["counts"] == folds_conf  # plain --from-cv: the folds


@pytest.mark.parametrize("which,field", [("folds", "cv"), ("sessions", "cv_sessions"),
                                         ("blocks", "cv_blocks")])
def test_from_cv_says_when_the_cv_left_the_synthetic_series_out(tmp_path, which, field):
    """A model trained on --data and --synthetic: its CV ran on the --data series only, and
    the source said "out-of-fold ... of the training recipe" for a recipe the CV models lacked
    the synthetic series of."""
    conf = [[9 if i == j else 1 for j in range(7)] for i in range(7)]
    m = _model_with_cv(tmp_path, conf)
    info = json.loads((m / "training.json").read_text())
    info[field] = dict(info["cv"], synthetic_excluded=40)
    (m / "training.json").write_text(json.dumps(info))
    out = tmp_path / "pm.json"
    argv = ["perception", "export", "--from-cv", which, "--model", str(m), "--out", str(out)]
    assert main(argv) == 0
    source = json.loads(out.read_text())["source"]
    assert "of the training recipe without its 40 synthetic series (the model itself also " \
           "trained on them)" in source
    if which == "blocks":
        assert "5-fold blocked cross-validation" in source
    info[field]["synthetic_excluded"] = 0  # (none left out: the plain wording)
    (m / "training.json").write_text(json.dumps(info))
    assert main(argv + ["--force"]) == 0
    source = json.loads(out.read_text())["source"]
    assert "synthetic" not in source and "predictions of the training recipe" in source


def test_from_cv_of_a_model_trained_before_synthetic_excluded_was_recorded(tmp_path):
    """A training.json written before `synthetic_excluded`, of a model trained on --data and
    --synthetic: its CV still left the synthetic series out, and the source said "of the
    training recipe". The count is derived from n_train + n_validation - the CV's n, or said
    unrecorded; a twin-only model (no --data: the CV ran on its synthetic series) keeps the
    plain wording."""
    conf = [[9 if i == j else 1 for j in range(7)] for i in range(7)]
    m = _model_with_cv(tmp_path, conf)
    base = json.loads((m / "training.json").read_text())
    out = tmp_path / "pm.json"
    argv = ["perception", "export", "--from-cv", "--model", str(m), "--out", str(out), "--force"]

    def source_of(**fields):
        info = dict(base, **fields)
        info["cv"] = dict(base["cv"], **info.pop("cv", {}))
        (m / "training.json").write_text(json.dumps(info))
        assert main(argv) == 0
        return json.loads(out.read_text())["source"]

    both = {"data": ["recordings"], "synthetic": ["twin_strokes"]}
    assert "of the training recipe without its 40 synthetic series (the model itself also " \
           "trained on them)" in source_of(**both, n_train=100, n_validation=15, cv={"n": 75})
    for unknown in ({}, {"n_train": 60, "n_validation": 15, "cv": {"n": 75}},
                    {"n_train": "100", "n_validation": 15, "cv": {"n": 75}}):
        assert "of the training recipe without its --synthetic series (count not recorded; " \
               "the model itself also trained on them)" in source_of(**both, **unknown), unknown
    for plain in ({"data": [], "synthetic": ["twin_strokes"]},  # twin-only
                  {"data": ["recordings"], "synthetic": []}, {}):
        source = source_of(**plain, n_train=100, n_validation=15, cv={"n": 75})
        assert "synthetic" not in source and "predictions of the training recipe" in source
    # A recorded count is taken as it is (0: none left out).
    source = source_of(**both, n_train=100, n_validation=15, cv={"n": 75,
                                                                 "synthetic_excluded": 0})
    assert "synthetic" not in source


def test_from_cv_blocks_needs_a_blocked_cv(tmp_path, capsys):
    m = _model_with_cv(tmp_path, [[1] * 7] * 7)
    assert main(["perception", "export", "--from-cv", "blocks", "--model", str(m), "--out",
                 str(tmp_path / "b.json")]) == 2
    assert "no cross-validation confusion in `cv_blocks` (train with --cv FOLDS --cv-blocks)" \
        in capsys.readouterr().err


@pytest.mark.parametrize("model, from_cv, shipped", [
    ("perception/default_model", [], "perception_matrix.json"),
    ("perception/default_model", ["sessions"], "perception_matrix_new_session.json"),
    ("perception/twin_model", [], "perception_matrix.json"),
])
def test_shipped_exports_are_what_their_model_cards_command_writes(tmp_path, model, from_cv,
                                                                   shipped):
    """The p(z|s) files shipped beside the models are `perception export --from-cv` of those
    models' own training runs, field for field: they predated `in_training_split` (0: every
    count out-of-fold), and a retrained model with stale exports went unnoticed."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "pm.json"
    assert main(["perception", "export", "--from-cv", *from_cv, "--model", str(root / model),
                 "--out", str(out)]) == 0
    fresh = json.loads(out.read_text())
    doc = json.loads((root / model / shipped).read_text())
    # (the model's name is written as the command was given it: relative from the repository)
    assert {k: v for k, v in doc.items() if k != "model"} == \
        {k: v for k, v in fresh.items() if k != "model"}
    assert doc["in_training_split"] == 0
