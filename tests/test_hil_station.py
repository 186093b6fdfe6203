"""The hardware station against the emulator (replay backend): cycles, faults, safety, loopback."""

import dataclasses as dc
import time

import numpy as np
import pytest

from twin import ports
from twin.hardware_config import FAULTS
from twin.regions import status_of_offset
from twin.scenario import LoadScenario, ScenarioError

OFFSET_SWEEP = "offset_sweep"
FAST = ["--rate", "300", "--speed", "5", "--port", "0", "--serial-link", ""]


def hil_scenario(info, **hw):
    # The FAST emulator streams at 300 Hz and moves 5x faster than sensor.sample_rate and the
    # motion say: the sample-rate checks (min_sample_fraction, both ways) are for a sensor at
    # its stated rate, tested on scripted strokes below.
    s = LoadScenario()
    h = dc.replace(s.hardware, sensor_device=info["serial"], arm_port=int(info["arm_port"]),
                   motion_timeout=1.0, stall_timeout=0.3, **{"min_sample_fraction": 0.0, **hw})
    return dc.replace(s, hardware=h)


def run_cycles(scenario, moves, wall_limit=20.0):
    """Drive the hardware station with a scripted list of lateral moves (mm); return results."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder, LeafSystem

    from twin.hardware import MakeHardwareStation, close_hardware, hardware_drivers, hardware_fault

    class Commander(LeafSystem):
        def __init__(self):
            super().__init__()
            self.status = self.DeclareVectorInputPort("status", 4)
            self.DeclareDiscreteState(2)
            self.DeclareVectorOutputPort(
                "cmd", 2, lambda c, o: o.SetFromVector(c.get_discrete_state(0).value()),
                prerequisites_of_calc={self.all_state_ticket()})
            self.DeclarePeriodicDiscreteUpdateEvent(0.01, 0.0, self._DoUpdate)

        def _DoUpdate(self, context, discrete):
            seq, _ = context.get_discrete_state(0).value()
            if self.status.Eval(context)[0] >= seq and int(seq) < len(moves):
                discrete.get_mutable_vector(0).SetFromVector([seq + 1, moves[int(seq)]])

    b = DiagramBuilder()
    station = b.AddSystem(MakeHardwareStation(scenario))
    cmd = b.AddSystem(Commander())
    b.Connect(station.GetOutputPort(ports.ARM_STATUS), cmd.get_input_port(0))
    b.Connect(cmd.get_output_port(0), station.GetInputPort(ports.ARM_CYCLE_COMMAND))
    sim = Simulator(b.Build())
    sim.set_target_realtime_rate(1.0)
    root = sim.get_mutable_context()
    strokes = {}
    t0 = time.monotonic()
    try:
        sim.Initialize()
        while time.monotonic() - t0 < wall_limit:
            sim.AdvanceTo(root.get_time() + 0.05)
            sc = station.GetMyContextFromRoot(root)
            status = station.GetOutputPort(ports.ARM_STATUS).Eval(sc)
            stroke = station.GetOutputPort(ports.TACTILE_STROKE).Eval(sc)
            if stroke.seq:
                strokes[stroke.seq] = stroke.counts.copy()
            if status[3] != 0 or (status[0] == len(moves) and status[2] == 0):
                break
        _, arm = hardware_drivers(station)
        truth = arm.truth(arm.GetMyContextFromRoot(root))
        return {"status": status, "strokes": strokes, "fault": hardware_fault(station, root),
                "truth": truth, "wall": time.monotonic() - t0}
    finally:
        close_hardware(station)


@pytest.fixture
def emulator(tmp_path, published_data):
    from twin.hil_emulator import EmulatorProcess

    procs = []

    def start(*extra, offset=0.9):
        p = EmulatorProcess(["--data", published_data / OFFSET_SWEEP, "--offset", offset,
                             *FAST, *extra], tmp_path / f"emu{len(procs)}", max_seconds=60)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


def test_cycles_stream_zeroed_strokes_and_offset_follows_moves(emulator):
    emu = emulator(offset=0.9)
    out = run_cycles(hil_scenario(emu.info), [0.0, -1.0, -0.5])
    assert out["fault"] == (0, ""), out["fault"]
    assert out["status"][0] == 3
    assert sorted(out["strokes"]) == [1, 2, 3]
    for counts in out["strokes"].values():
        assert counts.shape[0] >= 62 and counts.shape[1] == 3
        # zeroed at the stroke start: the emulator's raw bias (~120, -80, 40) is removed
        assert np.all(np.abs(counts[0]) < 15)
    # hidden offset follows the commanded moves: 0.9 → -0.1 → -0.6 mm
    offsets = {k: v[0] for k, v in out["truth"].items()}
    assert offsets == pytest.approx({1: 0.9, 2: -0.1, 3: -0.6})
    r = LoadScenario().regions
    expected = [status_of_offset(e, r.edges_mm, r.width_mm, r.n) for e in (0.9, -0.1, -0.6)]
    assert [v[1] for v in out["truth"].values()] == expected
    assert expected[0] > 0 and expected[1] == 0
    starts = emu.events("stroke_start")
    assert [e["status"] for e in starts] == expected


FAULT_WORDS = {
    "sensor_drop": ("link dropped", ports.ErrorCode.SENSOR_LINK),
    "sensor_stall": ("stalled", ports.ErrorCode.SENSOR_LINK),
    "garbage": ("non-numeric", ports.ErrorCode.SENSOR_LINK),
    "partial": ("expected 3 numbers", ports.ErrorCode.SENSOR_LINK),
    "nan": ("NaN", ports.ErrorCode.SENSOR_LINK),
    "saturated": ("saturated", ports.ErrorCode.FORCE_LIMIT),
    "force_spike": ("max_force", ports.ErrorCode.FORCE_LIMIT),
    "arm_reject": ("rejected", ports.ErrorCode.COMMAND_REJECTED),
    "arm_timeout": ("in time", ports.ErrorCode.MOTION_TIMEOUT),
}


def test_every_fault_has_a_case():
    assert set(FAULT_WORDS) == set(FAULTS)


@pytest.mark.parametrize("fault", sorted(FAULT_WORDS))
def test_fault_stops_lifts_and_names_itself(emulator, fault):
    emu = emulator("--fault", fault, "--fault-stroke", "2", offset=0.9)
    out = run_cycles(hil_scenario(emu.info), [0.0, -1.0, -0.5])
    word, code = FAULT_WORDS[fault]
    got_code, message = out["fault"]
    assert got_code == code, message
    assert word in message
    assert out["status"][1] == ports.Phase.FAULT
    assert out["wall"] < 10  # bounded wait
    # no further insertion: the faulty stroke is the last one started
    starts = emu.events("stroke_start")
    assert len(starts) == (1 if fault == "arm_reject" else 2)
    # a lift command after the fault, back to the approach height
    moves = [e for e in emu.events("cmd") if e["cmd"] == "move_to"]
    assert moves[-1]["pose"][2] == pytest.approx(LoadScenario().hardware.home_pose[2])
    assert "tool lifted" in message
    assert 1 in out["strokes"] and 2 not in out["strokes"]


def test_emulator_killed_mid_stroke_is_a_bounded_link_fault(emulator):
    import threading

    emu = emulator(offset=0.9)

    def killer():
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(emu.events("stroke_start")) < 2:
            time.sleep(0.01)
        emu.kill()

    th = threading.Thread(target=killer)
    th.start()
    out = run_cycles(hil_scenario(emu.info), [0.0, -1.0, -0.5])
    th.join()
    code, message = out["fault"]
    assert code in (ports.ErrorCode.SENSOR_LINK, ports.ErrorCode.ARM_LINK), message
    assert out["wall"] < 10
    assert sorted(out["strokes"]) == [1]


def test_restart_after_a_fault_works(emulator):
    emu = emulator("--fault", "arm_timeout", "--fault-stroke", "1")
    assert run_cycles(hil_scenario(emu.info), [0.0])["fault"][0] == ports.ErrorCode.MOTION_TIMEOUT
    emu.stop()
    emu2 = emulator(offset=0.0)
    out = run_cycles(hil_scenario(emu2.info), [0.0, 0.5])
    assert out["fault"] == (0, "")
    assert sorted(out["strokes"]) == [1, 2]


def test_a_second_context_takes_the_links_and_the_first_is_refused(emulator):
    """The drivers' serial port and arm link are the station's, shared by its contexts: B's
    Initialize closed and reopened both, and A then ran its cycle over B's connection, its
    record naming a session it no longer used. A context whose connection was replaced is
    refused at its next use of the link; a reset + re-Initialize (SetDefaultContext) takes
    the links back."""
    from pydrake.systems.analysis import Simulator

    from twin.hardware import HardwareError, MakeHardwareStation, close_hardware, hardware_fault

    emu = emulator(offset=0.9)
    station = MakeHardwareStation(hil_scenario(emu.info))
    command = station.GetInputPort(ports.ARM_CYCLE_COMMAND)

    def simulator():
        sim = Simulator(station)
        sim.set_target_realtime_rate(1.0)
        command.FixValue(sim.get_mutable_context(), [0.0, 0.0])
        return sim

    def cycle(sim, seq, wall_limit=10.0):
        """Command cycle `seq` and advance until it completes (or a fault latches)."""
        ctx = sim.get_mutable_context()
        command.FixValue(ctx, [float(seq), 0.0])
        t0 = time.monotonic()
        while time.monotonic() - t0 < wall_limit:
            sim.AdvanceTo(ctx.get_time() + 0.05)
            status = station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)
            if status[3] != 0 or (status[0] >= seq and status[2] == 0):
                break
        return status

    a, b = simulator(), simulator()
    try:
        a.Initialize()
        a.AdvanceTo(0.3)
        b.Initialize()  # (takes the links: the first context is idle, nothing to tell apart)
        with pytest.raises(HardwareError, match=r"_driver: another context opened this link; "
                                                "one live context per hardware station") as e:
            cycle(a, 1)
        assert e.value.code == ports.ErrorCode.SENSOR_LINK  # (the sensor polls first)
        assert emu.events("stroke_start") == []  # A never reached the arm
        assert cycle(b, 1)[0] == 1 and hardware_fault(station, b.get_context()) == (0, "")
        # A reset context opens the links anew and owns them; B is then the stale one.
        ctx = a.get_mutable_context()
        ctx.SetTime(0.0)
        station.SetDefaultContext(ctx)
        a.Initialize()
        assert cycle(a, 1)[0] == 1 and hardware_fault(station, a.get_context()) == (0, "")
        with pytest.raises(HardwareError, match="another context opened this link"):
            cycle(b, 2)
        assert len(emu.events("stroke_start")) == 2
    finally:
        close_hardware(station)


def test_the_arm_driver_refuses_a_context_whose_link_was_replaced(monkeypatch):
    """The arm driver's own check (the sensor's polls first on the station): a stale context
    neither steps nor retreats over the other context's connection; its owner does both."""
    import twin.hardware as hw

    home = list(LoadScenario().hardware.home_pose)
    clients = []

    class FakeArm:
        def __init__(self, *args):
            self.cmds = []
            clients.append(self)

        def request(self, cmd, **fields):
            self.cmds.append(cmd)
            if cmd == "hello":
                return {"ok": True, "protocol": 1, "truth": False, "session": len(clients) - 1}
            if cmd == "status":
                return {"ok": True, "status": {"pose_commanded": home, "pose_measured": home,
                                               "q": [0.0] * 6, "v": [0.0] * 6, "reached": True,
                                               "motion_id": 1, "error": ""}}
            return {"ok": True, "motion_id": 1}

        def close(self):
            pass

    monkeypatch.setattr(hw, "ArmClient", FakeArm)
    driver = hw.ArmCycleDriver(LoadScenario())
    driver.set_name("arm_driver")
    a, b = driver.CreateDefaultContext(), driver.CreateDefaultContext()
    for ctx in (a, b):
        driver.GetInputPort(hw.TACTILE_HEALTH).FixValue(ctx, [0.0, 0.0, 0.0])
        driver.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [0.0, 0.0])

    def step(ctx):
        driver._DoStep(ctx, ctx.get_mutable_state())

    driver._DoConnect(a, a.get_mutable_state())
    step(a)
    driver._DoConnect(b, b.get_mutable_state())  # (closes A's client: one per driver)
    sent = list(clients[1].cmds)
    with pytest.raises(hw.HardwareError, match=r"arm_driver: another context opened this link; "
                                               r"one live context per hardware station \(this "
                                               r"context's open 1, the link's 2") as e:
        step(a)
    assert e.value.code == ports.ErrorCode.ARM_LINK
    assert driver.abort(a).startswith("no retreat: arm_driver: another context opened")
    assert clients[1].cmds == sent  # neither the step nor the retreat reached B's link
    assert driver.emulator_session(b) == 1
    step(b)
    assert clients[1].cmds[len(sent):] == ["status"]
    # A reset context connects anew and owns the link; B is the stale one then.
    driver.SetDefaultContext(a)
    driver._DoConnect(a, a.get_mutable_state())
    step(a)
    with pytest.raises(hw.HardwareError, match="another context opened this link"):
        step(b)
    assert driver.abort(a) == "tool lifted" and clients[2].cmds[-3:] == ["stop", "move_to",
                                                                          "status"]


