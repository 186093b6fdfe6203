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
    real_set_aside = perception.train.set_aside_unmarked_card

    def interrupted(card):  # Ctrl-C the moment the swap starts
        os.kill(os.getpid(), signal.SIGINT)
        return real_set_aside(card)

    monkeypatch.setattr(perception.train, "set_aside_unmarked_card", interrupted)
    rc, stdout, err = _run_cli(_train_args(data, out, "--force", "--seed", "4"), capsys)
    assert rc == 130, err
    # The swap ran to its end and said so; the interrupt came after it.
    assert "removed from" in stdout and f"wrote {out}" in stdout
    assert json.loads((out / "training.json").read_text())["seed"] == 4
    assert not (out / "perception_matrix.json").exists()
    assert _no_stage_left(out)


def _refused_in_the_swap(err, out, name):
    assert err.strip().splitlines() == [
        f"ffc-twin: error: {out / name}: Operation not permitted: the new model was not saved "
        "(the folder is left as it was)"], err


@pytest.mark.parametrize("nth", [1, 5, 9, 10, 16])
def test_a_file_that_cannot_be_moved_in_the_swap_leaves_the_old_model(model, capsys,
                                                                      monkeypatch, nth):
    """One file of --out that cannot be replaced (an immutable training.json) left a folder of
    old and new files, and a message naming a hidden staging path that said the folder was left
    as it was. The swap's moves (9 old files aside, then 7 new ones in: calls 1-9 and 10-16)
    are undone on an OSError, and the message names the file in --out."""
    data, out = model
    before = _snapshot(out)
    real_replace = os.replace
    calls = []

    def flaky(src, dst, *a, **kw):  # the Nth move into or out of the model folder fails
        if out in (Path(src).parent, Path(dst).parent):
            calls.append((Path(src), Path(dst)))
            if len(calls) == nth:
                raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), str(src), str(dst))
        return real_replace(src, dst, *a, **kw)

    monkeypatch.setattr(os, "replace", flaky)
    rc, stdout, err = _run_cli(_train_args(data, out, "--force", "--seed", "4"), capsys)
    assert rc == 2, err
    src, dst = calls[nth - 1]
    _refused_in_the_swap(err, out, (src if src.parent == out else dst).name)
    assert len(calls) == 2 * nth - 1  # every move made before it undone, one by one
    assert "removed from" not in stdout and "wrote" not in stdout
    assert _snapshot(out) == before  # the old model whole, its p(z|s) export included
    assert _no_stage_left(out)  # neither staging nor backup folder left


def test_a_swap_whose_undoing_fails_says_what_the_folder_holds(model, capsys, monkeypatch):
    data, out = model
    real_replace = os.replace
    calls = []

    def flaky(src, dst, *a, **kw):  # the first new file moves in, the second fails, then the
        if out in (Path(src).parent, Path(dst).parent):  # first's undoing fails too
            calls.append(1)
            if len(calls) in (11, 12):
                raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), str(src), str(dst))
        return real_replace(src, dst, *a, **kw)

    monkeypatch.setattr(os, "replace", flaky)
    rc, stdout, err = _run_cli(_train_args(data, out, "--force", "--seed", "4"), capsys)
    assert rc == 2, err
    assert "left as it was" not in err and "wrote" not in stdout
    backup = [p for p in out.iterdir() if p.name.startswith(".training-backup-")]
    assert len(backup) == 1  # kept: it holds the old model
    assert sorted(p.name for p in backup[0].iterdir()) == sorted(
        ["MODEL_CARD.md", "config.json", "cv_predictions.csv", "model.safetensors",
         "perception_matrix.json", "split.json", "training.json", "training_curve.csv",
         "validation_confusion.json"])
    assert err.strip().splitlines() == [
        f"ffc-twin: error: {out / 'config.json'}: Operation not permitted, and undoing the swap "
        f"failed too ({out / 'MODEL_CARD.md'}: Operation not permitted): {out} now holds the "
        "new model's MODEL_CARD.md; the old model's model.safetensors, config.json, "
        "training_curve.csv, validation_confusion.json, split.json, training.json, "
        f"MODEL_CARD.md, cv_predictions.csv, perception_matrix.json are in {backup[0]} (move "
        f"them back by hand); no loader takes the folder while {out / '.swap-in-progress'} is "
        "there (remove it once the folder holds one model)"]
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == \
        ["MODEL_CARD.md"]
    # the half-swapped folder stays marked: no loader takes it
    from perception.model import ModelError, load_model

    with pytest.raises(ModelError, match=r"an interrupted `perception train` swap"):
        load_model(out)


