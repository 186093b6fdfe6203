"""Full Algorithm 1 episodes on the hardware ports against the emulator (replay and twin)."""

import dataclasses as dc
import json
import time

import numpy as np
import pytest

from twin import ports
from twin.hil_emulator import EmulatorProcess, read_published_folder
from twin.regions import status_of_offset
from twin.scenario import LoadScenario

FAST = ["--rate", "300", "--speed", "5", "--port", "0", "--serial-link", ""]


class NearestSeriesClassifier:
    """1-nearest-neighbour on the first `length` samples of a labelled bank: the controller's
    perception for loop tests (perception accuracy is tested with the TCN elsewhere)."""

    def __init__(self, bank: dict, n: int = 3, length: int = 40):
        self.n, self.length = n, length
        self.x = np.stack([self._fix(s) for k in sorted(bank) for s in bank[k]])
        self.y = np.array([k for k in sorted(bank) for _ in bank[k]])

    def _fix(self, s):
        s = np.asarray(s, dtype=float)
        pad = max(0, self.length - len(s))
        return np.vstack([s, np.repeat(s[-1:], pad, axis=0)])[: self.length]

    def predict(self, batch):
        z = []
        for s in batch:
            # the host's stroke may start a few rest samples before the replayed series
            s = np.asarray(s, dtype=float)
            d = np.min([((self.x - self._fix(s[k:])[None]) ** 2).sum(axis=(1, 2))
                        for k in range(min(8, max(1, len(s) - 1)))], axis=0)
            z.append(int(self.y[int(np.argmin(d))]))
        z = np.array(z)
        probs = np.zeros((len(z), 2 * self.n + 1), dtype=np.float32)
        probs[np.arange(len(z)), z + self.n] = 1.0
        return z, probs


def hil_scenario(info, tmp_path, **hw):
    s = LoadScenario()
    # (min_sample_fraction 0: the FAST emulator streams at 300 Hz, not sensor.sample_rate's
    # 45; the rate checks are tested on scripted strokes in test_hil_station.py.)
    fields = dict(sensor_device=info["serial"], arm_port=int(info["arm_port"]),
                  motion_timeout=1.5, stall_timeout=0.5, log_file=str(tmp_path / "hil.jsonl"),
                  min_sample_fraction=0.0)
    h = dc.replace(s.hardware, **{**fields, **hw})
    return dc.replace(s, hardware=h)


def read_log(path):
    return [json.loads(line) for line in open(path).read().splitlines()]


@pytest.fixture(scope="module")
def replay_classifier(published_data):
    return NearestSeriesClassifier(read_published_folder(published_data / "offset_sweep"))


@pytest.mark.parametrize("variant", ["with_memory", "without_memory"])
def test_replay_hil_episode_ends_in_correct_stop(tmp_path, published_data, replay_classifier,
                                                 variant):
    from twin.episode import format_iteration_table, run_hardware_episode

    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                          "--seed", "3", *FAST], tmp_path) as emu:
        s = hil_scenario(emu.info, tmp_path)
        record = run_hardware_episode(s, variant, classifier=replay_classifier)
        starts = emu.events("stroke_start")
    table = format_iteration_table(record)
    assert record.outcome == "correct_stop", table
    assert record.insertions == len(starts) >= 2
    r = LoadScenario().regions
    s0 = status_of_offset(1.1, r.edges_mm, r.width_mm, r.n)
    assert record.iterations[0].true_status == s0 > 0 and record.iterations[-1].true_status == 0
    assert record.iterations[0].action == 0 and record.iterations[1].action < 0
    assert "correct stop" in table
    log = read_log(tmp_path / "hil.jsonl")
    assert [e["event"] for e in log] == ["start"] + ["iteration"] * record.insertions + ["end"]
    assert log[-1]["outcome"] == "correct_stop"
    # what made it: the versions; no weights to fingerprint for a classifier given as an object
    from twin.provenance import versions

    assert {k: log[0][k] for k in versions()} == versions()
    assert log[0]["model"] == "a given NearestSeriesClassifier"
    assert log[0]["model_sha256"] is None


