"""The files a model folder and a data folder hold beside their main content, read by kind and
encoding: a FIFO in place of training.json, session_transitions.json, split.json, MODEL_CARD.md,
the weights or the swap marker is refused (or passed over) unopened, never blocks; a BOM does not
make training.json "absent"; an offsets.csv with a BOM still marks a twin dataset; an index.txt
name with a NUL byte, over 255 bytes or holding an invisible character is a DataError naming
its line, the name shown escaped."""

import json
import os
import shutil

import numpy as np
import pytest
import torch
from cli_run import run_cli
from conftest import PUBLISHED
from hang_guard import fail_if_blocked

from perception import data as D
from perception.cmd_common import training_hashes
from perception.model import (
    PUBLISHED_WIDTH_MM,
    SWAP_MARKER,
    TRAINING_NAME,
    TRANSITIONS_NAME,
    WEIGHTS_NAME,
    ModelError,
    check_whole,
    default_model_dir,
    label_width_mm,
    load_model,
    safetensors_fingerprint,
    save_tcn,
    weights_fingerprint,
)
from perception.tcn import Tcn, TcnConfig

SMALL = dict(channels=[8, 8], dilations=[1, 2], kernel_size=3, dropout=0.0, length=24)
SERIES = PUBLISHED / "train_valid_set" / "240624-4.txt"


def _small_model(tmp_path, name="m"):
    torch.manual_seed(0)
    return save_tcn(Tcn(TcnConfig(**SMALL)), tmp_path / name)


def _copy_model(src, dst, *names):
    dst.mkdir()
    for name in names:
        shutil.copy(src / name, dst / name)
    return dst


def _fifo(path):
    if path.exists():
        path.unlink()
    os.mkfifo(path)
    return path


# --- 1. FIFOs in a model folder ----------------------------------------------------------------


def test_a_training_json_that_is_a_fifo_is_refused_unopened(tmp_path):
    """label_width_mm read training.json with read_text: a FIFO of that name blocked every
    command loading the model (`perception evaluate` timed out). A ModelError naming the file
    and its kind now, from the loader too."""
    folder = _small_model(tmp_path)
    _fifo(folder / TRAINING_NAME)
    with fail_if_blocked():
        for read in (label_width_mm, load_model):
            with pytest.raises(ModelError, match=r"training\.json: cannot read it: not a regular "
                                                r"file \(a FIFO\)"):
                read(folder)
    (folder / TRAINING_NAME).unlink()
    (folder / TRAINING_NAME).mkdir()
    with pytest.raises(ModelError, match=r"training\.json: cannot read it: not a regular "
                                        r"file \(a folder\)"):
        label_width_mm(folder)


def test_session_maps_that_are_a_fifo_are_refused_unopened(tmp_path):
    """_attach_transitions read session_transitions.json with read_text once it existed: a
    FIFO blocked `load_model` of a session-mapped model for ever."""
    src = default_model_dir()
    folder = _copy_model(src, tmp_path / "m", WEIGHTS_NAME, "config.json", TRANSITIONS_NAME)
    load_model(folder)  # (the copy loads)
    _fifo(folder / TRANSITIONS_NAME)
    with fail_if_blocked(), pytest.raises(
            ModelError, match=r"session_transitions\.json: cannot read it: not a regular file "
                             r"\(a FIFO\)"):
        load_model(folder)


def test_a_split_json_that_is_a_fifo_is_named_not_opened(tmp_path, capsys):
    """_read_training_side (the overlap note of `perception evaluate`) and `--split` read
    split.json with read_text: a FIFO blocked both. (None, why) naming the FIFO now, and
    `--split validation` is refused naming it."""
    folder = _small_model(tmp_path)
    split = _fifo(folder / "split.json")
    with fail_if_blocked():
        trained, why = training_hashes(folder)
        assert trained is None, why
        assert why == f"{split}: cannot read it: not a regular file (a FIFO)", why
    data = tmp_path / "data"
    D.write_folder(data, [np.full((SMALL["length"], 3), float(i)) for i in range(3)], [0, 1, -1])
    with fail_if_blocked():
        rc, _, err = run_cli(["perception", "evaluate", "--data", str(data), "--model",
                              str(folder)], capsys)
        assert rc == 0 and "split.json: cannot read it: not a regular file (a FIFO)" in err, err
        rc, _, err = run_cli(["perception", "evaluate", "--data", str(data), "--model",
                              str(folder), "--split", "validation"], capsys)
    assert rc == 2 and "split.json: cannot read it: not a regular file (a FIFO)" in err, err


