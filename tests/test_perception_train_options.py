"""`perception train`'s options and what the model folder says of them: an ensemble's kept
epochs per member, bounded and typed TrainConfig counts, options that would do nothing refused,
--help stating the defaults and what the thread count changes."""

import csv
import json
import re

import numpy as np
import pytest
import torch
from cli_run import run_cli as _run_cli
from test_perception_train import SMALL, _dataset, _toy

from perception import data as D
from perception.tcn import TcnConfig
from perception.train import MAX_EPOCHS, TrainConfig, ensemble_result, save_training, train


@pytest.fixture(scope="module")
def toy_split():
    torch.set_num_threads(1)
    x, y = _toy(n_per_class=6)
    ds = _dataset(x, y)
    tr, va = D.stratified_split(y, 0.25, seed=0)
    return ds.subset(tr), ds.subset(va)


def _member(toy_split, epochs, seed):
    train_set, valid_set = toy_split
    cfg = TrainConfig(epochs=epochs, lr=1e-2, batch_size=16, seed=seed, select="last")
    return train(train_set, valid_set, TcnConfig(**SMALL), cfg)


def _save(toy_split, result, out, select="best"):
    train_set, valid_set = toy_split
    return save_training(out, result, train_set=train_set, valid_set=valid_set,
                         train_config=TrainConfig(epochs=5, select=select), data=["toy"])


def test_an_ensemble_reports_every_members_kept_epoch(toy_split, tmp_path):
    """Member 0's best epoch and epochs run were reported as the whole ensemble's (card
    "best epoch 3 of 8 run" while member 2 kept epoch 6)."""
    from reliability.memory import matrix_from_file

    members = [_member(toy_split, 3, seed=1), _member(toy_split, 5, seed=2)]
    result = ensemble_result(members, toy_split[1])
    assert result.best_epoch is None and result.history == []  # no epoch of its own
    summary = _save(toy_split, result, tmp_path / "m")
    assert summary["member_best_epoch"] == [3, 5] and summary["member_epochs_run"] == [3, 5]
    assert "best_epoch" not in summary and "epochs_run" not in summary
    saved = json.loads((tmp_path / "m" / "training.json").read_text())
    assert saved["member_best_epoch"] == [3, 5] and "best_epoch" not in saved
    confusion = json.loads((tmp_path / "m" / "validation_confusion.json").read_text())
    assert "best_epoch" not in confusion
    matrix_from_file(tmp_path / "m" / "validation_confusion.json")  # still a counts file
    card = (tmp_path / "m" / "MODEL_CARD.md").read_text()
    assert "best epoch of each member: 3 of 3 run, 5 of 5 run" in card


def test_one_kept_epoch_is_stated_where_every_member_kept_it(toy_split, tmp_path):
    one = _member(toy_split, 3, seed=1)
    summary = _save(toy_split, ensemble_result([one], toy_split[1]), tmp_path / "one")
    assert (summary["best_epoch"], summary["epochs_run"]) == (3, 3)
    assert summary["member_best_epoch"] == [3] and summary["member_epochs_run"] == [3]
    assert "best epoch 3 of 3 run" in (tmp_path / "one" / "MODEL_CARD.md").read_text()
    both = ensemble_result([one, _member(toy_split, 3, seed=2)], toy_split[1])
    assert both.best_epoch == 3
    summary = _save(toy_split, both, tmp_path / "both", select="last")
    assert (summary["best_epoch"], summary["epochs_run"]) == (3, 3)
    assert summary["member_best_epoch"] == [3, 3]
    confusion = json.loads((tmp_path / "both" / "validation_confusion.json").read_text())
    assert confusion["best_epoch"] == 3


