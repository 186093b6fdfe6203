"""An output option naming one of the command's own inputs is refused (exit 2, both named),
before the input is touched; the outputs are written whole or not at all.

`reliability replay --out`, `reliability analyze --frontier PREFIX`, `perception export --out`:
each once replaced a file it read (the study store, the counts, the model's weights) with its
own table, exit 0."""

import csv
import errno
import json
import os

import pytest

from twin.cli import main

COUNTS = [[50 if i == j else 1 for j in range(7)] for i in range(7)]
PLAIN_LOG = "test,iteration,action,perception\na,0,0,2\na,1,-2,0\n"


def _counts_json(path):
    path.write_text(json.dumps({"counts": COUNTS}))
    return path


def _counts_csv(path):
    path.write_text("\n".join(",".join(map(str, r)) for r in COUNTS) + "\n")
    return path


def _scenario_reading(tmp_path, counts_file):
    """The packaged default scenario with memory.counts_file = `counts_file`."""
    from importlib import resources

    text = (resources.files("studies") / "scenarios" / "default.yaml").read_text()
    assert "\n  memory:\n" in text
    path = tmp_path / "sc.yaml"
    path.write_text(text.replace("\n  memory:\n", f"\n  memory:\n    counts_file: {counts_file}\n", 1))
    return path


