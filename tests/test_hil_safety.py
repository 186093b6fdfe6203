"""hil safety after crashes and between runs: homing out of the slot, one run per sensor and
per log, refused runs leaving no files, and an emulator whose sensor is gone."""

import dataclasses as dc
import fcntl
import json
import math
import os
import socket
import time

import numpy as np
import pytest

from twin import ports
from twin.cli import main
from twin.scenario import LoadScenario

FAST = ["--rate", "300", "--speed", "5", "--port", "0"]


@pytest.fixture(autouse=True)
def _no_link_left_open():
    """Each test closes the hardware links it opened: one left open is an "earlier station of
    this process" to every later test's sensor or arm (they failed or passed by test order).
    Closes what is left and fails the test that left it."""
    from twin.hardware import close_open_hardware

    close_open_hardware()  # (links an earlier test file left open are not this test's)
    yield
    assert close_open_hardware() == 0, "this test left hardware links open"


# --- homing from the slot: a vertical retreat first -----------------------------------------

class _RecordingArm:
    """An arm controller that records every request (with its fields) and reports `pose` as
    measured, `reached` for the last motion it started."""

    def __init__(self, pose):
        self.pose = list(pose)
        self.requests = []
        self.motion_id = 0

    def request(self, cmd, **fields):
        self.requests.append((cmd, fields))
        if cmd == "hello":
            return {"ok": True, "protocol": 1, "truth": False}
        if cmd == "move_to":
            self.motion_id += 1
            self.pose = list(fields["pose"])  # (reached at once)
            return {"ok": True, "motion_id": self.motion_id}
        if cmd == "status":
            return {"ok": True, "status": {
                "motion_id": self.motion_id, "reached": True, "pose_commanded": self.pose,
                "pose_measured": self.pose, "q": [0.0] * 6, "v": [0.0] * 6, "error": ""}}
        return {"ok": True}

    def close(self):
        pass

    def moves(self):
        return [(f["pose"], f["speed"]) for c, f in self.requests if c == "move_to"]


def _home_from(monkeypatch, pose, steps=5):
    """Connect an ArmCycleDriver to a _RecordingArm whose tool stands at `pose`, then step it
    until it is idle, and close it; the arm."""
    import twin.hardware as hw

    s = LoadScenario()
    arm = _RecordingArm(pose)
    monkeypatch.setattr(hw, "ArmClient", lambda *a: arm)
    driver = hw.ArmCycleDriver(s)
    ctx = driver.CreateDefaultContext()
    driver.GetInputPort(hw.TACTILE_HEALTH).FixValue(ctx, [0.0, 0.0, 0.0])
    driver.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])
    try:
        driver._DoConnect(ctx, ctx.get_mutable_state())
        for _ in range(steps):
            driver._DoStep(ctx, ctx.get_mutable_state())
        st = driver._get(ctx)
    finally:
        # (left open, it stayed in twin.hardware's open links: a later test's arm was told an
        # earlier station of this process holds it)
        driver.close()
    assert st.error_code == ports.ErrorCode.OK, st.error
    assert st.step == hw.IDLE
    return s, arm


def test_homing_from_the_slot_retreats_vertically_before_it_translates(monkeypatch):
    """A run killed mid-stroke left the tool in the slot (x = -1 mm, z = -1.722 mm); the next
    run's homing moved x and z together, dragging the FFC sideways through the housing."""
    s = LoadScenario()
    home = list(s.hardware.home_pose)
    bottom = home[2] - s.motion.approach_height - s.motion.insert_depth
    in_slot = [-0.001, 0.0, bottom, *home[3:]]
    _, arm = _home_from(monkeypatch, in_slot)
    moves = arm.moves()
    assert len(moves) == 2, moves
    (lift, lift_speed), (across, across_speed) = moves
    # first straight up where it stands, at the ascent's speed ...
    assert lift[:2] == in_slot[:2] and math.isclose(lift[2], home[2]), lift
    assert lift_speed == s.motion.ascend_speed
    # ... then across to home, at the home height all the way
    assert np.allclose(across, home) and across_speed == s.motion.translate_speed


def test_homing_from_the_home_height_is_one_move(monkeypatch):
    s = LoadScenario()
    home = list(s.hardware.home_pose)
    _, arm = _home_from(monkeypatch, [0.001, 0.0, home[2], *home[3:]])
    assert [np.allclose(p, home) for p, _ in arm.moves()] == [True]