def test_cli_ensemble_files_agree_with_what_each_member_printed(tmp_path, capsys):
    x, y = _toy(n_per_class=8, length=70, seed=3)
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist())
    model = tmp_path / "model"
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out", str(model),
                             "--seed", "5", "--epochs", "6", "--patience", "2", "--ensemble",
                             "2", "--threads", "1", "--quiet"], capsys)
    assert rc == 0, err
    printed = [int(e) for e in re.findall(r"member \d/2: .*\(epoch (\d+)\)", out)]
    assert len(printed) == 2
    info = json.loads((model / "training.json").read_text())
    assert info["member_best_epoch"] == printed
    with open(model / "training_curve.csv") as f:
        rows = list(csv.DictReader(f))
    assert info["member_epochs_run"] == [sum(r["member"] == str(j) for r in rows)
                                         for j in range(2)]
    card = (model / "MODEL_CARD.md").read_text()
    assert ", ".join(f"{b} of {r} run" for b, r in zip(printed, info["member_epochs_run"],
                                                      strict=True)) in card


@pytest.mark.parametrize("field", ["epochs", "patience"])
def test_epoch_counts_are_bounded(field):
    TrainConfig(**{field: MAX_EPOCHS}).validate()
    with pytest.raises(ValueError, match=f"training option {field} = 99999999999999999999: "
                                         "must be <= 1_000_000"):
        TrainConfig(**{field: 99999999999999999999}).validate()


@pytest.mark.parametrize("field,value", [("epochs", 2.5), ("epochs", True), ("patience", 1.5),
                                         ("batch_size", "32"), ("max_shift", 1.0),
                                         ("seed", 0.5)])
def test_integer_options_must_be_integers(field, value):
    with pytest.raises(ValueError, match=f"training option {field} = .*: must be a whole number"):
        TrainConfig(**{field: value}).validate()
    TrainConfig(epochs=np.int64(3)).validate()  # a numpy integer is a whole number


def test_a_negative_seed_and_a_non_bool_session_flag_are_named():
    with pytest.raises(ValueError, match="training option seed = -1: must be >= 0"):
        TrainConfig(seed=-1).validate()
    with pytest.raises(ValueError, match="training option session_transitions = 1"):
        TrainConfig(session_transitions=1).validate()


def _refused(capsys, tmp_path, *extra):
    x, y = _toy(n_per_class=4, length=70, seed=3)
    folder = D.write_folder(tmp_path / "toy", list(x), y.tolist())
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out",
                             str(tmp_path / "m"), "--threads", "1", "--quiet", *extra], capsys)
    assert rc == 2 and not (tmp_path / "m").exists(), (out, err)
    return err


def test_cli_epochs_beyond_the_bound_is_a_named_error(tmp_path, capsys):
    err = _refused(capsys, tmp_path, "--epochs", "99999999999999999999")
    assert "training option epochs = 99999999999999999999: must be <= 1_000_000" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("extra", [("--epochs", "2", "--cv-repeats", "3"),
                                   ("--epochs", "2", "--select", "last", "--cv-sessions",
                                    "--cv-repeats", "3")])
def test_cv_repeats_without_cv_is_refused(tmp_path, capsys, extra):
    assert "--cv-repeats 3 needs --cv FOLDS" in _refused(capsys, tmp_path, *extra)


def test_cross_validate_by_session_refuses_repeats(toy_split):
    from perception.cv import cross_validate

    with pytest.raises(ValueError, match="repeats = 2: leave-one-session-out has one split"):
        cross_validate(toy_split[0], TcnConfig(**SMALL), TrainConfig(select="last"),
                       repeats=2, by_session=True)



def test_cross_validate_by_blocks_refuses_repeats_and_a_second_split(toy_split):
    from perception.cv import cross_validate

    with pytest.raises(ValueError, match="repeats = 2: the blocked split is fixed"):
        cross_validate(toy_split[0], TcnConfig(**SMALL), TrainConfig(select="last"),
                       folds=2, repeats=2, by_blocks=True)
    with pytest.raises(ValueError, match="by_session and by_blocks are two splits"):
        cross_validate(toy_split[0], TcnConfig(**SMALL), TrainConfig(select="last"),
                       by_session=True, by_blocks=True)


