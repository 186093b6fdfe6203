"""The emulator and the hardware drivers against bad input: a rate it cannot serve, requests
with fields of the wrong type, a baud rate the kernel refuses, malformed arm replies, signals.
Each is a named error or reply, never a traceback, a hang or a silent wrong answer."""

import dataclasses as dc
import json
import os
import signal
import time

import pytest

from twin import ports
from twin.scenario import LoadScenario, ScenarioError


class _Backend:
    """A replay-like backend that needs no recordings."""

    has_truth = True
    offset_mm = 0.0

    def status(self):
        return 0

    def stroke(self, move_mm):
        import numpy as np

        return np.zeros((5, 3))

    def close(self):
        pass


# --- defect 1: a sample rate the emulator cannot serve -----------------------------------

def test_the_emulators_rate_is_bounded_naming_the_option_and_the_field(capsys):
    from twin.cli import main
    from twin.hil_emulator import Emulator, EmulatorError

    with pytest.raises(SystemExit) as e:
        main(["hil", "emulator", "--rate", "1e8", "--port", "0", "--serial-link", ""])
    assert e.value.code == 2
    assert "argument --rate: must be at most 10000 Hz" in capsys.readouterr().err
    with pytest.raises(ScenarioError, match=r"`hardware.emulator_sample_rate` = 100000000.0: "
                                            r"must lie in \[0, 10000\] Hz"):
        LoadScenario(data="hardware: {emulator_sample_rate: 1.0e8}")
    with pytest.raises(EmulatorError, match=r"--rate / hardware.emulator_sample_rate = 100000000.0: must lie in"):
        Emulator(LoadScenario(), _Backend(), port=0, rate=1e8)


def test_the_serve_loop_bounds_its_samples_per_pass_and_sees_its_stop_flag(monkeypatch):
    """The inner sample loop once wrote up to a second's worth of samples (at 1e8 Hz: all of
    them) before it looked at its sockets, its stop flag or --max-seconds again. Here each
    sample takes 2 ms at 10 kHz: the loop can never catch up."""
    from twin import hil_emulator as H

    emu = H.Emulator(LoadScenario(), _Backend(), port=0, rate=10_000.0)
    written, per_pass, real_select = [0], [0], H.select.select

    def slow_sample(now):
        time.sleep(0.002)
        written[0] += 1
        per_pass[-1] += 1
        if written[0] == 100:
            emu.stop_flag = True

    def counting_select(*a):
        per_pass.append(0)
        return real_select(*a)

    monkeypatch.setattr(emu, "write_sample", slow_sample)
    monkeypatch.setattr(H.select, "select", counting_select)
    try:
        emu.serve(max_seconds=30.0)
        assert written[0] == 100  # stopped at the sample that set the flag
        assert max(per_pass) <= H.MAX_SAMPLES_PER_PASS and len(per_pass) >= 100 // 32
        # --max-seconds is seen inside the loop too
        written[0], emu.stop_flag = 0, False
        t0 = time.monotonic()
        emu.serve(max_seconds=0.2)
        assert time.monotonic() - t0 < 0.5 and written[0] < 150
    finally:
        emu.close()


# --- defect 2: requests the emulator cannot serve are replies, never its end --------------

@pytest.mark.parametrize("line, words", [
    (b'{"v":1,"id":1,"cmd":"inject","fault":"nan","stroke":[1]}', "inject needs stroke"),
    (b'{"v":1,"id":1,"cmd":"inject","fault":"nan","stroke":true}', "inject needs stroke"),
    (b'{"v":1,"id":1,"cmd":"inject","fault":["nan"]}', "unknown fault ['nan']"),
    (b'{"v":1,"id":1,"cmd":"move_to","pose":[0,0,0.002,3.14,0,0],"speed":NaN}',
     "NaN is not JSON"),
    (b'{"v":1,"id":1,"cmd":"move_to","pose":[0,0,"z",3.14,0,0],"speed":0.01}',
     "pose [6 finite numbers]"),
    (b'{"v":1,"id":1,"cmd":"move_to","pose":[0,0,NaN,3.14,0,0],"speed":0.01}',
     "NaN is not JSON"),
    (b'{"v":1,"id":1,"cmd":"move_joints","q":[0,0,0,0,0,0],"speed":Infinity}',
     "Infinity is not JSON"),
    (b'{"v":1,"id":1,"cmd":"move_joints","q":[0,0,0,0,0,0],"speed":1e999}',
     "1e999 is beyond a double's range"),
    (b'{"v":1,"id":1,"cmd":{"a":1}}', "`cmd` must be a command name"),
    (b"[" * 100_000 + b"]" * 100_000, "RecursionError"),
])
def test_a_request_with_fields_of_the_wrong_kind_is_a_bad_request(tmp_path, line, words):
    from twin.hil_emulator import Emulator

    emu = Emulator(LoadScenario(), _Backend(), port=0, journal=str(tmp_path / "j.jsonl"))
    try:
        reply = emu._reply(line)
        assert reply["ok"] is False and reply["error"]["code"] == "BAD_REQUEST", reply
        assert words in reply["error"]["message"]
        assert emu.motion is None and emu.fault == ""  # nothing started, nothing armed
        assert emu._reply(b'{"v":1,"id":9,"cmd":"status"}')["ok"]  # still serving
    finally:
        emu.close()


