"""Paths in the text a command writes, and outputs that are the command's own inputs.

A path that is no UTF-8 (a folder named in Latin-1, `lat\\xe4n`) reaches Python as lone
surrogates ('\\udce4'): the study's report.html, the model card and the CV predictions were
refused by a strict UTF-8 encoder after the whole run (the study's report, the trained model,
the fitted scenario lost). They are written with the escape `\\udce4`; the JSON files keep the
path exactly (json.loads gives it back). An --out that is an input folder, or a model's or a
dataset's, is refused instead of mixing the outputs into it; the printed `calibrate edges`
hint is shell-quoted."""

import json
import os
import shlex
from importlib import resources

import numpy as np
import pytest

from twin.cli import main

QUICK_TRAIN = ["--epochs", "1", "--threads", "1", "--quiet", "--select", "last"]


def _streams_taking_any_path():
    """The captured stdout and stderr take a path that is no UTF-8, as a C.UTF-8 locale's do
    (there by surrogateescape; here escaped, which the capture reads back; called in the test:
    pytest swaps the streams after the fixtures). What a strict stdout does with one (the
    commands print the paths they read) is `twin.cli_common`'s, not tested here."""
    import sys

    sys.stdout.reconfigure(errors="backslashreplace")
    sys.stderr.reconfigure(errors="backslashreplace")


@pytest.fixture
def latin(tmp_path):
    """A folder under tmp_path whose name is not UTF-8 (b"lat\\xe4n")."""
    folder = tmp_path / os.fsdecode(b"lat\xe4n")
    folder.mkdir()
    assert "\udce4" in str(folder)
    return folder


def _default_scenario(path):
    path.write_text((resources.files("studies") / "scenarios" / "default.yaml").read_text())
    return path


