"""`ffc-twin dataset generate`: published format, loader round trip, seeding, the surrogate,
its warnings."""

import dataclasses as dc
import re

import numpy as np
import pytest

from perception.data import load_folder
from twin import dataset as D
from twin.cli import main
from twin.regions import status_of_offset
from twin.scenario import LoadScenario


@pytest.fixture(scope="module")
def scenario():
    return LoadScenario()


def test_generated_dataset_loads_with_the_project_loader(tmp_path, scenario):
    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--per-region", "4", "--out", str(out), "--seed", "5",
                 "--quiet"]) == 0
    ds = load_folder(out, 66)
    assert len(ds) == 28
    np.testing.assert_array_equal(ds.class_counts(), [4] * 7)
    # Every series starts near zero (zeroed at the stroke start) and has the stroke's length.
    first = ds.series[:, 0]
    assert np.all(np.abs(first) < 10)
    p = D.nominal_params(scenario)
    assert abs(int(np.median(ds.lengths)) - D.stroke_samples(p, scenario.sensor.sample_rate)) <= 2
    # The true offsets lie in the labelled region, whose width the stamp line names (for
    # `perception train`'s label_width_mm).
    from perception.train import stamped_label_width

    assert stamped_label_width(out) == scenario.regions.width_mm
    rows = [line.split(",") for line in (out / "offsets.csv").read_text().splitlines()[2:]]
    r = scenario.regions
    # ... and index.txt, what training reads, gives each file that same label
    index = dict(line.split() for line in (out / "index.txt").read_text().splitlines())
    assert len(rows) == len(index) == 28
    for name, label, offset in rows:
        assert status_of_offset(float(offset), r.edges_mm, r.width_mm, r.n) == int(label), name
        assert int(index[name]) == int(label), name


def test_series_files_hold_each_series_counts_in_x_y_z_order(tmp_path, scenario):
    results = D.generate(scenario, 1, 7)
    out = D.write_dataset(tmp_path / "ds", results, scenario, 7, "surrogate")
    for index, _, _, counts in results:
        got = np.loadtxt(out / D.series_name(index), ndmin=2)
        assert got.shape == counts.shape
        np.testing.assert_allclose(got, counts, rtol=1e-5, atol=1e-3)


def test_force_does_not_replace_a_twin_dataset_that_lists_a_users_own_series(tmp_path, capsys):
    """A twin dataset whose index.txt also lists a file not named twin-NNNNN.txt (a recording
    added to it) is no longer only ours: --force is refused and the file kept."""
    out = tmp_path / "ds"
    gen = ["dataset", "generate", "--per-region", "1", "--out", str(out), "--quiet"]
    assert main(gen) == 0
    (out / "rec-1.txt").write_text("0 0 0\n" * 70)
    with open(out / "index.txt", "a") as f:
        f.write("rec-1.txt 0\n")
    before = (out / "index.txt").read_text()
    assert main([*gen, "--force"]) == 2
    assert "did not write" in capsys.readouterr().err
    assert (out / "rec-1.txt").exists() and (out / "index.txt").read_text() == before


def test_the_stamp_line_names_the_sample_rate_and_the_versions(tmp_path):
    """offsets.csv's stamp named the seed, engine and region width but not the sensor rate the
    series were sampled at (`perception train` could not record it) nor the versions."""
    from perception.train import offsets_stamp, stamped_label_width, stamped_sample_rate
    from twin.provenance import versions

    yaml = tmp_path / "s.yaml"
    yaml.write_text("R90:\n  sensor:\n    sample_rate: 90.0\n")
    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(out), "--seed", "12",
                 "--quiet", "--scenario", str(yaml), "--scenario-name", "R90"]) == 0
    line = (out / "offsets.csv").read_text().splitlines()[0]
    assert line.startswith("# ffc-twin dataset: seed 12, engine surrogate, regions.width_mm 0.5, "
                           "sensor.sample_rate 90.0, ffc_twin_version "), line
    assert offsets_stamp(out) == {"seed": "12", "engine": "surrogate", "regions.width_mm": "0.5",
                                  "sensor.sample_rate": "90.0", **versions()}
    assert stamped_sample_rate(out) == 90.0 and stamped_label_width(out) == 0.5
    # the line as written before: still read (its width; no rate)
    rows = (out / "offsets.csv").read_text().splitlines()[1:]
    (out / "offsets.csv").write_text("# ffc-twin dataset: seed 12, engine surrogate, "
                                     "regions.width_mm 0.5\n" + "\n".join(rows) + "\n")
    assert stamped_label_width(out) == 0.5 and stamped_sample_rate(out) is None