def test_hardware_episodes_built_once_give_the_records_of_separate_calls(
        tmp_path, published_data, replay_classifier, monkeypatch):
    """run_hardware_episode builds its diagram per call, and pydrake never frees one (Drake
    #22515: ~0.6 MB a call for the process's life). HardwareEpisodes builds it once: two runs
    on it, against an emulator served as another was for two calls (the same seed, offset
    and sessions), give the same records and log lines (but the wall times), its links
    opened and closed per run."""
    from twin import hardware
    from twin.episode import HardwareEpisodes, run_hardware_episode

    def logged(path):  # (the wall clock, and the emulator's port and pty, are no result)
        other = ("wall", "arm", "sensor", "scenario_yaml")
        return [{k: v for k, v in e.items() if k not in other} for e in read_log(path)]

    args = ["--data", published_data / "offset_sweep", "--offset", "1.1", "--seed", "4", *FAST]
    with EmulatorProcess(args, tmp_path / "calls") as emu:
        s = hil_scenario(emu.info, tmp_path, log_file=str(tmp_path / "calls.jsonl"))
        calls = [run_hardware_episode(s, "with_memory", classifier=replay_classifier,
                                      emulator_seed=4) for _ in range(2)]
    real, builds = hardware.MakeHardwareStation, []
    monkeypatch.setattr(hardware, "MakeHardwareStation",
                        lambda *a, **k: builds.append(1) or real(*a, **k))
    with EmulatorProcess(args, tmp_path / "runs") as emu:
        s = hil_scenario(emu.info, tmp_path, log_file=str(tmp_path / "runs.jsonl"))
        episodes = HardwareEpisodes(s, "with_memory", classifier=replay_classifier)
        runs = []
        for _ in range(2):
            runs.append(episodes.run(emulator_seed=4))
            tactile, arm = hardware.hardware_drivers(episodes.station)
            assert not tactile.is_open() and not arm.is_open()  # (closed per run)
    assert len(builds) == 1
    assert [r.emulator_session for r in runs] == [0, 1]
    assert runs[0].outcome == "correct_stop" and runs[0].insertions >= 2
    as_json = [json.dumps(dc.asdict(r), sort_keys=True) for r in runs]
    assert as_json == [json.dumps(dc.asdict(r), sort_keys=True) for r in calls]
    assert logged(tmp_path / "runs.jsonl") == logged(tmp_path / "calls.jsonl")


def test_a_hil_log_through_a_pipe_is_written_whole(tmp_path, published_data, replay_classifier):
    """A pipe (`--log >(jq ...)`, a FIFO) has no position: the check of the last episode's
    last line (tell, seek) failed the run "cannot write (underlying stream is not seekable)"
    before it started. Its lines now arrive as a file's would, replayable."""
    import os
    import threading

    from twin.episode import run_hardware_episode

    read, write = os.pipe()
    got = []
    reader = threading.Thread(target=lambda: got.append(os.fdopen(read, "rb").read()))
    reader.start()  # (the start line alone, the scenario and p(z|s) in it, fills a pipe)
    try:
        with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                              "--seed", "3", *FAST], tmp_path) as emu:
            s = hil_scenario(emu.info, tmp_path, log_file=f"/dev/fd/{write}")
            record = run_hardware_episode(s, "with_memory", classifier=replay_classifier)
    finally:
        os.close(write)
        reader.join(timeout=30)
    log = [json.loads(line) for line in got[0].decode().splitlines()]
    assert record.outcome == "correct_stop", record.fault
    assert [e["event"] for e in log] == ["start"] + ["iteration"] * record.insertions + ["end"]


def test_standard_output_is_no_hil_log():
    """The run's table and --json line would be mixed into the log's JSON lines (`hil run`
    refuses it before anything runs: tests/test_hil_cli.py); the episode refuses it too."""
    from twin.episode import EpisodeLogError, run_hardware_episode

    s = LoadScenario()
    s = dc.replace(s, hardware=dc.replace(s.hardware, sensor_device="/dev/null",
                                          log_file="/dev/stdout"))
    with pytest.raises(EpisodeLogError, match=r"hardware\.log_file /dev/stdout: is this "
                                              r"command's standard output: a hil log is JSON"):
        run_hardware_episode(s, "with_memory",
                             classifier=NearestSeriesClassifier({0: [np.zeros((5, 3))]}))