_KILL_AT = """
import os, signal, sys
from pathlib import Path
import perception.train as T
real, out, at = T._move, Path(sys.argv[1]), sys.argv[2]
def move(src, dst, named):  # kill -9 as the new `at` is about to move into the model folder
    if src.name == at and dst.parent == out:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, named)
T._move = move
from twin.cli import main
sys.exit(main(sys.argv[3:]))
"""


@pytest.mark.parametrize("at", ["split.json", "MODEL_CARD.md"])
def test_a_swap_killed_midway_is_refused_by_the_loaders_and_force_makes_it_whole(
        model, capsys, at):
    """A kill -9 inside the swap (after the new weights moved in: MODEL_CARD.md, config.json,
    model.safetensors beside none of split.json/training.json) left a folder that `study` and
    `evaluate` took for a model, and the old model hidden in its backup for ever."""
    import re
    import subprocess
    import sys

    from perception.model import ModelError, load_model, model_config
    from perception.train import CARD_BEGIN

    data, out = model
    card = out / "MODEL_CARD.md"
    # a note a person wrote into the old card: kept by the retraining, even where the kill came
    # before the new card moved in (the old one then only in the backup)
    card.write_text(card.read_text().replace(CARD_BEGIN, "my note on the rig\n\n" + CARD_BEGIN))
    before = _snapshot(out)
    killed = subprocess.run([sys.executable, "-c", _KILL_AT, str(out), at,
                             *_train_args(data, out, "--force", "--seed", "4")],
                            capture_output=True, text=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    marker = out / ".swap-in-progress"
    assert marker.is_file()
    backup, = [p for p in out.iterdir() if p.name.startswith(".training-backup-")]
    for name in ("model.safetensors", "config.json", "split.json", "training.json"):
        assert (backup / name).read_bytes() == before[name], name  # the old model, whole
    moved_in = {"split.json": ["MODEL_CARD.md", "config.json", "model.safetensors"],
                "MODEL_CARD.md": []}[at]
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == moved_in
    why = (f"{out}: an interrupted `perception train` swap ({marker} is there: the folder may "
           f"hold parts of two models); the previous model's files are in {backup}; rerun the "
           f"train with --force, or move {backup}'s files back and remove {marker}")
    for loader in (load_model, model_config):  # (evaluate/export/tiers; study's first read)
        with pytest.raises(ModelError, match=f"^{re.escape(why)}$"):
            loader(out)
    rc, _, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model", str(out)],
                          capsys)
    assert rc == 2 and why in err, err
    rc, _, err = _run_cli(["study", "--model", str(out), "--trials", "1", "--workers", "1",
                           "--out", str(out.parent / "st"), "--quiet"], capsys)
    # (also killed before the weights came: studies.tiers.resolve_model_dir names the swap
    # before its own "no model.safetensors")
    assert rc == 2 and why in err, err
    # without --force: refused, the folder left as it is (the killed run's lock file aside)
    from perception.cmd_train import LOCK_NAME

    during = _snapshot(out)
    during.pop(LOCK_NAME)
    rc, stdout, err = _run_cli(_train_args(data, out, "--seed", "5"), capsys)
    assert rc == 2 and "training on" not in stdout
    assert err.strip().splitlines() == [f"ffc-twin: error: {why}"]
    assert _snapshot(out) == during
    # with --force: a whole model, the marker and every backup and stage gone
    rc, stdout, err = _run_cli(_train_args(data, out, "--force", "--seed", "5"), capsys)
    assert rc == 0, err
    assert not marker.exists() and _no_stage_left(out)
    assert sorted(p.name for p in out.iterdir()) == [
        "MODEL_CARD.md", "config.json", "model.safetensors", "split.json", "training.json",
        "training_curve.csv", "validation_confusion.json"]
    assert json.loads((out / "training.json").read_text())["seed"] == 5
    assert "my note on the rig" in card.read_text()
    load_model(out)
    rc, _, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model", str(out)],
                          capsys)
    assert rc == 0, err


def test_a_marker_names_no_backup_where_there_was_no_model(tmp_path, capsys):
    """A swap into a new folder cut short: nothing to move back; --force makes it whole. And a
    dead run's backup left without a marker (killed after the marker went) is removed by the
    next swap there."""
    from perception.model import ModelError, load_model

    data = write_toy_ramps(tmp_path / "toy")
    out = tmp_path / "model"
    out.mkdir()
    (out / ".swap-in-progress").write_text("# ...\nnone\n")
    (out / "model.safetensors").write_bytes(b"half")
    with pytest.raises(ModelError, match=r"swap .*; no backup of a previous model is left; "
                                         r"rerun the train with --force$"):
        load_model(out)
    orphan = out / ".training-backup-4194305-abcd"  # (no such pid: a dead run's)
    orphan.mkdir()
    (orphan / "model.safetensors").write_bytes(b"old")
    rc, _, err = _run_cli(_train_args(data, out, "--force"), capsys)
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []
    load_model(out)


