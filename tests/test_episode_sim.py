"""One closed-loop episode in one Drake diagram: station + sensor + sequencer + perception +
memory, ended by the controller's stop (ReachedTermination)."""

import math

import numpy as np
import pytest
from readme_example import flipped_to_rig, readme_python_block, run_script

from twin.scenario import LoadScenario


def region_centres(scenario) -> dict:
    """{status: offset (mm)} at the middle of each region of the scenario."""
    from twin.regions import region_interval

    r = scenario.regions
    return {k: 0.5 * sum(region_interval(k, r.edges_mm, r.width_mm)) for k in range(-r.n, r.n + 1)}


class NearestStrokeClassifier:
    """1-nearest-neighbour on twin strokes at the region centres: a perception that suits the
    twin's sensor without a trained model (the TCN's accuracy is tested elsewhere)."""

    n = 3

    def __init__(self, bank: dict, length: int = 65):
        self.length = length
        self.x = np.stack([self._fix(bank[k]) for k in sorted(bank)])
        self.y = np.array(sorted(bank))

    def _fix(self, s):
        s = np.asarray(s, dtype=float)
        pad = max(0, self.length - len(s))
        return np.vstack([s, np.repeat(s[-1:], pad, axis=0)])[: self.length]

    def predict(self, batch):
        z = np.array([int(self.y[int(np.argmin(((self.x - self._fix(s)[None]) ** 2)
                                                .sum(axis=(1, 2))))]) for s in batch])
        p = np.zeros((len(z), 7), dtype=np.float32)
        p[np.arange(len(z)), z + 3] = 1.0
        return z, p


class Always:
    n = 3

    def __init__(self, z):
        self.z = z

    def predict(self, batch):
        p = np.zeros((len(batch), 7), dtype=np.float32)
        p[:, self.z + 3] = 1.0
        return np.full(len(batch), self.z), p


@pytest.fixture(scope="module")
def classifier():
    from twin.station import run_cycle

    s = LoadScenario()
    return NearestStrokeClassifier({k: run_cycle(s, off, seed=1)["series"].counts
                                    for k, off in region_centres(s).items()})


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["with_memory", "without_memory"])
def test_episode_from_r2_ends_in_a_correct_stop(classifier, variant):
    from twin.episode import format_iteration_table, run_episode

    s = LoadScenario()
    start = region_centres(s)[2]
    rec = run_episode(s, start, 3, variant, classifier=classifier)
    table = format_iteration_table(rec)
    assert rec.outcome == "correct_stop", table
    assert rec.variant == variant and rec.initial_offset_mm == start and rec.seed == 3
    it = rec.iterations
    assert rec.insertions == len(it) >= (2 if variant == "with_memory" else 1)
    assert it[0].action == 0 and it[0].true_status == 2 and it[0].inserted == 0
    assert it[-1].stop and it[-1].true_status == 0 and it[-1].inserted == 1
    assert not any(r.stop for r in it[:-1])
    for a, b in zip(it, it[1:], strict=False):  # the offset follows the actions (Eq. 1)
        assert b.true_offset_mm - a.true_offset_mm == pytest.approx(
            b.action * s.regions.width_mm, abs=0.03)
    if variant == "without_memory":
        assert all(math.isnan(r.reliability) for r in it)
        assert all(r.estimate == r.perception for r in it)
    else:
        assert it[-1].reliability >= s.memory.gamma_target
    assert "correct stop" in table and len(table.splitlines()) == len(it) + 2


@pytest.mark.slow
def test_false_stop_and_no_stop_are_classified():
    from twin.episode import run_episode

    s = LoadScenario()
    # perception.session names a real setup: the simulated strokes ignore it (a stand-in
    # classifier without session maps would refuse it)
    s.perception.session = "240701"
    # a perception that always says M: without memory, the first stroke stops, in R2
    rec = run_episode(s, region_centres(s)[2], 0, "without_memory", classifier=Always(0))
    assert rec.outcome == "false_stop" and rec.insertions == 1
    # always R1 with memory, K = 2: never stops
    s.memory.max_iterations = 2
    rec = run_episode(s, 0.0, 0, "with_memory", classifier=Always(1))
    assert rec.outcome == "no_stop" and rec.insertions == 2
    assert [r.action for r in rec.iterations] == [0, -1]


def test_bad_variant_is_refused():
    from twin.episode import run_episode

    with pytest.raises(ValueError, match="variant 'sometimes'"):
        run_episode(LoadScenario(), 0.0, 0, "sometimes", classifier=Always(0))


def test_the_sequencer_itself_ends_the_simulation():
    """No per-step monitor (a Python call after every 1 ms plant step): the sequencer's event
    returns ReachedTermination from the decision that ends the episode on."""
    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

    from twin.episode import BuildEpisodeDiagram, episode_time_limit, run_episode

    s = LoadScenario()
    ep = BuildEpisodeDiagram(s, region_centres(s)[2], 0, "without_memory", classifier=Always(0))
    sim = Simulator(ep.diagram)
    ApplySimulatorConfig(s.simulator_config, sim)
    sim.Initialize()
    t_max = episode_time_limit(s)
    status = sim.AdvanceTo(t_max)
    assert status.reason() == status.ReturnReason.kReachedTerminationCondition
    assert "controller done" in status.FormatMessage()
    seq = ep.controller.GetSubsystemByName("sequencer")
    log = seq.get_log(seq.GetMyContextFromRoot(sim.get_context()))
    assert log.done and log.stopped and len(log.rows) == 1
    assert sim.get_context().get_time() < t_max
    # advanced again after the end, it ends again at once (as the monitor did)
    t_end = sim.get_context().get_time()
    status = sim.AdvanceTo(t_max)
    assert status.reason() == status.ReturnReason.kReachedTerminationCondition
    assert sim.get_context().get_time() - t_end <= 0.011
    rec = run_episode(s, region_centres(s)[2], 0, "without_memory", classifier=Always(0))
    assert rec.outcome == "false_stop" and rec.insertions == 1