def test_a_model_trained_on_a_dataset_records_its_seed_and_engine(tmp_path):
    """The help said the stamp line is what `perception train` records in training.json, which
    kept its width and sample rate only: a twin-trained model did not say the seed or engine
    of its strokes. training.json's `dataset_stamps` holds each twin folder's whole stamp;
    recordings (no stamp) are left out."""
    import json

    from perception.data import write_folder
    from perception.train import offsets_stamp

    ds = tmp_path / "ds"
    assert main(["dataset", "generate", "--engine", "surrogate", "--per-region", "2", "--out",
                 str(ds), "--seed", "11", "--quiet"]) == 0
    model = tmp_path / "m"
    assert main(["perception", "train", "--synthetic", str(ds), "--out", str(model),
                 "--epochs", "1", "--select", "last", "--threads", "1", "--quiet"]) == 0
    doc = json.loads((model / "training.json").read_text())
    assert doc["dataset_stamps"] == {str(ds): offsets_stamp(ds)}
    assert doc["dataset_stamps"][str(ds)]["seed"] == "11"
    assert doc["dataset_stamps"][str(ds)]["engine"] == "surrogate"
    # beside recordings (other strokes, written without offsets.csv): no stamp, no entry
    other = tmp_path / "other"
    assert main(["dataset", "generate", "--per-region", "2", "--out", str(other), "--seed",
                 "12", "--quiet"]) == 0
    loaded = load_folder(other, 66)
    rec = write_folder(tmp_path / "rec", list(loaded.series), loaded.labels.tolist(),
                       [f"rec-{i:04d}.txt" for i in range(len(loaded))])
    assert main(["perception", "train", "--data", str(rec), "--synthetic", str(ds), "--out",
                 str(model), "--epochs", "1", "--select", "last", "--threads", "1", "--quiet",
                 "--force"]) == 0
    doc = json.loads((model / "training.json").read_text())
    assert list(doc["dataset_stamps"]) == [str(ds)]


def test_same_seed_same_files_any_worker_count(tmp_path):
    from twin.sensor import _noise_block

    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    # Each run draws its sensor noise from the seeds, not from blocks memoised by an earlier
    # run in this process (forked workers inherit the parent's cache).
    _noise_block.cache_clear()
    assert main(["dataset", "generate", "--per-region", "3", "--out", str(a), "--seed", "9",
                 "--quiet"]) == 0
    _noise_block.cache_clear()
    assert main(["dataset", "generate", "--per-region", "3", "--out", str(b), "--seed", "9",
                 "--workers", "2", "--quiet"]) == 0
    assert main(["dataset", "generate", "--per-region", "3", "--out", str(c), "--seed", "10",
                 "--quiet"]) == 0
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for name in names:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "twin-00000.txt").read_bytes() != (c / "twin-00000.txt").read_bytes()


def test_refuses_to_overwrite_and_bad_arguments(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(out), "--quiet"]) == 0
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(out), "--force",
                 "--quiet"]) == 0
    # A smaller dataset over a larger one leaves no stale series; other files stay.
    (out / "notes.txt").write_text("mine")
    assert main(["dataset", "generate", "--per-region", "3", "--out", str(out), "--force",
                 "--quiet"]) == 0
    assert main(["dataset", "generate", "--per-region", "2", "--out", str(out), "--force",
                 "--quiet"]) == 0
    series = sorted(p.name for p in out.glob("twin-*.txt"))
    assert series == sorted(line.split()[0] for line in
                            (out / "index.txt").read_text().splitlines()) and len(series) == 14
    assert (out / "notes.txt").read_text() == "mine"
    # A folder of recordings is not this command's dataset: --force does not replace its labels.
    real = tmp_path / "recordings"
    real.mkdir()
    (real / "240623-1.txt").write_text("0 0 0\n" * 70)
    (real / "index.txt").write_text("240623-1.txt 2\n")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(real), "--force",
                 "--quiet"]) == 2
    assert "did not write" in capsys.readouterr().err
    assert (real / "index.txt").read_text() == "240623-1.txt 2\n"
    assert not list(real.glob("twin-*.txt"))
    assert main(["dataset", "generate", "--per-region", "0", "--out", str(out)]) == 2
    assert "--per-region" in capsys.readouterr().err
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(out), "--workers",
                 "0"]) == 2
    # A binary index.txt or offsets.csv is not this command's dataset either (no traceback).
    (real / "index.txt").write_bytes(b"\xff\xfe\x00")
    (real / "offsets.csv").write_bytes(b"\xff# ffc-twin dataset")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(real), "--force",
                 "--quiet"]) == 2
    assert "did not write" in capsys.readouterr().err


def test_strokes_far_from_the_published_ones_are_warned(tmp_path, capsys):
    """simulate warns of a 1000 Hz sensor's 1500-sample strokes; dataset generate wrote them
    silently."""
    f = tmp_path / "s.yaml"
    f.write_text("Default: {sensor: {sample_rate: 1000.0}}\n")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "d"),
                 "--scenario", str(f), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"ffc-twin: warning: the dataset's series have 1\d{3}-1\d{3} samples \(at "
                     r"sensor\.sample_rate = 1000 Hz and the stroke of sensor\.surrogate\)",
                     err), err
    from perception.model import model_length

    shipped = model_length()
    assert f"and the shipped models read the first {shipped}\n" in err, err
    # A scenario's perception.length is the T a model trained on it reads, not the shipped
    # models' (the warning said "read the first 75" for models that read 66).
    f.write_text("Default:\n  perception: {length: 75}\n  sensor: {sample_rate: 60.0}\n")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "l75"),
                 "--scenario", str(f), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"warning: the dataset's series have 9\d-9\d samples \(at "
                     r"sensor\.sample_rate = 60 Hz", err), err
    assert f"the published strokes have 58-75, and the shipped models read the first {shipped} " \
        "(a model trained with this scenario would read the first perception.length = 75)" \
        in err, err
    # Motion does not drive the surrogate's strokes: no warning from it (once: "337 samples"
    # for series of 68).
    f.write_text("Default: {motion: {insert_speed: 0.0005}}\n")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "m"),
                 "--scenario", str(f), "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert main(["dataset", "generate", "--per-region", "100001", "--out",
                 str(tmp_path / "e")]) == 2