def test_a_folder_under_a_model_files_name_is_refused_before_training(model, capsys):
    data, out = model
    (out / "training.json").unlink()
    (out / "training.json").mkdir()
    (out / "training.json" / "notes.txt").write_text("mine\n")
    before = _snapshot(out)
    rc, stdout, err = _run_cli(_train_args(data, out, "--force", "--seed", "4"), capsys)
    assert rc == 2 and "training on" not in stdout
    assert f"{out / 'training.json'} is a folder where the model's file goes" in err
    assert _snapshot(out) == before


def test_the_swap_refuses_a_folder_under_a_model_files_name(tmp_path):
    """(`_check_out` refuses one at the start: the swap's own check, for one made meanwhile)"""
    from perception.train import replace_model

    out = tmp_path / "m"
    (out / "config.json").mkdir(parents=True)

    def write(stage):
        for name in ("config.json", "model.safetensors"):
            (stage / name).write_text("new\n")
        return {}

    with pytest.raises(IsADirectoryError) as e:
        replace_model(out, write)
    assert e.value.filename == str(out / "config.json")
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]


def test_a_second_run_into_a_locked_out_is_refused_naming_the_first(tmp_path, capsys):
    """Two `perception train` into one new --out both exited 0, the second silently replacing
    the first's model: it checked for a model only at its start."""
    from lock_holder import held_lock

    from perception.cmd_train import LOCK_NAME

    data = write_toy_ramps(tmp_path / "toy")
    out = tmp_path / "model"
    with held_lock(out, f"output_lock(out, {LOCK_NAME!r}, '`perception train`')") as pid:
        rc, stdout, err = _run_cli(_train_args(data, out), capsys)
        assert rc == 2 and "training on" not in stdout
        assert f"another `perception train` (pid {pid}) is writing {out}: wait for it " \
            "to end, or choose another --out" in err
    assert not out.exists()  # the holder made it, and removed it empty


def test_a_model_written_meanwhile_is_kept_without_force(tmp_path, capsys, monkeypatch):
    """Just before the swap the folder is checked again: a model written meanwhile by a process
    that took no lock is not replaced without --force."""
    import perception.train

    data = write_toy_ramps(tmp_path / "toy")
    out = tmp_path / "model"
    real_save = perception.train.save_training

    def meanwhile(stage, *a, **kw):
        (out / "model.safetensors").write_bytes(b"the other run's")
        return real_save(stage, *a, **kw)

    monkeypatch.setattr(perception.train, "save_training", meanwhile)
    rc, stdout, err = _run_cli(_train_args(data, out), capsys)
    assert rc == 2 and "wrote" not in stdout
    assert err.strip().splitlines() == [
        f"ffc-twin: error: {out / 'model.safetensors'}: a model appeared there during this "
        "run, written by a process that took no lock: give another --out, or --force to "
        "replace it: the new model was not saved (the folder is left as it was)"]
    assert sorted(p.name for p in out.iterdir()) == ["model.safetensors"]  # no lock, no stage
    assert (out / "model.safetensors").read_bytes() == b"the other run's"


def test_the_lock_is_no_model_and_a_killed_runs_lock_blocks_no_one(tmp_path, capsys):
    from perception.cmd_train import LOCK_NAME
    from perception.model import load_model

    data = write_toy_ramps(tmp_path / "toy")
    out = tmp_path / "model"
    out.mkdir()
    # hidden, no `*.txt` (an unlabelled folder's loader reads those), no staging name
    assert LOCK_NAME.startswith(".") and not LOCK_NAME.endswith(".txt")
    assert not LOCK_NAME.startswith(".training-")
    (out / LOCK_NAME).write_text("4194305\n")  # a killed run's (its flock died with it)
    rc, stdout, err = _run_cli(_train_args(data, out), capsys)
    assert rc == 0, err
    assert not (out / LOCK_NAME).exists() and _no_stage_left(out)
    load_model(out)
    rc, _, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model", str(out)],
                          capsys)
    assert rc == 0, err


def test_a_study_names_a_swap_killed_before_the_weights_moved_in(tmp_path):
    """studies.tiers.resolve_model_dir looked for model.safetensors first: 'has no
    model.safetensors; train one', not the interrupted swap and where the old model is."""
    from perception.model import SWAP_MARKER
    from studies.tiers import TierError, resolve_model_dir

    folder = tmp_path / "m"
    (folder / ".training-backup-1-x").mkdir(parents=True)
    (folder / SWAP_MARKER).write_text(".training-backup-1-x\n")
    with pytest.raises(TierError, match=r"interrupted `perception train` swap.*training-backup"):
        resolve_model_dir(str(folder))
