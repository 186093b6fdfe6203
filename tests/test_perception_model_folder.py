"""A model folder stays one model: retraining over it, editing its config, exports of other
weights, and inputs far beyond any sensor reading."""

import json
import os
import warnings

import numpy as np
import pytest
import torch
from cli_run import run_cli as _run_cli

from perception import data as D
from perception.evaluate import evaluate, format_report
from perception.export import perception_matrix, write_matrix
from perception.model import ModelError, load_members, load_model, save_tcn, weights_fingerprint
from perception.selection import MatrixFallbackWarning, model_matrix, with_model_matrix
from perception.tcn import Tcn, TcnConfig
from perception.train import TrainConfig
from twin.scenario import Scenario

SMALL = dict(channels=[8, 8], dilations=[1, 2], kernel_size=3, dropout=0.0, length=24)


def _model(tmp_path, seed=0, name="m", **config):
    torch.manual_seed(seed)
    return save_tcn(Tcn(TcnConfig(**(SMALL | config))), tmp_path / name)


def test_an_export_of_other_weights_is_not_taken_for_the_model(tmp_path):
    folder = _model(tmp_path)
    doc = perception_matrix(np.diag([3] * 7), model="m", model_sha256=weights_fingerprint(folder))
    write_matrix(doc, folder / "perception_matrix.json")
    assert model_matrix(str(folder)) == (folder / "perception_matrix.json", "")
    # The folder retrained (other weights): its old export describes another network.
    _model(tmp_path, seed=1)
    exported, why = model_matrix(str(folder))
    assert exported is None and "was exported from other weights" in why and "retrained" in why
    with pytest.warns(MatrixFallbackWarning, match="exported from other weights"):
        scenario = with_model_matrix(Scenario(), str(folder))
    assert scenario.memory.counts_file == ""
    # An export from before exports carried the fingerprint is still the model's.
    write_matrix(perception_matrix(np.diag([3] * 7), model="m"), folder / "perception_matrix.json")
    assert model_matrix(str(folder))[0] == folder / "perception_matrix.json"
    # So is one that recorded the sha256 of the weights file's bytes (the fingerprint before it
    # was taken over the content); another file's bytes are not.
    import hashlib

    raw = hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()
    for sha, ours in ((raw, True), (hashlib.sha256(b"other").hexdigest(), False)):
        write_matrix(perception_matrix(np.diag([3] * 7), model="m", model_sha256=sha),
                     folder / "perception_matrix.json")
        assert (model_matrix(str(folder))[0] is not None) == ours


def test_the_shipped_exports_belong_to_the_shipped_weights():
    from importlib import resources

    for name in ("default_model", "twin_model"):
        folder = resources.files("perception") / name
        exported, why = model_matrix(str(folder))
        assert exported is not None, why
        assert json.loads(exported.read_text())["model_sha256"] == weights_fingerprint(folder)
    # ... and the memory module reads every shipped export (its key check knows the field).
    from reliability.memory import load_counts_file

    for path in resources.files("perception").glob("*/perception_matrix*.json"):
        assert load_counts_file(path)[0] in ("counts", "probabilities"), path


def test_a_config_edited_after_training_is_refused(tmp_path):
    folder = _model(tmp_path)
    assert oct(os.stat(folder / "model.safetensors").st_mode & 0o777) == \
        oct(os.stat(folder / "config.json").st_mode & 0o777)
    load_members(folder)
    cfg = json.loads((folder / "config.json").read_text())
    # Edits that keep every tensor's shape, which once loaded silently and read wrongly.
    for field, value in (("length", 40), ("normalize", True), ("dilations", [1, 4])):
        (folder / "config.json").write_text(json.dumps(dict(cfg, **{field: value})))
        with pytest.raises(ModelError, match=rf"config\.json: does not match the config these "
                                             rf"weights were trained with \({field}: "):
            load_model(folder)
    (folder / "config.json").write_text(json.dumps(cfg))
    load_model(folder)
    # Weights whose travelling config is JSON but no object: named, not an AttributeError.
    from safetensors.torch import load_file, save_file

    weights = folder / "model.safetensors"
    save_file(load_file(str(weights)), str(weights), metadata={"format": "pt", "config": "[1]"})
    with pytest.raises(ModelError, match=r"model\.safetensors: metadata config is not a JSON "
                                         r"object"):
        load_model(folder)