def test_strokes_are_held_to_the_scenario_models_own_training_range(tmp_path, capsys, repo_root):
    """A model that records its training strokes (`stroke_samples` in its training.json) holds
    them to that range, within TRAINED_RANGE_SLACK, as `simulate` does (`stroke_fit`): a 90 Hz
    scenario with its own 133-137-sample model was warned against the published 58-75 and the
    shipped models' T; a model that records none (or a bad one) is held to the published
    range, and the warning says which."""
    import json
    import shutil

    model = tmp_path / "m90"
    shutil.copytree(repo_root / "perception" / "twin_model", model)
    doc = json.loads((model / "training.json").read_text())

    def record(stroke_samples):
        (model / "training.json").write_text(json.dumps(dict(doc, stroke_samples=stroke_samples)))

    f = tmp_path / "r90.yaml"
    f.write_text(f"R90:\n  sensor: {{sample_rate: 90.0}}\n"
                 f"  perception: {{model_dir: {json.dumps(str(model))}, length: 136}}\n")

    def generate():
        assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "d"),
                     "--scenario", str(f), "--scenario-name", "R90", "--quiet", "--force"]) == 0
        return capsys.readouterr().err

    record({"min": 133, "max": 137})  # (the surrogate's 90 Hz strokes: 134-137)
    assert "warning" not in generate()
    record({"min": 60, "max": 70})
    err = generate()
    assert re.search(r"warning: the dataset's series have 13\d-13\d samples \(at "
                     r"sensor\.sample_rate = 90 Hz and the stroke of sensor\.surrogate\); the "
                     r"scenario's perception model .*m90 was trained on strokes of 60-70 samples "
                     r"\(stroke_samples in its training\.json; warned beyond 5 % past them\), "
                     r"and reads the first T = 66\n", err), err
    assert "published" not in err and "shipped" not in err
    record(None)  # (none recorded: the published range, said to be so)
    err = generate()
    # (its own T, not the shipped models': a model of T = 136 was said to read 66)
    assert f"the published strokes have 58-75 (perception.model_dir {model} records no " \
           "stroke_samples of its own), and the scenario's perception model reads the first " \
           "T = 66" in err and "shipped" not in err, err
    record({"min": 9, "max": 3})  # (a bad record: said, the dataset kept)
    err = generate()
    assert "the published strokes have 58-75 (the scenario's model's own range cannot be " \
           "read: " in err and "stroke_samples = {'min': 9, 'max': 3}" in err, err
    assert (tmp_path / "d" / "index.txt").is_file()