def test_hil_fault_keeps_the_log_and_a_restart_works(tmp_path, published_data,
                                                     replay_classifier):
    from twin.episode import run_hardware_episode

    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                          "--fault", "nan", "--fault-stroke", "2", *FAST], tmp_path / "a") as emu:
        s = hil_scenario(emu.info, tmp_path)
        record = run_hardware_episode(s, "with_memory", classifier=replay_classifier)
        assert len(emu.events("stroke_start")) == 2  # no insertion after the fault
    assert record.outcome == "fault"
    assert "NaN" in record.fault and "tool lifted" in record.fault
    # the error code's name leads (the README's "a named error code"; rig scripts branch on it)
    assert record.fault.startswith("SENSOR_LINK: tactile sensor: ")
    assert record.insertions == 1
    log = read_log(tmp_path / "hil.jsonl")
    assert [e["event"] for e in log] == ["start", "iteration", "end"]
    assert "NaN" in log[-1]["fault"] and log[-1]["fault"] == record.fault
    # the emulator process killed → restart against a fresh one works
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "-0.6",
                          *FAST], tmp_path / "b") as emu:
        s = hil_scenario(emu.info, tmp_path)
        again = run_hardware_episode(s, "with_memory", classifier=replay_classifier)
    assert again.outcome == "correct_stop"


def test_ctrl_c_mid_episode_lifts_the_tool_and_ends_the_log(tmp_path, published_data,
                                                            replay_classifier, monkeypatch):
    from twin import episode

    real_write = episode._LogWriter.write
    fired = []

    def write(self, obj):  # the user presses Ctrl-C as the first stroke is about to be logged
        if obj.get("event") == "iteration" and not fired:
            fired.append(1)
            raise KeyboardInterrupt
        real_write(self, obj)

    monkeypatch.setattr(episode._LogWriter, "write", write)
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                          *FAST], tmp_path) as emu:
        s = hil_scenario(emu.info, tmp_path)
        with pytest.raises(episode.EpisodeInterrupted) as e:
            episode.run_hardware_episode(s, "with_memory", classifier=replay_classifier)
        assert isinstance(e.value, KeyboardInterrupt) and e.value.record.insertions == 1
        cmds = [e["cmd"] for e in emu.events("cmd")]
    log = read_log(tmp_path / "hil.jsonl")
    assert [e["event"] for e in log] == ["start", "iteration", "end"]
    assert log[-1]["outcome"] == "fault"
    assert "interrupted by the user" in log[-1]["fault"] and "tool lifted" in log[-1]["fault"]
    # The retreat reached the arm: a stop, then a move (to the approach height).
    assert "stop" in cmds and cmds[cmds.index("stop") + 1:].count("move_to") >= 1


def test_hil_without_emulator_is_a_clear_fault(tmp_path):
    from twin.episode import run_hardware_episode

    s = LoadScenario()
    s = dc.replace(s, hardware=dc.replace(s.hardware, sensor_device=str(tmp_path / "nope"),
                                          arm_port=1, read_timeout=0.5))
    record = run_hardware_episode(s, "with_memory",
                                  classifier=NearestSeriesClassifier({0: [np.zeros((5, 3))]}))
    assert record.outcome == "fault"
    assert "cannot" in record.fault and record.insertions == 0
    assert record.fault.split(": ", 1)[0] in ("SENSOR_LINK", "ARM_LINK"), record.fault


@pytest.fixture(scope="module")
def twin_classifier():
    """1-NN on twin strokes at the region centres (the emulator's twin backend is the same
    physics), so the loop test does not depend on a trained model."""
    from twin.regions import region_interval
    from twin.station import run_cycle

    s = LoadScenario()
    r = s.regions
    bank = {k: [run_cycle(s, 0.5 * sum(region_interval(k, r.edges_mm, r.width_mm)),
                          seed=1)["series"].counts] for k in range(-r.n, r.n + 1)}
    return NearestSeriesClassifier(bank, length=65)


@pytest.mark.slow
def test_twin_hil_episode_ends_in_correct_stop(tmp_path, twin_classifier):
    from twin.episode import format_iteration_table, run_hardware_episode
    from twin.regions import region_interval

    r = LoadScenario().regions
    start = 0.5 * sum(region_interval(2, r.edges_mm, r.width_mm))  # middle of R2
    with EmulatorProcess(["--backend", "twin", "--offset", start, "--seed", "2", *FAST],
                         tmp_path, ready_timeout=60) as emu:
        # the default force limit holds: the sensor is calibrated to the recordings' scale
        s = hil_scenario(emu.info, tmp_path, motion_timeout=20.0)
        record = run_hardware_episode(s, "with_memory", classifier=twin_classifier)
    assert record.outcome == "correct_stop", format_iteration_table(record)
    assert record.iterations[0].true_status == 2
    assert record.iterations[-1].true_status == 0