def test_a_study_reads_inputs_under_a_path_that_is_no_utf8(latin, tmp_path, capsys):
    """The scenario and --counts named by such a path: the report was lost to a traceback after
    the work (and --resume met the same one)."""
    _streams_taking_any_path()
    scenario = _default_scenario(latin / "s.yaml")
    counts = latin / "pm.json"
    counts.write_text(json.dumps({"counts": [[50 if i == j else 1 for j in range(7)]
                                             for i in range(7)]}))
    out = tmp_path / "st"
    argv = ["study", "--perception", "matrix", "--trials", "3", "--workers", "1",
            "--variants", "with_memory", "--scenario", str(scenario), "--counts", str(counts),
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    html = (out / "report.html").read_text(encoding="utf-8")  # (valid UTF-8 throughout)
    assert r"lat\udce4n/s.yaml" in html and r"lat\udce4n/pm.json" in html
    info = json.loads((out / "summary.json").read_text())["info"]
    assert str(counts) in info["memory_counts_file"]  # the path itself, surrogate and all
    assert main(argv + ["--resume"]) == 0


def test_a_model_trained_on_a_folder_that_is_no_utf8_is_written(latin, tmp_path, capsys):
    """Its card, training.json and the CV predictions name the folder: the card's write raised
    after the training, and no model was left."""
    _streams_taking_any_path()
    data = latin / "d"
    assert main(["dataset", "generate", "--per-region", "6", "--out", str(data), "--seed", "3",
                 "--quiet"]) == 0
    out = latin / "m"
    assert main(["perception", "train", "--synthetic", str(data), "--out", str(out),
                 "--cv", "2", *QUICK_TRAIN]) == 0
    card = (out / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert r"lat\udce4n/d" in card
    with open(out / "cv_predictions.csv", encoding="utf-8") as f:
        assert r"lat\udce4n/d/twin-00000.txt" in f.read()
    summary = json.loads((out / "training.json").read_text())
    assert summary["synthetic"] == [str(data)]  # the exact path back
    split = json.loads((out / "split.json").read_text())
    assert all(os.path.isfile(row["file"]) for row in split["train"])
    # retrained over it: the card's generated part is merged into the card written before
    assert main(["perception", "train", "--synthetic", str(data), "--out", str(out), "--force",
                 *QUICK_TRAIN]) == 0
    from perception.train import CARD_BEGIN

    assert (out / "MODEL_CARD.md").read_text(encoding="utf-8").count(CARD_BEGIN) == 1


def test_a_fit_of_recordings_under_a_path_that_is_no_utf8_is_written(latin, tmp_path, capsys,
                                                                      monkeypatch):
    """scenario.yaml's first line names --data: its write raised after the fit, losing it; and
    the `calibrate edges` command printed for an --out with a space was not one a shell runs."""
    _streams_taking_any_path()
    from perception.data import write_folder
    from twin import calibrate_sensor as C
    from twin import dataset as D
    from twin.scenario import LoadScenario

    scenario = LoadScenario()
    results = D.generate(scenario, 2, 5)
    data = latin / "rec"
    write_folder(data, [r[3] for r in results], [r[1] for r in results],
                 [f"rec-{i:04d}.txt" for i in range(len(results))])
    info = {"status": 1, "message": "ftol satisfied", "nfev": 3, "evaluations": 60,
            "start_cost": 2.0, "final_cost": 1.0, "residual_rms": {},
            "values": {"gain_x": 1.0}, "labels": list(range(-3, 4)),
            "T": int(np.median(C.load_real([data], 3).lengths)), "converged": True}
    monkeypatch.setattr(C, "fit", lambda *a, **k: (scenario, dict(info)))
    out = tmp_path / "cal dä"
    assert main(["calibrate", "fit", "--data", str(data), "--out", str(out), "--no-plots"]) == 0
    err = capsys.readouterr().err
    text = (out / "scenario.yaml").read_text(encoding="utf-8")
    assert text.startswith("# Fitted by `ffc-twin calibrate` on ") and r"lat\udce4n/rec" in text
    LoadScenario(filename=out / "scenario.yaml")  # it loads
    hint = err.split("measure the edges of this scenario (`", 1)[1].split("`", 1)[0]
    fitted = str(out / "scenario.yaml")
    assert shlex.split(hint) == ["ffc-twin", "calibrate", "edges", "--scenario", fitted,
                                 "--write", fitted]


# --- an --out that is an input folder, or a model's or a dataset's --------------------------


@pytest.fixture(scope="module")
def twin_data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("twin") / "d"
    assert main(["dataset", "generate", "--per-region", "6", "--out", str(folder), "--seed", "3",
                 "--quiet"]) == 0
    return folder


@pytest.fixture(scope="module")
def model(tmp_path_factory, twin_data):
    folder = tmp_path_factory.mktemp("model") / "m"
    assert main(["perception", "train", "--synthetic", str(twin_data), "--out", str(folder),
                 *QUICK_TRAIN]) == 0
    return folder


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_train_refuses_an_out_that_is_an_input_or_a_dataset(twin_data, tmp_path, capsys):
    before = _listing(twin_data)
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("index.txt", "twin-00000.txt"):
        (copy / name).write_bytes((twin_data / name).read_bytes())
    for out, force, message in (
            (twin_data, [], f"--out {twin_data} is the folder of --synthetic ({twin_data}): "),
            (twin_data, ["--force"], "is the folder of --synthetic"),
            (twin_data / ".." / twin_data.name, [], "is the folder of --synthetic"),
            (copy, ["--force"], f"--out {copy} holds a dataset ({copy / 'index.txt'})")):
        capsys.readouterr()
        assert main(["perception", "train", "--synthetic", str(twin_data), "--out", str(out),
                     *force, *QUICK_TRAIN]) == 2
        err = capsys.readouterr().err
        assert message in err and "would be mixed with its files" in err, err
    assert _listing(twin_data) == before
    assert _listing(copy) == ["index.txt", "twin-00000.txt"]
    # A folder inside the data is a folder of its own.
    inside = twin_data / "model"
    try:
        assert main(["perception", "train", "--synthetic", str(twin_data), "--out", str(inside),
                     *QUICK_TRAIN]) == 0
    finally:
        import shutil

        shutil.rmtree(inside, ignore_errors=True)


def test_a_study_refuses_an_out_that_is_its_model_or_bank_or_holds_one(twin_data, model,
                                                                       tmp_path, capsys):
    bank = ["--sensor", f"bank:{twin_data}", "--model", str(model)]
    before = {d: _listing(d) for d in (twin_data, model)}
    for argv, out, message in (
            (bank, twin_data, f"--out {twin_data} is the folder of --sensor bank:{twin_data} "
                              f"({twin_data})"),
            (bank, model, f"--out {model} is the folder of --model ({model})"),
            (["--sensor", f"bank:{twin_data}"], model / ".." / model.name,
             f"holds a model ({model / '..' / model.name / 'model.safetensors'})"),
            # the matrix tier reads no model, but its folder holds one
            (["--perception", "matrix"], model, "holds a model"),
            (["--perception", "matrix"], twin_data,
             f"holds a dataset ({twin_data / 'index.txt'})")):
        capsys.readouterr()
        assert main(["study", *argv, "--trials", "2", "--workers", "1", "--out", str(out),
                     "--quiet"]) == 2
        err = capsys.readouterr().err
        assert message in err and "would be mixed" in err, err
    assert {d: _listing(d) for d in before} == before
    # a study folder beside them is fine
    assert main(["study", *bank, "--trials", "2", "--workers", "1", "--variants", "with_memory",
                 "--out", str(tmp_path / "st"), "--quiet"]) == 0


def test_a_model_in_a_folder_that_is_no_utf8_loads_and_predicts_the_same(latin, repo_root):
    """safetensors' file readers refused the path ('is not valid UTF-8'): a model saved there
    could not be evaluated, exported or used by a study."""
    import shutil

    from perception.model import load_model

    shipped = repo_root / "perception" / "twin_model"
    copy = latin / "model"
    shutil.copytree(shipped, copy)
    x = np.random.default_rng(0).normal(0.0, 40.0, (5, 66, 3))
    a, b = load_model(shipped), load_model(copy)
    for u, v in zip(a.predict(x), b.predict(x), strict=True):  # (statuses, probabilities)
        np.testing.assert_array_equal(u, v)