def test_inputs_far_beyond_any_reading_are_named(tmp_path):
    rng = np.random.default_rng(0)
    series = [rng.normal(0, 20, size=(68, 3)) for _ in range(7)]
    series[2][:] = 3e38  # finite in float32, and the shipped network's output overflows
    data = D.write_folder(tmp_path / "data", series, list(range(-3, 4)))
    with pytest.warns(D.RangeWarning, match=r"s?\w*\.txt: samples up to 3e\+38 counts, far "
                                            r"beyond any sensor reading"):
        ds = D.load_folder(data)
    with pytest.raises(D.DataError, match=rf"{ds.files[2]}: the network's output is not finite"):
        evaluate(load_model(), ds)
    # A reading in range is no warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error", D.RangeWarning)
        D.load_folder(D.write_folder(tmp_path / "ok", series[:2], [0, 1]))


def test_line_numbers_count_only_line_ends(tmp_path):
    folder = tmp_path / "ff"
    folder.mkdir()
    rows = ["1 2 3"] * 40
    rows[5] = "1 2\x0c3"  # a form feed inside a line is whitespace, not a line end
    rows[20] = "1 2 x"
    (folder / "a.txt").write_text("\r\n".join(rows))
    (folder / "index.txt").write_text("a.txt 0\n")
    with pytest.raises(D.DataError, match=r"a\.txt:21: not a number: 'x'"):
        D.load_folder(folder)


def test_an_index_entry_naming_a_folder_is_said_so(tmp_path):
    folder = tmp_path / "d"
    (folder / "sub.txt").mkdir(parents=True)
    (folder / "index.txt").write_text("sub.txt 0\n")
    with pytest.raises(D.DataError, match=r"index\.txt:1: sub\.txt is a folder in .*, not a "
                                          r"series file"):
        D.load_folder(folder)


def test_the_readable_report_counts_dropped_duplicates(tmp_path):
    folder = _model(tmp_path, length=66)
    rng = np.random.default_rng(1)
    series = [rng.normal(0, 20, size=(68, 3)) for _ in range(7)]
    data = D.write_folder(tmp_path / "data", series + [series[0]], list(range(-3, 4)) + [-3])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = evaluate(load_model(folder), D.load_folder(data))
    assert res["n"] == 7 and res["duplicates_dropped"] == 1
    assert "identical series kept once: 1 duplicate file(s) not counted" in format_report(res)


def test_a_time_shift_must_leave_part_of_the_series():
    TrainConfig(max_shift=65).validate(length=66)
    with pytest.raises(ValueError, match=r"max_shift = 66: must be below the series length "
                                         r"T = 66"):
        TrainConfig(max_shift=66).validate(length=66)


def write_toy_ramps(folder):
    """A published-format folder of 42 separable 70-sample ramps, 6 per status -3..3."""
    rng = np.random.default_rng(2)
    t = np.arange(70)
    series = [np.stack([k * t + rng.normal(0, 1, 70), -k * t * 0.5, np.full(70, k)], 1)
              for k in range(-3, 4) for _ in range(6)]
    labels = [k for k in range(-3, 4) for _ in range(6)]
    return D.write_folder(folder, series, labels)


