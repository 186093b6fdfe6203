"""Model folders and data folders the QA fuzzing found mishandled: a stray session-maps file,
split.json / config.json that are not UTF-8 text, an index listing one file under two spellings."""

import json
import re

import numpy as np
import pytest
import torch
from cli_run import run_cli as _run_cli

from perception import data as D
from perception.model import (
    NO_TRANSITIONS,
    TRANSITIONS_NAME,
    WEIGHTS_NAME,
    ModelError,
    default_model_dir,
    load_model,
    save_tcn,
)
from perception.tcn import CONFIG_NAME, Tcn, TcnConfig

SMALL = dict(channels=[8, 8], dilations=[1, 2], kernel_size=3, dropout=0.0, length=24)


def _model(tmp_path, name="m"):
    torch.manual_seed(0)
    return save_tcn(Tcn(TcnConfig(**SMALL)), tmp_path / name)


def _one_member_maps():
    """The shipped default model's session maps, its member 0's alone (a valid file for a
    one-member model: under the old rule it loaded and moved the answers in silence)."""
    doc = json.loads((default_model_dir() / TRANSITIONS_NAME).read_text())
    return json.dumps({"members": doc["members"][:1]}) + "\n"


def test_a_stray_maps_file_in_a_model_trained_without_maps_is_refused(tmp_path):
    folder = _model(tmp_path)
    from safetensors import safe_open

    with safe_open(str(folder / WEIGHTS_NAME), framework="pt") as f:
        assert f.metadata()["session_transitions"] == NO_TRANSITIONS
    assert not load_model(folder).known_sessions()
    (folder / TRANSITIONS_NAME).write_text(_one_member_maps())
    with pytest.raises(ModelError, match=r"session_transitions\.json: this model was trained "
                                         r"without session maps .*remove session_transitions"):
        load_model(folder)
    (folder / TRANSITIONS_NAME).unlink()
    load_model(folder)


def test_weights_from_before_the_maps_were_recorded_still_read_their_maps(tmp_path):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    folder = _model(tmp_path)
    w = str(folder / WEIGHTS_NAME)
    with safe_open(w, framework="pt") as g:
        meta = {k: v for k, v in g.metadata().items() if k != "session_transitions"}
    save_file(load_file(w), w, metadata=meta)
    (folder / TRANSITIONS_NAME).write_text(_one_member_maps())
    assert load_model(folder).known_sessions()


def test_the_shipped_models_still_load():
    from perception.model import resolve_model_dir

    assert load_model(None).known_sessions()  # maps, their hash recorded
    twin = resolve_model_dir(default_model_dir().parent / "twin_model")
    assert not (twin / TRANSITIONS_NAME).exists()
    assert not load_model(twin).known_sessions()


def _data(tmp_path):
    rng = np.random.default_rng(0)
    series = [rng.normal(0, 1, (30, 3)) for _ in range(7)]
    return D.write_folder(tmp_path / "data", series, list(range(-3, 4)))


@pytest.mark.parametrize("raw", [b"\xff\xfe{\x00}\x00", "{}".encode("utf-16")])
def test_split_json_that_is_not_utf8_text(tmp_path, capsys, raw):
    folder, data = _model(tmp_path), _data(tmp_path)
    (folder / "split.json").write_bytes(raw)
    # Without --split it only feeds a note: ignored, as a malformed one is.
    rc, out, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model",
                             str(folder)], capsys)
    assert rc == 0, err
    assert "training split" not in err
    rc, out, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model",
                             str(folder), "--split", "train"], capsys)
    assert rc == 2
    assert f"{folder / 'split.json'}: not UTF-8 text" in err
    assert "Traceback" not in err


def test_split_json_with_an_integer_beyond_pythons_digit_limit(tmp_path, capsys):
    folder, data = _model(tmp_path), _data(tmp_path)
    (folder / "split.json").write_text('{"train": [' + "9" * 5000 + "]}")
    rc, out, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model",
                             str(folder)], capsys)
    assert rc == 0, err
    rc, out, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model",
                             str(folder), "--split", "validation"], capsys)
    assert rc == 2 and f"{folder / 'split.json'}: malformed" in err


@pytest.mark.parametrize("raw", [b'{"length": 24\xff}', json.dumps({"length": 24})
                                 .encode("utf-16")])
def test_config_json_that_is_not_utf8_text_names_the_file(tmp_path, raw):
    folder = _model(tmp_path)
    (folder / CONFIG_NAME).write_bytes(raw)
    with pytest.raises(ModelError, match=r"config\.json: not UTF-8 text \(invalid start byte "
                                         r"at byte \d+\)"):
        load_model(folder)
    with pytest.raises(ValueError, match=r"config\.json: not UTF-8 text"):
        TcnConfig.load(folder / CONFIG_NAME)


def test_config_json_with_an_integer_beyond_pythons_digit_limit(tmp_path):
    folder = _model(tmp_path)
    (folder / CONFIG_NAME).write_text('{"length": ' + "9" * 5000 + "}")
    with pytest.raises(ModelError, match=r"config\.json: invalid JSON: .*4300"):
        load_model(folder)


@pytest.mark.parametrize("second", ["./a.txt", ".//a.txt", "././a.txt"])
def test_index_duplicate_check_compares_normalised_paths(tmp_path, second):
    folder = tmp_path / "set"
    D.write_folder(folder, [np.zeros((70, 3))], [1], names=["a.txt"])
    (folder / "index.txt").write_text(f"a.txt 1\n{second} -2\n")
    with pytest.raises(D.DataError, match=rf"index\.txt:2: {re.escape(second)} already listed "
                                          r"on line 1 \(as a\.txt\)"):
        D.load_folder(folder)