def test_non_finite_fields_that_reach_a_command_are_still_refused(tmp_path):
    """The commands' own checks, behind the strict parse (`parse_request`): a NaN speed or
    pose passed `speed <= 0` and gave a motion that never reached."""
    from twin.hil_emulator import Emulator

    emu = Emulator(LoadScenario(), _Backend(), port=0)
    nan = float("nan")
    try:
        for req, words in [
                ({"cmd": "move_to", "pose": [0, 0, 0.002, 3.14, 0, 0], "speed": nan},
                 "finite speed > 0"),
                ({"cmd": "move_to", "pose": [0, 0, nan, 3.14, 0, 0], "speed": 0.01},
                 "pose [6 finite numbers]"),
                ({"cmd": "move_joints", "q": [0] * 6, "speed": float("inf")},
                 "finite speed > 0")]:
            reply = emu.handle({"v": 1, "id": 1, **req}, time.monotonic())
            assert reply["error"]["code"] == "BAD_REQUEST" and words in \
                reply["error"]["message"], reply
            assert emu.motion is None
    finally:
        emu.close()


def _strict(text):
    """JSON text read as any strict reader does: NaN/Infinity are errors."""
    def refuse(name):
        raise ValueError(f"{name} in {text!r}")

    return json.loads(text, parse_constant=refuse)


def test_non_finite_numbers_from_an_arm_client_are_a_bad_request_and_stay_out_of_json(
        tmp_path):
    """`{"id": NaN, ...}` came back as `{"v": 1, "id": NaN, ...}` and NaN/Infinity fields went
    into the journal as bare NaN/Infinity: neither is JSON, and a strict reader of the reply
    or the journal (any language's but Python's) refused the line. Now such a request is
    BAD_REQUEST with id null, and the journal and replies are strict JSON."""
    import socket
    import threading

    from twin import hil_emulator as H

    class Backend(_Backend):
        def begin_session(self, seed, session):
            return {}

    journal = tmp_path / "j.jsonl"
    emu = H.Emulator(LoadScenario(), Backend(), port=0, journal=str(journal))
    server = threading.Thread(target=emu.serve, kwargs={"max_seconds": 20.0})
    server.start()
    try:
        with socket.create_connection(("127.0.0.1", emu.port), timeout=5) as c:
            f = c.makefile("rb")
            replies = []
            for line in (b'{"v":1,"id":NaN,"cmd":"hello"}', b'{"v":1,"id":2,"cmd":"move_to",'
                         b'"x":NaN}', b'{"v":1,"id":3,"cmd":"hello","x":-Infinity}',
                         b'{"v":1,"id":4,"cmd":"hello","x":1e400}',
                         b'{"v":1,"id":5,"cmd":"hello"}'):
                c.sendall(line + b"\n")
                replies.append(_strict(f.readline().decode()))
    finally:
        emu.stop_flag = True
        server.join(10)
        emu.close()
    assert not server.is_alive()
    for reply, words in zip(replies[:4], ("NaN is not JSON", "NaN is not JSON",
                                          "-Infinity is not JSON",
                                          "1e400 is beyond a double's range"), strict=True):
        assert reply["ok"] is False and reply["id"] is None, reply  # (no request was read)
        assert reply["error"]["code"] == "BAD_REQUEST" and words in \
            reply["error"]["message"], reply
    assert replies[4]["ok"] and replies[4]["id"] == 5  # still serving
    rows = [_strict(line) for line in journal.read_text().splitlines()]
    assert [r["event"] for r in rows if r["event"] in ("bad_request", "cmd")] == \
        ["bad_request"] * 4 + ["cmd"]
    assert not any(r.get("x") for r in rows)  # (no field of a refused request journalled)