def test_safety_refuses_large_actions_and_workspace_exits(emulator):
    emu = emulator(offset=0.0)
    out = run_cycles(hil_scenario(emu.info), [2.0])  # 4 regions > n = 3
    assert out["fault"][0] == ports.ErrorCode.COMMAND_REJECTED
    assert "beyond ±3 regions" in out["fault"][1]
    assert emu.events("stroke_start") == []
    emu2 = emulator(offset=0.0)
    tight = hil_scenario(emu2.info, workspace_min=[-0.001, -0.003, -0.003],
                         workspace_max=[0.001, 0.003, 0.02])
    out = run_cycles(tight, [1.0, 1.0])  # second move would reach x = 2 mm
    assert out["fault"][0] == ports.ErrorCode.COMMAND_REJECTED
    assert "outside the workspace" in out["fault"][1]
    assert len(emu2.events("stroke_start")) == 1


def test_emulator_refuses_non_loopback_addresses(tmp_path, published_data):
    from twin.hil_emulator import EmulatorError, check_bind_address

    check_bind_address("127.0.0.1", False)
    check_bind_address("localhost", False)
    with pytest.raises(EmulatorError, match="not a loopback address"):
        check_bind_address("0.0.0.0", False)
    with pytest.raises(EmulatorError, match="allow_remote"):
        check_bind_address("192.0.2.1", False)
    check_bind_address("0.0.0.0", True)  # explicitly configured
    from twin.cli import main

    rc = main(["hil", "emulator", "--data", str(published_data / OFFSET_SWEEP), "--host",
               "0.0.0.0", "--port", "0", "--serial-link", "", "--max-seconds", "1"])
    assert rc == 2