@pytest.mark.slow
def test_any_failure_mid_episode_lifts_the_tool_and_ends_the_log(tmp_path, published_data,
                                                                replay_classifier, monkeypatch):
    """A failure the drivers do not see (here the log's disk filling up as the first stroke is
    logged) raised a traceback with no stop or lift sent and no end line."""
    from twin import episode

    real_write = episode._LogWriter.write
    fired = []

    def write(self, obj):
        if obj.get("event") == "iteration" and not fired:
            fired.append(1)
            raise OSError(28, "No space left on device")
        real_write(self, obj)

    monkeypatch.setattr(episode._LogWriter, "write", write)
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                          *FAST], tmp_path) as emu:
        s = hil_scenario(emu.info, tmp_path)
        record = episode.run_hardware_episode(s, "with_memory", classifier=replay_classifier)
        cmds = [e["cmd"] for e in emu.events("cmd")]
    assert record.outcome == "fault"
    assert "hardware episode failed: OSError: [Errno 28] No space left on device" in record.fault
    assert "tool lifted" in record.fault  # the retreat was confirmed reached
    assert "stop" in cmds and cmds[cmds.index("stop") + 1:].count("move_to") >= 1
    assert read_log(tmp_path / "hil.jsonl")[-1]["event"] == "end"


def test_a_log_that_cannot_be_closed_still_returns_the_record(tmp_path, published_data,
                                                             replay_classifier, monkeypatch,
                                                             capsys):
    """A full disk fails the log's end line and then its close's flush: the close raised a
    traceback over the finished episode (no table, no --json)."""
    from twin import episode

    real_write = episode._LogWriter.write

    def write(self, obj):
        if obj.get("event") == "end":
            raise OSError(28, "No space left on device")
        real_write(self, obj)

    def close(self):
        self._f = None
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(episode._LogWriter, "write", write)
    monkeypatch.setattr(episode._LogWriter, "close", close)
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "0.0",
                          *FAST], tmp_path) as emu:
        s = hil_scenario(emu.info, tmp_path)
        record = episode.run_hardware_episode(s, "with_memory", classifier=replay_classifier)
    assert record.outcome != "fault" and record.insertions >= 1
    err = capsys.readouterr().err
    assert err.count("hil log") == 1 and "cannot write its end" in err, err


def test_signals_are_held_while_an_episode_retreats_and_ends_its_log():
    """The first Ctrl-C ends the run; a second one (during the retreat: it once left the tool
    in the slot) and any during the episode's end are recorded, reported after it. Handlers
    come back as they were, and a SIGINT the process inherited as ignored stays ignored."""
    import os
    import signal

    from twin.cli import Terminated
    from twin.episode import episode_signals

    before = signal.getsignal(signal.SIGINT)
    with episode_signals() as guard:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the Python-level handler runs between bytecodes
                pass
        os.kill(os.getpid(), signal.SIGINT)  # during the retreat: recorded, no raise
        os.kill(os.getpid(), signal.SIGTERM)
        done = True
    assert done and guard.late == [signal.SIGINT, signal.SIGTERM]
    assert signal.getsignal(signal.SIGINT) is before
    with episode_signals() as guard:
        with pytest.raises(Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with episode_signals() as guard:
            guard.record_only()
            os.kill(os.getpid(), signal.SIGINT)
        assert guard.late == [] and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_sigterm_and_a_stop_without_ground_truth_are_named():
    from reliability.records import UNKNOWN_STATUS, IterationRecord
    from twin.cli import Terminated
    from twin.controller import ControllerLog
    from twin.episode import OUTCOME_TEXT, _interruption, _outcome

    assert _interruption(Terminated()) == "terminated (SIGTERM)"
    assert _interruption(KeyboardInterrupt()) == "interrupted by the user"
    # A real rig reports no ground truth: a stop's estimate is always M, so it is unverified,
    # not "correct_stop" (the JSON and the log said correct).
    rows = [IterationRecord(iteration=0, action=0, true_status=UNKNOWN_STATUS,
                            true_offset_mm=float("nan"), perception=0, estimate=0,
                            reliability=0.9995, inserted=-1, stop=True)]
    log = ControllerLog(stopped=True, done=True)
    assert _outcome(log, rows) == ("unverified_stop", "")
    assert "unverified" in OUTCOME_TEXT["unverified_stop"]


@pytest.mark.slow
def test_an_episode_at_its_time_limit_lifts_the_tool(tmp_path, published_data, replay_classifier,
                                                     monkeypatch):
    """An arm that never reports reached while no driver sees a fault (here: a descent given
    no deadline, as a NaN pose once made it) ends at the episode's time limit; that path once
    sent neither stop nor lift, leaving the tool in the slot."""
    from twin import episode, hardware

    real_move = hardware.ArmCycleDriver._move

    def move(self, s, pose, speed, step):
        s = real_move(self, s, pose, speed, step)
        return dc.replace(s, deadline=float("inf")) if step == hardware.DESCEND else s

    monkeypatch.setattr(hardware.ArmCycleDriver, "_move", move)
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                          "--fault", "arm_timeout", "--fault-stroke", "1", *FAST],
                         tmp_path) as emu:
        s = hil_scenario(emu.info, tmp_path, motion_timeout=0.2, read_timeout=0.2)
        s = dc.replace(s, memory=dc.replace(s.memory, max_iterations=1))
        record = episode.run_hardware_episode(s, "with_memory", classifier=replay_classifier)
        cmds = [e["cmd"] for e in emu.events("cmd")]
    assert record.outcome == "fault"
    assert record.fault.startswith("episode not finished within 11 s; ")
    assert "stop" in cmds and cmds[cmds.index("stop") + 1:].count("move_to") >= 1