def test_a_model_card_that_is_a_fifo_does_not_block_the_new_session_note(tmp_path, capsys):
    """The note on a session the model never trained on reads MODEL_CARD.md for its
    leave-one-session-out figure: a FIFO there blocked `perception evaluate` for ever."""
    src = default_model_dir().parent / "twin_model"  # (one scale, no session maps)
    names = [p.name for p in src.iterdir() if p.is_file() and p.name != "__init__.py"]
    folder = _copy_model(src, tmp_path / "m", *names)
    _fifo(folder / "MODEL_CARD.md")
    data = tmp_path / "unseen"  # (not a published name: its session is the folder's)
    values = D.load_series_file(SERIES) + 1.0  # (a series no training side holds)
    D.write_folder(data, [values, values + 1.0], [0, 0], names=["a.txt", "b.txt"])
    with fail_if_blocked():
        rc, _, err = run_cli(["perception", "evaluate", "--data", str(data), "--model",
                              str(folder)], capsys)
    assert rc == 0 and "unseen (2 series) not trained on" in err, err
    assert "--cv-sessions` measures by how much" in err, err


def test_weights_and_a_swap_marker_that_are_fifos_are_not_opened(tmp_path):
    """safetensors_fingerprint (`weights_fingerprint`, a study's identity) read the weights
    with read_bytes, and the swap marker's backup name was read with read_text: a FIFO of
    either name blocked for ever."""
    folder = _small_model(tmp_path)
    fifo = _fifo(tmp_path / "w.safetensors")
    with fail_if_blocked():
        with pytest.raises(ModelError, match=r"w\.safetensors: cannot read weights: not a "
                                                    r"regular file \(a FIFO\)"):
            safetensors_fingerprint(fifo)
        _fifo(folder / SWAP_MARKER)
        with pytest.raises(ModelError, match="an interrupted `perception train` swap"):
            check_whole(folder)


# --- 2. training.json's encoding and contents --------------------------------------------------


def test_a_training_json_with_a_bom_keeps_its_width(tmp_path):
    """A training.json with a UTF-8 BOM (an editor's) was read as absent: the model's 0.3 mm
    labels were taken for the published 0.5 mm, and the scenario's width warning lost. It is
    read past now; a file that is there but unreadable is a ModelError naming it; only a
    missing file, or one recording no width (written before the key), reads as published."""
    folder = _small_model(tmp_path)
    path = folder / TRAINING_NAME
    text = json.dumps({"label_width_mm": 0.3})
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert label_width_mm(folder) == pytest.approx(0.3)
    assert load_model(folder).label_width_mm == pytest.approx(0.3)
    path.write_text(text.replace("\n", "\r\n"))
    assert label_width_mm(folder) == pytest.approx(0.3)
    path.write_text(text, encoding="utf-16")
    with pytest.raises(ModelError, match=r"training\.json: not UTF-8 text"):
        label_width_mm(folder)
    path.write_text('{"label_width_mm": 0.3')
    with pytest.raises(ModelError, match=r"training\.json:1: not valid JSON"):
        label_width_mm(folder)
    path.write_text("[0.3]")
    with pytest.raises(ModelError, match=r"training\.json: a JSON list, not the object"):
        label_width_mm(folder)
    path.write_text(json.dumps({"seed": 0}))  # (written before the width was recorded)
    assert label_width_mm(folder) == PUBLISHED_WIDTH_MM
    path.unlink()
    assert label_width_mm(folder) == PUBLISHED_WIDTH_MM


def test_a_split_json_with_a_bom_is_read(tmp_path):
    """split.json was read with read_text and json.loads: a BOM made it "unreadable"."""
    folder = _small_model(tmp_path)
    doc = {"train": [{"file": "a.txt", "sha1": "ab" * 20}], "validation": []}
    (folder / "split.json").write_bytes(b"\xef\xbb\xbf" + json.dumps(doc).encode())
    assert training_hashes(folder) == ({"ab" * 20}, "")