def test_parse_sample_line():
    from twin.hardware import parse_sample_line

    v, why = parse_sample_line(b"5.76 -1.34 -2.78\r")
    assert why == "" and v.tolist() == [5.76, -1.34, -2.78]
    assert parse_sample_line(b"1 2")[0] is None
    assert "non-numeric" in parse_sample_line(b"a b c")[1]
    assert "NaN" in parse_sample_line(b"NaN NaN NaN")[1]
    assert parse_sample_line(b"\xff\xfe 1 2")[0] is None
    assert "non-numeric" in parse_sample_line(b"1_000 2 3")[1]  # float() would take it


def test_protocol_versions_agree():
    from twin import hardware, hil_emulator

    assert hardware.PROTOCOL_VERSION == hil_emulator.PROTOCOL_VERSION


def test_hardware_config_validation_names_fields():
    with pytest.raises(ScenarioError, match="hardware.fault"):
        LoadScenario(data="hardware: {fault: melt}")
    with pytest.raises(ScenarioError, match="hardware.workspace_max"):
        LoadScenario(data="hardware: {workspace_min: [0, 0, 0], workspace_max: [0, 1, 1]}")
    with pytest.raises(ScenarioError, match="hardware.arm_host"):
        LoadScenario(data="hardware: {arm_host: 10.0.0.5}")


def test_joint_limits_are_checked_on_the_measured_joints(emulator):
    emu = emulator(offset=0.0)
    strict = hil_scenario(emu.info, joint_lower=[0.5] * 6, joint_upper=[3.0] * 6)
    out = run_cycles(strict, [0.0])
    assert out["fault"][0] == ports.ErrorCode.COMMAND_REJECTED
    assert "joint 0" in out["fault"][1] and "joint_lower/upper" in out["fault"][1]
    assert emu.events("stroke_start") == []