def test_series_that_saw_no_contact_are_warned_of(tmp_path, capsys):
    """Series whose counts never reach hardware.min_stroke_peak_counts (the no-contact rule of
    `simulate` and the rig) were written as labelled data in silence: all-zero series for a
    sensor saturated by its gain, no-contact M strokes for an insertion that touches nothing."""
    f = tmp_path / "s.yaml"
    f.write_text("Default: {sensor: {randomization: {gain_scale_range: [1.0e+9, 1.0e+9]}}}\n")
    out = tmp_path / "dead"
    assert main(["dataset", "generate", "--per-region", "2", "--out", str(out),
                 "--scenario", str(f), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "ffc-twin: warning: every one of the 14 series saw no contact: their largest " \
        "|counts| stays below hardware.min_stroke_peak_counts = 30, the rule by which " \
        "`simulate` and the rig refuse a stroke; e.g. twin-00000.txt (L3, peak 0.0), " \
        "twin-00001.txt (L3, peak 0.0), twin-00002.txt (L2, peak 0.0), .... They are written" \
        in err, err
    assert len((out / "index.txt").read_text().splitlines()) == 14
    # ... not where the check is off (its switch, 0).
    f.write_text("Default: {sensor: {randomization: {gain_scale_range: [1.0e+9, 1.0e+9]}},\n"
                 "          hardware: {min_stroke_peak_counts: 0}}\n")
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "off"),
                 "--scenario", str(f), "--quiet"]) == 0
    assert "no contact" not in capsys.readouterr().err
    # An insertion that touches nothing: the M series are rest noise, counted and named.
    f.write_text("Default: {sensor: {surrogate: {insert_contact_depth: -1}}}\n")
    assert main(["dataset", "generate", "--per-region", "4", "--out", str(tmp_path / "m"),
                 "--scenario", str(f), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"ffc-twin: warning: 4 of 28 series \(M 4 of 4\) saw no contact: their "
                     r"largest \|counts\| stays below hardware\.min_stroke_peak_counts = 30, "
                     r".*; e\.g\. twin-00012\.txt \(M, peak \d+\.\d\), twin-00013\.txt .*, "
                     r"\.\.\.\. They are written", err), err
    # The default scenario's (a stray M stroke below 30 counts, 1 of these 20, is no warning).
    assert main(["dataset", "generate", "--per-region", "20", "--out", str(tmp_path / "d"),
                 "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_the_physics_engine_warns_of_a_misalignment_it_does_not_draw(scenario):
    """`--engine physics` ignores the yaw/pitch ranges (its station holds the FFC square): the
    files were byte-identical with them set, and nothing said so."""
    import warnings

    from twin.cmd_dataset import _warn_misalignment_unused
    from twin.scenario_fit import ScenarioFitWarning

    def said(yaw, pitch, engine="physics"):
        r = dc.replace(scenario.sensor.randomization, yaw_deg_range=yaw, pitch_deg_range=pitch)
        s = dc.replace(scenario, sensor=dc.replace(scenario.sensor, randomization=r))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            _warn_misalignment_unused(s, engine)
        assert all(w.category is ScenarioFitWarning for w in caught)
        return [str(w.message) for w in caught]

    (text,) = said([-2.0, 2.0], [0.0, 0.0])
    assert text.startswith("sensor.randomization.yaw_deg_range = [-2, 2] (deg) not applied: "
                           "--engine physics draws no grip misalignment")
    (text,) = said([-2.0, 2.0], [-1.0, 1.0])  # once, both named
    assert "yaw_deg_range = [-2, 2] and sensor.randomization.pitch_deg_range = [-1, 1]" in text
    assert said([-2.0, 2.0], [0.0, 0.0], "surrogate") == []  # the surrogate draws them
    assert said([0.0, 0.0], [0.0, 0.0]) == []  # none asked for
    packaged = scenario.sensor.randomization
    assert said(packaged.yaw_deg_range, packaged.pitch_deg_range) == []  # --help, README


def test_physics_labels_the_physics_contradicts_are_warned_of_and_recorded(tmp_path, capsys):
    """Edges off the geometry ([-0.8, 0.2] for a ±0.40 mm capture) labelled a stroke at
    -0.534 mm M that did not insert, in silence: `simulate` and `study` warn of such edges and
    strokes, and this is training data. The edges are warned of before the run (file and line),
    the contradicted labels after it, and offsets.csv records each stroke's outcome."""
    from perception.data import is_twin_dataset
    from studies.bank import _read_meta

    f = tmp_path / "asym.yaml"
    f.write_text("Default:\n  regions: {edges_mm: [-0.8, 0.2]}\n")
    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--engine", "physics", "--per-region", "1", "--out",
                 str(out), "--scenario", str(f), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"ffc-twin: warning: {f}:2 (scenario `Default`): regions.edges_mm = [-0.8, 0.2] " \
        "lies 100.0 % of the half-width off the ±0.400 mm" in err, err
    assert "ffc-twin: warning: 1 of 7 series farther than 0.01 mm from the edges have a label " \
        "the physics contradicts (M but not inserted, or inserted outside M; offsets.csv's " \
        "`inserted` column), e.g. twin-00003.txt (M, offset -0.534 mm, not inserted): " \
        "regions.edges_mm = [-0.8, 0.2] do not fit this geometry, and the dataset teaches " \
        "those labels; measure them with `ffc-twin calibrate edges --write`" in err, err
    lines = (out / "offsets.csv").read_text().splitlines()
    assert lines[1] == "file,label,offset_mm,inserted"
    assert lines[5] == "twin-00003.txt,0,-0.534056,0"
    assert all(line.split(",")[3] == "0" for line in lines[2:])  # (blocked, L3..R3 here)
    # Its readers take the new column: the bank's offsets, the twin-dataset stamp, the loader.
    assert _read_meta(out)["twin-00003.txt"] == pytest.approx(-0.534056)
    assert is_twin_dataset(out) and len(load_folder(out, 66)) == 7


def test_the_surrogate_warns_of_the_edges_only_and_keeps_its_offsets_csv(tmp_path, capsys):
    f = tmp_path / "asym.yaml"
    f.write_text("Default:\n  regions: {edges_mm: [-0.8, 0.2]}\n")
    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(out), "--scenario",
                 str(f), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert f"{f}:2 (scenario `Default`): regions.edges_mm = [-0.8, 0.2] lies" in err, err
    assert "contradicts" not in err  # (no physics outcome to contradict a label)
    assert (out / "offsets.csv").read_text().splitlines()[1] == "file,label,offset_mm"
    # The shipped edges fit: no warning of them.
    assert main(["dataset", "generate", "--per-region", "1", "--out", str(tmp_path / "d"),
                 "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_label_contradictions_count_as_the_study_truth_check():
    """M but not inserted, or inserted outside M, farther than the tolerance from both edges;
    the surrogate's series (no outcome) and plain 4-tuples are not counted. A Series keeps its
    outcome through the workers' pickling and unpacks as four."""
    import pickle

    edges, tol = [-0.4, 0.4], 0.01
    counts = np.zeros((3, 3))
    results = [D.Series((0, 0, 0.1, counts), False),  # M, blocked: contradicted
               D.Series((1, 0, -0.2, counts), True),  # M, inserted
               D.Series((2, 1, 0.6, counts), True),  # R1, inserted: contradicted
               D.Series((3, -1, -0.6, counts), False),  # L1, blocked
               D.Series((4, 0, 0.395, counts), False),  # within the tolerance of an edge
               D.Series((5, 0, 0.0, counts)),  # the surrogate's: no outcome
               (6, 0, 0.0, counts)]
    bad, known = D.label_contradictions(results, edges, tol)
    assert bad == [(0, 0, 0.1, False), (2, 1, 0.6, True)] and known == 4
    back = pickle.loads(pickle.dumps(results[2]))
    assert back.inserted is True and tuple(back)[:3] == (2, 1, 0.6)
    index, label, offset, series = back
    assert series.shape == (3, 3)


def test_an_interrupted_overwrite_leaves_the_previous_dataset(tmp_path, monkeypatch):
    """Ctrl-C while `--force` wrote over a dataset left new series under the old index.txt and
    offsets.csv (an evaluate then failed on a missing series); the new files are written aside
    and moved in at the end, so the previous dataset stays whole."""
    import perception.data as PD

    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--per-region", "3", "--out", str(out), "--seed", "1",
                 "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real_write = PD.write_folder

    def interrupted_write(folder, series, *args, **kwargs):
        real_write(folder, series[:5], *(a[:5] if isinstance(a, list) else a for a in args),
                   **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(PD, "write_folder", interrupted_write)
    assert main(["dataset", "generate", "--per-region", "4", "--out", str(out), "--seed", "2",
                 "--force", "--quiet"]) == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no partial folder
    assert len(load_folder(out, 66)) == 21
    # Into a new folder: interrupted, it leaves nothing at all.
    assert main(["dataset", "generate", "--per-region", "4", "--out", str(tmp_path / "new"),
                 "--quiet"]) == 130
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("fails", ["series", "offsets"])
def test_a_full_disk_while_the_dataset_is_written_names_the_folder(tmp_path, monkeypatch,
                                                                   capsys, fails):
    """A write's ENOSPC names no file: `cannot write an output: No space left on device`,
    with no path; it names --out (or the file of --out being written) now."""
    import builtins
    import errno

    import perception.data as PD

    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--per-region", "2", "--out", str(out), "--seed", "1",
                 "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    full = OSError(errno.ENOSPC, "No space left on device")
    if fails == "series":
        def write_folder(folder, *args, **kwargs):
            raise full

        monkeypatch.setattr(PD, "write_folder", write_folder)
        where = out
    else:
        real_open = builtins.open

        def open_(file, *args, **kwargs):
            if str(file).endswith("offsets.csv") and ".writing-" in str(file):
                raise OSError(errno.ENOSPC, "No space left on device", str(file))
            return real_open(file, *args, **kwargs)

        monkeypatch.setattr(builtins, "open", open_)
        where = out / "offsets.csv"
    assert main(["dataset", "generate", "--per-region", "3", "--out", str(out), "--seed", "2",
                 "--force", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"ffc-twin: error: {where}: No space left on device (writing the new dataset; " \
           "the folder is left as it was)" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def _gen(out, per_region, *extra):
    return main(["dataset", "generate", "--per-region", str(per_region), "--out", str(out),
                 "--quiet", *extra])


def _files(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def test_a_folder_in_the_way_of_a_series_is_refused_before_anything_is_touched(tmp_path, capsys):
    """A folder named like a new series failed the --force swap halfway: the old index.txt was
    left over the new series (a complete-looking, mislabelled dataset)."""
    out = tmp_path / "ds"
    assert _gen(out, 1, "--seed", "1") == 0
    (out / "twin-00010.txt").mkdir()
    before = _files(out)
    assert _gen(out, 2, "--seed", "2", "--force") == 2
    assert f"{out / 'twin-00010.txt'} is a folder" in capsys.readouterr().err
    assert _files(out) == before
    assert len(load_folder(out, 66)) == 7
    # In the place of a series the old index lists (removed by the swap): refused as well.
    (out / "twin-00010.txt").rmdir()
    (out / "twin-00003.txt").unlink()
    (out / "twin-00003.txt").mkdir()
    assert _gen(out, 1, "--seed", "2", "--force") == 2
    assert "twin-00003.txt is a folder" in capsys.readouterr().err


def test_a_move_that_fails_midway_leaves_a_folder_no_loader_takes_for_data(tmp_path, capsys,
                                                                           monkeypatch):
    import os

    from perception.data import DataError, is_twin_dataset

    out = tmp_path / "ds"
    assert _gen(out, 1, "--seed", "1") == 0
    real_replace = os.replace
    moved = []

    def failing(src, dst):
        if len(moved) == 4:
            raise OSError(28, "No space left on device")
        moved.append(dst)
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", failing)
    assert _gen(out, 2, "--seed", "2", "--force") == 2
    monkeypatch.setattr(os, "replace", real_replace)
    err = capsys.readouterr().err
    assert "moving the new dataset in failed at twin-00003.txt (No space left on device)" in err
    assert "run `dataset generate` again with --force" in err
    # No index.txt over the new series; the stamped offsets.csv marks them as twin series.
    assert not (out / "index.txt").exists() and is_twin_dataset(out)
    with pytest.raises(DataError):
        load_folder(out, 66)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    assert _gen(out, 1) == 2
    err = capsys.readouterr().err
    assert "whose write was cut short" in err and "pass --force" in err
    assert _gen(out, 1, "--seed", "3", "--force") == 0
    assert sorted(p.name for p in out.glob("twin-*.txt")) == [f"twin-{i:05d}.txt"
                                                               for i in range(7)]


def test_a_non_empty_folder_that_holds_no_dataset_is_refused(tmp_path, capsys):
    """Recordings without index.txt, a copied model folder, a user's own twin-00003.txt were
    written into (and over) silently."""
    import os

    out = tmp_path / "mine"
    out.mkdir()
    (out / "240306-1.txt").write_text("0 0 0\n" * 70)
    (out / "twin-00003.txt").write_text("0 0 0\n")
    before = _files(out)
    for extra in ([], ["--force"]):
        assert _gen(out, 1, *extra) == 2
        err = capsys.readouterr().err
        assert f"{out} is not empty (240306-1.txt, twin-00003.txt)" in err
        assert "choose another --out" in err and "pass --force" not in err
        assert _files(out) == before and sorted(os.listdir(out)) == sorted(before)
    # An empty folder, or one holding only a dead run's staging folder, is written.
    empty = tmp_path / "empty"
    (empty / ".writing-4194305-abcd").mkdir(parents=True)  # (beyond any pid: a dead run's)
    assert _gen(empty, 1) == 0
    assert len(load_folder(empty, 66)) == 7 and not (empty / ".writing-4194305-abcd").exists()


def test_force_removes_the_stale_series_of_six_digit_names(tmp_path):
    out = tmp_path / "ds"
    assert _gen(out, 1) == 0
    # As a run of over 100,000 series names them (twin-100000.txt on).
    (out / "twin-100000.txt").write_bytes((out / "twin-00000.txt").read_bytes())
    with open(out / "index.txt", "a") as f:
        f.write("twin-100000.txt -3\n")
    assert _gen(out, 1, "--force") == 0
    assert not (out / "twin-100000.txt").exists()
    assert D.series_name(100_000) == "twin-100000.txt"
    assert D.SERIES_NAME.fullmatch(D.series_name(699_999))


def test_a_second_run_into_a_locked_folder_is_refused(tmp_path, capsys, monkeypatch):
    """Two runs into one new --out both exited 0, the second replacing the first's dataset
    without --force."""
    from lock_holder import held_lock

    out = tmp_path / "ds"
    with held_lock(out, "dataset_lock(out)") as pid:
        assert _gen(out, 1) == 2
        assert f"another `dataset generate` (pid {pid}) is writing {out}" in \
            capsys.readouterr().err
    assert not out.exists()  # the holder made it, and removed it empty
    # A lock file a killed run left (its flock died with it) blocks no one and is no content.
    out.mkdir()
    (out / D.LOCK_NAME).write_text("4194305\n")
    assert _gen(out, 1) == 0
    assert not (out / D.LOCK_NAME).exists() and len(load_folder(out, 66)) == 7
    # Just before the swap the folder is checked again: a dataset written meanwhile by a
    # process that took no lock is not replaced without --force.
    other, elsewhere = tmp_path / "other", tmp_path / "elsewhere"
    assert _gen(elsewhere, 1, "--seed", "4") == 0
    real_generate = D.generate

    def meanwhile(*args, **kwargs):
        results = real_generate(*args, **kwargs)
        for p in elsewhere.iterdir():
            p.rename(other / p.name)
        return results

    monkeypatch.setattr(D, "generate", meanwhile)
    assert _gen(other, 1) == 2
    assert f"{other / 'index.txt'} exists" in capsys.readouterr().err
    assert len(load_folder(other, 66)) == 7 and not (other / D.LOCK_NAME).exists()


def _nominal(scenario):
    sc = dc.replace(scenario.sensor.surrogate, tilt=0.0)
    return dc.replace(scenario, sensor=dc.replace(scenario.sensor, surrogate=sc))


def test_surrogate_mirror_symmetry(scenario):
    s = _nominal(scenario)
    p = D.nominal_params(s)
    e = 0.5 * (s.regions.edges_mm[1] + 0.9)
    right = D.surrogate_deformation(e, s, p)
    left = D.surrogate_deformation(-e, s, p)
    # Mirroring the offset mirrors the lateral shear, yaw and roll; axial push and pitch agree.
    np.testing.assert_allclose(right[:, [0, 2, 4]], left[:, [0, 2, 4]], atol=1e-15)
    np.testing.assert_allclose(right[:, [1, 3, 5]], -left[:, [1, 3, 5]], atol=1e-15)
    assert right[-1, 0] > 0  # the blocked tip is pushed back up into the gripper


def test_a_narrow_step_survives_the_logistic(scenario, tmp_path):
    """sensor.surrogate.step_width below ~1.2 µm overflowed math.exp (OverflowError, a
    traceback) for a stroke just beyond the edge, far below the step."""
    import math

    sc = dc.replace(scenario.sensor.surrogate, step_width=1.0e-6)
    s = dc.replace(scenario, sensor=dc.replace(scenario.sensor, surrogate=sc))
    p = D.nominal_params(s)
    near = D.surrogate_deformation(s.regions.edges_mm[1] + 0.05, s, p)  # (d - d_r)/w_r ≈ -820
    far = D.surrogate_deformation(s.regions.edges_mm[1] + 1.5, s, p)  # on the step
    assert np.all(np.isfinite(near)) and np.all(np.isfinite(far))
    assert D._logistic(-820.0) == 0.0 and D._logistic(-720.0) == math.exp(-720.0) > 0
    # The plain form, bit for bit, wherever it did not overflow (the default datasets' files).
    for x in (-709.0, -30.0, -1.5, 0.0, 0.3, 40.0, 1e6):
        assert D._logistic(x) == 1.0 / (1.0 + math.exp(-x)), x
    f = tmp_path / "s.yaml"
    f.write_text("Default: {sensor: {surrogate: {step_width: 1.0e-6}}}\n")
    assert main(["dataset", "generate", "--per-region", "2", "--out", str(tmp_path / "d"),
                 "--scenario", str(f), "--quiet"]) == 0


def test_surrogate_blocked_pushes_harder_than_inserted(scenario):
    s = _nominal(scenario)
    p = D.nominal_params(s)
    inserted = D.surrogate_deformation(0.0, s, p)
    blocked = D.surrogate_deformation(s.regions.edges_mm[1] + 0.3, s, p)
    assert np.all(inserted[:5] == 0.0) and np.all(blocked[:5] == 0.0)  # free descent first
    # The recordings' mean traces: blocked peaks ~3x M's; the fitted surrogate overshoots M's
    # peak by ~1.4 (README, "How close the twin is to the recordings"), so > 1.5x here.
    assert blocked[-1, 0] > 1.5 * inserted[:, 0].max()
    assert inserted[-1, 0] < 0.6 * inserted[:, 0].max()  # then the tip slides in
    # Contact starts later for the aligned FFC (it enters the slot) than for a blocked one.
    assert np.argmax(inserted[:, 0] > 0) > np.argmax(blocked[:, 0] > 0)


def test_friction_cone_bounds_the_lateral_force(scenario):
    sc = dc.replace(scenario.sensor.surrogate, lateral_fraction=0.3, lateral_fraction_slope=0.3)
    s = dc.replace(scenario, sensor=dc.replace(scenario.sensor, surrogate=sc))
    p = D.nominal_params(s)
    p.friction = 0.1
    q = D.surrogate_deformation(s.regions.edges_mm[1] + 1.2, s, p)
    F = q[:, 0] * p.k_pad[0]
    F_y = q[:, 1] * p.k_pad[1]
    assert np.all(np.abs(F_y) <= 0.1 * F + 1e-12)
    assert np.abs(F_y).max() > 0


def test_randomisation_off_gives_nominal(scenario):
    r = dc.replace(scenario.sensor.randomization, enabled=False)
    sc = dc.replace(scenario.sensor.surrogate, height_jitter=0.0)
    s = dc.replace(scenario, sensor=dc.replace(scenario.sensor, randomization=r, surrogate=sc))
    p, cfg = D.randomized(s, np.random.default_rng(0))
    nominal = D.nominal_params(s)
    for f in dc.fields(p):
        np.testing.assert_array_equal(getattr(p, f.name), getattr(nominal, f.name), f.name)
    assert cfg.gain == s.sensor.gain
    p2, cfg2 = D.randomized(scenario, np.random.default_rng(0))
    assert cfg2.gain != scenario.sensor.gain


def test_physics_scenario_carries_the_draw(scenario):
    p, cfg = D.randomized(scenario, np.random.default_rng(4))
    s = D.physics_scenario(scenario, p, cfg)
    n = D.nominal_params(scenario)
    assert s.ffc.friction == pytest.approx(p.friction)
    assert s.pad.force_stiffness[0] == pytest.approx(p.k_pad[0])
    assert s.ffc.bending_stiffness / scenario.ffc.bending_stiffness == pytest.approx(
        p.k_ffc / n.k_ffc)
    assert s.sensor.gain == cfg.gain
    assert s.motion.insert_speed / scenario.motion.insert_speed == pytest.approx(p.speed / n.speed)


def test_a_randomised_extreme_the_physics_cannot_take_is_refused_by_its_field(tmp_path, capsys):
    """A depth scale of 4 with --engine physics was refused per series as
    `motion.insert_depth`, a field the scenario never set: the randomisation range is named,
    with its file and line, before any work (no folder made)."""
    from cli_run import refused

    yaml = tmp_path / "deep.yaml"
    yaml.write_text("Default:\n  sensor:\n    randomization: {depth_scale_range: [4, 4]}\n")
    out = tmp_path / "ds"
    err = refused(capsys, ["dataset", "generate", "--per-region", "1", "--out", str(out),
                           "--engine", "physics", "--scenario", str(yaml), "--quiet"])
    assert f"{yaml}:3" in err and "sensor.randomization.depth_scale_range" in err
    assert "socket.slot_depth" in err and not out.exists()


def test_a_folder_that_only_looks_like_a_staging_folder_is_content(tmp_path):
    """`.writing-²-x` raised ValueError and `.writing-<20 digits>-x` OverflowError from
    twin.dataset._not_content (a --force over the folder stopped with a traceback)."""
    from twin.dataset import _not_content

    for name in (".writing-\u00b2-x", ".writing-99999999999999999999-x", ".writing-0-x"):
        (tmp_path / name).mkdir()
        assert not _not_content(tmp_path / name), name


def test_a_listing_that_is_no_regular_file_or_too_big_is_refused_not_read(tmp_path, capsys,
                                                                           monkeypatch):
    """`dataset generate --force` over a folder whose index.txt is a FIFO hung for ever
    (written_by_us opens it), one whose offsets.csv is a FIFO was "a dataset this command did
    not write", and a sparse 2 GB offsets.csv was read whole (4.3 GB): each is refused, naming
    the file, before anything is written (`twin.dataset._read_listing`)."""
    import os

    from hang_guard import fail_if_blocked

    import perception.data

    out = tmp_path / "ds"
    assert _gen(out, 1) == 0
    before = _files(out)
    with fail_if_blocked():
        for name in ("index.txt", "offsets.csv"):
            text = (out / name).read_bytes()
            (out / name).unlink()
            os.mkfifo(out / name)
            with pytest.raises(D.DatasetFolderError, match=rf"{name}: not a regular file \(a "
                                                           r"FIFO\); move it away"):
                D.check_output(out, True)
            assert _gen(out, 1, "--force") == 2
            assert f"{out / name}: not a regular file (a FIFO)" in capsys.readouterr().err
            (out / name).unlink()
            (out / name).write_bytes(text)
    assert _files(out) == before
    # over the cap (perception.data.MAX_OFFSETS_BYTES), its stamp line intact: refused unread
    size = (out / "offsets.csv").stat().st_size
    monkeypatch.setattr(perception.data, "MAX_OFFSETS_BYTES", size - 1)
    with pytest.raises(D.DatasetFolderError, match=rf"offsets\.csv: {size} bytes, over the "
                                                   rf"{size - 1} bytes cap"):
        D.check_output(out, True)
    monkeypatch.setattr(perception.data, "MAX_OFFSETS_BYTES", size)
    assert D.written_by_us(out) and D.check_output(out, True) is None
    assert _files(out) == before


def test_a_dataset_whose_offsets_csv_has_a_bom_is_still_ours_to_replace(tmp_path, capsys):
    """written_by_us matched offsets.csv's stamp without reading past a UTF-8 BOM (an editor
    saving it "with BOM"): the dataset was "not written by this command", and --force refused
    to replace it. Read past now, as the loaders read it (index.txt's too)."""
    out = tmp_path / "ds"
    assert _gen(out, 1) == 0
    for name in ("offsets.csv", "index.txt"):
        (out / name).write_bytes(b"\xef\xbb\xbf" + (out / name).read_bytes())
    assert D.written_by_us(out) and D.check_output(out, True) is None
    assert _gen(out, 1, "--seed", "3", "--force") == 0, capsys.readouterr().err
    assert not (out / "offsets.csv").read_bytes().startswith(b"\xef\xbb\xbf")


def test_a_bank_regenerated_under_other_versions_is_the_same_bank(tmp_path):
    """The stamp line names the versions that wrote a dataset, and the bank's fingerprint (its
    identity for `study --resume`) hashed the line whole: the same series regenerated under
    another numpy were another bank, and the study refused to resume. What the stamp says of
    the series (seed, engine, width, rate) still counts; a stamp that names no versions (every
    one before they did) hashes as it always has."""
    from studies.bank import _without_versions, bank_fingerprint

    out = tmp_path / "ds"
    assert _gen(out, 1) == 0
    offsets = out / "offsets.csv"
    before = bank_fingerprint(out)
    text = offsets.read_text()
    assert ", numpy_version " in text.splitlines()[0]
    offsets.write_text(re.sub(r"numpy_version [^,\n]*", "numpy_version 9.9.9", text, count=1))
    assert bank_fingerprint(out) == before
    offsets.write_text(text.replace("seed ", "seed 1", 1))
    assert bank_fingerprint(out) != before
    old = b"# ffc-twin dataset: seed 12, engine surrogate, regions.width_mm 0.5\nfile,label\n"
    assert _without_versions(old) == old