def test_cli_cv_blocks_with_a_fold_it_leaves_empty_is_refused_before_training(tmp_path,
                                                                               capsys):
    # Runs of 2, 1 and 1 series over 4 folds leave fold 3 empty (tests/test_perception_data.py)
    x, _ = _toy(n_per_class=1, length=70, seed=3)
    folder = D.write_folder(tmp_path / "toy", list(x[:4]), [1, 1, 2, 3],
                            names=[f"240601-{i}.txt" for i in range(1, 5)])
    rc, out, err = _run_cli(["perception", "train", "--data", str(folder), "--out",
                             str(tmp_path / "m"), "--epochs", "1", "--select", "last", "--cv",
                             "4", "--cv-blocks", "--threads", "1", "--quiet"], capsys)
    assert rc == 2 and not (tmp_path / "m").exists(), (out, err)
    assert "--cv-blocks: blocked 4-fold split: fold(s) 3 would hold no series" in err
    assert "cross-validating" not in out  # refused before the stratified CV ran

def test_help_names_cv_blocks_beside_cv_sessions():
    text = _help("--cv-blocks")
    assert "needs --cv" in text and "blocked_kfold" in text

def test_patience_with_select_last_is_refused(tmp_path, capsys):
    err = _refused(capsys, tmp_path, "--epochs", "2", "--select", "last", "--patience", "5")
    assert "--patience 5 does nothing with --select last" in err


def test_a_twin_dataset_as_unlabelled_recordings_is_refused(tmp_path, capsys):
    """--unlabeled took a `dataset generate` folder for unlabelled recordings (its series
    pseudo-labelled as real ones), where --data refuses it."""
    x, y = _toy(n_per_class=4, length=70, seed=4)
    twin = D.write_folder(tmp_path / "twin", list(x), y.tolist())
    (twin / "offsets.csv").write_text(f"{D.TWIN_DATASET_STAMP}: seed 0, engine surrogate\n"
                                      "file,label,offset_mm\n")
    err = _refused(capsys, tmp_path, "--unlabeled", str(twin), "--pseudo-threshold", "0.9",
                   "--epochs", "1")
    assert f"--unlabeled {twin} is a twin dataset (its offsets.csv was written by `ffc-twin " \
           "dataset generate`): pass it as --synthetic DIR" in err


def _help(option):
    import argparse

    from perception.cmd_train import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    action = next(a for a in parser._actions if option in a.option_strings)
    return action.help % {}  # (argparse's own %-formatting of help strings)


def test_help_states_the_defaults_of_lr_and_batch_size():
    cfg = TrainConfig()
    for option, value in (("--lr", cfg.lr), ("--batch-size", cfg.batch_size),
                          ("--epochs", cfg.epochs), ("--patience", cfg.patience)):
        stated = re.search(r"\(default ([0-9.e+-]+)[;)]", _help(option))
        assert stated and float(stated.group(1)) == value, (option, _help(option))


def test_data_help_says_the_folders_order_is_part_of_the_recipe():
    """The split and the stratified CV folds are drawn over the series in load order (the shipped
    model's split.json stays reproducible by its command, so the algorithm stays): two --data
    folders swapped shared 16 of 94 validation series. --help says so."""
    text = " ".join(_help("--data").split())
    assert "order of the --data folders and of their index.txt lines is part of the recipe" \
        in text
    assert "validation split and the stratified --cv folds" in text and "load order" in text
    assert "training.json's command records the order" in text
    assert "load order" in _help("--synthetic")


def test_threads_help_promises_only_what_holds():
    """It said another thread count gives weights within ~1e-3: after 40 epochs on the
    published data 1 and 2 threads differed by up to 0.0147."""
    text = _help("--threads")
    assert "1e-3" not in text
    assert "identical weights" in text and "different but equivalent model" in text