def test_retraining_over_a_model_folder(tmp_path, capsys):
    data = write_toy_ramps(tmp_path / "toy")
    out = tmp_path / "model"
    train = ["perception", "train", "--data", str(data), "--out", str(out), "--seed", "3",
             "--epochs", "2", "--threads", "1", "--quiet", "--select", "last"]
    # A folder holding only a card a person wrote is not overwritten without --force.
    out.mkdir()
    (out / "MODEL_CARD.md").write_text("# my notes\n")
    rc, _, err = _run_cli(train, capsys)
    assert rc == 2 and "already holds MODEL_CARD.md (use --force to overwrite)" in err
    assert (out / "MODEL_CARD.md").read_text() == "# my notes\n"
    (out / "MODEL_CARD.md").unlink()
    # Nor one holding only a p(z|s) export (its stale-file removal once deleted it without --force).
    (out / "perception_matrix.json").write_text("{}\n")
    rc, _, err = _run_cli(train, capsys)
    assert rc == 2 and "already holds perception_matrix.json (use --force" in err
    assert (out / "perception_matrix.json").read_text() == "{}\n"
    (out / "perception_matrix.json").unlink()
    # An export under a name of the user's counts as one too.
    (out / "perception_matrix_rig2.json").write_text("{}\n")
    rc, _, err = _run_cli(train, capsys)
    assert rc == 2 and "already holds perception_matrix_rig2.json (use --force" in err
    (out / "perception_matrix_rig2.json").unlink()
    rc, _, err = _run_cli(train + ["--cv", "2"], capsys)
    assert rc == 0, err
    assert (out / "cv_predictions.csv").is_file()
    rc, _, err = _run_cli(["perception", "export", "--from-cv", "--model", str(out), "--out",
                           str(out / "perception_matrix.json")], capsys)
    assert rc == 0, err
    assert model_matrix(str(out))[0] is not None
    (out / "perception_matrix_rig2.json").write_bytes((out / "perception_matrix.json").read_bytes())
    card = (out / "MODEL_CARD.md").read_text() + "\n## Notes\n\nThis model reads 99 %.\n"
    (out / "MODEL_CARD.md").write_text(card)
    rc, _, err = _run_cli(train, capsys)
    assert rc == 2 and "use --force" in err
    rc, stdout, err = _run_cli(train + ["--force", "--seed", "4"], capsys)
    assert rc == 0, err
    # What described the old weights is gone; the person's notes are kept, and flagged.
    assert "removed from" in stdout
    assert "cv_predictions.csv, perception_matrix.json, perception_matrix_rig2.json" in stdout
    assert not (out / "cv_predictions.csv").exists()
    assert not (out / "perception_matrix.json").exists()
    assert not (out / "perception_matrix_rig2.json").exists()
    assert "This model reads 99 %." in (out / "MODEL_CARD.md").read_text()
    assert "keeps its 2 hand-written line(s) outside the generated part" in stdout
    # A card without the generated part's markers (all a person's): set aside, not lost.
    (out / "MODEL_CARD.md").write_text("# notes by hand\n\nThe pad was replaced on 240624.\n")
    rc, stdout, err = _run_cli(train + ["--force"], capsys)
    assert rc == 0, err
    assert "had no generated part to update" in stdout and "MODEL_CARD.previous.md" in stdout
    assert (out / "MODEL_CARD.previous.md").read_text().endswith("replaced on 240624.\n")
    assert "<!-- written by `ffc-twin perception train`" in (out / "MODEL_CARD.md").read_text()