def test_a_second_client_is_answered_in_use_whatever_its_line_holds(tmp_path):
    """The IN_USE reply reads the request for its id: a NaN id is none, and a line nested
    beyond the parser's depth (RecursionError, not a ValueError) ended the emulator."""
    from twin.hil_emulator import Emulator, reply_line

    emu = Emulator(LoadScenario(), _Backend(), port=0)
    try:
        for line, rid in ((b'{"v":1,"id":NaN,"cmd":"hello"}', None),
                          (b"[" * 100_000 + b"]" * 100_000, None),
                          (b'{"v":1,"id":7,"cmd":"hello"}', 7)):
            reply = emu._in_use(line)
            assert reply["error"]["code"] == "IN_USE" and reply["id"] == rid, reply
            assert _strict(reply_line(reply).decode())["id"] == rid
    finally:
        emu.close()


def test_the_journal_writes_a_non_finite_number_of_its_own_as_null(tmp_path):
    from twin.hil_emulator import Emulator

    journal = tmp_path / "j.jsonl"
    emu = Emulator(LoadScenario(), _Backend(), port=0, journal=str(journal))
    try:
        emu.log("stroke_start", offset_mm=float("nan"), move_mm=float("inf"))
    finally:
        emu.close()
    row = [_strict(line) for line in journal.read_text().splitlines()][-1]
    assert row["event"] == "stroke_start"
    assert row["offset_mm"] is None and row["move_mm"] is None


def test_a_request_field_named_like_the_journals_own_is_journalled_as_given(tmp_path):
    """`{"cmd": "hello", "event": "x"}` once ended the emulator: Emulator.log() got multiple
    values for argument 'event'."""
    from twin.hil_emulator import Emulator

    journal = tmp_path / "j.jsonl"
    emu = Emulator(LoadScenario(), _Backend(), port=0, journal=str(journal))
    try:
        reply = emu._reply(b'{"v":1,"id":3,"cmd":"hello","event":"x","t":5}')
        assert reply["ok"] and reply["id"] == 3
    finally:
        emu.close()
    rows = [json.loads(r) for r in journal.read_text().splitlines()]
    cmd = [r for r in rows if r["event"] == "cmd"]
    assert cmd and cmd[0]["cmd"] == "hello" and cmd[0]["req_event"] == "x"
    assert cmd[0]["req_t"] == 5 and cmd[0]["t"] != 5


def test_the_emulator_process_keeps_serving_after_bad_requests_and_exits_143_on_sigterm(
        tmp_path, published_data):
    """Over the socket, as a host would send them; then SIGTERM: README's 143 (it exited 0),
    the link and its owner record removed."""
    import socket

    from twin.hil_emulator import EmulatorProcess

    link = tmp_path / "tty"
    emu = EmulatorProcess(["--data", published_data / "offset_sweep", "--port", "0",
                           "--serial-link", link, "--rate", "10000"], tmp_path / "emu")
    try:
        with socket.create_connection(("127.0.0.1", emu.info["arm_port"]), timeout=5) as c:
            f = c.makefile("rb")
            for line in (b'{"v":1,"id":3,"cmd":"hello","event":"x"}',
                         b'{"v":1,"id":1,"cmd":"inject","fault":"nan","stroke":[1]}'):
                c.sendall(line + b"\n")
                json.loads(f.readline())
            t0 = time.monotonic()
            c.sendall(b'{"v":1,"id":4,"cmd":"status"}\n')
            reply = json.loads(f.readline())
            assert reply["id"] == 4 and reply["ok"] and time.monotonic() - t0 < 0.5
        assert (tmp_path / "tty.owner").exists()
        emu.proc.send_signal(signal.SIGTERM)
        assert emu.proc.wait(10) == 143
    finally:
        emu.stop()
    assert "terminated (SIGTERM)" in (tmp_path / "emu" / "emulator_stderr.txt").read_text()
    assert not os.path.lexists(link) and not (tmp_path / "tty.owner").exists()


def test_the_emulator_exits_130_on_ctrl_c_and_0_after_max_seconds(tmp_path, published_data):
    from twin.hil_emulator import EmulatorProcess

    args = ["--data", published_data / "offset_sweep", "--port", "0", "--serial-link", ""]
    with EmulatorProcess(args, tmp_path / "a") as emu:
        emu.proc.send_signal(signal.SIGINT)
        assert emu.proc.wait(10) == 130
    with EmulatorProcess(args, tmp_path / "b", max_seconds=0.5) as emu:
        assert emu.proc.wait(10) == 0


# --- defect 6: the offset's errors name the option or the field --------------------------

def test_an_offset_outside_the_workspace_names_the_option(capsys):
    from twin.cli import main

    assert main(["hil", "emulator", "--offset", "7", "--port", "0", "--serial-link", ""]) == 2
    err = capsys.readouterr().err
    assert "hil emulator: --offset 7: outside the lateral workspace ±arm.max_lateral_mm" in err
    assert "offset_mm = " not in err


