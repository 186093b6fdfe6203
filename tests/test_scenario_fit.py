"""A scenario that the perception model or the region edges do not fit is refused or warned
about before work, and a stroke without contact is a fault, never a confident wrong answer."""

import dataclasses as dc
import os
import re

import numpy as np
import pytest

pytest.importorskip("pydrake")

from perception.system import StrokeNotPerceived, classify_stroke, stroke_peak  # noqa: E402
from twin.ports import StrokeSeries  # noqa: E402
from twin.scenario import LoadScenario, ScenarioError  # noqa: E402
from twin.scenario_fit import (  # noqa: E402
    ScenarioFitWarning,
    check_fit,
    edges_fit,
    stroke_fit,
    stroke_samples,
)


def _with(section: str, **kw):
    s = LoadScenario()
    return dc.replace(s, **{section: dc.replace(getattr(s, section), **kw)})


def test_the_default_scenario_fits():
    s = LoadScenario()
    few, many = stroke_samples(s)
    assert 58 <= few <= many <= 75  # the published strokes' range
    assert stroke_fit(s, 66) == ([], []) and edges_fit(s) == []


@pytest.mark.parametrize("rate", [33.0, 45.0, 86.0, 100.0])
def test_the_predicted_stroke_length_is_what_the_sensor_records(rate):
    from twin.station import run_cycle

    s = _with("sensor", sample_rate=rate)
    recorded = len(run_cycle(s, 0.9)["series"].counts)
    few, many = stroke_samples(s)
    assert few <= recorded <= many and many - few <= 1


@pytest.mark.parametrize("section, kw, field", [
    ("sensor", {"sample_rate": 100.0}, "sensor.sample_rate = 100 Hz"),
    ("sensor", {"sample_rate": 1e6}, "under half of each stroke"),
    ("sensor", {"latency": 1.0}, "sensor.latency = 1 s"),
    # at 70 Hz the stroke is longer than T, but all T samples the model reads lie in the lag
    ("sensor", {"latency": 1.0, "sample_rate": 70.0}, "reads, 0 would be the stroke"),
    ("sensor", {"latency": 0.8}, "reads, 30 would be the stroke"),
    ("sensor", {"max_samples": 40}, "sensor.max_samples = 40"),
    ("motion", {"insert_speed": 1.0}, "every stroke would be refused"),
])
def test_strokes_the_model_cannot_read_are_refused(section, kw, field):
    s = _with(section, **kw)
    errors, _ = stroke_fit(s, 66)
    assert errors and field in errors[0]
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        check_fit(s, 66)


@pytest.mark.parametrize("kw, text", [
    ({"latency": 0.2}, "delays every reading by 9 sample"),
    ({"saturation": 400.0}, "sensor.saturation = 400"),
    ({"sample_rate": 55.0}, "trained on strokes of 58-75"),
])
def test_strokes_outside_the_training_range_warn(kw, text):
    s = _with("sensor", **kw)
    errors, notes = stroke_fit(s, 66)
    assert not errors and any(text in n for n in notes)
    with pytest.warns(ScenarioFitWarning, match=text):
        check_fit(s, 66)


def test_the_saturation_floor_is_the_largest_published_reading(repo_root):
    """A saturation between the labelled folders' peak (591.6) and the largest published
    reading (606.54, unlabeled/240306-37) clips strokes the real sensor read: warned."""
    from twin.scenario_fit import PUBLISHED_PEAK_COUNTS

    _, notes = stroke_fit(_with("sensor", saturation=600.0), 66)
    assert any("sensor.saturation = 600" in n for n in notes)
    assert stroke_fit(_with("sensor", saturation=607.0), 66)[1] == []
    published = repo_root.parent / "shared" / "data" / "published"
    if not published.is_dir():
        pytest.skip(f"{published} absent: the published recordings are not on this machine")
    peak = 0.0
    for f in sorted(published.glob("*/*.txt")):
        if f.name != "index.txt":
            peak = max(peak, float(np.nanmax(np.abs(np.genfromtxt(f)))))
    assert peak == pytest.approx(PUBLISHED_PEAK_COUNTS, abs=0.005)