def test_an_export_of_training_series_says_so_and_warns_where_it_is_taken(tmp_path, capsys):
    """`perception export --data` of series the model trained on records how many
    (`in_training_split`, as `evaluate --json`); a memory taking that p(z|s) for the model,
    named or as the model's own export, is warned that it is optimistic. A `--split
    validation` export records 0 and is taken in silence."""
    from perception.selection import CountsTrainingOverlapWarning
    from reliability.memory import load_counts_file

    folder = _model(tmp_path, length=70)  # (the toy ramps' length)
    data = write_toy_ramps(tmp_path / "toy")
    ds = D.load_folders([str(data)], 70, n=3)
    side = [{"file": f, "label": int(lbl), "sha1": h}
            for f, lbl, h in zip(ds.files, ds.labels, ds.hashes, strict=True)]
    valid = [item for i, item in enumerate(side) if i % 6 == 0]  # one series per status
    train = [item for i, item in enumerate(side) if i % 6 != 0]
    (folder / "split.json").write_text(json.dumps({
        "model_sha256": weights_fingerprint(folder), "train": train, "validation": valid}))
    docs = {}
    for split in ("all", "validation"):
        out = tmp_path / f"pm_{split}.json"
        rc, stdout, err = _run_cli(["perception", "export", "--data", str(data), "--model",
                                    str(folder), "--split", split, "--smoothing", "1",
                                    "--out", str(out), "--json"], capsys)
        assert rc == 0, err
        docs[split] = json.loads(out.read_text())
        assert json.loads(stdout.strip().splitlines()[-1])["in_training_split"] == \
            docs[split]["in_training_split"]
        assert load_counts_file(out)[0] == "counts"  # the memory reads past the key
    assert docs["all"]["split"] == "all" and docs["all"]["n_series"] == 42
    assert docs["all"]["in_training_split"] == len(train) == 35
    assert docs["validation"]["in_training_split"] == 0
    named = Scenario()
    named.memory.counts_file = str(tmp_path / "pm_all.json")
    with pytest.warns(CountsTrainingOverlapWarning,
                      match=r"pm_all.json: the p\(z\|s\) counted 35 of its 42 series the "
                            r"exporting model trained on .*optimistic"):
        assert with_model_matrix(named, str(folder)).memory.counts_file == str(
            tmp_path / "pm_all.json")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        named.memory.counts_file = str(tmp_path / "pm_validation.json")
        with_model_matrix(named, str(folder))
        (folder / "perception_matrix.json").write_bytes(
            (tmp_path / "pm_validation.json").read_bytes())
        with_model_matrix(Scenario(), str(folder))
    # The model's own export, taken when the scenario names none: warned of too.
    (folder / "perception_matrix.json").write_bytes((tmp_path / "pm_all.json").read_bytes())
    with pytest.warns(CountsTrainingOverlapWarning, match="counted 35 of its 42 series"):
        s = with_model_matrix(Scenario(), str(folder))
    assert s.memory.counts_file == str(folder / "perception_matrix.json")


def test_an_export_that_cannot_tell_its_training_overlap_records_null(tmp_path, capsys):
    """`perception export --data --split all` of a model folder without its split.json, or
    with one of other weights, cannot tell how many of the series the model trained on: it
    recorded 0 (a p(z|s) of unseen series), and one counted on 378 training series of 472
    was taken in silence. Now null, with a note on stderr (export and evaluate alike, in both
    --json lines); the memory reads past a null, and taking it is warned of, more softly."""
    from perception.selection import CountsTrainingOverlapWarning
    from reliability.memory import load_counts_file

    folder = _model(tmp_path, length=70)
    data = write_toy_ramps(tmp_path / "toy")
    ds = D.load_folders([str(data)], 70, n=3)
    side = [{"file": f, "label": int(lbl), "sha1": h}
            for f, lbl, h in zip(ds.files, ds.labels, ds.hashes, strict=True)]
    other = weights_fingerprint(_model(tmp_path, seed=1, name="other", length=70))
    for case in ("no split.json", "other weights"):
        if case == "other weights":
            (folder / "split.json").write_text(json.dumps({
                "model_sha256": other, "train": side[6:], "validation": side[:6]}))
        out = tmp_path / f"pm_{case[:2]}.json"
        rc, stdout, err = _run_cli(["perception", "export", "--data", str(data), "--model",
                                    str(folder), "--split", "all", "--smoothing", "1",
                                    "--out", str(out), "--json"], capsys)
        assert rc == 0, err
        doc = json.loads(out.read_text())
        assert "in_training_split" in doc and doc["in_training_split"] is None, case
        assert json.loads(stdout.strip().splitlines()[-1])["in_training_split"] is None
        assert "how many of these series the model trained on is unknown" in err, case
        assert "split.json: not found" in err if case == "no split.json" else \
            "written for other weights" in err
        assert "`in_training_split` null" in stdout
        assert load_counts_file(out)[0] == "counts"  # (null: a value the memory reads past)
        named = Scenario()
        named.memory.counts_file = str(out)
        with pytest.warns(CountsTrainingOverlapWarning,
                          match=r"whether the p\(z\|s\) counted series the exporting model "
                                r"trained on is unknown \(`in_training_split` null"):
            with_model_matrix(named, str(folder))
        rc, stdout, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model",
                                    str(folder), "--json"], capsys)
        assert rc == 0, err
        assert json.loads(stdout.strip().splitlines()[-1])["in_training_split"] is None
        assert "how many of these series the model trained on is unknown" in err, case
    # With its own split.json the count is known (0 for series it never trained on: no note).
    (folder / "split.json").write_text(json.dumps({
        "model_sha256": weights_fingerprint(folder), "train": [], "validation": side}))
    rc, stdout, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model",
                                str(folder), "--json"], capsys)
    assert json.loads(stdout.strip().splitlines()[-1])["in_training_split"] == 0
    assert "unknown" not in err


