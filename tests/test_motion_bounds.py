"""Motion values that passed validation and then misled: a speed the arm's servo cannot follow
(every cycle faulted MOTION_TIMEOUT, blaming arm.kp / arm.kd), and a stroke too shallow to
insert (the truth note blamed regions.edges_mm, which `calibrate edges` then refused to
measure, pointing at motion.insert_depth)."""

import re
from pathlib import Path

import pytest
import yaml

from twin.scenario import LoadScenario, Scenario, ScenarioError


def _load(text: str):
    return LoadScenario(data=f"Default:\n  {text}\n", scenario_name="Default")


# --- motion.*_speed against the servo's one-step lag -----------------------------------------
@pytest.mark.parametrize("text, field, most", [
    ("motion: {ascend_speed: 0.1}", "motion.ascend_speed", "0.05"),
    ("motion: {translate_speed: 1.0}", "motion.translate_speed", "0.05"),
    ("motion: {insert_speed: 0.06, monitor_period: 0.005}", "motion.insert_speed", "0.05"),
    # the bound is the servo's share of the tracking bound over the plant step
    ("arm: {tracking_tolerance: 5.0e-5, ik_position_tolerance: 1.0e-7}\n"
     "  motion: {ascend_speed: 0.03}", "motion.ascend_speed", "0.025"),
    ("plant_config: {time_step: 0.0005}\n  motion: {ascend_speed: 0.11}",
     "motion.ascend_speed", "0.1"),
])
def test_speeds_the_servo_cannot_follow_are_refused_naming_the_field(text, field, most):
    """0.1 m/s ascended 0.105 mm behind its path (0.1 mm allowed) with the default gains, and
    every episode faulted MOTION_TIMEOUT; the lag is one plant step's travel whatever the
    gains (0.094-0.114 mm from kp ×0.5..×2, kd ×0.5..×1.4)."""
    from twin.scenario_fit import check_fit, scenario_fit
    from twin.station import MakeStation

    s = _load(text)  # (a rig's arm follows its own limits: the scenario loads)
    says = (rf"`{re.escape(field)}` = .*must be at most {re.escape(most)} m/s: the arm's "
            r"explicit joint servo .*arm\.tracking_tolerance")
    with pytest.raises(ScenarioError, match=says):
        check_fit(s)  # (simulate, study, view: before any work)
    with pytest.raises(ScenarioError, match=says):
        MakeStation(s)  # (every simulated station: dataset, calibrate, bench, the emulator)
    assert not [e for e in scenario_fit(s, hardware=True)[0] if "servo" in e]


def test_speeds_at_their_bound_and_the_packaged_scenarios_load():
    from twin.station_config import servo_problems, station_problems

    _load("motion: {ascend_speed: 0.05, translate_speed: 0.05, insert_speed: 0.05, "
          "monitor_period: 0.005}")
    _load("plant_config: {time_step: 0.0005}\n  motion: {ascend_speed: 0.1}")
    scenarios = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    for f in sorted(scenarios.glob("*.yaml")):
        for name in yaml.safe_load(f.read_text()):
            s = LoadScenario(filename=f, scenario_name=name)
            assert list(station_problems(s)) == [] == list(servo_problems(s))
    m = Scenario().motion
    assert max(m.insert_speed, m.ascend_speed, m.translate_speed) <= 0.2 * 0.05


@pytest.mark.slow
def test_a_cycle_at_the_speed_bound_follows_its_path():
    """At the largest accepted speeds (0.05 m/s) the ascent and a 3 mm translation run clean:
    run_cycle raises StationError on a MOTION_TIMEOUT (0.058 mm of 0.1 measured)."""
    from twin.station import run_cycle

    s = _load("motion: {ascend_speed: 0.05, translate_speed: 0.05}")
    assert run_cycle(s, -1.5, 3.0)["inserted"] is False
    assert run_cycle(s, 0.0)["inserted"] is True


def test_the_motion_timeout_hint_names_the_speeds_beside_the_gains():
    from twin.ports import ErrorCode, describe_error

    text = describe_error(ErrorCode.MOTION_TIMEOUT)
    assert "arm.tracking_tolerance: weak arm.kp / arm.kd" in text
    assert all(f in text for f in ("motion.translate_speed", "insert_speed", "ascend_speed"))


# --- a stroke published after its cycle completes ------------------------------------------
# The twin's sensor publishes a stroke at its first sample after the stroke's end, up to one
# sample period after arm.status completes the cycle (the ascent in the stroke and a short
# settle_time: 1/45 s against 5-20 ms). The closed loop waits for the stroke's seq; the
# one-cycle readers wait for it too (twin.station.await_stroke).
def test_a_short_settle_after_a_stroke_with_its_ascent_simulates_to_a_correct_stop(tmp_path,
                                                                                   capsys):
    """The closed loop never read the stroke at completion (the controller waits up to
    MEMORY_TIMEOUT_S for its seq), yet a refusal of this scenario made `simulate` exit 2."""
    import json

    from twin.cli import main

    f = tmp_path / "short.yaml"
    f.write_text("Default:\n  motion:\n    stroke_includes_ascent: true\n"
                 "    settle_time: 0.02\n")
    assert main(["simulate", "--scenario", str(f), "--offset", "0.1", "--seed", "1",
                 "--json"]) == 0
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert record["outcome"] == "correct_stop", record


