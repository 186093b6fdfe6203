"""The hil review's serial-line, seed, zero, loopback and CLI items: the first bytes after
opening the sensor, the emulator's sessions, the zero's window of rest samples, one loopback
rule on both ends, a log that is one of the run's inputs, an unset sensor device."""

import dataclasses as dc
import json
import os
import time
import tty

import numpy as np
import pytest

from twin import ports
from twin.scenario import LoadScenario, ScenarioError, ValidateScenario

# --- the bytes after opening start mid-line ---------------------------------------------------

@pytest.mark.parametrize("first", [b"0.10 -80.20 40.30\r\n", b"-80.20 40.30\r\n",
                                   b"\n", b"0.30\r"])
def test_the_tail_of_a_line_after_opening_is_dropped(first, repo_root):
    """After the flush at opening, a streaming sensor's next bytes are the tail of a line:
    "0.10 -80.20 40.30" of "120.10 -80.20 40.30" was a rest sample (a zero 120 counts off on
    x), "-80.20 40.30" a "garbled stream" fault with hardware.max_bad_lines 0."""
    from pydrake.systems.analysis import Simulator

    from twin.hardware import STROKE_CONTROL, SerialTactileSensor

    s = LoadScenario(filename=repo_root / "studies/scenarios/hil.yaml")
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        s = dc.replace(s, hardware=dc.replace(s.hardware, sensor_device=os.ttyname(slave)))
        sensor = SerialTactileSensor(s)
        sim = Simulator(sensor)
        ctx = sim.get_mutable_context()
        sensor.GetInputPort(STROKE_CONTROL).FixValue(ctx, [0, 0, 0, 1])  # at rest
        sim.Initialize()  # opens the port and flushes its input
        try:
            os.write(master, first + b"120.10 -80.20 40.30\r\n" * 2)
            deadline = time.monotonic() + 5.0
            while len(sensor._get(ctx).rest_raw) < 2 and time.monotonic() < deadline:
                sim.AdvanceTo(ctx.get_time() + 0.01)
            st = sensor._get(ctx)
            assert st.error == "" and st.synced
            np.testing.assert_allclose(st.rest_raw, [[120.1, -80.2, 40.3]] * 2)
        finally:
            sensor.close()
    finally:
        os.close(master)
        os.close(slave)


def test_no_line_end_yet_after_opening_keeps_the_bytes_pending():
    """The first line end may come in a later read: until then nothing is parsed, and the
    stream still may not run on without one (hardware_config's garbled-stream bound)."""
    from twin.hardware import SerialTactileSensor, TactileState

    sensor = SerialTactileSensor(LoadScenario())
    s = sensor._consume(TactileState(), b"0.10 -80.2", 0.0)
    assert not s.synced and s.pending == b"0.10 -80.2" and not len(s.rest_raw)
    s = sensor._consume(s, s.pending + b"0 40.30\r\n120 -80 40\r\n", 0.0)
    assert s.synced and s.error == ""
    np.testing.assert_allclose(s.rest_raw, [[120, -80, 40]])
    s = sensor._consume(TactileState(), b"x" * (sensor.MAX_PENDING + 1), 0.0)
    assert s.error_code == ports.ErrorCode.SENSOR_LINK and "without a line end" in s.error


# --- the zero averages the latest sensor.zero_samples rest samples ---------------------------

def test_the_zero_averages_the_latest_zero_samples_rest_samples_across_strokes():
    """Restarted at every stroke's start, the window held only the 2-14 rest samples between
    two strokes, not sensor.zero_samples (50): it now runs on across strokes, and averages
    min(zero_samples, rest samples since the port was opened)."""
    from test_hil_station import scripted_tactile_driver

    sensor, ctx, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0}\nsensor: {zero_samples: 4}")
    # 2 rest samples since opening: fewer than 4, both averaged
    assert len(sensor._get(ctx).rest_raw) == 0
    np.testing.assert_allclose(run_stroke(1, [b"100 0 0\n102 2 2\n", b"111 1 1\n", b""]).counts,
                               [[10, 0, 0]])
    # 3 more between the strokes: the latest 4 of the 5 (102 2 2 and the three new ones)
    run_stroke.between(1, b"104 4 4\n106 6 6\n", at_rest=True)
    np.testing.assert_allclose(run_stroke(2, [b"108 8 8\n", b"115 5 5\n", b""]).counts,
                               [[10, 0, 0]])
    assert len(sensor._get(ctx).rest_raw) == 4
    # No rest sample between strokes 2 and 3: the same window, not the stroke's first sample
    np.testing.assert_allclose(run_stroke(3, [b"", b"125 5 5\n", b""]).counts, [[20, 0, 0]])