def test_an_offset_outside_the_workspace_names_the_field_file_and_line(tmp_path, capsys):
    from twin.cli import main

    f = tmp_path / "emu.yaml"
    f.write_text("Default:\n  hardware:\n    emulator_offset_mm: 7\n")
    for backend in ("replay", "twin"):
        assert main(["hil", "emulator", "--scenario", str(f), "--backend", backend,
                     "--port", "0", "--serial-link", ""]) == 2
        err = capsys.readouterr().err
        assert (f"{f}:3 (scenario `Default`): scenario field `hardware.emulator_offset_mm` = "
                "7.0: outside the lateral workspace ±arm.max_lateral_mm = ±6 mm") in err, err


# --- defect 3: a baud rate the kernel refuses ---------------------------------------------

def test_a_baud_rate_out_of_range_is_refused_at_load_and_by_the_driver():
    from twin.hardware import HardwareError, SerialTactileSensor

    with pytest.raises(ScenarioError, match=r"`hardware.sensor_baud` = 2147483648: must be a "
                                            r"serial baud rate 50\.\.4000000"):
        LoadScenario(data="hardware: {sensor_baud: 2147483648}")
    with pytest.raises(ScenarioError, match="hardware.sensor_baud"):
        LoadScenario(data="hardware: {sensor_baud: 0}")
    # A scenario object edited after loading: the driver's open is the sensor's fault, named
    # (it was "hardware episode failed: OverflowError ...; arm link down, no retreat").
    s = LoadScenario()
    master, slave = os.openpty()
    try:
        for baud in (2 ** 31, -5):
            h = dc.replace(s.hardware, sensor_device=os.ttyname(slave), sensor_baud=baud)
            sensor = SerialTactileSensor(dc.replace(s, hardware=h))
            ctx = sensor.CreateDefaultContext()
            with pytest.raises(HardwareError) as e:
                sensor._DoOpen(ctx, ctx.get_mutable_state())
            assert e.value.code == ports.ErrorCode.SENSOR_LINK
            assert f"at hardware.sensor_baud = {baud}" in str(e.value)
            sensor.close()
    finally:
        os.close(master), os.close(slave)


# --- defect 4: every field of the arm's replies is checked --------------------------------

def _status(**over):
    home = list(LoadScenario().hardware.home_pose)
    st = {"pose_commanded": home, "pose_measured": home, "q": [0.0] * 6, "v": [0.0] * 6,
          "reached": True, "motion_id": 1, "error": ""}
    st.update(over)
    return {"ok": True, "status": st}


class _FakeArm:
    def __init__(self, status, truth=None):
        self.status, self.truth, self.cmds = status, truth or {}, []

    def request(self, cmd, **fields):
        self.cmds.append(cmd)
        if cmd == "status":
            return self.status
        if cmd == "move_to":
            return {"ok": True, "motion_id": 1}
        if cmd == "truth":
            return {"ok": True, **self.truth}
        return {"ok": True}

    def close(self):
        pass


@pytest.mark.parametrize("over, words", [
    # a 5-value pose_commanded was taken as the next translation's start
    ({"pose_commanded": [0.0, 0.0, 0.002, 3.14, 0.0]}, "`pose_commanded` must be a list of 6"),
    ({"v": [0.0] * 5}, "`v` must be a list of 6"),
    ({"v": [0.0, 0.0, float("inf"), 0.0, 0.0, 0.0]}, "non-finite v"),
    ({"q": ["0"] * 6}, "`q` must hold numbers only"),
    ({"pose_commanded": [True] * 6}, "`pose_commanded` must hold numbers only"),
    ({"reached": "false"}, "`reached` must be true or false"),
    ({"motion_id": True}, "`motion_id` must be an integer"),
    ({"error": ["jam"]}, "`error` must be text"),
])
def test_a_status_reply_with_a_malformed_field_is_an_arm_link_fault(over, words):
    from twin.hardware import ArmCycleDriver, ArmState, HardwareError

    driver = ArmCycleDriver(LoadScenario())
    driver._client = _FakeArm(_status(**over))
    s = ArmState(motion_id=1)
    with pytest.raises(HardwareError) as e:
        driver._poll(s)
    assert e.value.code == ports.ErrorCode.ARM_LINK and not e.value.link_down
    assert "malformed status reply" in str(e.value) and words in str(e.value), str(e.value)
    driver._client = _FakeArm(_status())  # the same reply, well formed: accepted
    assert driver._poll(s).reached