@pytest.mark.parametrize("section, kw", [
    ("socket", {"clearance": 0.2e-3}), ("socket", {"clearance": 0.4e-3}),
    ("regions", {"edges_mm": [-0.1, 0.738]}),  # as wide as the shipped edges, but shifted
])
def test_edges_measured_for_another_geometry_warn(section, kw):
    s = _with(section, **kw)
    (note,) = edges_fit(s)
    assert "this socket and FFC can capture" in note and "calibrate edges" in note
    with pytest.warns(ScenarioFitWarning) as seen:
        check_fit(s)
    said = [str(w.message) for w in seen]
    assert any("regions.edges_mm" in m for m in said)
    # another clearance is also another δ than regions.width_mm (width_fit)
    assert any("differs from socket.clearance" in m for m in said) == (section == "socket")
    assert check_fit(s, hardware=True) == []  # (a real rig's edges are measured on the rig)


def test_strokes_are_held_to_the_models_own_training_range(tmp_path, repo_root):
    """stroke_fit compared every model with the published 58-75 samples: a model trained on 90
    Hz twin strokes (133-137 samples, perception.length to fit) was warned of in the 90 Hz
    scenario it was trained under ("it was trained on strokes of 58-75 samples", false), and
    in the 45 Hz default scenario, whose 69-sample strokes it never saw, said nothing."""
    import json
    import shutil

    from twin.scenario_fit import scenario_fit

    fast = _with("sensor", sample_rate=90.0)
    assert stroke_samples(fast) == (138, 139)
    assert stroke_fit(fast, 136, trained_samples=(133, 137)) == ([], [])
    _, notes = stroke_fit(LoadScenario(), 136, trained_samples=(133, 137))
    assert notes == ["a stroke lasts 1.539 s (motion), 69-70 samples at sensor.sample_rate = "
                     "45 Hz; the perception model was trained on strokes of 133-137 samples, its "
                     "training data's (stroke_samples in its training.json), and reads the first "
                     "T = 136: expect misreadings"]
    # a model that records no range (the shipped ones): the published recordings', said so
    _, notes = stroke_fit(fast, 136)
    assert len(notes) == 1 and "trained on strokes of 58-75 samples, the published " \
        "recordings' (its training.json records no stroke_samples of its own)" in notes[0]
    errors, _ = stroke_fit(_with("sensor", sample_rate=1e3), 136, trained_samples=(133, 137))
    assert "it was trained on strokes of 133-137 samples, its training data's" in errors[0]
    # scenario_fit and check_fit take the range of the scenario's model (perception.model_dir)
    model = tmp_path / "m90"
    shutil.copytree(repo_root / "perception" / "twin_model", model)
    doc = json.loads((model / "training.json").read_text())
    (model / "training.json").write_text(json.dumps(dict(doc, stroke_samples={"min": 133,
                                                                               "max": 137})))
    own = dc.replace(fast, perception=dc.replace(fast.perception, model_dir=str(model)))
    assert [n for n in scenario_fit(own, 136)[1] if "trained on strokes" in n] == []
    assert check_fit(own, 136) == []
    shipped = dc.replace(fast, perception=dc.replace(fast.perception, model_dir=""))
    assert any("58-75 samples, the published recordings'" in n
               for n in scenario_fit(shipped, 136)[1])
    slow = dc.replace(LoadScenario(), perception=own.perception)
    with pytest.warns(ScenarioFitWarning, match="133-137 samples, its training data's"):
        check_fit(slow, 136)


def test_the_rig_is_not_held_to_the_simulated_sensors_fields():
    s = _with("sensor", max_samples=40, latency=1.0)
    assert stroke_fit(s, 66)[0]
    assert stroke_fit(s, 66, hardware=True) == ([], [])


def test_the_controller_refuses_a_sensor_the_model_cannot_read():
    from perception.model import load_model
    from twin.controller import MakeController

    classifier = load_model(None)
    with pytest.raises(ScenarioError, match=r"sensor\.sample_rate = 100 Hz"):
        MakeController(_with("sensor", sample_rate=100.0), classifier=classifier)
    MakeController(LoadScenario(), classifier=classifier)  # the default fits