def test_the_controller_log_is_shared_not_copied_and_a_rewind_reruns_the_same():
    """ControllerLog is immutable, so Drake's copies of the abstract state (two per 10 ms event)
    share it. A context cloned mid-episode and simulated again gives the same episode."""
    import copy
    import dataclasses as dc

    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

    from twin.controller import ControllerLog, IterationRow
    from twin.episode import BuildEpisodeDiagram, episode_record, episode_time_limit

    log = ControllerLog(rows=(IterationRow(0, 1, 0, 1, 1, 0.5, False, False, 1.0),))
    assert copy.deepcopy(log) is log and copy.copy(log) is log
    with pytest.raises(dc.FrozenInstanceError):
        log.rows[0].stop = True

    s = LoadScenario()
    ep = BuildEpisodeDiagram(s, 0.0, 4, "with_memory", classifier=Always(0))
    sim = Simulator(ep.diagram)
    ApplySimulatorConfig(s.simulator_config, sim)
    seq = ep.controller.GetSubsystemByName("sequencer")
    root = sim.get_mutable_context()
    t_max = root.get_time() + episode_time_limit(s)
    sim.Initialize()
    while not seq.get_log(seq.GetMyContextFromRoot(root)).rows:
        sim.AdvanceTo(root.get_time() + 0.05)
    saved = root.Clone()
    mid = seq.get_log(seq.GetMyContextFromRoot(saved))
    assert mid is seq.get_log(seq.GetMyContextFromRoot(root))  # shared, not deep-copied
    sim.AdvanceTo(t_max)
    first = episode_record(ep, root, s, 0.0, 4, "with_memory")
    assert first.insertions > len(mid.rows) and not mid.done  # the clone kept its own log
    assert seq.get_log(seq.GetMyContextFromRoot(saved)) is mid
    sim.reset_context(saved)
    sim.Initialize()
    sim.AdvanceTo(t_max)
    again = episode_record(ep, sim.get_context(), s, 0.0, 4, "with_memory")
    assert first.outcome == "correct_stop"
    assert repr(dc.asdict(again)) == repr(dc.asdict(first))


def test_the_hardware_time_limit_comes_from_the_rigs_timeouts():
    """One home for the hardware episode's limit: `episode_time_limit(hardware=True)` is the
    formula `run_hardware_episode` used (three motions and three replies per cycle, 10 s to
    connect and home), not the simulated cycles' (28.6 s here, which a paced rig overran)."""
    import dataclasses as dc

    from twin.episode import episode_time_limit

    s = LoadScenario()
    s = dc.replace(s, hardware=dc.replace(s.hardware, motion_timeout=1.5, read_timeout=0.2),
                   memory=dc.replace(s.memory, max_iterations=4))
    assert episode_time_limit(s, hardware=True) == 4 * (3 * 1.5 + 3 * 0.2) + 10.0
    assert episode_time_limit(s, hardware=False) == episode_time_limit(s)
    with pytest.raises(TypeError, match="hardware must be True or False, got 'no'"):
        episode_time_limit(s, hardware="no")


@pytest.mark.slow
def test_the_readme_hardware_example_keeps_pace_with_the_rig(repo_root, tmp_path,
                                                             published_data):
    """The README's "From Python" block with `hardware = True`, against the replay emulator at
    studies/scenarios/hil.yaml's pace (speed 2, the sensor's 45 Hz). It once ran at
    simulator_config's realtime rate 0 with the simulated episode's limit: 28.6 sim s went by
    in ~1.5 s of wall clock, before the first stroke ended, and it printed "no stop" for an
    episode that never ended (the arm left mid-descent)."""
    from twin.hil_emulator import EmulatorProcess

    block = readme_python_block(repo_root)
    pace = "    simulator.set_target_realtime_rate(scenario.hardware.target_realtime_rate)\n"
    limit = "episode_time_limit(scenario, hardware=hardware)"
    assert "\nhardware = False\n" in block and pace in block and limit in block
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "1.1",
                          "--speed", "2", "--port", "0", "--serial-link", ""], tmp_path) as emu:
        flipped = flipped_to_rig(block, emu.info, tmp_path)
        # A limit that comes first (paced, 0.5 s is less than one cycle of the rig's): the
        # block says so and lifts the tool, not "no stop".
        short, err = run_script(flipped.replace(limit, "0.5"), tmp_path, "short.py")
        assert "PacingWarning" not in err, err
        assert short[-2].startswith("unfinished") and short[-1] == "tool lifted", short
        lines, err = run_script(flipped, tmp_path, "paced.py")
        assert "PacingWarning" not in err, err
        # from R1 (1.1 mm): a stroke, a move of -2 regions, a stroke in M and the stop
        assert lines[-1] == "stopped" and len(lines) >= 3, lines
        # Unpaced (the rate line taken out), the station warns once: its clock runs ahead.
        unpaced, err = run_script(flipped.replace(pace, "    pass\n"), tmp_path, "unpaced.py")
    assert err.count("PacingWarning") == 1, err