# --- 3. a twin dataset's offsets.csv with a BOM ------------------------------------------------


def test_an_offsets_csv_with_a_bom_still_marks_a_twin_dataset(tmp_path):
    """is_twin_dataset matched the stamp without reading past a BOM: a twin dataset whose
    offsets.csv an editor saved with one passed for recordings (`calibrate fit --data`,
    `perception train --data` took it)."""
    stamp = D.TWIN_DATASET_STAMP + ": seed 0, engine surrogate\nfile,offset_mm,label\n"
    (tmp_path / "offsets.csv").write_bytes(b"\xef\xbb\xbf" + stamp.encode())
    assert D.is_twin_dataset(tmp_path)
    (tmp_path / "offsets.csv").write_text("file,offset_mm,label\n")
    assert not D.is_twin_dataset(tmp_path)


# --- 4./5. index.txt names ---------------------------------------------------------------------


def _index_folder(tmp_path, index: bytes):
    folder = tmp_path / "d"
    folder.mkdir(parents=True)
    shutil.copy(SERIES, folder / SERIES.name)
    (folder / D.INDEX_NAME).write_bytes(index)
    return folder


def test_an_index_name_with_a_nul_byte_is_a_data_error_naming_its_line(tmp_path, capsys):
    """os.stat's ValueError ("embedded null byte") escaped read_index: `perception evaluate`
    ended in a traceback."""
    folder = _index_folder(tmp_path, b"240624-4.txt 0\na\0b.txt 1\n")
    with pytest.raises(D.DataError, match=r"index\.txt:2: file name 'a\\x00b\.txt' holds a NUL"):
        D.read_index(folder)
    rc, _, err = run_cli(["perception", "evaluate", "--data", str(folder)], capsys)
    assert rc == 2 and "index.txt:2: file name 'a\\x00b.txt' holds a NUL byte" in err, err


def test_an_index_name_over_255_bytes_is_a_data_error_naming_its_line(tmp_path):
    """Path.is_dir raised the OSError of a name too long as it was, naming no index line."""
    folder = _index_folder(tmp_path, b"240624-4.txt 0\n" + b"a" * 300 + b".txt 1\n")
    with pytest.raises(D.DataError, match=r"index\.txt:2: series file a+\.txt in .*: cannot "
                                          r"read: File name too long"):
        D.read_index(folder)


def test_an_index_name_with_an_invisible_character_is_shown_escaped(tmp_path):
    """Two index files joined, the second with a BOM: its first name is '\\ufeff240624-4.txt'
    (a BOM is read past only at the start of the file), and the message read `series file
    240624-4.txt not found` of a file that is there. The name is shown escaped now."""
    folder = _index_folder(tmp_path, b"# first index\n\xef\xbb\xbf240624-4.txt 0\n")
    with pytest.raises(D.DataError, match=r"index\.txt:2: series file '\\ufeff240624-4\.txt' "
                                          "not found in"):
        D.read_index(folder)
    zero_width = _index_folder(tmp_path / "z", "240624-4.txt 0\n240624-4\u200b.txt 1\n".encode())
    with pytest.raises(D.DataError, match=r"series file '240624-4\\u200b\.txt' not found"):
        D.read_index(zero_width)
    # an ordinary name as it is, and the BOM at the file's start read past
    plain = _index_folder(tmp_path / "p", b"\xef\xbb\xbf240624-4.txt 0\nmissing.txt 1\n")
    with pytest.raises(D.DataError, match=r"index\.txt:2: series file missing\.txt not found"):
        D.read_index(plain)


def test_a_model_path_with_a_nul_byte_is_a_model_error(tmp_path):
    """A model_dir given through the Python API with a NUL byte: weights_fingerprint raised
    os.stat's bare ValueError ("embedded null byte"), which no `except ModelError` caught."""
    bad = str(tmp_path / "a\0b")
    for read in (weights_fingerprint, label_width_mm, load_model, check_whole):
        with pytest.raises(ModelError, match="a path with a NUL byte names no file"):
            read(bad)
    with pytest.raises(ModelError, match="a path with a NUL byte"):
        safetensors_fingerprint(bad + "/model.safetensors")
    trained, why = training_hashes(bad)
    assert trained is None and "a path with a NUL byte" in why