def _rewrite_header(path, edit):
    """Rewrite a safetensors file's JSON header through `edit(header) -> header` (data kept)."""
    raw = path.read_bytes()
    size = int.from_bytes(raw[:8], "little")
    header = edit(json.loads(raw[8:8 + size]))
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)  # the format pads the header to 8 bytes
    path.write_bytes(len(text).to_bytes(8, "little") + text + raw[8 + size:])


def test_the_fingerprint_is_of_the_content_not_the_bytes(tmp_path):
    # safetensors writes its metadata map in an order that differs between processes: the
    # same weights saved twice must keep one fingerprint (an export stays the model's).
    folder = _model(tmp_path)
    weights = folder / "model.safetensors"
    fp = weights_fingerprint(folder)
    before = weights.read_bytes()

    def reorder(h):
        h["__metadata__"] = dict(reversed(list(h["__metadata__"].items())))
        return {k: h[k] for k in reversed(list(h))}

    from studies.cmd_study import _fingerprint_files

    study_id = _fingerprint_files([weights, folder / "config.json"])
    _rewrite_header(weights, reorder)
    assert weights.read_bytes() != before
    assert weights_fingerprint(folder) == fp
    load_members(folder)
    # ... and a study of the model still resumes (its model id is of the content too).
    assert _fingerprint_files([weights, folder / "config.json"]) == study_id
    # ... but any tensor value or metadata value is part of it.
    raw = bytearray(weights.read_bytes())
    raw[-1] ^= 1
    weights.write_bytes(bytes(raw))
    assert weights_fingerprint(folder) != fp
    weights.write_bytes(before)

    def other_meta(h):
        h["__metadata__"]["format"] = "pt2"
        return h

    _rewrite_header(weights, other_meta)
    assert weights_fingerprint(folder) != fp
    weights.write_bytes(b"not a safetensors file")
    with pytest.raises(ModelError, match="model.safetensors: not a safetensors file"):
        weights_fingerprint(folder)


def test_a_split_or_cv_copied_from_another_model_is_refused(tmp_path, capsys):
    """split.json and training.json are stamped with the weights' fingerprint: one copied in
    from another model folder once made `--split validation` score training series as held
    out, and `export --from-cv` stamp another model's CV with these weights."""
    data = write_toy_ramps(tmp_path / "toy")
    models = []
    for seed in ("3", "4"):
        out = tmp_path / f"model{seed}"
        rc, _, err = _run_cli(["perception", "train", "--data", str(data), "--out", str(out),
                               "--seed", seed, "--epochs", "2", "--quiet", "--select", "last",
                               "--cv", "2"], capsys)
        assert rc == 0, err
        models.append(out)
    a, b = models
    stamp = weights_fingerprint(a)
    for name in ("split.json", "training.json"):
        assert json.loads((a / name).read_text())["model_sha256"] == stamp
    evaluate = ["perception", "evaluate", "--data", str(data), "--model", str(a), "--split",
                "validation", "--json"]
    export = ["perception", "export", "--from-cv", "--model", str(a), "--out",
              str(tmp_path / "pm.json"), "--force"]
    assert _run_cli(evaluate, capsys)[0] == 0 and _run_cli(export, capsys)[0] == 0
    (a / "split.json").write_bytes((b / "split.json").read_bytes())
    rc, _, err = _run_cli(evaluate, capsys)
    assert rc == 2 and "split.json: written for other weights" in err
    (a / "training.json").write_bytes((b / "training.json").read_bytes())
    rc, _, err = _run_cli(export, capsys)
    assert rc == 2 and "training.json: written for other weights" in err
    # A file from before the stamp (the shipped models') is read as it was.
    for name in ("split.json", "training.json"):
        doc = json.loads((b / name).read_text())
        del doc["model_sha256"]
        (a / name).write_text(json.dumps(doc))
    assert _run_cli(evaluate, capsys)[0] == 0 and _run_cli(export, capsys)[0] == 0


