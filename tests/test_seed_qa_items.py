"""Seeds and caches the QA round found wrong: a stale scenario dump in the calibration report,
a `hil run` record claiming the scenario's seed, the emulator's streams sharing bits with
each other and with the twin sensor's noise."""

import dataclasses as dc
import json
import os

import numpy as np
import pytest

from twin.scenario import LoadScenario


# --- twin_report_set: one dump per call, no id-keyed cache ------------------------------------
def test_twin_report_set_follows_a_scenario_changed_in_place():
    from twin.calibrate_sensor import twin_report_set

    s = LoadScenario()
    a, _ = twin_report_set(s, [0], {0: 2}, 0)
    # the same object, another sensor gain: it once came back with `a` (cached by id(s))
    s.sensor = dc.replace(s.sensor, gain=[x * 3 for x in s.sensor.gain])
    b, _ = twin_report_set(s, [0], {0: 2}, 0)
    assert not np.array_equal(a, b)
    fresh = LoadScenario()
    fresh.sensor = dc.replace(fresh.sensor, gain=[x * 3 for x in fresh.sensor.gain])
    c, _ = twin_report_set(fresh, [0], {0: 2}, 0)
    np.testing.assert_array_equal(b, c)  # what the changed scenario gives from scratch
    again, _ = twin_report_set(LoadScenario(), [0], {0: 2}, 0)
    np.testing.assert_array_equal(a, again)  # (still seeded: the same scenario, the same set)


# --- the emulator's streams -------------------------------------------------------------------
def test_emulator_streams_are_their_own():
    from twin import hil_emulator as emu
    from twin.sensor import _noise_block

    for seed in (0, 1, 7):
        idle = emu.idle_noise_rng(seed).standard_normal(64)
        choice = emu.replay_choice_rng(seed).standard_normal(64)
        sensor = np.asarray(_noise_block(seed, 0, 0, 0)).reshape(-1)[:64]  # first noise block
        assert not np.allclose(idle, choice)
        assert not np.allclose(idle, sensor)
        assert not np.allclose(choice, sensor)
        # (why tags: trailing zeros are no part of a SeedSequence's entropy)
        np.testing.assert_array_equal(np.random.default_rng(seed).standard_normal(64), sensor)
        # and why in the spawn key: an entropy [seed, TAG] was the sensor's block TAG
        for tag in (emu.IDLE_NOISE_TAG, emu.REPLAY_CHOICE_TAG):
            block = np.asarray(_noise_block(seed, tag, 0, 0)).reshape(-1)[:64]
            assert not np.allclose(idle, block) and not np.allclose(choice, block)
    np.testing.assert_array_equal(emu.idle_noise_rng(3).standard_normal(8),
                                  emu.idle_noise_rng(3).standard_normal(8))


def test_emulator_rest_samples_and_replay_choice_use_those_streams(published_data):
    from twin import hil_emulator as emu
    from twin.sensor import sample_noise

    s = LoadScenario()
    seed = 5
    backend = emu.make_backend(s, "replay", data_dir=str(published_data / "offset_sweep"),
                               offset_mm=0.0, seed=seed)
    e = emu.Emulator(s, backend, port=0, serial_link="", seed=seed)
    try:
        assert e.info()["seed"] == seed
        # a rest sample: bias + idle noise (counts, 2 decimals), not the twin sensor's sample 0
        rest = np.array([float(x) for x in e.sample_line(0.0).split()]) - emu.RAW_BIAS
        expect = emu.idle_noise_rng(seed).normal(0.0, 1.0, 3) * np.asarray(s.sensor.noise_std)
        np.testing.assert_allclose(rest, expect, atol=0.006)
        assert not np.allclose(rest, sample_noise(seed, 0, s.sensor), atol=0.006)
    finally:
        e.close()


def test_replay_choice_follows_its_stream(published_data):
    from twin import hil_emulator as emu

    s = LoadScenario()
    b = emu.make_backend(s, "replay", data_dir=str(published_data / "offset_sweep"),
                         offset_mm=0.0, seed=4)
    bank = emu.read_published_folder(published_data / "offset_sweep")[b.status()]
    rng = emu.replay_choice_rng(4)
    for _ in range(12):
        np.testing.assert_array_equal(b.stroke(0.0), bank[int(rng.integers(len(bank)))])


