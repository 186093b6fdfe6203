"""MemorySystem (LeafSystem) against the pure functions, driven by the same sequences."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from reliability import filter as bf
from reliability.algorithm1 import run_matrix_episodes
from reliability.memory import make_policy
from reliability.system import MemorySystem

M = bf.matrix_from_counts(bf.STUDY_COUNTS)
PERIOD = 0.005


def _drive(policy, strokes, idle_checks=3):
    """Feed (u, z) strokes one by one; after each, let a few idle periodic checks pass."""
    system = MemorySystem(policy, period_s=PERIOD)
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    system.perception_port.FixValue(ctx, [0.0, 0.0])
    system.action_port.FixValue(ctx, [0.0])
    sim.Initialize()
    outs = []
    for seq, (u, z) in enumerate(strokes, start=1):
        system.perception_port.FixValue(ctx, [float(seq), float(z)])
        system.action_port.FixValue(ctx, [float(u)])
        sim.AdvanceTo(ctx.get_time() + idle_checks * PERIOD)
        outs.append({
            "belief": system.belief_port.Eval(ctx).copy(),
            "estimate": system.estimate_port.Eval(ctx)[0],
            "reliability": system.reliability_port.Eval(ctx)[0],
            "next_action": system.next_action_port.Eval(ctx)[0],
            "stop": system.stop_port.Eval(ctx)[0],
            "iteration": system.iteration_port.Eval(ctx)[0],
            "zero_mass": system.zero_mass_port.Eval(ctx)[0],
        })
    return outs


def _assert_system_matches(name, matrix, max_iterations, sequences, **options):
    """The LeafSystem's outputs after each stroke equal the policy's pure functions, the stop
    decided for the 0-based iteration of that stroke."""
    policy = make_policy(name, matrix, max_iterations=max_iterations, **options)
    for strokes in sequences:
        outs = _drive(make_policy(name, matrix, max_iterations=max_iterations, **options),
                      strokes)
        b = policy.initial_belief()
        zeros = 0
        for i, ((u, z), o) in enumerate(zip(strokes, outs, strict=True)):
            b, s, g, zero = policy.step(b, int(u), int(z))
            zeros += zero
            assert np.array_equal(o["belief"], b)
            assert o["estimate"] == s
            assert (math.isnan(o["reliability"]) and math.isnan(g)) or o["reliability"] == g
            assert o["stop"] == float(policy.should_stop(s, g, belief=b, iteration=i)), \
                (strokes, i)
            assert o["next_action"] == policy.next_action(s, belief=b)
            assert o["iteration"] == i + 1  # each stroke processed once despite idle checks
            assert o["zero_mass"] == zeros


@pytest.mark.parametrize("name", ["with_memory", "without_memory", "bayes_stop"])
def test_system_equals_pure_functions(name):
    policy = make_policy(name, M, max_iterations=10)
    rec = run_matrix_episodes(policy, np.arange(-3, 4).repeat(3), np.random.default_rng(2),
                              record_iterations=True)
    # Also a sequence with an impossible perception (zero mass).
    sequences = [list(zip(rec["action"][i, :rec["insertions"][i]],
                          rec["perception"][i, :rec["insertions"][i]], strict=True))
                 for i in range(rec["outcome"].size)] + [[(0, 3), (-3, 3), (0, -3), (3, 0)]]
    _assert_system_matches(name, M, 10, sequences)


@pytest.mark.parametrize("name, options", [
    ("with_memory", {}), ("with_memory", {"boundary": "clip"}),
    ("with_memory", {"kernel": bf.transition_kernel(3, 0.5, 0.05)}),
    ("without_memory", {}), ("bayes_stop", {})])
def test_system_filters_with_the_executed_action_not_its_own(name, options):
    """Every sequence above executes the policy's own u = -ŝ: a system that filtered with its
    stored next_action instead of the `memory.action_executed` input passed them all. Random
    executed actions within ±2n (an operator's, a clipped or refused move) tell them apart."""
    rng = np.random.default_rng(7)
    matrix = bf.matrix_from_counts(bf.STUDY_COUNTS, alpha=0.3)
    sequences = [[(int(rng.integers(-6, 7)), int(rng.integers(-3, 4)))
                  for _ in range(int(rng.integers(2, 8)))] for _ in range(6)]
    policy = make_policy(name, matrix, max_iterations=8, **options)
    own = []  # whether each executed u after the first was the policy's own next action
    for strokes in sequences:
        b = policy.initial_belief()
        for u, z in strokes:
            b, s, g, _ = policy.step(b, u, z)
            own.append(policy.next_action(s, belief=b))
        own.pop()
    executed = [u for strokes in sequences for u, _ in strokes[1:]]
    assert any(u != o for u, o in zip(executed, own, strict=True))
    _assert_system_matches(name, matrix, 8, sequences, **options)


# Up to the iteration cap K = 6 with a noisy p(z|s) (the study's counts at α = 0.5): confusing
# perceptions around M keep P(M) near γ = 0.999, where bayes_stop's decision depends on the
# strokes left, K - iteration - 1. In A it stops at iteration 4 (one stroke left) but would not
# at the cap; in B P(M) < 0.999 at the cap (no stop) though with all K strokes ahead it would.
M_NOISY = bf.matrix_from_counts(bf.STUDY_COUNTS, alpha=0.5)
K_NOISY = 6
NEAR_CAP = {
    "A": [(0, 0), (0, -1), (0, 0), (0, -1), (0, 0), (0, 0)],
    "B": [(0, 1), (-1, 1), (-1, 0), (0, 0), (0, 1), (0, -1)],
}


def test_near_cap_sequences_make_the_stop_depend_on_the_iteration():
    """NEAR_CAP checks the iteration the system passes to the stop rule only while bayes_stop's
    decision there changes with it; the logged actions are the policy's own, u = -ŝ."""
    policy = make_policy("bayes_stop", M_NOISY, max_iterations=K_NOISY)
    changes = set()
    for key, strokes in NEAR_CAP.items():
        b, u = policy.initial_belief(), 0
        for i, (u_logged, z) in enumerate(strokes):
            assert u_logged == u
            b, s, g, _ = policy.step(b, u, z)
            here = policy.should_stop(s, g, belief=b, iteration=i)
            for label, other in (("next", i + 1), ("first", 0)):
                if policy.should_stop(s, g, belief=b, iteration=other) != here:
                    changes.add((key, i, label))
            u = policy.next_action(s, belief=b)
    # A system passing iteration + 1 would not stop A at 4; one passing 0 would stop B at 5.
    assert {("A", 4, "next"), ("B", 5, "first")} <= changes, changes


@pytest.mark.parametrize("name", ["with_memory", "without_memory", "bayes_stop"])
def test_system_equals_pure_functions_up_to_the_cap(name):
    _assert_system_matches(name, M_NOISY, K_NOISY, list(NEAR_CAP.values()))


def test_replay_gives_bayes_stop_each_rows_own_iteration():
    """`reliability replay` of a bayes_stop log decides each row's stop at that row's
    iteration, as the system does (NEAR_CAP A stops at iteration 4, not with iteration + 1)."""
    from reliability.cmd_replay import replay

    policy = make_policy("bayes_stop", M_NOISY, max_iterations=K_NOISY)
    for key, strokes in NEAR_CAP.items():
        rows = [{"iteration": i, "action": u, "perception": z}
                for i, (u, z) in enumerate(strokes)]
        replay({key: rows}, [key], policy)
        b, expected = policy.initial_belief(), []
        for i, (u, z) in enumerate(strokes):
            b, s, g, _ = policy.step(b, u, z)
            expected.append(bool(policy.should_stop(s, g, belief=b, iteration=i)))
        assert [r["stop"] for r in rows] == expected, key
    assert expected[5] is False  # B: no stop at the cap


def test_study_worked_check_through_the_system():
    outs = _drive(make_policy("with_memory", M), [(0, 2), (-2, 0)])
    assert (outs[0]["estimate"], round(outs[0]["reliability"], 6)) == (2, 0.964262)
    assert outs[0]["next_action"] == -2 and outs[0]["stop"] == 0
    assert (outs[1]["estimate"], round(outs[1]["reliability"], 5)) == (0, 0.99965)
    assert outs[1]["stop"] == 1


def test_system_rejects_bad_inputs():
    with pytest.raises(ValueError, match="perception z = 5"):
        _drive(make_policy("with_memory", M), [(0, 5)])
    with pytest.raises(ValueError, match="action u = 9"):
        _drive(make_policy("with_memory", M), [(9, 0)])
    # A NaN sequence number compares false with the last one: no stroke would ever be taken.
    system = MemorySystem(make_policy("with_memory", M), period_s=PERIOD)
    sim = Simulator(system)
    ctx = sim.get_mutable_context()
    system.perception_port.FixValue(ctx, [float("nan"), 0.0])
    system.action_port.FixValue(ctx, [0.0])
    with pytest.raises(ValueError, match="stroke sequence number nan is not finite"):
        sim.Initialize()
        sim.AdvanceTo(3 * PERIOD)


def test_ports_and_initial_outputs():
    system = MemorySystem(make_policy("with_memory", M))
    names = {system.get_output_port(i).get_name() for i in range(system.num_output_ports())}
    assert names == {"memory.estimate", "memory.reliability", "memory.belief",
                     "memory.next_action", "memory.stop", "memory.iteration", "memory.zero_mass"}
    ctx = system.CreateDefaultContext()
    assert system.next_action_port.Eval(ctx)[0] == 0  # u_0 = 0
    assert np.allclose(system.belief_port.Eval(ctx), 1 / 7)
    assert system.iteration_port.Eval(ctx)[0] == 0
    # before any stroke: γ of the uniform prior, 1/(2n+1) (the module docstring), ŝ = 0
    assert system.reliability_port.Eval(ctx)[0] == pytest.approx(1 / 7, rel=1e-15)
    assert system.estimate_port.Eval(ctx)[0] == 0
    assert system.stop_port.Eval(ctx)[0] == 0 and system.zero_mass_port.Eval(ctx)[0] == 0