@pytest.mark.parametrize("truth, words", [
    ({"status": 1, "strokes": 1}, "`offset_mm` must be a finite number (mm), got None"),
    ({"offset_mm": "0.9", "status": 1}, "`offset_mm` must be a finite number"),
    ({"offset_mm": 0.9}, "`status` must be an integer -3..3 (regions.n), got None"),
    ({"offset_mm": 0.9, "status": 9}, "`status` must be an integer -3..3"),
])
def test_a_truth_reply_without_its_fields_is_a_named_arm_link_fault(truth, words):
    """A `truth` reply without offset_mm once ended the episode as "hardware episode failed:
    KeyError: 'offset_mm'"."""
    from twin.hardware import ASCEND, TACTILE_HEALTH, ArmCycleDriver, ArmState

    driver = ArmCycleDriver(LoadScenario())
    arm = _FakeArm(_status(), truth)
    driver._client = arm
    ctx = driver.CreateDefaultContext()
    driver.GetInputPort(TACTILE_HEALTH).FixValue(ctx, [0.0, 0.0, 0.0])
    driver.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.0])
    home = tuple(LoadScenario().hardware.home_pose)
    ctx.SetAbstractState(0, ArmState(step=ASCEND, request_seq=1, motion_id=1,
                                     deadline=time.monotonic() + 10, reports_truth=True,
                                     pose_measured=home, pose_commanded=home))
    driver._DoStep(ctx, ctx.get_mutable_state())
    s = driver._get(ctx)
    assert s.error_code == ports.ErrorCode.ARM_LINK
    assert s.error.startswith("arm link: malformed truth reply") and words in s.error, s.error
    assert s.error.endswith("; tool lifted")  # the link still stood: stopped and lifted
    assert "truth" in arm.cmds and arm.cmds[-3:] == ["stop", "move_to", "status"]


def test_a_hello_whose_truth_flag_is_not_a_bool_is_malformed(monkeypatch):
    """"false" (text) once read as true: the driver asked a real rig for `truth`."""
    import twin.hardware as hw

    class Hello(_FakeArm):
        def request(self, cmd, **fields):
            return {"ok": True, "protocol": 1, "truth": "false"}

    monkeypatch.setattr(hw, "ArmClient", lambda *a: Hello(None))
    driver = hw.ArmCycleDriver(LoadScenario())
    ctx = driver.CreateDefaultContext()
    with pytest.raises(hw.HardwareError, match="malformed hello reply .*`truth` must be true or "
                                               "false"):
        driver._DoConnect(ctx, ctx.get_mutable_state())


def test_the_emulators_twin_backend_names_a_stroke_its_sensor_never_published():
    """At 0.5 Hz no sample falls within the stroke and the sensor publishes none: the backend
    waits a sample period past the completion (twin.station.await_stroke) and says so, never
    streaming seq 0's empty series (or the previous stroke's) as the cycle's."""
    from twin.hil_emulator import EmulatorError, TwinBackend

    s = LoadScenario(data="motion: {stroke_includes_ascent: true, settle_time: 0.005}\n"
                          "sensor: {sample_rate: 0.5}")
    backend = TwinBackend(s, 0.0, 1)
    try:
        with pytest.raises(EmulatorError, match=r"twin backend: cycle 1 completed by t = "
                                                r"[0-9.]+ s \(waited to t = [0-9.]+ s\) but "
                                                r"tactile\.stroke holds no stroke yet"):
            backend.stroke(0.0)
    finally:
        backend.close()


def test_the_emulators_twin_backend_names_a_station_fault():
    """A tracking fault on the emulator's simulated station was 'station error code 2'."""
    from twin.hil_emulator import EmulatorError, TwinBackend

    weak = LoadScenario(data="arm: {kp: [20.0, 20.0, 10.0, 2.0, 2.0, 1.0], "
                             "kd: [4.0, 4.0, 2.0, 0.4, 0.4, 0.2]}")
    backend = TwinBackend(weak, 0.0, 3)
    try:
        with pytest.raises(EmulatorError, match=r"station error code 2 \(MOTION_TIMEOUT: .*"
                                                r"arm\.tracking_tolerance: weak arm\.kp"):
            backend.stroke(0.0)
    finally:
        backend.close()


# --- the hardware cycle keeps the simulated primitive's timing ------------------------------