def test_faults_can_be_injected_over_the_protocol(emulator):
    from twin.hardware import ArmClient, HardwareError

    emu = emulator(offset=0.0)
    client = ArmClient("127.0.0.1", emu.info["arm_port"], 2.0)
    try:
        assert client.request("inject", fault="garbage", stroke=1)["ok"]
        with pytest.raises(HardwareError, match="BAD_REQUEST"):
            client.request("inject", fault="meteor")
    finally:
        client.close()
    out = run_cycles(hil_scenario(emu.info), [0.0])
    assert out["fault"][0] == ports.ErrorCode.SENSOR_LINK
    assert "garbled stream" in out["fault"][1]


def scripted_tactile_driver(yaml: str, rate_checks: bool = False):
    """A tactile driver on a scripted serial line: `stroke(seq, chunks)` runs one stroke over
    three polls (start, running, end), each poll reading one chunk (the first arrived at rest,
    before the stroke); `stroke.between(seq, chunk, at_rest)` is one poll between strokes;
    returns (sensor, context, stroke). Such a stroke lasts microseconds of wall time, so the
    sample-rate checks (hardware.min_sample_fraction) are off unless `rate_checks` (a test
    with its own clock)."""
    from twin.hardware import STROKE_CONTROL, SerialTactileSensor, TactileState

    class FakeSerial:
        def __init__(self, chunks):
            self.chunks = list(chunks)

        def read(self, _n):
            return self.chunks.pop(0) if self.chunks else b""

        def close(self):
            pass

    scenario = LoadScenario(data=yaml)
    if not rate_checks:
        scenario = dc.replace(scenario, hardware=dc.replace(scenario.hardware,
                                                            min_sample_fraction=0.0))
    sensor = SerialTactileSensor(scenario)
    ctx = sensor.CreateDefaultContext()
    # (synced: the script's first chunk starts at a line's start, not mid-line as after a flush)
    ctx.SetAbstractState(0, TactileState(last_sample_wall=time.monotonic(), synced=True))
    control = sensor.GetInputPort(STROKE_CONTROL)

    def stroke(seq, chunks):
        sensor._serial = FakeSerial(chunks)
        for active, at_rest in ((1, 1), (1, 0), (0, 0)):
            control.FixValue(ctx, [float(seq), float(active), 0.0, float(at_rest)])
            sensor._DoPoll(ctx, ctx.get_mutable_state())
        return sensor.GetOutputPort(ports.TACTILE_STROKE).Eval(ctx)

    def between(seq, chunk, at_rest):
        sensor._serial = FakeSerial([chunk])
        control.FixValue(ctx, [float(seq), 0.0, 0.0, float(at_rest)])
        sensor._DoPoll(ctx, ctx.get_mutable_state())

    stroke.between = between
    return sensor, ctx, stroke


def test_a_stroke_before_any_sample_is_zeroed_on_its_first_sample():
    """The tactile driver zeroes each stroke at its start; when no sample has arrived yet the
    first sample of the stroke is the zero (not (0, 0, 0), which kept the raw bias)."""
    _, _, run_stroke = scripted_tactile_driver("hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0}")

    def stroke_of(seq, chunks):
        stroke = run_stroke(seq, chunks)
        assert stroke.seq == seq
        return stroke.counts

    # Stroke 1 starts with no sample seen: zeroed on its first sample; the samples that arrived
    # before the end edge are the stroke's last ones.
    np.testing.assert_allclose(stroke_of(1, [b"", b"120 -80 40\n121 -78 43\n", b"122 -80 40\n"]),
                               [[0, 0, 0], [1, 2, 3], [2, 0, 0]])
    # No rest sample since the last stroke: zeroed on its own first sample too (the latest
    # sample in hand is the last stroke's, taken with the pad pressed).
    np.testing.assert_allclose(stroke_of(2, [b"", b"125 -80 41\n126 -80 41\n"]),
                               [[0, 0, 0], [1, 0, 0]])
    # Samples waiting when a stroke starts arrived before it: rest samples, not part of the
    # stroke; the zero is their mean (as the recordings', over sensor.zero_samples of them).
    np.testing.assert_allclose(stroke_of(3, [b"130 -70 50\n131 -70 50\n", b"133 -70 52\n", b""]),
                               [[2.5, 0, 2]])


def test_the_zero_is_the_mean_of_the_last_zero_samples_rest_samples():
    """The recordings were zeroed on a mean of 50 readings (their values are whole 1/50
    counts); the driver's zero is the mean of the latest `sensor.zero_samples` rest samples,
    a window across strokes (tests/test_hil_qa_serial.py: fewer only while fewer arrived)."""
    _, _, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0}\nsensor: {zero_samples: 2}")
    rest = b"100 0 0\n110 10 -10\n120 20 -20\n"  # only the last two count
    np.testing.assert_allclose(run_stroke(1, [rest, b"125 15 -15\n", b""]).counts, [[10, 0, 0]])
    # The window runs on across the stroke: the latest two are 120 20 -20 (before stroke 1)
    # and 200 0 0 (since its end), never the stroke's own samples.
    np.testing.assert_allclose(run_stroke(2, [b"200 0 0\n", b"210 5 5\n", b""]).counts,
                               [[50, -5, 15]])


def test_the_zero_never_averages_the_samples_of_the_unloading_ascent():
    """After a stroke the pad still presses on the FFC until the tip is out of the slot: those
    samples (the arm not at rest) are not rest samples. Averaged into the next zero (the ~20
    samples between two strokes at 45 Hz, the ascent among them), they shifted every later
    stroke by tens of counts."""
    _, _, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0}")
    assert run_stroke(1, [b"100 0 0\n", b"400 50 20\n", b"500 60 30\n"]).seq == 1
    run_stroke.between(1, b"450 55 25\n300 40 15\n", at_rest=False)  # the dwell, the ascent
    run_stroke.between(1, b"101 1 -1\n99 -1 1\n", at_rest=True)  # back at the approach height
    np.testing.assert_allclose(run_stroke(2, [b"", b"130 10 5\n", b""]).counts, [[30, 10, 5]])
    # Only unloading samples since the last stroke: the zero is still the earlier rest
    # samples' (100 0 0, 101 1 -1, 99 -1 1), none of the unloading ones.
    run_stroke.between(2, b"450 55 25\n", at_rest=False)
    np.testing.assert_allclose(run_stroke(3, [b"", b"102 0 0\n140 5 5\n", b""]).counts,
                               [[2, 0, 0], [40, 5, 5]])


