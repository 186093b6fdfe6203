"""The bank surrogate tier: nearest-offset draws, batched TCN, same results for 1 and 2 workers."""

from pathlib import Path

import numpy as np
import pytest

from perception.data import write_folder
from studies.bank import Bank, BankError, BankPerceiver
from studies.batched import run_batched, to_episodes
from twin.regions import region_interval

EDGES, WIDTH, N = [-0.25, 0.25], 0.5, 3


def _make_bank(folder, per_region=12, meta=True, skip_status=None, seed=0, samples=66):
    rng = np.random.default_rng(seed)
    series, labels, names, offsets = [], [], [], []
    for s in range(-N, N + 1):
        if s == skip_status:
            continue
        lo, hi = region_interval(s, EDGES, WIDTH)
        for j, off in enumerate(np.linspace(lo, hi, per_region, endpoint=False) + 0.01):
            # The series encodes its label in its mean (a fake classifier reads it back) and
            # its offset in channel z; channel y is its contact, 100 counts (a series that
            # never reaches hardware.min_stroke_peak_counts saw none: the bank leaves it out).
            x = np.full((samples, 3), 10.0 * s) + rng.normal(0, 0.1, (samples, 3))
            x[:, 1] = 100.0
            x[:, 2] = off
            series.append(x)
            labels.append(s)
            names.append(f"s{s + N}_{j:03d}.txt")
            offsets.append(off)
    write_folder(folder, series, labels, names=names)
    if meta:
        (folder / "meta.csv").write_text(
            "file,offset_mm\n" + "".join(f"{n},{o:.6f}\n" for n, o in zip(names, offsets,
                                                                          strict=True)))
    return folder


class LabelReader:
    """A classifier that reads the label back from the series (perfect perception)."""

    def __init__(self):
        self.calls = 0
        self.sessions = []

    def predict(self, batch, sessions=None):
        self.calls += 1
        self.sessions.extend(sessions)
        z = np.rint(np.asarray(batch)[:, :, 0].mean(axis=1) / 10.0).astype(np.int64)
        return z, np.zeros((len(z), 7))


def test_draws_nearest_series_of_the_true_region(tmp_path):
    bank = Bank(_make_bank(tmp_path / "b"), length=66, n=N, neighbors=1)
    assert bank.has_offsets and len(bank) == 7 * 12
    q = np.array([0.77, -1.2, 0.0, 1.74])
    s = np.array([2, -2, 0, 3])
    idx = bank.draw(s, q, np.random.default_rng(0))
    np.testing.assert_array_equal(bank.labels[idx], s)
    for i, k in enumerate(idx):
        same = np.flatnonzero(bank.labels == s[i])
        best = same[np.argmin(np.abs(bank.offsets[same] - q[i]))]
        assert k == best
    bank3 = Bank(tmp_path / "b", length=66, n=N, neighbors=3)
    picks = {int(bank3.draw(np.array([2]), np.array([0.77]), np.random.default_rng(i))[0])
             for i in range(60)}
    same = np.flatnonzero(bank3.labels == 2)
    nearest3 = set(same[np.argsort(np.abs(bank3.offsets[same] - 0.77))[:3]].tolist())
    assert picks == nearest3


def test_without_meta_draws_uniformly_in_the_region(tmp_path):
    bank = Bank(_make_bank(tmp_path / "b", meta=False), length=66, n=N)
    assert not bank.has_offsets
    idx = bank.draw(np.full(5000, -1), np.zeros(5000), np.random.default_rng(1))
    assert set(bank.labels[idx]) == {-1}
    counts = np.bincount(idx, minlength=len(bank))[bank.labels == -1]
    assert counts.min() > 300  # all 12 series of L1 are used, ~417 each