def test_an_abort_before_the_state_knows_the_pose_measures_it_first(monkeypatch):
    """Interrupted inside the connection (its homing move sent, the state not yet set), the
    retreat took the default pose's x and orientation (zeros): a diagonal move from the slot."""
    import twin.hardware as hw

    s = LoadScenario()
    home = list(s.hardware.home_pose)
    bottom = home[2] - s.motion.approach_height - s.motion.insert_depth
    in_slot = [-0.001, 0.0, bottom, *home[3:]]
    arm = _RecordingArm(in_slot)
    monkeypatch.setattr(hw, "ArmClient", lambda *a: arm)
    driver = hw.ArmCycleDriver(s)
    ctx = driver.CreateDefaultContext()
    driver._client = arm  # (connected; the state still the default, never polled)
    assert driver.abort(ctx) == "tool lifted"
    (lift, speed), = arm.moves()
    assert lift[:2] == in_slot[:2] and lift[3:] == in_slot[3:] and math.isclose(lift[2], home[2])
    assert speed == s.motion.ascend_speed


def test_the_emulated_tool_left_in_the_slot_is_lifted_before_homing(tmp_path, published_data):
    """The same against the emulator: its journal's motions after a client left the tool at
    the bottom of a stroke 1 mm off home."""
    from pydrake.systems.analysis import Simulator

    from twin.hardware import MakeHardwareStation, close_hardware, hardware_fault
    from twin.hil_emulator import EmulatorProcess

    s = LoadScenario()
    home = list(s.hardware.home_pose)
    bottom = home[2] - s.motion.approach_height - s.motion.insert_depth
    with EmulatorProcess(["--data", published_data / "offset_sweep", *FAST, "--serial-link",
                          ""], tmp_path, max_seconds=60) as emu:
        with _Client(emu.info) as c:
            c.move([-0.001, 0.0, home[2], *home[3:]])
            c.move([-0.001, 0.0, bottom, *home[3:]])  # (a stroke: the series streams)
        h = dc.replace(s.hardware, sensor_device=emu.info["serial"],
                       arm_port=int(emu.info["arm_port"]), motion_timeout=2.0,
                       stall_timeout=0.5, min_sample_fraction=0.0)
        station = MakeHardwareStation(dc.replace(s, hardware=h))
        sim = Simulator(station)
        root = sim.get_mutable_context()
        station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(root, [0.0, 0.0])
        try:
            sim.Initialize()
            t0 = time.monotonic()
            while time.monotonic() - t0 < 20:
                sim.AdvanceTo(root.get_time() + 0.05)
                status = station.GetOutputPort(ports.ARM_STATUS).Eval(root)
                if status[2] == 0 or status[3] != 0:
                    break
            assert hardware_fault(station, root) == (0, ""), hardware_fault(station, root)
            assert status[2] == 0  # idle: homed
        finally:
            close_hardware(station)
        moves = [e["pose"] for e in emu.events("cmd") if e["cmd"] == "move_to"][2:]
    assert len(moves) == 2, moves
    assert moves[0][0] == -0.001 and math.isclose(moves[0][2], home[2]), moves[0]
    assert np.allclose(moves[1], home), moves[1]


class _Client:
    """A raw protocol client of an emulator."""

    def __init__(self, info):
        self._sock = socket.create_connection((info["host"], info["arm_port"]), timeout=5)
        self._f = self._sock.makefile("rwb")
        self._id = 0
        assert self.request("hello", client="test")["ok"]

    def request(self, cmd, **fields):
        self._id += 1
        self._f.write((json.dumps({"v": 1, "id": self._id, "cmd": cmd, **fields}) + "\n")
                      .encode())
        self._f.flush()
        return json.loads(self._f.readline())

    def move(self, pose, speed=0.05, wait=10.0):
        reply = self.request("move_to", pose=pose, speed=speed)
        assert reply["ok"], reply
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            st = self.request("status")["status"]
            if st["reached"] and st["motion_id"] == reply["motion_id"]:
                return
            time.sleep(0.01)
        raise AssertionError(f"move to {pose} not reached in {wait} s")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()
        self._sock.close()


# --- one run per sensor and per log ----------------------------------------------------------