@pytest.mark.parametrize("includes_ascent", [False, True])
def test_the_hardware_cycle_settles_dwells_and_flags_rest_like_the_primitive(
        monkeypatch, includes_ascent):
    """The driver's cycle is the primitive's (twin.primitive): settle after the translation,
    the stroke = descent + dwell (+ ascent with motion.stroke_includes_ascent), settle after the
    ascent; the stroke control's at_rest is 0 from the descent to the end of the ascent (the
    pad still presses on the FFC then). Without the dwell and settles, a hardware stroke was
    2-3 samples shorter than `scenario_fit`'s expectation (85 with the ascent: all of them),
    and the zero averaged the unloading ascent."""
    import twin.hardware as hw

    clock = [1000.0]
    monkeypatch.setattr(hw.time, "monotonic", lambda: clock[0])
    s = LoadScenario(data=f"motion: {{stroke_includes_ascent: {str(includes_ascent).lower()}, "
                          "settle_time: 0.2}")
    driver = hw.ArmCycleDriver(s)
    driver._client = _FakeArm(_status())  # every motion reached at the next poll
    ctx = driver.CreateDefaultContext()
    driver.GetInputPort(hw.TACTILE_HEALTH).FixValue(ctx, [0.0, 0.0, 0.0])
    driver.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.5])
    home = tuple(s.hardware.home_pose)
    ctx.SetAbstractState(0, hw.ArmState(step=hw.IDLE, pose_measured=home, pose_commanded=home))
    names = {v: k for k, v in vars(hw).items()
             if k in ("IDLE", "TRANSLATE", "SETTLE", "DESCEND_START", "DESCEND", "DWELL",
                      "ASCEND", "SETTLE_AFTER")}
    seen = []  # (step, time since the command, active, at_rest) at each change of step
    for _ in range(400):
        driver._DoStep(ctx, ctx.get_mutable_state())
        st = driver._get(ctx)
        _, active, aborted, at_rest = driver.GetOutputPort(hw.STROKE_CONTROL).Eval(ctx)
        assert st.error_code == ports.ErrorCode.OK and not aborted, st.error
        if not seen or seen[-1][0] != names[st.step]:
            seen.append((names[st.step], round(clock[0] - 1000.0, 3), active, at_rest))
        if st.step == hw.IDLE and st.completed_seq == 1:
            break
        clock[0] += 0.01
    steps = [x[0] for x in seen]
    assert steps == ["TRANSLATE", "SETTLE", "DESCEND_START", "DESCEND", "DWELL", "ASCEND",
                     "SETTLE_AFTER", "IDLE"], seen
    at = {x[0]: x for x in seen}
    assert at["DESCEND_START"][1] - at["SETTLE"][1] == pytest.approx(0.2, abs=0.011)
    assert at["ASCEND"][1] - at["DWELL"][1] == pytest.approx(0.2, abs=0.011)
    assert at["IDLE"][1] - at["SETTLE_AFTER"][1] == pytest.approx(0.2, abs=0.011)
    for step in ("DESCEND_START", "DESCEND", "DWELL"):
        assert at[step][2] == 1.0, seen
    assert at["ASCEND"][2] == (1.0 if includes_ascent else 0.0)
    for step in ("TRANSLATE", "SETTLE", "DESCEND_START", "SETTLE_AFTER", "IDLE"):
        assert at[step][3] == 1.0, seen
    for step in ("DESCEND", "DWELL", "ASCEND"):
        assert at[step][3] == 0.0, seen


def test_a_replay_folder_rewritten_while_it_is_read_is_refused(tmp_path, monkeypatch):
    """The emulator's replay bank read index.txt, then each series: a `dataset generate
    --force` swapping the folder meanwhile gave the new series under the old labels."""
    from perception import data as D
    from twin.hil_emulator import EmulatorError, read_published_folder

    for name in ("a.txt", "b.txt"):
        (tmp_path / name).write_text("1 2 3\n" * 70)
    (tmp_path / "index.txt").write_text("a.txt 0\nb.txt 1\n")
    assert sorted(read_published_folder(tmp_path)) == [0, 1]
    real = D.read_series_file

    def swapping(path, **kwargs):  # the writer's swap lands after the index was read
        (tmp_path / "index.txt").unlink()
        (tmp_path / "index.txt").write_text("a.txt 1\nb.txt 0\n")
        return real(path, **kwargs)

    monkeypatch.setattr(D, "read_series_file", swapping)
    with pytest.raises(EmulatorError, match="changed while it was read"):
        read_published_folder(tmp_path)


# --- unbounded buffers: a client or a server that never ends its line ----------------------

