"""`perception train --force` over a model folder: the new model is written whole aside, then
swapped in; a failure or interrupt before the swap leaves the old model as it was."""

import errno
import json
import os
import shutil
import signal
import stat
from pathlib import Path

import pytest
from cli_run import run_cli as _run_cli
from test_perception_model_folder import write_toy_ramps


def _snapshot(folder: Path) -> dict:
    """Every entry under `folder` (hidden ones too): a file's bytes, a folder's None."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


def _train_args(data, out, *extra):
    return ["perception", "train", "--data", str(data), "--out", str(out), "--seed", "3",
            "--epochs", "2", "--threads", "1", "--quiet", "--select", "last", *extra]


@pytest.fixture(scope="module")
def old_model(tmp_path_factory):
    """(data folder, a trained model folder with its CV predictions and p(z|s) export)."""
    tmp = tmp_path_factory.mktemp("staging")
    data = write_toy_ramps(tmp / "toy")
    out = tmp / "model"
    capsys = _NoCapture()
    rc, _, err = _run_cli(_train_args(data, out, "--cv", "2"), capsys)
    assert rc == 0, err
    rc, _, err = _run_cli(["perception", "export", "--from-cv", "--model", str(out), "--out",
                           str(out / "perception_matrix.json")], capsys)
    assert rc == 0, err
    for name in ("model.safetensors", "cv_predictions.csv", "perception_matrix.json"):
        assert (out / name).is_file(), name
    return data, out


class _NoCapture:
    """A stand-in for capsys in the module fixture (output not checked there)."""

    class _Out:
        out = err = ""

    def readouterr(self):
        return self._Out()


@pytest.fixture
def model(old_model, tmp_path):
    data, out = old_model
    copy = tmp_path / "model"
    shutil.copytree(out, copy)
    return data, copy


def _no_stage_left(folder: Path):
    return [p.name for p in folder.iterdir() if p.name.startswith(".training-")] == []


@pytest.mark.parametrize("failure", ["full disk", "Ctrl-C"])
def test_a_save_cut_short_leaves_the_old_model_byte_for_byte(model, capsys, monkeypatch,
                                                             failure):
    import perception.cv

    data, out = model
    before = _snapshot(out)

    def cut(report, path, **kw):  # after the weights, config, curve and split are written
        assert (path.parent / "model.safetensors").is_file()
        if failure == "Ctrl-C":
            raise KeyboardInterrupt
        path.write_text("file,label")  # begun, then the disk is full
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # (a write's: no file name)

    monkeypatch.setattr(perception.cv, "write_predictions", cut)
    rc, stdout, err = _run_cli(_train_args(data, out, "--cv", "2", "--force", "--seed", "4"),
                               capsys)
    if failure == "Ctrl-C":
        assert rc == 130, err
    else:
        # one line naming the folder (a write's ENOSPC names no file), no traceback
        assert rc == 2, err
        assert err.strip().splitlines() == [
            f"ffc-twin: error: {out}: No space left on device: the new model was not saved (the "
            "folder is left as it was)"]
    assert "removed from" not in stdout and "wrote" not in stdout
    assert _snapshot(out) == before  # the p(z|s) export included
    assert _no_stage_left(out)


def test_a_full_disk_on_the_weights_is_an_error_naming_them(tmp_path):
    from perception.model import save_tcn
    from perception.tcn import Tcn, TcnConfig

    if not (os.path.exists("/dev/full") and stat.S_ISCHR(os.stat("/dev/full").st_mode)):
        pytest.skip("no /dev/full")
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / "model.safetensors").symlink_to("/dev/full")  # every write: ENOSPC
    model = Tcn(TcnConfig(channels=[4], dilations=[1], kernel_size=3, length=24))
    with pytest.raises(OSError) as e:
        save_tcn(model, folder)
    assert e.value.errno == errno.ENOSPC
    assert e.value.filename == str(folder / "model.safetensors")


def test_a_forced_retraining_replaces_the_model_and_removes_the_stale_exports(model, capsys):
    data, out = model
    before = _snapshot(out)
    rc, stdout, err = _run_cli(_train_args(data, out, "--force", "--seed", "4"), capsys)
    assert rc == 0, err
    assert (f"removed from {out}, as they describe the model trained before: "
            "cv_predictions.csv, perception_matrix.json") in stdout
    assert f"wrote {out}" in stdout
    assert not (out / "perception_matrix.json").exists()
    assert not (out / "cv_predictions.csv").exists()
    for name in ("model.safetensors", "training_curve.csv", "training.json", "MODEL_CARD.md"):
        assert (out / name).read_bytes() != before[name], name  # the seed-4 model's
    assert json.loads((out / "training.json").read_text())["seed"] == 4
    assert "cv" not in json.loads((out / "training.json").read_text())
    assert _no_stage_left(out)
    # the new files have the folder's usual mode, not a staging file's
    assert (out / "model.safetensors").stat().st_mode == (out / "config.json").stat().st_mode
    from perception.model import load_model

    load_model(out)


def test_an_interrupt_during_the_swap_waits_for_the_new_model_and_its_report(model, capsys,
                                                                             monkeypatch):
    import perception.train

    data, out = model
    real_remove = perception.train.remove_stale

    def interrupted(folder):  # Ctrl-C the moment the swap starts
        os.kill(os.getpid(), signal.SIGINT)
        return real_remove(folder)

    monkeypatch.setattr(perception.train, "remove_stale", interrupted)
    rc, stdout, err = _run_cli(_train_args(data, out, "--force", "--seed", "4"), capsys)
    assert rc == 130, err
    # The swap ran to its end and said so; the interrupt came after it.
    assert "removed from" in stdout and f"wrote {out}" in stdout
    assert json.loads((out / "training.json").read_text())["seed"] == 4
    assert not (out / "perception_matrix.json").exists()
    assert _no_stage_left(out)