def test_a_stroke_without_contact_is_not_perceived():
    class Never:
        n = 3

        def predict(self, batch):
            raise AssertionError("a stroke without contact must not be classified")

    rest = np.random.default_rng(0).normal(0, 2.4, size=(68, 3))
    assert stroke_peak(rest) < 30
    with pytest.raises(StrokeNotPerceived, match="stroke 4 saw no contact"):
        classify_stroke(Never(), StrokeSeries(seq=4, counts=rest), min_peak_counts=30.0)
    with pytest.raises(StrokeNotPerceived, match=r"stroke 5: counts shape \(0, 3\)"):
        classify_stroke(Never(), StrokeSeries(seq=5), min_peak_counts=30.0)
    assert stroke_peak(np.full((68, 3), np.nan)) == 0.0  # all NaN shows no contact


def test_a_sensor_that_reads_nothing_ends_the_episode_as_a_fault():
    from twin.episode import run_episode

    class Always:
        n = 3

        def predict(self, batch):
            p = np.zeros((len(batch), 7), dtype=np.float32)
            p[:, 3] = 1.0
            return np.zeros(len(batch), dtype=int), p

    # an lsb of 1e9 counts rounds every reading to 0: before, read as M, a false stop
    rec = run_episode(_with("sensor", lsb=1e9), 1.0, 0, "without_memory", classifier=Always())
    assert rec.outcome == "fault" and rec.insertions == 0
    assert "saw no contact" in rec.fault and "hardware.min_stroke_peak_counts" in rec.fault


@pytest.mark.parametrize("section, field, value", [
    ("memory", "max_iterations", 1001), ("sensor", "zero_samples", 257),
    ("sensor", "max_samples", 100_001), ("ffc", "links", 101), ("perception", "length", 1025),
])
def test_integer_fields_that_size_arrays_are_bounded(section, field, value):
    with pytest.raises(ScenarioError, match=rf"`{section}\.{field}` = {value}"):
        LoadScenario(data=f"{{{section}: {{{field}: {value}}}}}")


def test_a_replay_file_that_cannot_be_written_is_refused_first_or_said(tmp_path, capsys):
    from twin.meshcat_replay import check_html_path, save_replay

    with pytest.raises(OSError, match="cannot write it"):
        check_html_path("/proc/ffc_twin_test.html")
    ok = tmp_path / "r.html"
    assert check_html_path(ok) == ok and not ok.exists()  # the probe leaves nothing behind

    class Scene:
        def StaticHtml(self):
            return "<html></html>"

    full = tmp_path / "full.html"
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full to fill")
    full.symlink_to("/dev/full")
    assert save_replay(Scene(), full) is False
    assert "cannot write the replay" in capsys.readouterr().err
    assert save_replay(Scene(), ok) is True and ok.read_text() == "<html></html>"


def test_the_study_store_counts_labels_the_physics_contradicts(tmp_path):
    from studies.store import IDENTITY_KEYS, StudyStore

    st = StudyStore.open_for(tmp_path / "s", {k: "x" for k in IDENTITY_KEYS}, "yaml",
                             resume=False)

    def stroke(i, status, offset, inserted):
        # (trial, variant, iteration, action, true_status, true_offset_mm, perception,
        #  estimate, reliability, inserted, zero_mass, stop)
        return (0, "with_memory", i, 0, status, offset, 0, 0, 0.99, inserted, 0, 0)

    st.write_rows(0, "with_memory", [(0, "with_memory", 0, 0.1, 5, "correct_stop", 3, "")],
                  [stroke(0, 0, 0.1, 1),  # M, inserted: agrees
                   stroke(1, 0, 0.4, 0),  # M, not inserted
                   stroke(2, 1, 0.6, 1)],  # R1, inserted
                  0.01)
    assert st.truth_disagreements([-0.419, 0.419], 0.01) == (2, 3)
    # a stroke within the edges' measuring tolerance may go either way: left out
    assert st.truth_disagreements([-0.419, 0.405], 0.01) == (1, 2)
    st.close()