# --- reliability replay --out ---------------------------------------------------------------


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A small matrix-tier study folder: iterations.csv with its study.sqlite beside it."""
    out = tmp_path_factory.mktemp("study") / "st"
    assert main(["study", "--perception", "matrix", "--trials", "4", "--variants", "with_memory",
                 "--out", str(out), "--quiet"]) == 0
    return out


def test_replay_refuses_the_study_store_beside_its_log(study, tmp_path, capsys):
    store = study / "study.sqlite"
    before = store.read_bytes()
    for out, extra in ((store, []), (study / ".." / study.name / "study.sqlite", []),
                       # --scenario: the store is not read, but it is still the log's study
                       (store, ["--scenario", str(_scenario_reading(tmp_path, ""))])):
        capsys.readouterr()
        assert main(["reliability", "replay", "--log", str(study / "iterations.csv"),
                     "--out", str(out), *extra]) == 2
        out_, err = capsys.readouterr()
        assert f"--out {out} is the same file as the study.sqlite beside --log {store}" in err
        assert "replayed" not in out_
    assert store.read_bytes() == before
    # Another output beside the log is fine.
    assert main(["reliability", "replay", "--log", str(study / "iterations.csv"), "--out",
                 str(tmp_path / "r.csv")]) == 0


def test_replay_refuses_its_counts_and_scenario(tmp_path, capsys):
    log = tmp_path / "log.csv"
    log.write_text(PLAIN_LOG)
    pm = _counts_json(tmp_path / "pm.json")
    sc = _scenario_reading(tmp_path, pm)
    texts = {p: p.read_bytes() for p in (pm, sc)}
    for argv, message in (
            (["--counts", str(pm), "--out", str(pm)], f"is the same file as --counts {pm}"),
            (["--scenario", str(sc), "--out", str(sc)], f"is the same file as --scenario {sc}"),
            # the counts file the scenario's memory section names
            (["--scenario", str(sc), "--out", str(tmp_path / "." / "pm.json")],
             f"is the same file as memory.counts_file {pm}")):
        assert main(["reliability", "replay", "--log", str(log), *argv]) == 2, argv
        assert message in capsys.readouterr().err
    assert {p: p.read_bytes() for p in texts} == texts
    assert main(["reliability", "replay", "--log", str(log), "--counts", str(pm), "--out",
                 str(tmp_path / "out.csv")]) == 0


def test_replay_output_is_whole_or_as_it_was(tmp_path, monkeypatch, capsys):
    log, out = tmp_path / "log.csv", tmp_path / "out.csv"
    log.write_text(PLAIN_LOG)
    out.write_text("the previous replay\n")
    real = csv.writer

    class FullDisk:  # the header and one row written, then the disk is full
        def __init__(self, f):
            self.w, self.rows = real(f), 0

        def writerow(self, row):
            if self.rows == 2:
                raise OSError(errno.ENOSPC, "No space left on device")
            self.rows += 1
            return self.w.writerow(row)

    monkeypatch.setattr(csv, "writer", FullDisk)
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--force"]) == 2
    assert f"{out}: No space left on device" in capsys.readouterr().err
    assert out.read_text() == "the previous replay\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


# --- reliability analyze --frontier PREFIX --------------------------------------------------

SWEEP = ["--max-iter", "2", "--frontier-gammas", "0.99", "--frontier-alphas", "0", "--quiet"]


def test_frontier_files_are_checked_before_the_analysis(tmp_path, capsys):
    counts = _counts_csv(tmp_path / "counts.csv")
    before = counts.read_bytes()
    for argv, message in (
            # PREFIX.csv is the --counts file (the frontier table once replaced it)
            (["--counts", str(counts), "--frontier", str(tmp_path / "counts")],
             f"--frontier {tmp_path / 'counts.csv'} is the same file as --counts {counts}"),
            (["--truth-counts", str(counts), "--frontier", str(tmp_path / "." / "counts.png")],
             "is the same file as --truth-counts"),
            (["--scenario", str(_scenario_reading(tmp_path, counts)), "--frontier",
              str(tmp_path / "counts")],
             "is the same file as the scenario's memory.counts_file"),
    ):
        assert main(["reliability", "analyze", *argv, *SWEEP]) == 2, argv
        out, err = capsys.readouterr()
        assert message in err and "exact analysis" not in out
    assert counts.read_bytes() == before
    # PREFIX.csv a folder: said before the analysis, not after the sweep.
    (tmp_path / "fr.csv").mkdir()
    assert main(["reliability", "analyze", "--frontier", str(tmp_path / "fr"), *SWEEP]) == 2
    out, err = capsys.readouterr()
    assert "fr.csv is a folder, not a file" in err and "exact analysis" not in out


def test_frontier_csv_is_whole_or_as_it_was(tmp_path, monkeypatch, capsys):
    old = tmp_path / "fr.csv"
    old.write_text("the previous frontier\n")

    def full_disk(self, row):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(csv.DictWriter, "writerow", full_disk)
    assert main(["reliability", "analyze", "--frontier", str(tmp_path / "fr"), *SWEEP]) == 2
    assert f"{old}: No space left on device" in capsys.readouterr().err
    assert old.read_text() == "the previous frontier\n"
    monkeypatch.undo()
    assert main(["reliability", "analyze", "--frontier", str(tmp_path / "fr"), *SWEEP]) == 0
    assert old.read_text().startswith("policy,boundary,alpha,gamma,")
    assert (tmp_path / "fr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


# --- perception export --out ----------------------------------------------------------------


def _model(tmp_path):
    from perception.model import save_tcn
    from perception.tcn import Tcn, TcnConfig

    d = save_tcn(Tcn(TcnConfig(channels=[4], dilations=[1])), tmp_path / "m")
    conf = [[9 if i == j else 1 for j in range(7)] for i in range(7)]
    (d / "training.json").write_text(json.dumps({"cv": {
        "folds": 5, "members": 1, "single_mean": 0.85, "single_confusion": conf}}))
    (d / "split.json").write_text(json.dumps({"train": [], "validation": []}))
    return d


def _data(tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    for k in range(3):
        rows = [[round(2.0 * i + k, 2), round(-1.5 * i, 2), round(0.5 * i, 2)] for i in range(70)]
        (folder / f"s{k}.txt").write_text("\n".join(" ".join(map(str, r)) for r in rows) + "\n")
    (folder / "index.txt").write_text("s0.txt 0\ns1.txt 1\ns2.txt -2\n")
    return folder


def test_export_never_writes_over_the_model_or_its_data_even_with_force(tmp_path, capsys):
    m, data = _model(tmp_path), _data(tmp_path)
    link = tmp_path / "weights-link"
    os.link(m / "model.safetensors", link)  # the same file under another name
    files = sorted(p for p in (*m.iterdir(), *data.iterdir()))
    before = {p: p.read_bytes() for p in files}
    cv = ["--from-cv", "--model", str(m)]
    on_data = ["--model", str(m), "--data", str(data), "--smoothing", "1"]
    for argv, out, named in (
            (cv, m / "model.safetensors", f"the model file {m / 'model.safetensors'}"),
            (cv, m / "training.json", f"the model file {m / 'training.json'}"),
            (cv, tmp_path / "." / "m" / "config.json", f"the model file {m / 'config.json'}"),
            (cv, m / "split.json", "the model file"),
            (cv, link, f"the model file {m / 'model.safetensors'}"),
            (on_data, data / "index.txt", f"the --data index {data / 'index.txt'}"),
            (on_data, data / "s1.txt", f"the --data series file {data / 's1.txt'}")):
        assert main(["perception", "export", *argv, "--out", str(out), "--force"]) == 2, out
        err = capsys.readouterr().err
        assert f"--out {out} is the same file as {named}" in err and "even with --force" in err
    assert {p: p.read_bytes() for p in files} == before
    # An export of its own into the model folder (as perception/default_model keeps one).
    assert main(["perception", "export", *cv, "--out", str(m / "perception_matrix.json")]) == 0
    assert main(["perception", "export", *on_data, "--out", str(tmp_path / "pm.json")]) == 0
    assert json.loads((tmp_path / "pm.json").read_text())["n_series"] == 3
