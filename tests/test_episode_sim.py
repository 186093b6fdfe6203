"""One closed-loop episode in one Drake diagram: station + sensor + sequencer + perception +
memory, ended by the controller's stop (ReachedTermination)."""

import math

import numpy as np
import pytest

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