def test_weights_of_another_shape_than_the_config_are_refused_before_it_is_built(tmp_path,
                                                                                   monkeypatch):
    """A config.json (and metadata) of channels [16, 400000, 64] beside the weights of [16, 32,
    64] built the Tcn first: a 13-frame DefaultCPUAllocator traceback, or GBs allocated."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    import perception.model as M

    folder = _model(tmp_path)
    weights = folder / "model.safetensors"
    with safe_open(str(weights), "pt") as f:
        meta = f.metadata()
    cfg = json.loads(meta["config"]) | {"channels": [8, 1000]}  # in bounds, not these weights
    meta["config"] = json.dumps(cfg, sort_keys=True)
    save_file(load_file(str(weights)), str(weights), metadata=meta)
    (folder / "config.json").write_text(json.dumps(cfg))
    built = []

    class Spy(Tcn):  # (only a real-device build counts: the check's runs on "meta")
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            if self.head.weight.device.type != "meta":
                built.append(self)

    monkeypatch.setattr(M, "Tcn", Spy)
    with pytest.raises(ModelError, match=r"model\.safetensors: tensor 'blocks\.1\.net\.0\.bias' "
                                         r"has shape \[8\], not the \[1000\] that .*config\.json "
                                         r"\(channels \[8, 1000\]") as e:
        load_model(folder)
    assert "\n" not in str(e.value) and not built
    # A tensor the config has no place for, or one it needs that is missing: named too.
    state = load_file(str(weights))
    (folder / "config.json").write_text(json.dumps(cfg | {"channels": [8, 8]}))
    meta["config"] = json.dumps(cfg | {"channels": [8, 8]}, sort_keys=True)
    for edit, why in ((lambda st: st | {"extra": torch.zeros(1)}, r"'extra' is not in the Tcn"),
                      (lambda st: {k: v for k, v in st.items() if k != "head.bias"},
                       r"'head\.bias' is missing")):
        save_file(edit(state), str(weights), metadata=meta)
        with pytest.raises(ModelError, match=why):
            load_members(folder)
    assert not built


def test_the_classifier_cache_keeps_the_newest_weights_of_a_few_folders(tmp_path, monkeypatch):
    """Each (folder, fingerprint) loaded stayed for the process (~2 MB each, 30 folders: +330
    MB): a folder keeps its newest weights only, and the folders used last
    (MAX_CACHED_MODEL_FOLDERS) alone are kept; a hit is the same network, not a reload."""
    import dataclasses as dc

    from perception import selection

    monkeypatch.setattr(selection, "_CLASSIFIERS", type(selection._CLASSIFIERS)())
    cap = selection.MAX_CACHED_MODEL_FOLDERS

    def classifier(folder):
        sc = Scenario()
        return selection.scenario_classifier(
            dc.replace(sc, perception=dc.replace(sc.perception, model_dir=str(folder))))

    first = _model(tmp_path, name="m0")
    a = classifier(first)
    assert classifier(first) is a and len(selection._CLASSIFIERS) == 1
    _model(tmp_path, seed=1, name="m0")  # retrained in place: loaded again, the old one gone
    b = classifier(first)
    assert b is not a and len(selection._CLASSIFIERS) == 1
    folders = [_model(tmp_path, name=f"m{i}") for i in range(1, cap + 2)]
    for folder in folders:
        classifier(folder)
        classifier(first)  # used again each time: the newest, never the one dropped
    assert len(selection._CLASSIFIERS) == cap
    assert classifier(first) is b
    assert str(folders[0]) not in selection._CLASSIFIERS  # the least recently used left
    assert list(selection._CLASSIFIERS)[-1] == str(first)


def test_series_that_saw_no_contact_are_warned_of_in_evaluate_and_export(tmp_path, capsys):
    """A labelled series that never reaches hardware.min_stroke_peak_counts saw no contact:
    the rig and `simulate` refuse such a stroke and a bank study leaves it out, but `perception
    evaluate` (and `export`, reading the same way) scored it without a word. Now a warning
    naming the files and their peaks; the figures are still computed (the folder is the
    user's), and the scenario's 0 turns the check off."""
    folder = _model(tmp_path, length=70)
    data = write_toy_ramps(tmp_path / "toy")  # the 6 M ramps are flat noise (peak ~3 counts)
    names = sorted(p.name for p in data.iterdir() if p.name != "index.txt")
    flat = [n for n in names if np.abs(np.loadtxt(data / n)).max() < 10]
    assert len(flat) == 6
    for cmd in (["evaluate", "--json"], ["export", "--out", str(tmp_path / "pm.json")]):
        with warnings.catch_warnings():
            warnings.simplefilter("always")  # (each command its own process, as from a shell)
            rc, stdout, err = _run_cli(["perception", *cmd, "--data", str(data), "--model",
                                        str(folder)], capsys)
        assert rc == 0, err
        assert "ffc-twin: warning: 6 of the 42 series saw no contact: their largest |counts| " \
            "stays below hardware.min_stroke_peak_counts = 30" in err, cmd
        assert f"{data / flat[0]} (peak " in err and ", ..." in err
        assert "They are scored all the same" in err
    assert json.loads((tmp_path / "pm.json").read_text())["n_series"] == 42
    off = tmp_path / "off.yaml"
    off.write_text("Default:\n  hardware: {min_stroke_peak_counts: 0}\n")
    rc, stdout, err = _run_cli(["perception", "evaluate", "--data", str(data), "--model",
                                str(folder), "--scenario", str(off), "--json"], capsys)
    assert rc == 0 and "no contact" not in err, err
    assert json.loads(stdout.strip().splitlines()[-1])["n"] == 42


def test_the_counts_files_notes_read_a_file_with_a_bom_or_a_fifo_as_the_memory_does(tmp_path):
    """perception.selection's notes on memory.counts_file read it with read_text + json.loads:
    a file with a UTF-8 BOM, which the memory uses (utf-8-sig), was "unreadable" to them, and
    the export of other weights and the optimistic p(z|s) (`in_training_split` 300) were used
    without a word; a FIFO there blocked `simulate` for ever before the memory's loader could
    refuse it. They now read it as the memory does (`reliability.memory.read_counts_document`)."""
    from hang_guard import fail_if_blocked

    from perception.selection import (
        CountsModelMismatchWarning,
        CountsTrainingOverlapWarning,
        exported_from_other_weights,
        training_overlap_note,
    )

    a, b = _model(tmp_path, name="a"), _model(tmp_path, seed=1, name="b")
    doc = perception_matrix(np.diag([3] * 7), model="a", model_sha256=weights_fingerprint(a),
                            in_training_split=300, n_series=472)
    plain = write_matrix(doc, tmp_path / "plain.json")
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    for path in (plain, bom):
        assert "was exported from other weights" in exported_from_other_weights(path, b), path
        assert exported_from_other_weights(path, a) == ""
        assert "the p(z|s) counted 300 of its 472 series" in training_overlap_note(path), path
        scenario = Scenario()
        scenario.memory.counts_file = str(path)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with_model_matrix(scenario, str(b))
        assert {w.category for w in caught} == {CountsModelMismatchWarning,
                                                CountsTrainingOverlapWarning}, path
    # a FIFO: nothing to say (and no open that blocks); the memory's loader names it
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    with fail_if_blocked():
        assert exported_from_other_weights(fifo, b) == "" and training_overlap_note(fifo) == ""