def test_an_emulator_client_that_sends_no_line_end_is_answered_and_dropped():
    """A client sending bytes without a newline grew its buffer without bound, and each recv
    concatenated and split it again whole (RSS 162 -> 392 MB, each chunk slower). Past
    MAX_REQUEST_BYTES it is answered BAD_REQUEST and dropped; the arm it held is free and the
    emulator serves on."""
    import socket
    import threading

    from twin import hil_emulator as H

    class Backend(_Backend):
        def begin_session(self, seed, session):
            return {}

    emu = H.Emulator(LoadScenario(), Backend(), port=0)
    server = threading.Thread(target=emu.serve, kwargs={"max_seconds": 20.0})
    server.start()
    try:
        with socket.create_connection(("127.0.0.1", emu.port), timeout=5) as c:
            f = c.makefile("rb")
            c.sendall(b'{"v":1,"id":1,"cmd":"hello"}\n')
            assert json.loads(f.readline())["session"] == 0  # (it holds the arm)
            t0 = time.monotonic()
            chunk = b"x" * 1024
            with pytest.raises(OSError):  # the emulator hangs up: a reset, a broken pipe
                for _ in range(10_000):
                    c.sendall(chunk)
            reply = json.loads(f.readline())
            assert f.readline() == b""  # then end of file
            assert not emu.clients  # (dropped before its socket was closed)
        assert time.monotonic() - t0 < 5
        assert reply["ok"] is False and reply["id"] is None
        assert reply["error"]["code"] == "BAD_REQUEST"
        assert f"over {H.MAX_REQUEST_BYTES} bytes without a line end" in \
            reply["error"]["message"]
        with socket.create_connection(("127.0.0.1", emu.port), timeout=5) as c:
            f = c.makefile("rb")
            c.sendall(b'{"v":1,"id":2,"cmd":"hello"}\n')
            hello = json.loads(f.readline())
        assert hello["ok"] and hello["session"] == 1  # the arm was let go with the client
    finally:
        emu.stop_flag = True
        server.join(10)
        emu.close()
    assert not server.is_alive()


def test_an_arm_reply_without_a_line_end_is_a_named_arm_link_fault():
    """The rig's arm client read a reply until read_timeout, however long: a server that
    streams bytes without a newline grew its buffer without bound (rescanned whole at every
    recv). Past ArmClient.MAX_REPLY_BYTES it is a garbled reply naming the link, at once."""
    import contextlib
    import socket
    import threading

    from twin.hardware import ArmClient, HardwareError

    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def flood():
        conn, _ = listener.accept()
        with conn:
            conn.recv(4096)
            with contextlib.suppress(OSError):
                for _ in range(64):
                    conn.sendall(b"y" * 8192)
                time.sleep(5)

    server = threading.Thread(target=flood, daemon=True)
    server.start()
    client = ArmClient("127.0.0.1", port, timeout=10.0)
    try:
        t0 = time.monotonic()
        with pytest.raises(HardwareError) as e:
            client.request("status")
        assert time.monotonic() - t0 < 5  # (not the 10 s read timeout)
    finally:
        client.close()
        listener.close()
    assert e.value.code == ports.ErrorCode.ARM_LINK and not e.value.link_down
    assert (f"arm link: garbled reply to `status` (127.0.0.1:{port}): over "
            f"{ArmClient.MAX_REPLY_BYTES} bytes without a line end") in str(e.value), e.value
    assert len(client._buf) <= ArmClient.MAX_REPLY_BYTES  # (dropped, not kept)


# --- what a replay emulator streams -----------------------------------------------------------

def _replay_folder(folder, lengths):
    """A published-format folder of one series per status -3..3, of the given lengths."""
    folder.mkdir()
    lines = []
    for status, length in zip(range(-3, 4), lengths, strict=True):
        rows = "".join(f"{status} {i % 7} {2 * i}\n" for i in range(length))
        (folder / f"s{status + 3}.txt").write_text(rows)
        lines.append(f"s{status + 3}.txt {status}\n")
    (folder / "index.txt").write_text("".join(lines))
    return folder


def test_the_replay_bank_refuses_a_recording_over_twice_the_series_length(tmp_path):
    """A 140-sample recording (a faster sample rate) streamed at the sensor's rate passes the
    host's rate checks, and its model read the first T = 66 samples: refused up front, named."""
    from twin.hil_emulator import EmulatorError, ReplayBackend, replay_choice_rng

    scenario = LoadScenario()
    assert scenario.perception.length == 66
    ok = _replay_folder(tmp_path / "ok", [70, 66, 132, 60, 68, 69, 70])
    backend = ReplayBackend(scenario, ok, 0.0, replay_choice_rng(0))
    assert backend.folder == str(ok.resolve())
    long = _replay_folder(tmp_path / "long", [70, 66, 133, 60, 68, 69, 70])
    with pytest.raises(EmulatorError, match=r"s2.txt: 133 samples, at most 132 accepted \(the "
                                            r"ceiling is twice the series length T = 66 of the "
                                            r"host's model .*default_model: the host's model "
                                            r"reads only the first 66"):
        ReplayBackend(scenario, long, 0.0, replay_choice_rng(0))