@pytest.mark.slow
@pytest.mark.parametrize("includes_ascent", [False, True])
def test_twin_emulated_strokes_have_the_simulated_strokes_length_and_zero(tmp_path,
                                                                          includes_ascent):
    """At the sensor's rate the emulated rig's strokes are as long as `scenario_fit` and the
    simulated station say (69-70 samples; 85-86 with the ascent), each zeroed at rest: the
    twin's series already holds the dwell (and the ascent), so streaming it all before the
    descent counted as reached added the driver's own dwell on top (71-72; 106 samples)."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from twin.hardware import MakeHardwareStation, close_hardware
    from twin.scenario_fit import stroke_samples

    yaml = tmp_path / "s.yaml"
    yaml.write_text(f"Default:\n  motion: {{stroke_includes_ascent: "
                    f"{str(includes_ascent).lower()}}}\n")
    s = LoadScenario(filename=yaml)
    lo, hi = stroke_samples(s)
    with EmulatorProcess(["--backend", "twin", "--offset", "1.6", "--seed", "2", "--scenario",
                          yaml, "--port", "0", "--serial-link", ""], tmp_path,
                         ready_timeout=60) as emu:
        h = dc.replace(s.hardware, sensor_device=emu.info["serial"],
                       arm_port=int(emu.info["arm_port"]), motion_timeout=20.0)
        b = DiagramBuilder()
        station = b.AddSystem(MakeHardwareStation(dc.replace(s, hardware=h)))
        cmd = b.AddSystem(ConstantVectorSource([1.0, 0.0]))
        b.Connect(cmd.get_output_port(), station.GetInputPort(ports.ARM_CYCLE_COMMAND))
        sim = Simulator(b.Build())
        sim.set_target_realtime_rate(1.0)
        ctx = station.GetMyContextFromRoot(sim.get_mutable_context())
        try:
            sim.Initialize()
            t0 = time.monotonic()
            while time.monotonic() - t0 < 40:
                sim.AdvanceTo(sim.get_context().get_time() + 0.1)
                status = station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)
                if status[3] != 0 or (status[0] == 1 and status[2] == 0):
                    break
            stroke = station.GetOutputPort(ports.TACTILE_STROKE).Eval(ctx)
        finally:
            close_hardware(station)
    assert status[3] == 0 and stroke.seq == 1, status
    assert lo - 1 <= len(stroke.counts) <= hi + 1, (len(stroke.counts), lo, hi)
    assert np.all(np.abs(stroke.counts[0]) < 15), stroke.counts[0]


def test_a_slow_sensor_open_is_no_pacing_fault(tmp_path, published_data, replay_classifier,
                                               monkeypatch):
    """Drake's pacing clock starts as Initialize begins: the sensor's open (the station's first
    initialization event, before the arm's connect) taking 1.6 s let the paced sim clock catch
    up at once after it, and the arm driver, counting from its own connect, warned "faster
    than real time" of a run paced at 1."""
    import warnings

    import serial

    from twin import hardware
    from twin.episode import run_hardware_episode

    opened = serial.Serial

    def slow_serial(*args, **kwargs):
        time.sleep(1.6)  # (a Bluetooth rfcomm port connects on open)
        return opened(*args, **kwargs)

    monkeypatch.setattr(serial, "Serial", slow_serial)
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                          *FAST], tmp_path) as emu:
        s = hil_scenario(emu.info, tmp_path)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            record = run_hardware_episode(s, "with_memory", classifier=replay_classifier)
    assert record.outcome == "correct_stop"
    assert not [w for w in seen if issubclass(w.category, hardware.PacingWarning)], \
        [str(w.message) for w in seen]