def test_opening_the_port_starts_a_new_window():
    """The rest may have changed with a new connection (or after a fault, which reads no
    more): the state, the window with it, starts anew at opening."""
    from twin.hardware import SerialTactileSensor, TactileState

    sensor = SerialTactileSensor(LoadScenario())
    ctx = sensor.CreateDefaultContext()
    ctx.SetAbstractState(0, TactileState(rest_raw=np.ones((5, 3)), synced=True))
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        sensor._hw = dc.replace(sensor._hw, sensor_device=os.ttyname(slave))
        sensor._DoOpen(ctx, ctx.get_mutable_state())
        st = sensor._get(ctx)
        assert len(st.rest_raw) == 0 and not st.synced
    finally:
        sensor.close()
        os.close(master)
        os.close(slave)


# --- the emulator's sessions ------------------------------------------------------------------

def _choices(journal_rows, session):
    return [tuple(e["series"]) for e in journal_rows
            if e["event"] == "stroke_start" and e["session"] == session]


def test_each_arm_client_is_a_session_whose_draws_its_seed_and_number_give(tmp_path,
                                                                           published_data):
    """Run 2 against an emulator that served run 1 drew other series than run 1 though both
    recorded seed 2: each client is now a session whose draws restart from (seed, session),
    recorded as emulator_session; a fresh emulator's first client draws session 0's."""
    from test_hil_episode import FAST, NearestSeriesClassifier, hil_scenario, read_log

    from twin.episode import run_hardware_episode
    from twin.hil_emulator import EmulatorProcess, read_published_folder, replay_choice_rng

    folder = published_data / "offset_sweep"
    bank = read_published_folder(folder)
    classifier = NearestSeriesClassifier(bank)
    args = ["--data", folder, "--offset", "0.6", "--seed", "2", *FAST]
    records, logs = [], []
    with EmulatorProcess(args, tmp_path / "a") as emu:
        for k in range(2):
            s = hil_scenario(emu.info, tmp_path, log_file=str(tmp_path / f"run{k}.jsonl"))
            records.append(run_hardware_episode(s, "with_memory", classifier=classifier,
                                                emulator_seed=emu.info["seed"]))
            logs.append(read_log(tmp_path / f"run{k}.jsonl"))
        journal = emu.events()
    assert [r.outcome for r in records] == ["correct_stop"] * 2
    assert [r.emulator_session for r in records] == [0, 1]
    for k, log in enumerate(logs):
        for event in (log[0], log[-1]):  # the start line too: a SIGKILLed run's log has it
            assert (event["emulator_seed"], event["emulator_session"]) == (2, k), event
    assert [e["session"] for e in journal if e["event"] == "session"] == [0, 1]
    for session in (0, 1):  # each session's choices: its own stream's first draws
        choices = _choices(journal, session)
        assert choices
        rng = replay_choice_rng(2, session)
        assert choices == [(st, int(rng.integers(len(bank[st])))) for st, _ in choices]
    with EmulatorProcess(args, tmp_path / "b") as fresh:
        s = hil_scenario(fresh.info, tmp_path, log_file="")
        again = run_hardware_episode(s, "with_memory", classifier=classifier,
                                     emulator_seed=fresh.info["seed"])
        assert again.emulator_session == 0
        assert _choices(fresh.events(), 0) == _choices(journal, 0)
    assert [r.perception for r in again.iterations] == \
        [r.perception for r in records[0].iterations]


def test_a_hello_session_that_is_no_count_is_malformed(monkeypatch):
    import twin.hardware as hw

    class Hello:
        def __init__(self, session):
            self.session = session

        def request(self, cmd, **fields):
            return {"ok": True, "protocol": 1, "truth": True, "session": self.session}

        def close(self):
            pass

    for bad in ("1", -1, True, 1.5):
        monkeypatch.setattr(hw, "ArmClient", lambda *a, bad=bad: Hello(bad))
        driver = hw.ArmCycleDriver(LoadScenario())
        ctx = driver.CreateDefaultContext()
        with pytest.raises(hw.HardwareError, match="`session` must be an integer >= 0 or null"):
            driver._DoConnect(ctx, ctx.get_mutable_state())


def test_the_twin_backend_rebuilds_its_station_per_session():
    """The twin's sensor noise and actuation error are functions of its station's seed and
    sample / cycle counters, which ran on across clients: a session after the first now runs
    on the station started at the current offset with twin_station_seed(seed, session), as a
    fresh station with that seed there would."""
    from twin.hil_emulator import TwinBackend, twin_station_seed

    s = LoadScenario()
    assert twin_station_seed(2, 0) == 2 and twin_station_seed(2, 1) != 2
    served = TwinBackend(s, 0.5, 2)
    served.stroke(0.0)
    at = served.offset_mm
    assert served.begin_session(2, 1) == {"station_seed": twin_station_seed(2, 1)}
    second = served.stroke(0.3)
    fresh = TwinBackend(s, at, twin_station_seed(2, 1))
    np.testing.assert_array_equal(second, fresh.stroke(0.3))
    ran_on = TwinBackend(s, 0.5, 2)
    ran_on.stroke(0.0)
    assert not np.array_equal(second, ran_on.stroke(0.3))  # (what the rule changes)