def test_an_episode_that_would_run_for_hours_warns():
    from twin.scenario_fit import runtime_fit

    assert runtime_fit(LoadScenario()) == []  # ~3 s of wall time at most
    s = LoadScenario()
    s.plant_config.time_step = 1e-9  # (a Drake config: no dataclasses.replace)
    (note,) = runtime_fit(s)
    assert "plant_config.time_step = 1e-09 s" in note and "h of wall time" in note
    with pytest.warns(ScenarioFitWarning, match="h of wall time"):
        check_fit(s)


# --- the rig's thresholds against the sensor's rate and the motion (hardware_fit) ----------

def test_the_default_hardware_thresholds_fit(repo_root):
    from twin.scenario_fit import hardware_fit

    assert hardware_fit(LoadScenario()) == []
    assert hardware_fit(LoadScenario(filename=repo_root / "studies/scenarios/hil.yaml")) == []


@pytest.mark.parametrize("kw, words", [
    # 45 Hz over the 1.54 s stroke: at most 70 samples; 100 faulted every stroke as "samples
    # were lost on <link>", blaming the device for a setting
    ({"min_stroke_samples": 100}, "hardware.min_stroke_samples = 100 is more than a stroke "
                                  "gives: it lasts 1.539 s (motion), at most 70 samples"),
    # a healthy 45 Hz stream has 22 ms between samples (+ a 5 ms poll): 15 ms faulted it as
    # "stream stalled"
    ({"stall_timeout": 0.015}, "hardware.stall_timeout = 0.015 s is not longer than the gap"),
    ({"stall_timeout": 0.027}, "(27.2 ms in all)"),
    # the descent's bottom (home z − approach − insert depth) below the box: every stroke refused
    ({"workspace_min": [-0.004, -0.003, -0.001]}, "the descent ends at z = -0.001722 m"),
])
def test_hardware_thresholds_that_fault_every_stroke_are_refused(kw, words):
    from twin.scenario_fit import hardware_fit

    s = _with("hardware", **kw)
    errors = hardware_fit(s)
    assert len(errors) == 1 and words in errors[0], errors
    with pytest.raises(ScenarioError, match=r"hardware\."):
        check_fit(s, hardware=True)
    assert check_fit(s) == []  # (the simulated station has no such thresholds)


@pytest.mark.parametrize("kw", [{"min_stroke_samples": 72},  # 70 + the stream's jitter
                                {"min_stroke_samples": 0}, {"stall_timeout": 0.03}])
def test_hardware_thresholds_at_the_edge_still_fit(kw):
    from twin.scenario_fit import hardware_fit

    assert hardware_fit(_with("hardware", **kw)) == []


def test_a_home_pose_outside_the_workspace_is_refused_at_load_naming_file_and_line(tmp_path):
    f = tmp_path / "rig.yaml"
    f.write_text("Default:\n  hardware:\n    home_pose: [0.01, 0, 0.002, 3.14, 0, 0]\n")
    with pytest.raises(ScenarioError) as e:
        LoadScenario(filename=f)
    assert f"{f}:3" in str(e.value)
    assert "`hardware.home_pose`" in str(e.value) and "x = 0.01 m lies outside" in str(e.value)