# --- hil run: the seed the emulator served with -----------------------------------------------
def _ready(tmp_path, **fields):
    path = tmp_path / "ready.json"
    path.write_text(json.dumps({"serial": "/dev/null", "arm_port": 30010, "host": "127.0.0.1",
                                "pid": os.getpid(), **fields}))
    return str(path)


def _capture_episode(monkeypatch, seen):
    from reliability.records import EpisodeRecord
    from twin import episode

    def fake(scenario, variant, **kw):
        seen.update(kw)
        return EpisodeRecord(variant=variant, initial_offset_mm=float("nan"),
                             seed=kw.get("emulator_seed"), outcome="fault", insertions=0,
                             fault="no arm here")

    monkeypatch.setattr(episode, "run_hardware_episode", fake)


@pytest.mark.parametrize("fields, argv, expect", [
    ({"seed": 3}, [], 3),
    ({}, [], None),  # a ready file written by hand (or an older emulator): not known
    ({"seed": None}, [], None),
    ({"seed": 3}, ["--sensor-device", "/dev/null"], None),  # another sensor than its own
])
def test_hil_run_passes_the_ready_files_seed(tmp_path, monkeypatch, capsys, fields, argv,
                                             expect):
    from twin.cli import main

    seen = {}
    _capture_episode(monkeypatch, seen)
    rc = main(["hil", "run", "--emulator-info", _ready(tmp_path, **fields), *argv,
               "--log", str(tmp_path / "log.jsonl"), "--json"])
    assert rc == 1 and seen == {"emulator_seed": expect}
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["emulator_seed"] == expect and last["seed"] == expect


def test_hil_run_without_a_ready_file_records_no_seed(tmp_path, monkeypatch, capsys):
    from twin.cli import main

    seen = {}
    _capture_episode(monkeypatch, seen)
    s = tmp_path / "s.yaml"
    s.write_text("Default:\n  random_seed: 9\n")  # the host uses none: a rig's record says null
    assert main(["hil", "run", "--scenario", str(s), "--log", str(tmp_path / "log.jsonl"),
                 "--sensor-device", "/dev/null", "--json"]) == 1
    assert seen == {"emulator_seed": None}
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["emulator_seed"] is None and last["seed"] is None


@pytest.mark.parametrize("seed", ['"3"', "-1", "true", "2.5", str(2**63)])
def test_hil_run_refuses_a_ready_files_bad_seed(tmp_path, capsys, seed):
    from twin.cli import main

    path = tmp_path / "ready.json"
    path.write_text('{"serial": "/dev/null", "arm_port": 30010, "host": "127.0.0.1", '
                    f'"seed": {seed}}}')
    assert main(["hil", "run", "--emulator-info", str(path)]) == 2
    assert "`seed` must be an integer 0..9223372036854775807" in capsys.readouterr().err


@pytest.mark.parametrize("emulator_seed", [2, None])
def test_hil_episode_records_the_emulators_seed(tmp_path, published_data, emulator_seed):
    """Against a replay emulator run with --seed 2 (scenario random_seed 0): the record says 2
    when told, None when not (a real rig) — never the scenario's 0."""
    from test_hil_episode import FAST, NearestSeriesClassifier, hil_scenario, read_log

    from twin.episode import run_hardware_episode
    from twin.hil_emulator import EmulatorProcess, read_published_folder

    classifier = NearestSeriesClassifier(read_published_folder(published_data / "offset_sweep"))
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "0.6",
                          "--seed", "2", *FAST], tmp_path) as emu:
        assert emu.info["seed"] == 2
        s = hil_scenario(emu.info, tmp_path)
        assert s.random_seed == 0
        record = run_hardware_episode(s, "with_memory", classifier=classifier,
                                      emulator_seed=emu.info["seed"] if emulator_seed else None)
    assert record.outcome == "correct_stop" and record.seed == emulator_seed
    end = read_log(tmp_path / "hil.jsonl")[-1]
    assert end["event"] == "end" and end["emulator_seed"] == emulator_seed