def test_a_tolerated_bad_line_stays_a_sample_at_its_place():
    """With hardware.max_bad_lines, a NaN or garbled line inside a stroke is a NaN sample where
    it came (perception repairs it there, as the loader repairs a file), not dropped: dropped,
    every later sample moved one step earlier and the live reading differed from the same
    series read from a file."""
    import warnings

    from perception.data import RepairWarning
    from perception.system import classify_stroke

    _, _, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0, max_bad_lines: 2}")
    rows = [b"%d %d 0\n" % (100 + 10 * i, i) for i in range(70)]
    rows[20], rows[40] = b"NaN NaN NaN\n", b"7 7\n"
    counts = run_stroke(1, [b"100 0 0\n", b"".join(rows[:35]), b"".join(rows[35:])]).counts
    assert counts.shape == (70, 3)
    assert np.isnan(counts[[20, 40]]).all() and np.isfinite(np.delete(counts, [20, 40], 0)).all()
    np.testing.assert_allclose(counts[21], [210, 21, 0])

    class Linear:  # a stand-in classifier that hands back what it was given
        n, config = 3, None

        def predict(self, series):
            self.seen = np.asarray(series[0])
            return np.array([0]), np.full((1, 7), 1 / 7)

    clf = Linear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        classify_stroke(clf, ports.StrokeSeries(seq=1, counts=counts))
    assert any(issubclass(w.category, RepairWarning) for w in caught)
    np.testing.assert_allclose(clf.seen[:, 0], 10.0 * np.arange(70))  # repaired in place


def test_a_stroke_that_lost_samples_is_a_sensor_fault_not_perceived():
    """A stroke ending with fewer than hardware.min_stroke_samples samples is not published (the
    TCN would read it padded from a few samples) and latches a named SENSOR_LINK fault."""
    from twin.hardware import TACTILE_HEALTH

    rows = b"".join(b"%d 1 2\n" % i for i in range(10))
    sensor, ctx, run_stroke = scripted_tactile_driver("hardware: {min_stroke_samples: 12, "
                                                     "min_stroke_peak_counts: 0}")
    assert run_stroke(1, [b"", rows[:40], rows[40:] + b"10 1 2\n11 1 2\n"]).seq == 1  # 12 kept
    stroke = run_stroke(2, [b"", rows])  # 10 samples: too few
    assert stroke.seq == 1  # the short stroke 2 was not published
    code, _, _ = sensor.GetOutputPort(TACTILE_HEALTH).Eval(ctx)
    assert int(code) == ports.ErrorCode.SENSOR_LINK
    message = sensor.fault_message(ctx)
    assert "stroke 2 recorded 10 samples" in message
    assert "hardware.min_stroke_samples = 12" in message and "not perceived" in message
    with pytest.raises(ScenarioError, match="hardware.min_stroke_samples"):
        LoadScenario(data="hardware: {min_stroke_samples: -1}")


def test_a_slow_stroke_that_lost_samples_is_a_sensor_fault(monkeypatch):
    """Enough samples by count but not for the stroke's duration at sensor.sample_rate (45 Hz):
    every other line lost on a slow stroke is caught."""
    from twin import hardware

    clock = [100.0]

    def monotonic():  # each poll 0.4 s after the last: a stroke of 0.8 s, 36 samples at 45 Hz
        clock[0] += 0.4
        return clock[0]

    monkeypatch.setattr(hardware.time, "monotonic", monotonic)
    rows = b"".join(b"%d 1 2\n" % i for i in range(40))
    sensor, ctx, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0}", rate_checks=True)
    assert run_stroke(1, [b"", rows[:100], rows[100:]]).seq == 1  # 40 of 36: kept
    assert run_stroke(2, [b"", rows[:40], rows[40:90]]).seq == 1  # 14 of 36: not published
    message = sensor.fault_message(ctx)
    assert "stroke 2 recorded 14 samples in 0.80 s, 39% of the 36" in message
    assert "sensor.sample_rate = 45 Hz" in message and "min_sample_fraction = 0.8" in message
    with pytest.raises(ScenarioError, match="hardware.min_sample_fraction"):
        LoadScenario(data="hardware: {min_sample_fraction: 1.5}")


def test_an_emulator_on_a_taken_port_names_it_and_leaves_no_link(tmp_path):
    import socket

    from twin.hil_emulator import Emulator, EmulatorError

    class Backend:
        def close(self):
            pass

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    link = tmp_path / "tty"
    try:
        with pytest.raises(EmulatorError, match=rf"cannot listen on 127.0.0.1:{port} "
                                                r"\(--port / hardware.arm_port\)"):
            Emulator(LoadScenario(), Backend(), port=port, serial_link=str(link))
    finally:
        taken.close()
    assert not link.is_symlink() and not link.exists()