def test_the_twin_backend_builds_one_station_for_all_its_sessions(monkeypatch):
    """Each session after the first built a station again (MakeStation), and pydrake never
    frees one (Drake #22515): `hil emulator --backend twin` grew ~2.7 MB per arm client. The
    station is now built once and started again per session; each session's strokes (the
    actuation error on: memory.actuation_sigma_mm) are those of a station freshly built at
    that session's offset with its seed, the offset and seed both changing."""
    import twin.station as station
    from twin.hil_emulator import TwinBackend, twin_station_seed

    s = LoadScenario()
    s = dc.replace(s, memory=dc.replace(s.memory, actuation_sigma_mm=0.05))
    real, builds = station.MakeStation, []
    monkeypatch.setattr(station, "MakeStation",
                        lambda *a, **k: builds.append(k) or real(*a, **k))
    served = TwinBackend(s, -0.4, 5)
    served.stroke(0.5)
    sessions = ((1, -0.5), (2, 1.0))
    starts, ends, strokes = [], [], []
    for session, move in sessions:
        starts.append(served.offset_mm)
        served.begin_session(5, session)
        strokes.append([served.stroke(move), served.stroke(-0.5)])
        ends.append(served.offset_mm)
        assert ends[-1] != starts[-1]  # (each session moved the FFC on)
    assert len(builds) == 1  # the emulator's own station only
    for (session, move), at, end, got in zip(sessions, starts, ends, strokes, strict=True):
        fresh = TwinBackend(s, at, twin_station_seed(5, session))
        for mine, theirs in zip(got, [fresh.stroke(move), fresh.stroke(-0.5)], strict=True):
            np.testing.assert_array_equal(mine, theirs)
        assert fresh.offset_mm == end


# --- one loopback rule ------------------------------------------------------------------------

def test_the_scenario_and_the_emulator_share_one_loopback_rule(monkeypatch):
    """`hil emulator --host 127.0.0.2` served; `hil run` with its ready file was refused
    ("only loopback addresses"): the scenario took only three literal strings."""
    import socket

    from twin.hardware_config import loopback_problem
    from twin.hil_emulator import EmulatorError, check_bind_address

    def scenario(host, allow_remote=False):
        s = LoadScenario()
        return dc.replace(s, hardware=dc.replace(s.hardware, arm_host=host,
                                                 allow_remote=allow_remote))

    for host in ("127.0.0.2", "127.0.0.1", "::1", "localhost"):
        assert loopback_problem(host) == ""
        check_bind_address(host, False)
        ValidateScenario(scenario(host))
    for host in ("0.0.0.0", "192.0.2.1"):
        assert "not a loopback address" in loopback_problem(host)
        with pytest.raises(EmulatorError, match="not a loopback address"):
            check_bind_address(host, False)
        with pytest.raises(ScenarioError, match=r"`hardware.arm_host` = .*only loopback"):
            ValidateScenario(scenario(host))
        ValidateScenario(scenario(host, allow_remote=True))
    # An IP literal or localhost needs no look-up; another name is resolved, and loopback
    # only where every address it gives is.
    answers = {"rig.lan": ["192.0.2.7", "127.0.0.1"], "me.local": ["127.0.1.1"]}

    def getaddrinfo(name, *a, **k):
        if name not in answers:
            raise socket.gaierror(-2, "Name or service not known")
        return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", (ip, 0)) for ip in answers[name]]

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    for host in ("127.0.0.2", "::1", "localhost"):
        ValidateScenario(scenario(host))
    ValidateScenario(scenario("me.local"))
    check_bind_address("me.local", False)
    with pytest.raises(ScenarioError, match=r"resolves to 192\.0\.2\.7.*only loopback"):
        ValidateScenario(scenario("rig.lan"))
    with pytest.raises(EmulatorError, match=r"resolves to 192\.0\.2\.7"):
        check_bind_address("rig.lan", False)
    with pytest.raises(ScenarioError, match="does not resolve"):
        ValidateScenario(scenario("nowhere.invalid"))
    # Judged as written, as both ends then use it: "localhost." is a name to resolve (it did
    # not, here, and passed as localhost), and blanks are refused (the socket looked them up).
    with pytest.raises(ScenarioError, match="does not resolve"):
        ValidateScenario(scenario("localhost."))
    for host in ("127.0.0.1 ", " localhost"):
        assert "blanks around the host name" in loopback_problem(host)
        with pytest.raises(ScenarioError, match="blanks around the host name"):
            ValidateScenario(scenario(host))
    ValidateScenario(scenario("LocalHost"))