def test_bank_errors_name_the_problem(tmp_path):
    with pytest.raises(BankError, match="no series of status 2"):
        Bank(_make_bank(tmp_path / "a", skip_status=2), length=66, n=N)
    folder = _make_bank(tmp_path / "b")
    lines = (folder / "meta.csv").read_text().splitlines()
    (folder / "meta.csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(BankError, match="no offset_mm for 1 series"):
        Bank(folder, length=66, n=N)
    (folder / "meta.csv").write_text("file,offset_mm\nx.txt,abc\n")
    with pytest.raises(BankError, match=r"meta.csv:2: offset_mm 'abc' is not a number"):
        Bank(folder, length=66, n=N)
    # The dataset generator's offsets.csv (comment line, extra label column) is read too.
    (folder / "meta.csv").unlink()
    (folder / "offsets.csv").write_text("# ffc-twin dataset\nfile,label,offset_mm\n"
                                        + "".join(row.split(",")[0] + ",0," + row.split(",")[1]
                                                  + "\n" for row in lines[1:]))
    bank = Bank(folder, length=66, n=N)
    assert bank.has_offsets and bank.meta_path.name == "offsets.csv"
    (folder / "offsets.csv").write_text("# c\nfile,label,offset_mm\na.txt,1\n")
    with pytest.raises(BankError, match=r"offsets.csv:3: 2 columns, header has 3"):
        Bank(folder, length=66, n=N)
    with pytest.raises(BankError, match="not found"):
        Bank(tmp_path / "missing", length=66, n=N)
    # Labels that disagree with the scenario's regions (a bank made with other edges).
    good = _make_bank(tmp_path / "c")
    Bank(good, length=66, n=N, edges_mm=EDGES, width_mm=WIDTH)
    with pytest.raises(BankError, match=r"labelled differently from the scenario's regions"):
        Bank(good, length=66, n=N, edges_mm=[-0.42, 0.42], width_mm=WIDTH)


def test_perfect_perception_through_the_bank(tmp_path):
    from reliability.filter import STUDY_COUNTS, matrix_from_counts
    from reliability.memory import MemoryModule, NoMemoryPolicy

    bank = Bank(_make_bank(tmp_path / "b"), length=66, n=N, neighbors=2)
    clf = LabelReader()
    perceive = BankPerceiver(bank, clf)
    M = matrix_from_counts(STUDY_COUNTS)
    offs = np.random.default_rng(2).uniform(-1.75, 1.75, 400)
    kw = dict(edges_mm=EDGES, width_mm=WIDTH, n=N, max_iterations=10)
    for policy in (MemoryModule(M), NoMemoryPolicy(M)):
        eps = to_episodes(run_batched(policy, policy.name, np.arange(400), offs, np.zeros(400),
                                      perceive, np.random.default_rng(3), **kw))
        assert all(e.outcome == "correct_stop" for e in eps)
        assert all(it.perception == it.true_status for e in eps for it in e.iterations)
    assert clf.calls == 1  # the bank was classified once, in one batch
    nocache = BankPerceiver(bank, LabelReader(), cache=False)
    z = nocache(np.array([1, -3]), np.array([0.3, -1.7]), np.random.default_rng(0))
    np.testing.assert_array_equal(z, [1, -3])


def test_bank_reads_each_series_in_its_recording_session(tmp_path):
    """Series named by recording date are perceived with that session's label map (the labels
    the bank's index gives them), not on the model's anchor scale."""
    import torch

    from perception.model import Classifier
    from perception.tcn import Tcn, TcnConfig

    folder = tmp_path / "b"
    _make_bank(folder, per_region=2, meta=False)
    lines = (folder / "index.txt").read_text().splitlines()
    # Half the series renamed into session 240701 (the rest: folder name "b", no map).
    renamed = []
    for i, line in enumerate(lines):
        name, label = line.split()
        new = f"240701-{i}.txt" if i % 2 else name
        (folder / name).rename(folder / new)
        renamed.append(f"{new} {label}")
    (folder / "index.txt").write_text("\n".join(renamed) + "\n")
    bank = Bank(folder, length=66, n=N)
    assert bank.sessions == [("240701" if i % 2 else "b") for i in range(len(bank))]
    reader = LabelReader()
    BankPerceiver(bank, reader).classify_all()
    assert reader.sessions == bank.sessions
    torch.manual_seed(0)
    tcn = Tcn(TcnConfig()).eval()
    shift = np.roll(np.eye(7), 1, axis=1)  # the session labels every class one region higher
    shift[-1] = np.eye(7)[-1]
    tcn.session_transitions = {"anchor": "a", "transitions": {"240701": shift.tolist()}}
    clf = Classifier(tcn)
    bank = Bank(folder, length=66, n=N)  # a fresh bank: the first perceiver cached its z
    z = BankPerceiver(bank, clf).classify_all()
    plain, probs = clf.predict(bank.series)
    mapped = np.array(bank.sessions) == "240701"
    np.testing.assert_array_equal(z[~mapped], plain[~mapped])
    np.testing.assert_array_equal(z[mapped], (probs[mapped] @ shift).argmax(1) - N)
    assert (z[mapped] != plain[mapped]).any()


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
    import torch

    from perception.model import save_tcn
    from perception.tcn import Tcn, TcnConfig

    torch.manual_seed(0)
    return save_tcn(Tcn(TcnConfig()), tmp_path_factory.mktemp("model"))


def test_a_bank_study_says_once_when_actuation_noise_caps_gamma(tmp_path, random_model, capsys):
    # (the check once ran for the matrix tier alone; the other tiers' workers are silenced)
    from twin.cli import main

    bank = _make_bank(tmp_path / "bank")
    scenario = tmp_path / "noisy.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n"
                        "  memory:\n    actuation_sigma_mm: 0.1\n    max_iterations: 3\n")
    out = tmp_path / "s"
    rc = main(["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
               "--model", str(random_model), "--trials", "20", "--unit-size", "5",
               "--workers", "2", "--variants", "with_memory", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    # a warning on stderr, once (as `simulate` says it), not among stdout's notes
    assert captured.err.count("ffc-twin: warning: actuation σ = 0.1 mm") == 1
    assert captured.err.count("settle the memory at γ") == 1
    assert "settle the memory" not in captured.out
    assert "settle the memory" in (out / "report.html").read_text()


def test_bank_tier_cli_same_for_1_and_2_workers(tmp_path, random_model, capsys):
    import sqlite3

    from twin.cli import main

    bank = _make_bank(tmp_path / "bank")
    scenario = tmp_path / "edges.yaml"  # the regions the bank was made with
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    rows = []
    for w in (1, 2):
        out = tmp_path / f"w{w}"
        rc = main(["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
                   "--model", str(random_model),
                   "--trials", "400", "--unit-size", "100", "--workers", str(w), "--out",
                   str(out)])
        captured = capsys.readouterr()
        assert rc == 0, captured.err
        assert "bank: 84 series, offsets from meta.csv" in captured.out
        con = sqlite3.connect(out / "study.sqlite")
        rows.append((con.execute("SELECT * FROM trials ORDER BY variant, trial").fetchall(),
                     con.execute("SELECT * FROM iterations ORDER BY variant, trial, iteration"
                                 ).fetchall()))
        assert "strokes are assumed independent given the offset" in (
            out / "report.html").read_text()
    assert rows[0] == rows[1] and len(rows[0][0]) == 800
    # The study's offsets went to the bank: iteration-0 offsets are the initial offsets.
    first = {(r[0], r[1]): r[5] for r in rows[0][1] if r[2] == 0}
    for r in rows[0][0]:
        assert first[(r[0], r[1])] == pytest.approx(r[3])


def test_a_resume_with_other_bank_settings_is_refused(tmp_path, random_model, capsys):
    """--bank-neighbors once stayed out of the study's identity: a resume with another K
    mixed two studies' strokes under one report (credited to the last K)."""
    from twin.cli import main

    bank = _make_bank(tmp_path / "bank")
    scenario = tmp_path / "edges.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    out = tmp_path / "k1"
    argv = ["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
            "--model", str(random_model), "--trials", "40", "--workers", "1", "--out", str(out)]
    assert main(argv + ["--bank-neighbors", "1"]) == 0
    capsys.readouterr()
    assert main(argv + ["--bank-neighbors", "3", "--resume"]) == 2
    assert "study.bank_neighbors: stored 1, this run 3" in capsys.readouterr().err
    assert main(argv + ["--bank-neighbors", "1", "--no-bank-cache", "--resume"]) == 2
    assert "bank: stored" in capsys.readouterr().err
    assert main(argv + ["--bank-neighbors", "1", "--resume"]) == 0


def test_bank_overlapping_the_models_training_split_is_noted(tmp_path, random_model, capsys):
    import json
    import shutil

    from perception.data import load_folder
    from twin.cli import main

    bank = _make_bank(tmp_path / "bank")
    model = tmp_path / "model"
    shutil.copytree(random_model, model)
    hashes = load_folder(bank).hashes
    (model / "split.json").write_text(json.dumps(
        {"train": [{"sha1": h} for h in hashes[:10]], "validation": []}))
    scenario = tmp_path / "edges.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    out = tmp_path / "out"
    assert main(["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
                 "--model", str(model), "--trials", "100", "--workers", "1", "--out",
                 str(out)]) == 0
    note = "bank: 10 of its 84 series were in the model's training split"
    assert note in capsys.readouterr().out
    assert note.replace("'", "&#x27;") in (out / "report.html").read_text()


def test_bank_is_read_at_the_models_length_not_perception_length(tmp_path, random_model,
                                                                  capsys):
    """perception.length is `perception train`'s setting: a scenario setting 40 once cut the
    bank to 40 samples that the classifier padded back to 66 (28 of 40 trials stopped falsely
    on the real bank); the study reads the bank at the model's T and says so."""
    import sqlite3

    from twin.cli import main

    bank = _make_bank(tmp_path / "bank")
    rows = []
    for length in (66, 40):
        scenario = tmp_path / f"len{length}.yaml"
        scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n"
                            f"  perception:\n    length: {length}\n")
        out = tmp_path / f"len{length}"
        assert main(["study", "--quiet", "--scenario", str(scenario), "--sensor",
                     f"bank:{bank}", "--model", str(random_model), "--trials", "60",
                     "--workers", "1", "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        note = "bank read at T = 66, the model's length (perception.length = 40"
        assert (note in printed) == (length == 40)
        con = sqlite3.connect(out / "study.sqlite")
        rows.append(con.execute("SELECT * FROM iterations ORDER BY variant, trial, iteration"
                                ).fetchall())
    assert rows[0] == rows[1] and rows[0]


def test_a_bank_of_strokes_the_model_was_not_trained_on_is_a_warning(tmp_path, random_model,
                                                                     capsys):
    """A bank of 80 Hz strokes (119-122 samples, under the loader's 2T = 132) was perceived by a
    model trained on the published 58-75 in silence (8 of 10 false stops): the study warns on
    stderr and keeps it as a report note, by stroke_fit's rule (a recorded training range with
    its slack, else the published one)."""
    import json
    import shutil

    from twin.cli import main

    long_bank = _make_bank(tmp_path / "long", per_region=2, samples=120)
    scenario = tmp_path / "edges.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    recorded = tmp_path / "recorded"  # a model trained on strokes of 118-122 samples
    shutil.copytree(random_model, recorded)
    (recorded / "training.json").write_text(json.dumps({"stroke_samples": {"min": 118,
                                                                            "max": 122}}))
    for bank, model, warned in ((long_bank, random_model, True),
                                (_make_bank(tmp_path / "short", per_region=2), random_model,
                                 False),
                                (long_bank, recorded, False),
                                (_make_bank(tmp_path / "s", per_region=2, samples=110),
                                 recorded, True)):  # 110 < 118 * 0.95
        out = tmp_path / f"out_{bank.name}_{Path(model).name}"
        rc = main(["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
                   "--model", str(model), "--trials", "10", "--workers", "1", "--variants",
                   "with_memory", "--out", str(out)])
        captured = capsys.readouterr()
        assert rc == 0, captured.err
        report = (out / "report.html").read_text()
        assert ("expect misreadings" in captured.err) == warned, captured.err
        assert "expect misreadings" not in captured.out  # (once also among stdout's notes)
        assert ("expect misreadings" in report) == warned
        if warned:
            count = "120" if bank == long_bank else "110"
            trained = ("strokes of 58-75 samples, the published recordings'" if model ==
                       random_model else "strokes of 118-122 samples, its training data's")
            note = (f"bank {bank}: 14 of its 14 series lie outside the lengths the perception "
                    f"model {Path(model).resolve()} was trained on (the bank's series have "
                    f"{count} samples; the model, {trained}")
            assert f"ffc-twin: warning: {note}" in captured.err
            assert note.replace("'", "&#x27;") in report


def test_bank_fingerprint_covers_the_series_files(tmp_path):
    """A bank whose series were edited or swapped since is another bank: `--resume` must not
    mix the two (the index and meta.csv alone stay the same)."""
    from studies.bank import bank_fingerprint

    folder = _make_bank(tmp_path / "b")
    before = bank_fingerprint(folder)
    assert bank_fingerprint(folder) == before
    a, b = folder / "s0_000.txt", folder / "s6_000.txt"
    ta, tb = a.read_bytes(), b.read_bytes()
    a.write_bytes(tb)
    b.write_bytes(ta)
    assert bank_fingerprint(folder) != before
    a.write_bytes(ta)
    b.write_bytes(tb)
    assert bank_fingerprint(folder) == before


def test_a_named_counts_file_of_other_weights_is_a_warning_and_the_model_id_is_its_weights(
        tmp_path, random_model, capsys):
    """--counts / memory.counts_file exported from another model was paired with this one in
    silence (the memory believed another network's errors); a new JSON beside the weights
    changed the model id and refused a resume; a model folder with another weights name was
    accepted by the check and failed after the store was made."""
    import shutil
    import warnings

    from perception.selection import CountsModelMismatchWarning, with_model_matrix
    from twin.cli import main
    from twin.scenario import LoadScenario

    other = Path(__file__).resolve().parents[1] / "perception" / "twin_model" / \
        "perception_matrix.json"  # the twin model's export: other weights than random_model's
    bank = _make_bank(tmp_path / "bank")
    scenario = tmp_path / "edges.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    model = tmp_path / "model"
    shutil.copytree(random_model, model)
    out = tmp_path / "s"
    argv = ["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
            "--model", str(model), "--counts", str(other), "--trials", "20", "--workers", "1",
            "--out", str(out)]
    assert main(argv) == 0
    captured = capsys.readouterr()
    said = f"memory.counts_file {other} was exported from other weights"
    assert f"ffc-twin: warning: {said}" in captured.err and said not in captured.out
    assert "exported from other weights" in (out / "report.html").read_text()
    with pytest.warns(CountsModelMismatchWarning, match="another network's errors"):
        with_model_matrix(LoadScenario(data=f"memory: {{counts_file: {other}}}"), str(model))
    with warnings.catch_warnings():  # the folder's own export, or none recorded: no warning
        warnings.simplefilter("error", CountsModelMismatchWarning)
        twin = other.parent
        with_model_matrix(LoadScenario(data=f"memory: {{counts_file: {other}}}"), str(twin))
    # A new export beside the weights is not the model: the study resumes.
    (model / "perception_matrix_extra.json").write_text("{}")
    assert main(argv + ["--resume"]) == 0, capsys.readouterr().err
    # Weights under another name: refused before any store is made.
    (model / "model.safetensors").rename(model / "weights.safetensors")
    fresh = tmp_path / "fresh"
    assert main(argv[:-1] + [str(fresh)]) == 2
    err = capsys.readouterr().err
    assert "has no model.safetensors (it has weights.safetensors" in err
    assert not (fresh / "study.sqlite").exists()


@pytest.mark.parametrize("sensor", ["bank", "physics"])
def test_a_model_for_other_regions_is_refused_before_any_work(tmp_path, capsys, sensor):
    # A 5-class model (n = 2) under the default 7 regions: the bank tier read its -2..2 on the
    # regions' scale and reported a study; the physics tier failed in its first worker.
    import torch

    from perception.model import save_tcn
    from perception.tcn import Tcn, TcnConfig
    from twin.cli import main

    torch.manual_seed(0)
    model = save_tcn(Tcn(TcnConfig(n_classes=5)), tmp_path / "m5")
    bank = _make_bank(tmp_path / "bank")
    out = tmp_path / "out"
    rc = main(["study", "--quiet", "--sensor", f"bank:{bank}" if sensor == "bank" else sensor,
               "--model", str(model), "--trials", "20", "--workers", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "reports statuses -2..2 (5 regions), the scenario's regions.n = 3 (7)" in err
    assert "Traceback" not in err and not out.exists()


def test_a_moved_model_and_counts_file_resume_the_same_study(tmp_path, random_model, capsys):
    """The model folder's and the p(z|s) file's absolute paths were hashed into the study's
    identity: the packaged model, installed elsewhere (site-packages, then a checkout), refused
    to resume an unchanged study. Their contents are the identity; a path alone is not."""
    import shutil
    import sqlite3

    from twin.cli import main

    counts = Path(__file__).resolve().parents[1] / "perception" / "twin_model" / \
        "perception_matrix.json"
    bank = _make_bank(tmp_path / "bank")
    scenario = tmp_path / "edges.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    for place in ("a", "b"):
        shutil.copytree(random_model, tmp_path / place / "model")
        shutil.copy(counts, tmp_path / place / "pm.json")
    out = tmp_path / "s"

    def argv(place, scenario=scenario):
        return ["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
                "--model", str(tmp_path / place / "model"), "--counts",
                str(tmp_path / place / "pm.json"), "--trials", "40", "--unit-size", "20",
                "--workers", "1", "--out", str(out)]

    assert main(argv("a")) == 0
    con = sqlite3.connect(out / "study.sqlite")
    with con:
        con.execute("DELETE FROM trials WHERE trial >= 20")  # (as if stopped after a unit)
        con.execute("DELETE FROM iterations WHERE trial >= 20")
        con.execute("DELETE FROM units WHERE unit > 0")
    con.close()
    capsys.readouterr()
    assert main(argv("b") + ["--resume"]) == 0, capsys.readouterr().err
    con = sqlite3.connect(out / "study.sqlite")
    assert con.execute("SELECT COUNT(*) FROM trials").fetchone()[0] == 80
    con.close()
    # Another scenario is still refused, and the paths are not named as its difference.
    other = tmp_path / "other.yaml"
    other.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n"
                     "  memory: {gamma_target: 0.99}\n")
    assert main(argv("b", other) + ["--resume"]) == 2
    err = capsys.readouterr().err
    assert "scenario differs (memory.gamma_target: stored 0.999, this run 0.99;" in err, err
    # (the refusal itself: the p(z|s)'s warning before it names memory.counts_file)
    refusal = next(line for line in err.splitlines() if line.startswith("ffc-twin: error:"))
    assert "model_dir" not in refusal and "counts_file" not in refusal
    # Another p(z|s) content is another study, whatever its path.
    (tmp_path / "b" / "pm.json").write_text(counts.read_text().replace("\n", "\n\n", 1))
    assert main(argv("b") + ["--resume"]) == 2
    assert "the memory's p(z|s) differs" in capsys.readouterr().err


def test_a_bank_in_sub_folders_is_keyed_by_the_names_index_txt_gives(tmp_path):
    """meta.csv was looked up by the files' base names: `sub/a.txt` (which index.txt accepts)
    was 'missing' its offset, and `sub/a.txt` and `sub2/a.txt` could not both have one."""
    flat = _make_bank(tmp_path / "flat")
    folder = tmp_path / "nested"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub2").mkdir()
    index, meta = [], ["file,offset_mm"]
    offsets = dict(line.split(",") for line in (flat / "meta.csv").read_text().splitlines()[1:])
    for k, line in enumerate((flat / "index.txt").read_text().splitlines()):
        name, label = line.split()
        # the first two: one base name in two sub-folders
        where = (f"{'sub' if k else 'sub2'}/same.txt" if k < 2 else f"sub/{name}")
        (folder / where).write_text((flat / name).read_text())
        index.append(f"{where} {label}")
        meta.append(f"./{where},{offsets[name]}")
    (folder / "index.txt").write_text("\n".join(index) + "\n")
    (folder / "meta.csv").write_text("\n".join(meta) + "\n")
    bank = Bank(folder, length=66, n=N)
    assert bank.has_offsets and bank.files[:2] == ["sub2/same.txt", "sub/same.txt"]
    np.testing.assert_array_equal(bank.offsets, Bank(flat, length=66, n=N).offsets)


def test_a_study_hashed_as_before_resumes_after_its_model_moved(tmp_path, random_model,
                                                                 capsys):
    """A study stored by the previous version (its scenario hash over the whole text, the
    model's path in it) was refused once its model moved, and the refusal named no field."""
    import shutil
    import sqlite3

    from studies.store import scenario_hash
    from twin.cli import main

    bank = _make_bank(tmp_path / "bank")
    scenario = tmp_path / "edges.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    shutil.copytree(random_model, tmp_path / "a")
    out = tmp_path / "s"

    def argv(model):
        return ["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
                "--model", str(model), "--trials", "20", "--workers", "1", "--out", str(out)]

    assert main(argv(tmp_path / "a")) == 0
    con = sqlite3.connect(out / "study.sqlite")
    with con:  # as the previous version stored it
        text = con.execute("SELECT value FROM meta WHERE key = 'scenario_yaml'").fetchone()[0]
        con.execute("UPDATE meta SET value = ? WHERE key = 'scenario_sha256'",
                    (scenario_hash(text),))
    con.close()
    shutil.move(tmp_path / "a", tmp_path / "b")
    capsys.readouterr()
    assert main(argv(tmp_path / "b") + ["--resume"]) == 0, capsys.readouterr().err


def test_a_path_the_hash_keeps_is_named_when_it_differs(tmp_path, capsys):
    """The matrix tier runs no model: its scenario's perception.model_dir stays in the hash,
    and a resume refused for it names it (the refusal had left it out)."""
    from twin.cli import main

    out = tmp_path / "mx"
    for k, model in enumerate(("default_model", "twin_model")):
        sc = tmp_path / f"p{k}.yaml"
        sc.write_text(f"Default:\n  perception: {{model_dir: perception/{model}}}\n")
        rc = main(["study", "--quiet", "--scenario", str(sc), "--perception", "matrix",
                   "--trials", "50", "--out", str(out)] + (["--resume"] if k else []))
    err = capsys.readouterr().err
    assert rc == 2 and "scenario differs (perception.model_dir: stored " in err, err


def test_a_bank_study_names_the_model_folder_it_perceived_with(tmp_path, capsys):
    """Without --model the bank tier perceives with the shipped perception/default_model: the
    report names that folder (it once said "(shipped default)", and two models are shipped)."""
    import json

    import perception.default_model
    from twin.cli import main

    bank = _make_bank(tmp_path / "bank")
    scenario = tmp_path / "edges.yaml"
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    out = tmp_path / "out"
    assert main(["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
                 "--trials", "20", "--workers", "1", "--variants", "with_memory", "--out",
                 str(out)]) == 0, capsys.readouterr().err
    shipped = str(Path(perception.default_model.__file__).parent.resolve())
    assert json.loads((out / "summary.json").read_text())["info"]["model"] == shipped
    assert f"<td>model</td><td>{shipped}</td>" in (out / "report.html").read_text()


def test_an_offsets_file_that_is_no_regular_file_or_too_big_is_refused_not_read(
        tmp_path, monkeypatch):
    """A FIFO named offsets.csv (or meta.csv) in a bank folder was skipped as no offsets file:
    the study drew per region in silence; a sparse 2 GB one took 15 GB to read and ended in a
    csv traceback. Both are refused, naming the file, before any work."""
    import os

    from hang_guard import fail_if_blocked

    import perception.data as PD
    import studies.bank as B

    folder = _make_bank(tmp_path / "b")
    meta = (folder / "meta.csv").read_text()
    (folder / "meta.csv").unlink()
    os.mkfifo(folder / "offsets.csv")
    with fail_if_blocked():
        with pytest.raises(BankError, match=r"offsets\.csv: not a regular file \(a FIFO\)"):
            Bank(folder, length=66, n=N)
        (folder / "meta.csv").mkdir()  # (meta.csv first: a folder of that name is no file)
        with pytest.raises(BankError, match=r"meta\.csv: not a regular file \(a folder\)"):
            Bank(folder, length=66, n=N)
        (folder / "meta.csv").rmdir()
        (folder / "meta.csv").write_text(meta)
        # (the FIFO beside the meta.csv read: hashed by name, never opened)
        fingerprint = B.bank_fingerprint(folder)
        assert Bank(folder, length=66, n=N).has_offsets
    (folder / "offsets.csv").unlink()
    assert B.bank_fingerprint(folder) == fingerprint
    # over the cap (MAX_OFFSETS_BYTES): refused unread
    size = len(meta.encode())
    monkeypatch.setattr(PD, "MAX_OFFSETS_BYTES", size - 1)
    with pytest.raises(BankError, match=rf"meta\.csv: {size} bytes, over the {size - 1} bytes "
                                        "cap"):
        Bank(folder, length=66, n=N)
    monkeypatch.setattr(PD, "MAX_OFFSETS_BYTES", size)
    assert Bank(folder, length=66, n=N).has_offsets
    # a field over csv's own limit (128 kB) was a csv.Error traceback; a long token is cut short
    monkeypatch.undo()
    (folder / "meta.csv").write_text("file,offset_mm\n" + "a" * 200_000 + ",1\n")
    with pytest.raises(BankError, match=r"meta\.csv:2: not a CSV row \(field larger than"):
        Bank(folder, length=66, n=N)
    (folder / "meta.csv").write_text("file,offset_mm\na.txt," + "9" * 5000 + "x\n")
    with pytest.raises(BankError, match=r"meta\.csv:2: offset_mm '9{19}\.\.\. \(5003 "
                                        r"characters\) is not a number") as e:
        Bank(folder, length=66, n=N)
    assert len(str(e.value)) < 200


def _no_contact(folder, names):
    """Rewrite the series `names` of a bank folder as rest noise (a dead sensor: peak under
    hardware.min_stroke_peak_counts = 30), each its own (the loader refuses identical series
    under two labels)."""
    import zlib

    for name in names:
        rng = np.random.default_rng(zlib.crc32(name.encode()))
        np.savetxt(folder / name, rng.normal(0, 2, (66, 3)), fmt="%.3f")


def test_bank_series_that_saw_no_contact_are_left_out_and_a_dead_region_refused(tmp_path):
    """A bank series that never reaches hardware.min_stroke_peak_counts saw no contact: the
    rig's driver and `simulate` refuse such a stroke, but the bank perceived it (rest noise,
    read as M: a bank whose R2 was rest noise gave 14 of 20 false stops with no word). A stray
    one (a default-made twin bank holds a few M ones) is left out with a note naming it, most
    of a status is a warning, and a status with none left is refused."""
    folder = _make_bank(tmp_path / "b")
    _no_contact(folder, ["s3_000.txt", "s3_005.txt"])  # two of the 12 M series (status 0)
    bank = Bank(folder, length=66, n=N, neighbors=1)
    assert len(bank) == 82 and bank.by_status[0].size == 10
    assert [(f, s) for f, s, _ in bank.no_contact] == [("s3_000.txt", 0), ("s3_005.txt", 0)]
    assert all(0 < peak < 30 for _, _, peak in bank.no_contact)
    assert not {"s3_000.txt", "s3_005.txt"} & set(bank.files)
    # (nor drawn at their own offsets: the nearest series left of M is another one)
    dead_offsets = np.array([-0.25 + 0.01, -0.25 + 5 * 0.5 / 12 + 0.01])
    idx = bank.draw(np.zeros(2, np.int64), dead_offsets, np.random.default_rng(0))
    assert all(bank.labels[idx] == 0) and len(set(idx.tolist())) == 2
    text, warn = bank.no_contact_note()
    assert not warn
    assert text.startswith("bank: 2 of its 84 series (M 2 of 12) saw no contact, left out of "
                           "the draws: their largest |counts| stays below "
                           "hardware.min_stroke_peak_counts = 30")
    assert "s3_000.txt (peak " in text and "s3_005.txt (peak " in text
    # the scenario's threshold decides (0 = off: every series kept, nothing said)
    every = Bank(folder, length=66, n=N, min_peak_counts=0)
    assert len(every) == 84 and every.no_contact == [] and every.no_contact_note() is None
    # most of a status's series: said as a warning
    _no_contact(folder, [f"s4_{j:03d}.txt" for j in range(7)])  # 7 of the 12 R1
    text, warn = Bank(folder, length=66, n=N).no_contact_note()
    assert warn and "bank: 9 of its 84 series (M 2 of 12, R1 7 of 12) saw no contact" in text
    # every series of a status: nothing to draw for it, refused, saying why and what to do
    _no_contact(folder, [f"s5_{j:03d}.txt" for j in range(12)])  # all 12 R2
    with pytest.raises(BankError) as e:
        Bank(folder, length=66, n=N)
    message = str(e.value)
    assert f"bank {folder}: every series of status 2 (R2), 12 of 12, saw no contact: their " \
        "largest |counts| stays below hardware.min_stroke_peak_counts = 30" in message
    assert "s5_000.txt (peak " in message and ", ..." in message
    assert "record that region again" in message and "0 turns the check off" in message
    assert len(Bank(folder, length=66, n=N, min_peak_counts=0)) == 84


def test_a_bank_study_leaves_out_series_without_contact_by_the_scenarios_rule(
        tmp_path, random_model, capsys):
    """`study --sensor bank:DIR` refuses a bank with a region of dead-sensor series before any
    work (it perceived them: false stops where the rig faults), leaves out a stray one with a
    note, and takes the threshold from the scenario (hardware.min_stroke_peak_counts), in the
    command's check and in the workers' banks alike."""
    from studies.tiers import make_tier
    from twin.cli import main
    from twin.scenario import DumpScenario, LoadScenario

    bank = _make_bank(tmp_path / "bank")
    _no_contact(bank, ["s3_000.txt"])  # a stray M series
    _no_contact(bank, [f"s5_{j:03d}.txt" for j in range(12)])  # every R2 series
    scenario = tmp_path / "edges.yaml"  # the regions the bank was made with
    scenario.write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n")
    out = tmp_path / "s"
    argv = ["study", "--quiet", "--scenario", str(scenario), "--sensor", f"bank:{bank}",
            "--model", str(random_model), "--trials", "20", "--unit-size", "10", "--workers",
            "2", "--variants", "with_memory", "--out", str(out)]
    rc = main(argv)
    captured = capsys.readouterr()
    assert rc == 2 and not out.exists()
    assert f"--sensor bank:{bank}: bank {bank}: every series of status 2 (R2), 12 of 12, saw " \
        "no contact" in captured.err and "hardware.min_stroke_peak_counts = 30" in captured.err
    _make_bank(tmp_path / "good")  # R2 recorded again (the stray M series stays)
    for j in range(12):
        name = f"s5_{j:03d}.txt"
        (bank / name).write_bytes((tmp_path / "good" / name).read_bytes())
    rc = main(argv)
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "bank: 83 series, offsets from meta.csv" in captured.out
    assert "bank: 1 of its 84 series (M 1 of 12) saw no contact, left out of the draws" \
        in captured.out and "s3_000.txt (peak " in captured.out
    assert "saw no contact" in (out / "report.html").read_text()
    # The workers' banks by the same scenario field.
    s = LoadScenario()
    s.regions.edges_mm = list(EDGES)
    spec = dict(tier="bank", scenario_name="S", model_dir=str(random_model),
                bank_dir=str(bank), bank_neighbors=5)
    assert len(make_tier(spec | {"scenario_yaml": DumpScenario(s, "S")}).bank) == 83
    s.hardware.min_stroke_peak_counts = 0.0
    assert len(make_tier(spec | {"scenario_yaml": DumpScenario(s, "S")}).bank) == 84
    (tmp_path / "off.yaml").write_text("Default:\n  regions:\n    edges_mm: [-0.25, 0.25]\n"
                                       "  hardware: {min_stroke_peak_counts: 0}\n")
    rc = main([*argv[:3], str(tmp_path / "off.yaml"), *argv[4:-1], str(tmp_path / "off")])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "bank: 84 series" in captured.out and "saw no contact" not in captured.out
    # Most of a region's series: a warning on stderr too (the region is a thin sample).
    _no_contact(bank, [f"s4_{j:03d}.txt" for j in range(7)])  # 7 of the 12 R1
    rc = main([*argv[:-1], str(tmp_path / "most")])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "ffc-twin: warning: bank: 8 of its 84 series (M 1 of 12, R1 7 of 12) saw no " \
        "contact, left out of the draws" in captured.err


def test_no_contact_tally_counts_each_status_and_names_those_mostly_without_contact():
    """The per-status tally `dataset generate`'s warning and the bank's note both word: a
    status whose series are more than half without contact is `most`; exactly half is not; a
    status with no series is neither."""
    from perception.evaluate import no_contact_tally, tally_text

    labels = [-1, -1, 0, 0, 0, 0, 1, 1, 1]
    dead = [-1, -1, 0, 0, 1]
    tally, most = no_contact_tally(dead, labels, 1)
    assert tally == {-1: (2, 2), 0: (2, 4), 1: (1, 3)} and most == [-1]
    assert tally_text(tally, [0, 1], 1) == "M 2 of 4, R1 1 of 3"
    assert no_contact_tally([], [], 2) == ({s: (0, 0) for s in range(-2, 3)}, [])