def test_a_stroke_that_saw_no_contact_is_a_sensor_fault_not_perceived():
    """Rest noise (a wrong or unplugged sensor device) would read as M and stop the memory
    falsely: a stroke whose counts stay below hardware.min_stroke_peak_counts is a fault."""
    sensor, ctx, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_sample_fraction: 0}")
    # (the rest 70 -1 2 for both strokes: the zero's window spans them)
    contact = b"".join(b"%d 3 1\n" % (10 * i) for i in range(8))  # peaks at |(-70, 4, -1)|
    assert run_stroke(1, [b"70 -1 2\n", contact, b""]).seq == 1
    noise = b"".join(b"%d -2 3\n" % (i % 3 + 70) for i in range(30))  # rest noise around 70 0 0
    assert run_stroke(2, [b"70 -1 2\n", noise, b""]).seq == 1  # stroke 2 not published
    message = sensor.fault_message(ctx)
    assert "stroke 2 saw no contact: its largest |counts| is 2.4" in message
    assert "hardware.min_stroke_peak_counts = 30" in message and "not perceived" in message
    # A stroke with no sample at all says so (with the count checks off).
    sensor, ctx, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_sample_fraction: 0}")
    assert run_stroke(1, [b"", b"", b""]).seq == 0
    assert "stroke 1 recorded no samples" in sensor.fault_message(ctx)


def test_cr_only_lines_are_samples_and_an_unterminated_stream_is_garbled():
    """A CR-only device's lines are samples; bytes that never end a line (a wrong baud rate)
    are a garbled stream, not "stalled: no sample" while data pours in."""
    sensor, ctx, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0}")
    stroke = run_stroke(1, [b"", b"120 -80 40\r121 -78 43\r\n", b"122 -80 40\r"])
    np.testing.assert_allclose(stroke.counts, [[0, 0, 0], [1, 2, 3], [2, 0, 0]])
    run_stroke(2, [b"", b"\x8f\x13" * 600, b""])
    message = sensor.fault_message(ctx)
    assert "garbled stream: 1200 bytes without a line end" in message, message


def test_the_retreat_waits_for_reached_and_says_what_went_wrong():
    """The retreat after a fault waits for the arm's `reached` (a controller error reported
    meanwhile does not end the wait), and a reply it cannot read is said, never raised (a
    raise there skipped closing the links and the log's end)."""
    from twin.hardware import ArmCycleDriver, ArmState

    scenario = LoadScenario()
    home = list(scenario.hardware.home_pose)

    class FakeArm:
        def __init__(self, status):
            self.status, self.cmds = status, []

        def request(self, cmd, **fields):
            self.cmds.append(cmd)
            if cmd == "move_to":
                return {"motion_id": 7}
            if cmd == "status":
                return {"status": {"pose_commanded": home, "pose_measured": home,
                                   "q": [0.0] * 6, "v": [0.0] * 6, **self.status}}
            return {}

        def close(self):
            pass

    driver = ArmCycleDriver(scenario)
    state = ArmState(pose_measured=tuple(home))
    driver._client = FakeArm({"reached": True, "motion_id": 7, "error": "twin backend failed"})
    assert driver._lift(state) == ""
    assert driver._client.cmds == ["stop", "move_to", "status"]
    driver._client = FakeArm({"reached": True, "motion_id": None})
    assert driver._lift(state).startswith("retreat failed: arm link: malformed status reply")
    driver._client = FakeArm({"reached": False, "motion_id": 7})
    driver._hw = dc.replace(driver._hw, motion_timeout=0.05)
    assert "retreat commanded but not confirmed" in driver._lift(state)

    class Broken(FakeArm):
        def request(self, cmd, **fields):
            raise TypeError("a driver bug")

    driver._client = Broken({})
    assert driver._lift(state) == "retreat failed: TypeError: a driver bug"


def test_an_emulator_names_the_flag_of_a_link_or_journal_it_cannot_write(tmp_path):
    from twin.hil_emulator import Emulator, EmulatorError

    class Backend:
        def close(self):
            pass

    with pytest.raises(EmulatorError, match=r"--serial-link / hardware.sensor_device .*nodir.*"
                                            r"cannot make the link"):
        Emulator(LoadScenario(), Backend(), port=0, serial_link=str(tmp_path / "nodir" / "tty"))
    with pytest.raises(EmulatorError, match=r"--journal .*nodir.*: cannot write"):
        Emulator(LoadScenario(), Backend(), port=0, serial_link="",
                 journal=str(tmp_path / "nodir" / "j.jsonl"))


@pytest.mark.parametrize("existing", [False, True])
def test_an_emulator_on_a_full_disk_names_its_journal(tmp_path, monkeypatch, existing):
    """The journal opened on a full disk, its first line did not go in: `hil emulator: [Errno
    28] No space left on device` (no path) and an empty j.jsonl left behind."""
    import builtins
    import errno

    from twin import hil_emulator as H

    class Backend:
        def close(self):
            pass

    class FullDisk:  # the file opens; no write goes in
        def __init__(self, f):
            self.f = f

        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

        def flush(self):
            pass

        def close(self):
            self.f.close()

    journal = tmp_path / "j.jsonl"
    if existing:
        journal.write_text("")  # the user's own (empty) file: appended to, never removed
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open", lambda file, *a, **k: FullDisk(real_open(file, *a, **k))
                        if str(file) == str(journal) else real_open(file, *a, **k))
    with pytest.raises(H.EmulatorError,
                       match=rf"--journal {journal}: cannot write \(No space left on device\)"):
        H.Emulator(LoadScenario(), Backend(), port=0, journal=str(journal))
    assert journal.exists() == existing
    # a later line the disk cannot take: test_a_full_journal_stops_journalling_not_serving