def _ready(tmp_path, **fields):
    path = tmp_path / "ready.json"
    path.write_text(json.dumps({"serial": "/dev/null", "arm_port": 30010, "host": "127.0.0.1",
                                "pid": os.getpid(), "seed": 4, **fields}))
    return path


def _fake_episode(monkeypatch, calls):
    from twin import episode

    def fake(scenario, variant, **kw):
        calls.append(scenario.hardware)
        return episode.HardwareEpisodeRecord(
            variant=variant, initial_offset_mm=float("nan"), seed=kw.get("emulator_seed"),
            outcome="fault", insertions=0, fault="no arm here", emulator_session=3)

    monkeypatch.setattr(episode, "run_hardware_episode", fake)


def test_hil_run_takes_a_ready_file_on_another_loopback_address(tmp_path, monkeypatch,
                                                                  capsys):
    from twin.cli import main

    calls = []
    _fake_episode(monkeypatch, calls)
    ready = _ready(tmp_path, host="127.0.0.2")
    assert main(["hil", "run", "--emulator-info", str(ready), "--log",
                 str(tmp_path / "log.jsonl"), "--json"]) == 1
    assert calls[0].arm_host == "127.0.0.2"
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (last["emulator_seed"], last["emulator_session"]) == (4, 3)


# --- the log is none of the run's inputs ------------------------------------------------------

def test_hil_run_refuses_a_log_that_is_its_ready_file_or_sensor(tmp_path, monkeypatch, capsys):
    """`--log` the ready file exited 0 and appended the episode to it."""
    from twin.cli import main

    calls = []
    _fake_episode(monkeypatch, calls)
    ready = _ready(tmp_path)
    text = ready.read_text()
    assert main(["hil", "run", "--emulator-info", str(ready), "--log", str(ready)]) == 2
    err = capsys.readouterr().err
    assert f"--log / hardware.log_file {ready}: the same file as --emulator-info" in err, err
    # the same file by another name (a link), and the sensor device
    link = tmp_path / "link.json"
    link.symlink_to(ready)
    assert main(["hil", "run", "--emulator-info", str(link), "--log", str(ready)]) == 2
    device = tmp_path / "tty-like"
    device.write_text("")
    assert main(["hil", "run", "--sensor-device", str(device), "--log",
                 str(tmp_path / "." / "tty-like")]) == 2
    assert "the same file as --sensor-device" in capsys.readouterr().err
    assert calls == [] and ready.read_text() == text and device.read_text() == ""
    # nor the memory's p(z|s), nor a file in the model's folder (the packaged export by default)
    counts = tmp_path / "counts.json"
    counts.write_text("{}")
    scenario = tmp_path / "s.yaml"
    scenario.write_text(f"Default:\n  memory:\n    counts_file: {counts}\n")
    assert main(["hil", "run", "--scenario", str(scenario), "--sensor-device", str(device),
                 "--log", str(counts)]) == 2
    assert "the same file as memory.counts_file" in capsys.readouterr().err
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    scenario.write_text(f"Default:\n  perception:\n    model_dir: {model_dir}\n")
    assert main(["hil", "run", "--scenario", str(scenario), "--sensor-device", str(device),
                 "--log", str(model_dir / "perception_matrix.json")]) == 2
    assert "inside the perception model's folder" in capsys.readouterr().err
    assert calls == [] and counts.read_text() == "{}"


# --- an unset sensor device -------------------------------------------------------------------

def test_hil_run_without_a_sensor_device_is_refused_before_anything_runs(tmp_path,
                                                                        monkeypatch, capsys):
    """It was a SENSOR_LINK fault (exit 1) after the model loaded and an empty table."""
    from perception import selection
    from twin.cli import main

    calls = []
    _fake_episode(monkeypatch, calls)

    def no_model(*a, **k):
        raise AssertionError("the model must not load")

    monkeypatch.setattr(selection, "model_dir_for", no_model)
    scenario = tmp_path / "s.yaml"
    scenario.write_text('Default:\n  hardware:\n    sensor_device: ""\n')
    assert main(["hil", "run", "--scenario", str(scenario)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and calls == []
    err = captured.err
    assert f"{scenario}:3 (scenario `Default`): hardware.sensor_device is empty" in err, err
    assert "--sensor-device" in err and "--emulator-info" in err
    # a ready file with an empty `serial` is named as such
    assert main(["hil", "run", "--emulator-info", str(_ready(tmp_path, serial=""))]) == 2
    assert "its `serial`: hardware.sensor_device is empty" in capsys.readouterr().err