def test_the_twin_backend_streams_each_cycles_own_stroke_when_it_is_published_late():
    """The QA repro: with the ascent in the stroke and settle_time 0.005 s each cycle completes
    before the sensor's next sample publishes its stroke, and the emulator's twin backend
    streamed stroke 1's counts again as stroke 2 (then refused the cycle as unpublished)."""
    from twin import ports
    from twin.hil_emulator import TwinBackend

    s = _load("motion: {stroke_includes_ascent: true, settle_time: 0.005}")
    backend = TwinBackend(s, 0.0, 1)
    try:
        strokes = []
        for seq in (1, 2, 3):
            strokes.append(backend.stroke(0.0))
            published = backend._station.GetOutputPort(ports.TACTILE_STROKE).Eval(backend._ctx)
            assert published.seq == seq and len(strokes[-1])
            assert (published.counts == strokes[-1]).all()
    finally:
        backend.close()
    assert all(a.shape != b.shape or (a != b).any()
               for a, b in zip(strokes, strokes[1:], strict=False))


@pytest.mark.parametrize("rate, samples", [(10.0, 18), (0.5, 0)])
def test_run_cycle_returns_the_cycles_own_stroke_or_says_none_was_published(rate, samples):
    """At 10 Hz the cycle completed before the sensor published its stroke, and run_cycle
    returned the empty series of seq 0 as the cycle's; it waits for the stroke now. At 0.5 Hz
    no sample falls within the stroke: nothing is ever published, a clear error."""
    from twin.station import StationError, run_cycle

    s = _load("motion: {stroke_includes_ascent: true, settle_time: 0.005}\n"
              f"  sensor: {{sample_rate: {rate}}}")
    if not samples:
        with pytest.raises(StationError, match=r"cycle 1 completed by t = 1\.896 s \(waited to "
                                               r"t = [0-9.]+ s\) but tactile\.stroke holds no "
                                               r"stroke yet \(seq 0\), not its own: .*"
                                               r"1/sensor\.sample_rate = 2 s.*no sample fell "
                                               r"within the stroke"):
            run_cycle(s, 0.0)
        return
    series = run_cycle(s, 0.0)["series"]
    assert series.seq == 1 and series.counts.shape == (samples, 3)


# --- a stroke that never inserts: the note names motion.insert_depth -------------------------
def _store_with(strokes):
    """An in-memory study store holding one episode of `strokes` [(status, offset, inserted)]."""
    from reliability.records import EpisodeRecord, IterationRecord
    from studies.store import StudyStore

    its = [IterationRecord(iteration=i, action=0, true_status=st, true_offset_mm=off,
                           perception=st, estimate=st, reliability=0.9, inserted=ins)
           for i, (st, off, ins) in enumerate(strokes)]
    store = StudyStore(Path(":memory:"))
    store.write_unit(0, "with_memory", [0], [EpisodeRecord("with_memory", 0.9, 1,
                                                             "correct_stop", len(its), its)], 0.0)
    return store


def test_the_truth_note_names_the_stroke_depth_when_no_stroke_inserted():
    """motion.insert_depth 0.76 mm (inserted_depth 0.75) was accepted and no stroke inserted,
    not even an aligned one; the note said the edges do not fit the geometry, and `calibrate
    edges` refused them (the aligned stroke does not insert). With no insertion at all
    nothing places the insertable region elsewhere: the note names the depth."""
    edges = (-0.419, 0.419)
    s = _load("motion: {insert_depth: 0.00076}")
    store = _store_with([(1, 0.899, 0), (0, -0.101, 0)])  # simulate --offset 0.9's strokes
    try:
        note = store.truth_note(edges, 0.01, "correct_stop", scenario=s)
        assert note.startswith("truth: 1 of 2 strokes farther than 0.01 mm from the edges")
        assert "(truth.status M but not inserted), and the outcome (correct stop)" in note
        assert "no stroke inserted at all" in note and "do not fit this geometry" not in note
        assert "motion.insert_depth must exceed it (0.76 mm against 0.75 mm)" in note
        assert "motion.inserted_depth" in note and "calibrate edges --write" in note
        # without the scenario (nothing says the edges fit): the edges, as before
        assert "do not fit this geometry" in store.truth_note(edges, 0.01)
        # edges off the geometry (a few strokes, none inside the true capture): the edges
        off = _load("motion: {insert_depth: 0.00076}\n  regions: {edges_mm: [-0.8, 0.2]}")
        note = store.truth_note(edges, 0.01, scenario=off)
        assert "do not fit this geometry" in note and "motion.insert_depth" not in note
    finally:
        store.close()
    # A stroke that inserted anywhere (here outside M: the edges are stale) keeps the edges'.
    store = _store_with([(1, 0.899, 0), (0, -0.101, 0), (-1, -0.6, 1)])
    try:
        note = store.truth_note(edges, 0.01, scenario=s)
        assert note.startswith("truth: 2 of 3 strokes") and "do not fit this geometry" in note
        assert "motion.insert_depth" not in note
    finally:
        store.close()