def test_a_full_journal_stops_journalling_not_serving(tmp_path, capsys):
    """A journal that filled up mid-run (a full disk, `ulimit -f`) made `log` raise, and
    `handle` journals each command before serving it: every later request, `stop` and `hello`
    included, was answered BAD_REQUEST, nothing on stderr. Now one warning names the --journal,
    journalling stops, and the emulator serves on."""
    import errno
    import json

    from twin import hil_emulator as H

    class Backend:
        has_truth = False

        def close(self):
            pass

    class FillsUp:  # takes one line, then the disk is full
        def __init__(self, f):
            self.f, self.lines = f, 0

        def write(self, text):
            if self.lines >= 1:
                raise OSError(errno.ENOSPC, "No space left on device")
            self.lines += 1
            return self.f.write(text)

        def flush(self):
            self.f.flush()

        def close(self):
            self.f.close()

    journal = tmp_path / "j.jsonl"
    emu = H.Emulator(LoadScenario(), Backend(), port=0, journal=str(journal))
    try:
        before = len(journal.read_text().splitlines())  # the start line
        emu._journal = FillsUp(emu._journal)
        replies = [emu._reply(json.dumps({"v": 1, "id": i, "cmd": cmd}).encode())
                   for i, cmd in enumerate(["hello", "hello", "stop", "hello"])]
        assert all(r["ok"] for r in replies), replies
        assert replies[-1]["server"] == "ffc-twin-emulator"
        err = capsys.readouterr().err
        assert err.count("warning") == 1, err
        assert (f"--journal {journal}: cannot write (No space left on device); journalling "
                "stopped") in err
        assert emu._journal is None
        # the line it took went in; none after it
        assert len(journal.read_text().splitlines()) == before + 1
    finally:
        emu.close()


@pytest.mark.parametrize("fails", ["fsync", "replace"])
def test_a_ready_file_that_cannot_be_written_leaves_no_temporary(tmp_path, monkeypatch, fails):
    """write_ready_file wrote a fixed `PATH.tmp`, never removed: a full disk left an empty
    ready.json.tmp beside no ready file."""
    import errno
    import json
    import os

    from twin.hil_emulator import write_ready_file

    ready = tmp_path / "ready.json"
    write_ready_file(ready, {"pid": 1, "serial": "/dev/pts/9"})
    assert json.loads(ready.read_text()) == {"pid": 1, "serial": "/dev/pts/9"}

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, fails, full)
    with pytest.raises(OSError) as e:
        write_ready_file(ready, {"pid": 1, "serial": None})
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(ready)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ready.json"]  # the earlier, whole
    assert json.loads(ready.read_text())["serial"] == "/dev/pts/9"


def test_a_sensor_streaming_faster_than_its_rate_is_a_fault(monkeypatch):
    """The mirror of the lost-samples check: twice the samples sensor.sample_rate gives (another
    firmware rate, each sample sent twice) would put only the stroke's start in the T samples
    the model reads; it is a named fault, not perceived."""
    from twin import hardware

    clock = [100.0]

    def monotonic():  # a stroke of 0.8 s: 36 samples at 45 Hz
        clock[0] += 0.4
        return clock[0]

    monkeypatch.setattr(hardware.time, "monotonic", monotonic)
    rows = [b"%d 1 2\n" % i for i in range(80)]
    sensor, ctx, run_stroke = scripted_tactile_driver(
        "hardware: {min_stroke_samples: 0, min_stroke_peak_counts: 0}", rate_checks=True)
    # 44 of 36: within 1/0.8 of them (and the jitter)
    assert run_stroke(1, [b"", b"".join(rows[:22]), b"".join(rows[22:44])]).seq == 1
    # 80 of 36: not published
    assert run_stroke(2, [b"", b"".join(rows[:40]), b"".join(rows[40:])]).seq == 1
    message = sensor.fault_message(ctx)
    assert "stroke 2 recorded 80 samples in 0.80 s, 222% of the 36" in message
    assert "the sensor streams faster than sensor.sample_rate" in message


class _ScriptedArm:
    """An arm controller on 127.0.0.1 answering each request from a script: a reply dict, the
    bytes to send instead, None (no reply), or "close" (drop the connection)."""

    def __init__(self, script):
        import socket
        import threading

        self.script, self.requests = list(script), []
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        import json

        conn, _ = self.server.accept()
        buf = b""
        with conn:
            while True:
                data = conn.recv(65536)
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    msg = json.loads(line)
                    self.requests.append(msg["cmd"])
                    step = self.script.pop(0) if self.script else {}
                    if step == "close":
                        return
                    if isinstance(step, bytes):
                        conn.sendall(step)
                    elif step is not None:
                        conn.sendall((json.dumps({"id": msg["id"], "ok": True, **step})
                                      + "\n").encode())

    def close(self):
        self.server.close()


@pytest.mark.parametrize("reply, link_down, words", [
    (b"\x00\xff garbage\n", False, "garbled reply to `status`"),
    (None, False, "no reply to `status` within 0.2 s"),
    ("close", True, "arm link lost during `status`"),
])
def test_an_arm_link_fault_lifts_over_a_connection_that_still_stands(reply, link_down, words):
    """A late or garbled reply mid-descent once skipped the retreat as if the link were gone
    ("arm link down, no retreat") and left "descend" the arm's last command; only a closed
    connection has no one to lift the tool."""
    from twin.hardware import ArmClient, ArmCycleDriver, ArmState, HardwareError

    scenario = LoadScenario()
    home = list(scenario.hardware.home_pose)
    status = {"status": {"pose_commanded": home, "pose_measured": home, "q": [0.0] * 6,
                         "v": [0.0] * 6, "reached": True, "motion_id": 1}}
    arm = _ScriptedArm([reply, {}, {"motion_id": 1}, status])
    try:
        driver = ArmCycleDriver(scenario)
        driver._client = ArmClient("127.0.0.1", arm.port, 0.2)
        s = ArmState(pose_measured=tuple(home), motion_id=1)
        with pytest.raises(HardwareError) as e:
            driver._poll(s)
        assert words in str(e.value) and e.value.link_down == link_down
        faulted = driver._on_fault(s, e.value)
        assert faulted.error_code == ports.ErrorCode.ARM_LINK
        if link_down:
            assert faulted.error.endswith("; arm link down, no retreat")
            assert arm.requests == ["status"]
        else:
            assert faulted.error.endswith("; tool lifted")
            assert arm.requests == ["status", "stop", "move_to", "status"]
        assert driver._client is None  # closed after the fault either way
    finally:
        arm.close()