def test_the_replay_ceiling_is_the_host_models_length_not_perception_length(tmp_path):
    """The ceiling came from perception.length, the training setting; the host perceives with
    its model at the model's own T (the shipped one's 66). With perception.length: 30 the
    emulator refused every ordinary 68-sample recording (a ceiling of 60); with 100 it passed a
    recording at twice the rate (138 samples) that the host's model read by its first 66, all
    before contact: a false stop, exit 0. Where the model folder cannot be read, the ceiling is
    perception.length's, and the message says so."""
    from twin.hil_emulator import EmulatorError, ReplayBackend, host_model_length

    ordinary = _replay_folder(tmp_path / "ordinary", [68, 66, 132, 60, 68, 69, 75])
    fast = _replay_folder(tmp_path / "fast", [68, 66, 138, 60, 68, 69, 75])
    for length in (30, 100):
        scenario = LoadScenario(data=f"Default:\n  perception: {{length: {length}}}\n",
                                scenario_name="Default")
        assert host_model_length(scenario)[0] == 66
        ReplayBackend(scenario, ordinary, 0.0, None)
        with pytest.raises(EmulatorError, match=r"s2.txt: 138 samples, at most 132 .*T = 66 of "
                                                r"the host's model"):
            ReplayBackend(scenario, fast, 0.0, None)
    # perception.model_dir's own T (its config.json, not its weights, read)
    model = tmp_path / "model"
    model.mkdir()
    (model / "config.json").write_text(json.dumps({"length": 40}))
    scenario = LoadScenario()
    own = dc.replace(scenario, perception=dc.replace(scenario.perception, model_dir=str(model)))
    assert host_model_length(own) == (40, f"the host's model {model}")
    with pytest.raises(EmulatorError, match=r"s2.txt: 132 samples, at most 80 accepted .*T = 40"):
        ReplayBackend(own, ordinary, 0.0, None)
    # a folder without a config: perception.length (66 here), named as the ceiling's source
    (model / "config.json").unlink()
    t, source = host_model_length(own)
    assert t == scenario.perception.length == 66
    assert source.startswith(f"perception.length (model {model} could not be read: ")
    with pytest.raises(EmulatorError, match=r"s2.txt: 138 samples, at most 132 accepted \(the "
                                            r"ceiling is twice the series length T = 66 of "
                                            r"perception.length \(model .* could not be read"):
        ReplayBackend(own, fast, 0.0, None)


def test_the_ready_file_names_the_replay_folder(tmp_path):
    from twin import hil_emulator as emu

    scenario = LoadScenario()
    folder = _replay_folder(tmp_path / "rec", [70] * 7)
    backend = emu.ReplayBackend(scenario, folder, 0.0, emu.replay_choice_rng(0))
    emulator = emu.Emulator(scenario, backend, port=0, serial_link="", seed=0)
    try:
        assert emulator.info()["replay_data"] == str(folder.resolve())
    finally:
        emulator.close()


def test_a_replay_of_training_series_is_named_and_a_replay_of_others_is_not(tmp_path,
                                                                             published_data):
    """`hil run` against a replay emulator: the default folder, offset_sweep, is mostly the
    shipped model's training series, and a run against it said nothing of it."""
    import shutil

    from perception.model import default_model_dir
    from perception.selection import replay_overlap_note

    model = default_model_dir()
    trained = json.loads((model / "split.json").read_text())["train"]
    validation = json.loads((model / "split.json").read_text())["validation"]
    folder = tmp_path / "rec"
    folder.mkdir()
    for name, item in (("t.txt", trained[0]), ("v.txt", validation[0])):
        shutil.copyfile(published_data / item["file"].split("published/", 1)[1],
                        folder / name)
    (folder / "index.txt").write_text(f"t.txt {trained[0]['label']}\n"
                                      f"v.txt {validation[0]['label']}\n")
    note = replay_overlap_note(folder, model, 3)
    assert f"the emulator replays {folder}: 1 of its 2 series are ones the perception model" \
        in note and "optimistic" in note
    (folder / "index.txt").write_text(f"v.txt {validation[0]['label']}\n")
    assert replay_overlap_note(folder, model, 3) == ""
    # a model folder that cannot tell (no split.json of its weights): said to be unknown
    copy = tmp_path / "model"
    shutil.copytree(model, copy)
    (copy / "split.json").unlink()
    note = replay_overlap_note(folder, copy, 3)
    assert "is unknown" in note and "split.json: not found" in note
    full = replay_overlap_note(published_data / "offset_sweep", model, 3)
    assert "of its 360 series are ones the perception model" in full