@pytest.mark.slow
def test_simulate_with_a_shallow_stroke_names_motion_insert_depth(tmp_path, capsys):
    """The repro: `simulate --offset 0.9` on insert_depth 0.76 mm stops "correctly" on an M
    stroke that did not insert; its note now points at the depth, as calibrate edges does."""
    import json

    from twin.cli import main

    sc = tmp_path / "shallow.yaml"
    sc.write_text("Default:\n  motion: {insert_depth: 0.00076}\n")
    main(["simulate", "--scenario", str(sc), "--offset", "0.9", "--json"])
    out, err = capsys.readouterr()
    record = json.loads(out.strip().splitlines()[-1])
    assert not any(it["inserted"] == 1 for it in record["iterations"])
    (note,) = record["notes"]
    assert "no stroke inserted at all" in note and "(0.76 mm against 0.75 mm)" in note
    assert "do not fit this geometry" not in note and f"note: {note}" in err


@pytest.mark.parametrize("edges, inserted, says", [
    ("", (False, False, False), "motion.insert_depth must exceed it (0.76 mm against 0.75 mm)"),
    ("", (False, True, False), "] do not fit this geometry, and the dataset teaches"),
    # edges off the geometry: its M series may all lie outside the true capture range
    ("\nregions: {edges_mm: [-0.8, 0.2]}", (False, False, False),
     "[-0.8, 0.2] do not fit this geometry, and the dataset teaches")])
def test_a_physics_datasets_contradicted_labels_name_the_depth_when_nothing_inserted(
        edges, inserted, says):
    """`dataset generate --engine physics` names the stroke depth as the study's note does
    where none of its strokes inserted (it named the edges, which `calibrate edges` cannot
    measure on such a station), and the edges where any did."""
    import numpy as np

    from twin.cmd_dataset import _warn_label_contradictions
    from twin.dataset import Series
    from twin.scenario_fit import ScenarioFitWarning

    s = LoadScenario(data="motion: {insert_depth: 0.00076}" + edges)
    results = [Series((i, label, offset, np.zeros((66, 3))), ins) for i, (label, offset, ins)
               in enumerate(zip((0, 2, 0), (0.0, 1.1, 0.1), inserted, strict=True))]
    with pytest.warns(ScenarioFitWarning) as seen:
        _warn_label_contradictions(s, results)
    (w,) = seen
    assert says in str(w.message), str(w.message)


def test_simulate_names_the_file_and_line_of_a_speed_the_servo_cannot_follow(tmp_path, capsys):
    from twin.cli import main

    f = tmp_path / "fast.yaml"
    f.write_text("Default:\n  motion: {ascend_speed: 0.1}\n")
    assert main(["simulate", "--scenario", str(f), "--offset", "0.9"]) == 2
    err = capsys.readouterr().err
    assert f"{f}:2 (scenario `Default`): scenario field `motion.ascend_speed` = 0.1: must be at " \
           "most 0.05 m/s" in err, err


@pytest.mark.parametrize("words, lead", [
    (["dataset", "generate", "--engine", "physics", "--per-region", "1", "--out", "{tmp}/ds"],
     ""),
    (["calibrate", "edges"], ""),
    (["bench", "station", "--", "--repeats", "1"], ""),
    (["hil", "emulator", "--backend", "twin", "--max-seconds", "3"], "hil emulator: ")])
def test_commands_building_stations_name_the_file_and_line_of_a_speed_too(tmp_path, capsys,
                                                                          words, lead):
    """Those that build stations without a controller named only the field (MakeStation's
    refusal, outside any scenario_source)."""
    from twin.cli import main

    f = tmp_path / "fast.yaml"
    f.write_text("Default:\n  motion:\n    ascend_speed: 0.1\n")
    words = [w.format(tmp=tmp_path) for w in words]
    at = words.index("--") if "--" in words else len(words)
    words[at + (1 if "--" in words else 0):at + (1 if "--" in words else 0)] = [
        "--scenario", str(f)]
    assert main(words) == 2
    err = capsys.readouterr().err
    assert f"ffc-twin: error: {lead}{f}:3 (scenario `Default`): scenario field " \
           "`motion.ascend_speed` = 0.1: must be at most 0.05 m/s" in err, err