def test_hil_run_names_a_threshold_that_faults_every_stroke_by_file_and_line(tmp_path, capsys):
    from twin.cli import main

    f = tmp_path / "rig.yaml"
    log = tmp_path / "hil.jsonl"
    f.write_text(f"Default:\n  hardware:\n    log_file: {log}\n    min_stroke_samples: 100\n")
    assert main(["hil", "run", "--scenario", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"{f}:4 (scenario `Default`): hardware.min_stroke_samples = 100" in err, err
    assert not log.exists()  # refused before the log (and the model, and the arm)


def test_a_region_width_other_than_the_clearance_is_warned():
    """`regions.width_mm: 0.3` with the 0.5 mm socket read the shipped model's classes on
    their 0.5 mm scale (0.8 mm perceived +1 where truth.status was +2), without a word."""
    from twin.scenario import LoadScenario
    from twin.scenario_fit import scenario_fit, width_fit

    assert width_fit(LoadScenario(data="{}")) == []
    narrow = LoadScenario(data="regions: {width_mm: 0.3}")
    (note,) = width_fit(narrow)
    assert "regions.width_mm = 0.3 differs from socket.clearance = 0.5 mm" in note
    assert note in scenario_fit(narrow)[1] and note not in scenario_fit(narrow, hardware=True)[1]


# the QA's scenario: a 0.2 mm socket with regions as wide, its measured edges (no width_fit)
C02 = "socket: {clearance: 0.0002}\nregions: {width_mm: 0.2, edges_mm: [-0.25, 0.25]}"
LABELS_02 = ("the perception model's labels are δ = 0.5 mm regions, the scenario's "
             "regions.width_mm = 0.2: its statuses mean other mm ranges")


def test_a_region_width_other_than_the_models_labels_is_warned():
    """The shipped models (labels δ = 0.5 mm: the published data's, the twin model's default
    scenario) read a 0.2 mm scenario's strokes one or two regions too low, and nothing said so:
    width_fit compared regions.width_mm with the clearance only."""
    import math

    from twin.scenario_fit import label_width_fit, scenario_fit, scenario_model_width, width_fit

    s = LoadScenario(data=C02)
    assert width_fit(s) == []
    # the shipped models' training.json records no width: the published δ
    assert scenario_model_width(s) == scenario_model_width(s, hardware=True) == 0.5
    for hardware in (False, True):
        notes = scenario_fit(s, 66, hardware=hardware)[1]
        assert any(LABELS_02 in n for n in notes), notes
    assert not any("perception model's labels" in n for n in scenario_fit(s)[1])  # (no model)
    assert label_width_fit(s, 0.2) == [] and label_width_fit(LoadScenario(), 0.5) == []
    assert scenario_fit(s, 66, model_width_mm=0.2) == scenario_fit(s)  # given: not read
    (mixed,) = label_width_fit(s, math.nan)
    assert "different widths" in mixed and "no one mm range" in mixed


def test_the_controller_checks_the_width_of_the_model_it_perceives_with():
    import warnings

    from perception.model import load_model
    from perception.selection import model_dir_for
    from twin.controller import MakeController

    s = LoadScenario(data=C02)
    for hardware in (False, True):
        with pytest.warns(ScenarioFitWarning, match=re.escape(LABELS_02)):
            MakeController(s, hardware=hardware)
    # the loaded classifier's own width, not the scenario's model's: a model of 0.2 mm labels
    classifier = load_model(model_dir_for(s, "twin"))
    assert classifier.label_width_mm == 0.5
    classifier.label_width_mm = 0.2
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        MakeController(s, classifier=classifier)
    assert not [w for w in seen if "perception model's labels" in str(w.message)]


def test_a_largest_correction_beyond_the_rigs_box_is_warned():
    """δ = 2 mm with max_action_regions 3: a 6 mm move from home leaves the ±4 mm box; the
    first such correction faulted the rig after its first stroke, with nothing said before."""
    from twin.scenario import LoadScenario
    from twin.scenario_fit import reach_fit, scenario_fit

    assert reach_fit(LoadScenario(data="{}")) == []
    wide = LoadScenario(data="regions: {width_mm: 2.0}")
    (note,) = reach_fit(wide)
    assert "max_action_regions = 3 × regions.width_mm = 2 mm = 6 mm" in note
    assert note in scenario_fit(wide, hardware=True)[1] and note not in scenario_fit(wide)[1]


# --- sensor.randomization against the physics engine's station --------------------------------
@pytest.mark.parametrize("ranges, field, why", [
    # was "`motion.insert_depth` = 0.003924: must be less than socket.slot_depth", unasked
    ("depth_scale_range: [4.0, 4.0]", "depth_scale_range",
     r"at its draw ×4, .*motion\.insert_depth = 0\.003924: must be less than "
     r"socket\.slot_depth"),
    # was "`motion.monitor_period` ... must be at most 1.2e-10 s"
    ("speed_scale_range: [1.0e+9, 1.0e+9]", "speed_scale_range",
     r"at its draw ×1e\+09, .*motion\.max_penetration"),
    ("speed_scale_range: [1.0, 20.0]", "speed_scale_range",
     r"at its draw ×20, .*motion\.monitor_period = 0\.01: must be at most"),
    ("depth_scale_range: [0.7, 1.0]", "depth_scale_range",
     r"at its draw ×0\.7, .*motion\.inserted_depth"),
    ("pad_stiffness_scale_range: [0.9, 30.0]", "pad_stiffness_scale_range",
     r"at its draw ×30, .*pad\.mass = 0\.02: too light for pad\.force_stiffness\[0\] = 60000"),
    ("pad_stiffness_scale_range: [0.04, 1.0]", "pad_stiffness_scale_range",
     r"at its draw ×0\.04, .*pad\.force_stiffness = \[80, 80, 200\]: .* sag "),
])
def test_a_randomization_range_the_physics_station_cannot_take_is_named(ranges, field, why):
    from twin.scenario_fit import randomization_fit

    s = LoadScenario(data=f"sensor: {{randomization: {{{ranges}}}}}")  # loads: not its check
    (error,) = randomization_fit(s)
    assert re.match(rf"scenario field `sensor\.randomization\.{field}` = \[.*\]: {why}", error), \
        error


def test_ranges_that_fail_only_together_are_named_together():
    from twin.scenario_fit import randomization_fit

    text = ("motion: {monitor_period: 0.07}\nsensor: {randomization: {speed_scale_range: "
            "[1.0, 1.5], depth_scale_range: [0.9, 1.0]}}")
    (error,) = randomization_fit(LoadScenario(data=text))
    assert "`sensor.randomization.speed_scale_range` = [1.0, 1.5]: at its draw ×1.5 and " \
           "sensor.randomization.depth_scale_range's ×0.9" in error
    assert "motion.monitor_period = 0.07: must be at most 0.06772 s" in error
    for alone in ("speed_scale_range: [1.0, 1.5]", "depth_scale_range: [0.9, 1.0]"):
        assert randomization_fit(LoadScenario(
            data=f"motion: {{monitor_period: 0.07}}\nsensor: {{randomization: {{{alone}}}}}")) \
            == []
    off = text.replace("{speed_scale_range", "{enabled: false, speed_scale_range")
    assert randomization_fit(LoadScenario(data=off)) == []


def test_the_shipped_randomization_fits_and_a_scenario_at_a_bound_still_loads(repo_root):
    from twin.scenario_fit import randomization_fit

    for f in ("default.yaml", "hil.yaml"):
        assert randomization_fit(LoadScenario(filename=repo_root / "studies/scenarios" / f)) == []
    assert randomization_fit(LoadScenario(
        filename=repo_root / "studies/scenarios/test_scenarios.yaml",
        scenario_name="OneOfEverything")) == []
    # Its monitor period at the guard's bound: simulate takes it, the ±1 % speed draw does not.
    s = LoadScenario(data="motion: {max_penetration: 1.0e-6, monitor_period: 4.0e-4}")
    (error,) = randomization_fit(s)
    assert "sensor.randomization.speed_scale_range` = [0.99, 1.01]: at its draw ×1.01" in error


def test_check_randomization_fit_names_file_and_line(tmp_path):
    from twin.scenario_fit import check_randomization_fit, scenario_source

    f = tmp_path / "s.yaml"
    f.write_text("Default:\n  random_seed: 0\n  sensor:\n    randomization:\n"
                 "      depth_scale_range: [4.0, 4.0]\n")
    s = LoadScenario(filename=f)
    with scenario_source(f, None), pytest.raises(
            ScenarioError, match=r"s\.yaml:5 \(scenario `Default`\): scenario field "
                                 r"`sensor\.randomization\.depth_scale_range`"):
        check_randomization_fit(s)
    check_randomization_fit(LoadScenario())