@pytest.mark.parametrize("reply", [b'{"v": 1, "id": 1}\n', b'{"v": 1, "id": 1, "ok": "false"}\n',
                                   b'{"v": 1, "id": 1, "ok": 1}\n'])
def test_a_reply_without_a_boolean_ok_is_garbled_never_done(reply):
    """A reply of the right id with no `ok` (or a string or number for it) is no reply of the
    protocol: a garbled reply on a link that still stands, not an acceptance."""
    from twin.hardware import ArmClient, HardwareError

    arm = _ScriptedArm([reply, {"pong": 1}])
    try:
        client = ArmClient("127.0.0.1", arm.port, 2.0)
        with pytest.raises(HardwareError, match="garbled reply to `status`.*no boolean `ok`") as e:
            client.request("status")
        assert e.value.code == ports.ErrorCode.ARM_LINK and not e.value.link_down
        assert client.request("ping")["pong"] == 1  # the connection still stands
        client.close()
    finally:
        arm.close()


def test_a_non_finite_pose_is_a_malformed_status_and_the_last_pose_stands():
    """A NaN in pose_measured once made the motion deadline NaN (never passed: the episode
    ran to its time limit) and the retreat's target NaN (refused)."""
    from twin.hardware import ArmCycleDriver, ArmState, HardwareError

    scenario = LoadScenario()
    home = list(scenario.hardware.home_pose)
    bad = list(home)
    bad[1] = float("nan")

    class FakeArm:
        def request(self, cmd, **fields):
            return {"status": {"pose_commanded": home, "pose_measured": bad, "q": [0.0] * 6,
                               "v": [0.0] * 6}}

    driver = ArmCycleDriver(scenario)
    driver._client = FakeArm()
    s = ArmState(pose_measured=tuple(home))
    with pytest.raises(HardwareError, match="malformed status reply .*non-finite pose"):
        driver._poll(s)
    assert s.pose_measured == tuple(home)


def test_an_emulator_never_takes_over_a_live_link(tmp_path):
    """A second emulator with the same --serial-link once replaced the first one's link and
    deleted it on exit, while the first kept serving."""
    from twin.hil_emulator import Emulator, EmulatorError

    class Backend:
        def close(self):
            pass

    link = tmp_path / "tty"
    first = Emulator(LoadScenario(), Backend(), port=0, serial_link=str(link))
    try:
        target = link.resolve()
        with pytest.raises(EmulatorError, match=r"tty is in use \(it leads to /dev/"):
            Emulator(LoadScenario(), Backend(), port=0, serial_link=str(link))
        assert link.resolve() == target
    finally:
        first.close()
    assert not link.is_symlink()
    # A dead emulator's link (its pty gone) is replaced, and the new one removes only its own.
    link.symlink_to(tmp_path / "gone")
    second = Emulator(LoadScenario(), Backend(), port=0, serial_link=str(link))
    link.unlink()
    link.symlink_to(tmp_path / "someone-else")
    second.close()
    assert link.is_symlink()


def test_a_dead_emulators_link_is_replaced_though_its_pty_number_lives_again(tmp_path):
    """Linux reuses a freed /dev/pts number: a link left by a killed emulator usually leads to
    a live pty again (this emulator's own, or a terminal's), and was refused as "another
    emulator's sensor" until removed by hand."""
    import json
    import os
    import subprocess
    import sys

    from twin.hil_emulator import Emulator, EmulatorError

    class Backend:
        def close(self):
            pass

    link = tmp_path / "tty"
    # Its pty closed before the new emulator opens one: the number comes back to it.
    m, s = os.openpty()
    link.symlink_to(os.ttyname(s))
    os.close(m), os.close(s)
    emu = Emulator(LoadScenario(), Backend(), port=0, serial_link=str(link))
    try:
        assert os.readlink(link) == emu.serial_path
        owner = json.loads((tmp_path / "tty.owner").read_text())
        assert owner == {"pid": os.getpid(), "serial": emu.serial_path}
    finally:
        emu.close()
    assert not link.is_symlink() and not (tmp_path / "tty.owner").exists()
    # Its pty taken by someone else meanwhile, its owner record naming a process gone.
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    m, s = os.openpty()
    try:
        link.symlink_to(os.ttyname(s))
        (tmp_path / "tty.owner").write_text(json.dumps({"pid": gone.pid,
                                                        "serial": os.ttyname(s)}))
        emu = Emulator(LoadScenario(), Backend(), port=0, serial_link=str(link))
        emu.close()
        # A live pty with no record at all (a link made by hand): refused, saying what to do.
        link.symlink_to(os.ttyname(s))
        with pytest.raises(EmulatorError, match=r"no record of an emulator that made it: if "
                                                r"no emulator runs, remove .*tty"):
            Emulator(LoadScenario(), Backend(), port=0, serial_link=str(link))
    finally:
        os.close(m), os.close(s)


def test_the_hardware_station_validates_its_scenario():
    from twin.station import MakeStation

    s = LoadScenario()
    bad = dc.replace(s, hardware=dc.replace(s.hardware, update_period=float("nan")))
    with pytest.raises(ScenarioError, match="hardware.update_period"):
        MakeStation(bad, hardware=True)