def test_a_sensor_another_run_holds_is_a_named_sensor_link_error():
    """A second `hil run` on the same emulator shared its sensor with the first: both faulted
    later with misleading arm errors (COMMAND_REJECTED busy, MOTION_TIMEOUT)."""
    import subprocess
    import sys

    from twin.hardware import HardwareError, SerialTactileSensor

    master, slave = os.openpty()
    dev = os.ttyname(slave)
    s = LoadScenario()
    s = dc.replace(s, hardware=dc.replace(s.hardware, sensor_device=dev))
    sensor = SerialTactileSensor(s)
    holder = subprocess.Popen(  # another process holding it as pyserial's exclusive open does
        [sys.executable, "-c", "import fcntl, os, sys\n"
         f"fd = os.open({dev!r}, os.O_RDWR | os.O_NOCTTY)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
         "print('locked', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "locked\n"
        ctx = sensor.CreateDefaultContext()
        with pytest.raises(HardwareError) as e:
            sensor._DoOpen(ctx, ctx.get_mutable_state())
        assert e.value.code == ports.ErrorCode.SENSOR_LINK
        assert f"{dev} is in use: another process holds it" in str(e.value)
        assert "another `ffc-twin hil run`" in str(e.value), str(e.value)
        holder.communicate("")  # released with the other run: the next one opens it
        sensor._DoOpen(ctx, ctx.get_mutable_state())
    finally:
        if holder.poll() is None:
            holder.kill()
        sensor.close()
        os.close(master), os.close(slave)


def test_a_sensor_an_earlier_station_of_this_process_holds_is_named_so():
    """A notebook cell re-run after a Ctrl-C whose station was never closed was told the
    sensor is held by "another process (likely another `ffc-twin hil run`)": the holder was
    its own process (flock is per open). The error now says so and how to free it, and
    `close_open_hardware` frees a link whose station is out of reach."""
    from twin.hardware import HardwareError, SerialTactileSensor, close_open_hardware

    master, slave = os.openpty()
    s = LoadScenario()
    s = dc.replace(s, hardware=dc.replace(s.hardware, sensor_device=os.ttyname(slave)))
    first, second = SerialTactileSensor(s), SerialTactileSensor(s)
    try:
        ctx = first.CreateDefaultContext()
        first._DoOpen(ctx, ctx.get_mutable_state())
        ctx2 = second.CreateDefaultContext()
        with pytest.raises(HardwareError) as e:
            second._DoOpen(ctx2, ctx2.get_mutable_state())
        assert e.value.code == ports.ErrorCode.SENSOR_LINK
        message = str(e.value)
        assert f"{os.ttyname(slave)} is in use: an earlier hardware station in this process " \
               "holds it" in message, message
        assert "another process" not in message and "close_hardware(station)" in message
        assert "twin.hardware.close_open_hardware()" in message
        assert close_open_hardware() >= 1 and not first.is_open()  # the earlier one's link
        second._DoOpen(ctx2, ctx2.get_mutable_state())
        assert second.is_open()
    finally:
        first.close(), second.close()
        os.close(master), os.close(slave)


def test_an_arm_an_earlier_station_of_this_process_holds_is_named_so(monkeypatch):
    """The emulator answers a second arm client IN_USE; where the first client is an earlier
    station of this process (never closed), the error says so and how to free it."""
    import twin.hardware as hw

    class Busy:
        def request(self, cmd, **fields):
            raise hw.HardwareError(ports.ErrorCode.COMMAND_REJECTED,
                                   f"arm rejected `{cmd}`: IN_USE: another client "
                                   "(127.0.0.1:40000) holds the arm")

        def close(self):
            pass

    earlier, later = hw.ArmCycleDriver(LoadScenario()), hw.ArmCycleDriver(LoadScenario())
    monkeypatch.setattr(hw, "ArmClient", lambda *a: Busy())
    try:
        ctx = later.CreateDefaultContext()
        with pytest.raises(hw.HardwareError) as e:  # (no earlier station of this process)
            later._DoConnect(ctx, ctx.get_mutable_state())
        assert "in this process" not in str(e.value)
        earlier._client = Busy()  # its connection, never closed
        hw._OPEN_DRIVERS.add(earlier)
        with pytest.raises(hw.HardwareError) as e:
            later._DoConnect(ctx, ctx.get_mutable_state())
        assert e.value.code == ports.ErrorCode.COMMAND_REJECTED
        assert str(e.value).startswith("arm rejected `hello`: IN_USE: another client")
        assert "an earlier hardware station in this process holds it" in str(e.value)
    finally:
        earlier.close(), later.close()
    assert not earlier.is_open() and earlier not in hw._OPEN_DRIVERS


def _hold(path):
    f = open(path, "a")  # noqa: SIM115
    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    return f


def test_hil_run_refuses_a_log_another_run_is_writing(tmp_path, capsys):
    """Two episodes interleaved in one log made a log `reliability replay` refuses."""
    log = tmp_path / "shared.jsonl"
    log.write_text('{"event": "start"}\n')
    with _hold(log):
        assert main(["hil", "run", "--log", str(log)]) == 2
        err = capsys.readouterr().err
        assert f"--log / hardware.log_file {log}: locked by another process" in err, err
        assert "another `ffc-twin hil run`" in err
    assert log.read_text() == '{"event": "start"}\n'  # untouched


def test_the_episode_takes_the_log_lock_itself(tmp_path):
    """The CLI's look is before the model loads; the episode's own lock is the one that holds
    (a second run may start in between)."""
    from twin.episode import EpisodeLogError, run_hardware_episode

    log = tmp_path / "shared.jsonl"
    log.write_text("")
    s = LoadScenario()
    s = dc.replace(s, hardware=dc.replace(s.hardware, log_file=str(log), arm_port=1))
    with _hold(log), pytest.raises(EpisodeLogError, match="locked by another process"):
        run_hardware_episode(s, "with_memory", classifier=_NoClassifier())
    assert log.read_text() == ""


class _NoClassifier:
    n = 3  # regions.n

    def predict(self, batch):  # (never called: the episode is refused before any stroke)
        raise AssertionError("no stroke expected")


# --- a refused run leaves no files -----------------------------------------------------------

@pytest.mark.parametrize("failure, rc", [("model", 2), ("interrupt", 130)])
def test_a_refused_hil_run_leaves_no_log_and_no_folders(tmp_path, monkeypatch, failure, rc):
    """A model folder not found, or Ctrl-C during the model load, left an empty log and the
    folders made for it."""
    from perception import selection
    from perception.model import ModelError

    def model_dir_for(*a, **k):
        if failure == "model":
            raise ModelError("model folder /nowhere not found")
        raise KeyboardInterrupt

    monkeypatch.setattr(selection, "model_dir_for", model_dir_for)
    assert main(["hil", "run", "--sensor-device", "/dev/null", "--log",
                 str(tmp_path / "new" / "deeper" / "log.jsonl")]) == rc
    assert list(tmp_path.iterdir()) == []


def test_the_episodes_log_writer_makes_the_log_folders(tmp_path):
    from twin.episode import _LogWriter

    path = tmp_path / "new" / "deeper" / "log.jsonl"
    w = _LogWriter(str(path))
    w.write({"event": "start"})
    w.close()
    assert path.read_text() == '{"event": "start"}\n'


# --- an emulator whose sensor is gone --------------------------------------------------------

def test_a_dropped_sensor_is_no_longer_advertised_and_refuses_descents(tmp_path,
                                                                        published_data):
    """After sensor_drop the emulator's ready file and --serial-link still named the closed
    pty: its number, reused, led a later `hil run` into another process's terminal (and a
    MOTION_TIMEOUT: the descent never reached without a sensor to stream its series)."""
    from twin.cli_common import CliError
    from twin.cmd_hil import _read_ready_file
    from twin.hil_emulator import EmulatorProcess

    s = LoadScenario()
    home = list(s.hardware.home_pose)
    bottom = home[2] - s.motion.approach_height - s.motion.insert_depth
    link = tmp_path / "tactile"
    with EmulatorProcess(["--data", published_data / "offset_sweep", *FAST, "--serial-link",
                          str(link), "--fault", "sensor_drop", "--fault-stroke", "1"],
                         tmp_path / "emu", max_seconds=60) as emu:
        assert json.loads(emu.ready_file.read_text())["serial"] == emu.info["serial"]
        assert link.is_symlink()
        with _Client(emu.info) as c:
            assert c.request("move_to", pose=[0.0, 0.0, bottom, *home[3:]], speed=0.05)["ok"]
            deadline = time.monotonic() + 10
            while json.loads(emu.ready_file.read_text())["serial"] is not None:
                assert time.monotonic() < deadline, "the ready file still names the pty"
                time.sleep(0.05)
            assert not link.is_symlink() and not (tmp_path / "tactile.owner").exists()
            with pytest.raises(CliError, match="its emulator's tactile sensor is gone"):
                _read_ready_file(emu.ready_file)
            assert c.request("stop")["ok"]
            c.move(home)
            reply = c.request("move_to", pose=[0.0, 0.0, bottom, *home[3:]], speed=0.05)
        assert not reply["ok"] and reply["error"]["code"] == "REJECTED", reply
        assert "the tactile sensor is gone" in reply["error"]["message"]
        assert [e["why"] for e in emu.events("sensor_gone")] == \
            ["injected fault sensor_drop at stroke 1"]


def test_the_emulator_serves_one_arm_controller_at_a_time(tmp_path, published_data):
    """A second client's moves interleaved with the first's (one arm, two cycles): it is
    refused from its hello (IN_USE, naming the holder) until the first has hung up."""
    from twin.hil_emulator import EmulatorProcess

    with EmulatorProcess(["--data", published_data / "offset_sweep", *FAST, "--serial-link",
                          ""], tmp_path, max_seconds=60) as emu:
        first = _Client(emu.info)
        try:
            second = socket.create_connection((emu.info["host"], emu.info["arm_port"]),
                                              timeout=5)
            with second, second.makefile("rwb") as f:
                for rid, cmd in ((7, "hello"), (8, "status")):
                    f.write((json.dumps({"v": 1, "id": rid, "cmd": cmd}) + "\n").encode())
                    f.flush()
                    reply = json.loads(f.readline())
                    assert reply["id"] == rid and not reply["ok"], reply
                    assert reply["error"]["code"] == "IN_USE", reply
                    assert "holds the arm: one controller at a time" in \
                        reply["error"]["message"]
            assert first.request("status")["ok"]  # the holder is served throughout
        finally:
            first.__exit__()
        with _Client(emu.info) as again:  # the next run, right after the first hung up
            assert again.request("status")["ok"]
    assert [e["event"] for e in emu.events("refused_client")] == ["refused_client"] * 2


def test_the_sensors_stroke_output_cannot_edit_the_drivers_state():
    """`tactile.stroke` was the state's own StrokeSeries with writeable counts: a reader that
    edited its input in place edited the driver's state."""
    from twin.hardware import SerialTactileSensor, TactileState
    from twin.ports import TACTILE_STROKE, StrokeSeries

    s = SerialTactileSensor(LoadScenario())
    ctx = s.CreateDefaultContext()
    ctx.get_mutable_abstract_state(0).set_value(
        TactileState(stroke=StrokeSeries(seq=1, counts=np.zeros((3, 3)))))
    out = s.GetOutputPort(TACTILE_STROKE).Eval(ctx)
    assert out.seq == 1 and out.counts.shape == (3, 3)
    with pytest.raises(ValueError, match="read-only"):
        out.counts[0, 0] = 99.0
    assert ctx.get_abstract_state(0).get_value().stroke.counts[0, 0] == 0.0


def _published_like(folder, series):
    folder.mkdir()
    for k, (_label, text) in enumerate(series):
        (folder / f"s{k}.txt").write_text(text)
    (folder / "index.txt").write_text("".join(f"s{k}.txt {label}\n"
                                              for k, (label, _) in enumerate(series)))
    return folder


def test_the_replay_emulator_reads_recordings_by_the_loaders_policy(tmp_path):
    """The replay backend left a glitched recording (a NaN sample) out in silence — a label
    whose every file had one was 'no series for status' naming no file — and took series of
    any length, streaming strokes the host then faulted as lost samples."""
    from perception.data import RepairWarning
    from twin.hil_emulator import EmulatorError, ReplayBackend

    s = LoadScenario()
    good = "".join(f"{k} {k} {k}\n" for k in range(70))
    glitch = good.replace("5 5 5\n", "NaN NaN NaN\n")
    folder = _published_like(tmp_path / "a", [(z, glitch if z == 0 else good)
                                              for z in range(-3, 4)])
    with pytest.warns(RepairWarning, match=r"s3.txt: repaired 1 NaN/inf sample\(s\) by "
                                           r"interpolation \(lines 6\)"):
        backend = ReplayBackend(s, folder, 0.0, np.random.default_rng(0))
    np.testing.assert_allclose(backend.stroke(0.0)[5], [5, 5, 5])  # repaired, streamed
    short = "".join(f"{k} {k} {k}\n" for k in range(10))
    folder = _published_like(tmp_path / "b", [(z, short if z == 1 else good)
                                              for z in range(-3, 4)])
    with pytest.raises(EmulatorError, match=r"s4.txt: 10 samples, need at least 58 "
                                            r"\(hardware.min_stroke_samples: the host faults a "
                                            r"shorter stroke\) \(listed in .*index.txt:5\)"):
        ReplayBackend(s, folder, 0.0, np.random.default_rng(0))
