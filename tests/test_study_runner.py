"""The runner: matrix tier vs the exact analysis, 1 vs W workers, resume after a partial run."""

import numpy as np
import pytest

from reliability.analysis import analyze
from studies import seeds, summary
from studies.runner import StudySpec, execute
from studies.store import StudyStore, scenario_hash
from studies.tiers import make_policy, make_tier
from twin.regions import offset_range
from twin.scenario import DumpScenario, LoadScenario


def _spec(trials=3000, unit_size=500, tier="matrix", **kw):
    sc = LoadScenario()
    y = DumpScenario(sc, "Study")
    rng = offset_range(sc.regions.edges_mm, sc.study.offset_margin_mm)
    return StudySpec(scenario_yaml=y, scenario_name="Study", tier=tier, trials=trials, seed=5,
                     unit_size=unit_size, offset_range_mm=rng, **kw), sc


def _run(tmp_path, name, spec, workers):
    st = StudyStore.open_for(tmp_path / name, spec.identity(scenario_hash(spec.scenario_yaml)),
                             spec.scenario_yaml, resume=False)
    execute(spec, st, workers=workers)
    return st


def _dump(st, variant):
    rows = st.conn.execute("SELECT * FROM trials WHERE variant = ? ORDER BY trial",
                           (variant,)).fetchall()
    its = st.conn.execute("SELECT * FROM iterations WHERE variant = ? ORDER BY trial, iteration",
                          (variant,)).fetchall()
    return rows, its


def test_same_results_for_1_and_2_workers(tmp_path):
    spec, _ = _spec(trials=1200, unit_size=100)
    a = _run(tmp_path, "w1", spec, 1)
    b = _run(tmp_path, "w2", spec, 2)
    for v in spec.variants:
        ra, rb = _dump(a, v), _dump(b, v)
        assert len(ra[0]) == 1200 and ra == rb
    # Both variants ran on the same offsets and seeds.
    t1, t2 = a.trial_table("with_memory"), a.trial_table("without_memory")
    np.testing.assert_array_equal(t1["initial_offset_mm"], t2["initial_offset_mm"])
    np.testing.assert_array_equal(t1["seed"], t2["seed"])


def test_resume_redoes_only_missing_units(tmp_path):
    spec, _ = _spec(trials=900, unit_size=100)
    full = _run(tmp_path, "full", spec, 1)
    part = StudyStore.open_for(tmp_path / "part", spec.identity(scenario_hash(spec.scenario_yaml)),
                               spec.scenario_yaml, resume=False)
    from studies.runner import run_task

    for u in (0, 3, 8):  # a "killed" run that got three units done
        _, v, tr, it, w = run_task(spec.as_dict(), u, "with_memory")
        part.write_rows(u, v, tr, it, w)
    info = execute(spec, part, workers=1)
    assert info["tasks_run"] == 9 * 2 - 3
    for v in spec.variants:
        assert _dump(part, v) == _dump(full, v)


def test_matrix_tier_agrees_with_exact_analysis():
    """Large matrix-tier sample vs `reliability.analysis` (model: independent p(z|s))."""
    spec, sc = _spec(trials=60000, unit_size=20000)
    tier = make_tier(spec.as_dict())
    r = sc.regions
    lo, hi = spec.offset_range_mm
    w = summary.status_weights(lo, hi, r.edges_mm, r.width_mm, r.n)
    # e0 ~ U[P_L - 1.5, P_R + 1.5]: M gets its width, each other region δ of the range.
    span = hi - lo
    assert w[r.n] == pytest.approx((r.edges_mm[1] - r.edges_mm[0]) / span)
    np.testing.assert_allclose(np.delete(w, r.n), r.width_mm / span)
    # ... each weight at its own status (the range above is symmetric): an offset range inside
    # R1 is all R1, and one over M and R1 splits between those two, none on the left.
    p_l, p_r = r.edges_mm
    e_r1 = np.eye(2 * r.n + 1)[r.n + 1]
    inside = (p_r + 0.25 * r.width_mm, p_r + 0.75 * r.width_mm)
    np.testing.assert_allclose(summary.status_weights(*inside, r.edges_mm, r.width_mm, r.n), e_r1)
    w_mr = summary.status_weights(p_l, p_r + r.width_mm, r.edges_mm, r.width_mm, r.n)
    m_share = (p_r - p_l) / (p_r - p_l + r.width_mm)
    np.testing.assert_allclose(w_mr, (1 - m_share) * e_r1 + m_share * np.eye(2 * r.n + 1)[r.n])
    units = seeds.plan_units(spec.seed, spec.trials, spec.unit_size, spec.offset_range_mm)
    for v in spec.variants:
        cols = [tier.run_unit(u, v) for u in units]
        outcome = np.concatenate([c.trials["outcome"] for c in cols])
        ins = np.concatenate([c.trials["insertions"] for c in cols])
        exact = analyze(make_policy(sc, v), initial=w)["mean"]
        n = outcome.size
        for name, key in (("false_stop", "p_false_stop"), ("no_stop", "p_no_stop"),
                          ("correct_stop", "p_correct")):
            k = int(np.count_nonzero(outcome == name))
            lo_ci, hi_ci = summary.clopper_pearson(k, n, level=0.999)
            assert lo_ci <= exact[key] <= hi_ci, (v, name, k / n, exact[key])
        se = ins.std() / np.sqrt(n)
        assert abs(ins.mean() - exact["e_insertions_all"]) < 4 * se + 1e-9, v


def test_clopper_pearson_known_values():
    lo, hi = summary.clopper_pearson(0, 100)
    assert lo == 0 and hi == pytest.approx(0.036217, abs=1e-5)
    lo, hi = summary.clopper_pearson(100, 100)
    assert hi == 1 and lo == pytest.approx(0.963783, abs=1e-5)
    lo, hi = summary.clopper_pearson(98, 100)
    assert lo == pytest.approx(0.929611, abs=1e-5) and hi == pytest.approx(0.997567, abs=1e-5)
    assert summary.clopper_pearson(0, 0) == [0.0, 1.0]


def test_per_iteration_series():
    trials = {"trial": np.array([0, 1]), "initial_offset_mm": np.array([0.6, 0.0]),
              "outcome": np.array(["correct_stop", "false_stop"], dtype=object),
              "insertions": np.array([2, 1])}
    its = {"trial": np.array([0, 0, 1]), "iteration": np.array([0, 1, 0]),
           "action": np.array([0, -1, 0]), "true_status": np.array([2, 1, 1]),
           "true_offset_mm": np.array([0.6, 0.1, 0.0]), "perception": np.array([1, 0, 0]),
           "estimate": np.array([2, 0, 0]), "reliability": np.array([0.9, 0.9995, 0.5]),
           "inserted": np.array([0, 0, 0]), "zero_mass": np.zeros(3, bool),
           "stop": np.array([False, True, True])}
    p = summary.per_iteration(trials, its, 3)
    assert p["revisions"] == [1, 0, 0]
    assert p["perception_accuracy"][0] == 0.0
    assert p["memory_accuracy"][0] == pytest.approx(0.5)
    assert p["stopped"] == [1, 1, 0]
    assert p["stopped_success_rate"][0] == 0.0  # trial 1 stopped in R1
    assert p["mae"] == [pytest.approx(1.5), pytest.approx(1.0), pytest.approx(1.0)]
    assert p["cumulative_success_rate"] == [0.0, 0.0, 0.0]


def test_false_stop_bins_cover_exactly_the_offset_range():
    """np.arange bins once ran past hi (a last bin 1.931 mm for a range ending at 1.919):
    part-empty, its centre plotted off the range."""
    from studies.summary import false_stop_by_offset

    rng = np.random.default_rng(0)
    lo, hi = -1.919, 1.919
    off = rng.uniform(lo, hi, 5000)
    outcome = np.where(rng.random(5000) < 0.1, "false_stop", "correct_stop")
    b = false_stop_by_offset({"initial_offset_mm": off, "outcome": outcome}, lo, hi, 0.05)
    assert b["n"].sum() == 5000 and b["k"].sum() == (outcome == "false_stop").sum()
    centres = np.asarray(b["centres"])
    assert centres.min() > lo and centres.max() < hi
    assert len(centres) == 77  # 3.838 mm in bins of ~0.05 mm
    assert np.allclose(np.diff(b["edges"]), 3.838 / 77) and b["edges"][-1] == hi
    # equal widths: each bin holds about the same number of uniform offsets
    assert b["n"].min() > 0.6 * b["n"].mean()


def test_fig7_marks_a_mean_of_few_estimates_hollow_by_its_own_count():
    """The incorrect-estimate reliability and the success rate of stops rest on far fewer
    samples than the strokes: their hollow markers follow their own counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from studies.figures import draw_panel

    series = {"iteration": [0, 1, 2], "strokes": [500, 400, 300],
              "reliability_correct": [0.9, 0.95, 0.99], "reliability_incorrect": [0.5, 0.6, 0.7],
              "incorrect_estimates": [50, 5, 3], "reliability_all": [0.85, 0.9, 0.98],
              "stopped": [100, 4, 60], "stopped_success_rate": [1.0, 0.5, 1.0]}
    hollow = {}
    for letter in ("C", "D"):
        fig, ax = plt.subplots()
        draw_panel(ax, letter, series, gamma_target=0.999)
        axes = fig.get_axes()
        hollow[letter] = [list(line.get_ydata()) for a in axes for line in a.get_lines()
                          if line.get_markerfacecolor() == "white"]
        plt.close(fig)
    assert hollow["C"] == [[0.6, 0.7]]  # iterations 1, 2: 5 and 3 incorrect estimates
    assert hollow["D"] == [[0.5]]  # iteration 1: 4 stops


def test_fig7_marks_every_proportion_and_mean_of_few_samples_hollow():
    """Every per-iteration proportion or mean of Fig. 7 from fewer than FEW_STROKES samples is
    hollow, by its own count: the perception accuracy beside the memory's (6 strokes), the
    correct estimates' reliability (5 of them), the mean |revision| (2 revisions), the MAE and
    the cumulative success rate (6 trials). Only the memory accuracy, the reliability of all
    and of incorrect estimates and the success rate of stops once were."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from studies.figures import draw_panel

    nan = float("nan")
    series = {"iteration": [0, 1], "strokes": [6, 6], "revisions": [2, 0],
              "mean_abs_revision": [1.0, nan], "perception_accuracy": [0.5, 1.0],
              "memory_accuracy": [0.83, 1.0], "reliability_correct": [0.55, 1.0],
              "reliability_incorrect": [0.4, nan], "incorrect_estimates": [1, 0],
              "reliability_all": [0.53, 1.0], "stopped": [0, 6],
              "stopped_success_rate": [nan, 1.0], "mae": [1.7, 0.0],
              "cumulative_success_rate": [0.0, 1.0]}

    def hollow(letter, s):
        fig, ax = plt.subplots()
        draw_panel(ax, letter, s, gamma_target=0.999)
        out = [[float(y) for y in line.get_ydata()] for a in fig.get_axes()
               for line in a.get_lines() if line.get_markerfacecolor() == "white"]
        plt.close(fig)
        return out

    assert hollow("A", series) == [[1.0]]  # iteration 0: 2 revisions (1: none, no mean)
    assert hollow("B", series) == [[0.5, 1.0], [0.83, 1.0]]
    assert hollow("C", series) == [[0.53, 1.0], [0.55, 1.0], [0.4]]
    assert hollow("D", series) == [[1.0]]
    assert hollow("E", series) == [[1.7, 0.0]]
    assert hollow("F", series) == [[0.0, 1.0]]
    # From many samples: solid, each by its own count (5 correct estimates of 500 strokes
    # hollow; the cumulative rate is over 1,000 trials: 12 correct stops / 0.012).
    many = dict(series, strokes=[500, 12], revisions=[40, 0], incorrect_estimates=[495, 1],
                stopped=[0, 12], stopped_success_rate=[nan, 1.0],
                cumulative_success_rate=[0.0, 0.012])
    assert hollow("A", many) == []
    assert hollow("B", many) == []
    assert hollow("C", many) == [[0.55]]
    assert hollow("E", many) == []
    assert hollow("F", many) == []
    # 6 correct stops of 1,000 trials (994 faulted before their first stroke): not few
    assert hollow("F", dict(series, cumulative_success_rate=[0.0, 0.006])) == []


def test_matrix_tier_ground_truth_columns_follow_the_actions_at_sigma_0():
    """The matrix tier's world (MatrixTier docstring): s0 = the status of the initial offset,
    then s <- clip(s + u, -n, n) with u the action of the next row (the move made before that
    stroke); `inserted` is the truth (s == 0), not the memory's estimate. Without memory the
    estimate is the raw perception, wrong somewhere: the truth columns must not copy it."""
    from twin.regions import status_of_offset

    spec, sc = _spec(trials=400, unit_size=400)
    assert sc.memory.actuation_sigma_mm == 0  # the world of the statement above
    n = sc.regions.n
    (unit,) = seeds.plan_units(spec.seed, spec.trials, spec.unit_size, spec.offset_range_mm,
                               only=[0])
    tier = make_tier(spec.as_dict())
    for v in spec.variants:
        it = tier.run_unit(unit, v).iterations
        s = np.asarray(it["true_status"])
        trial, k, u = (np.asarray(it[c]) for c in ("trial", "iteration", "action"))
        first = k == 0
        pos = trial[first] - unit.start
        s0 = status_of_offset(unit.offsets_mm[pos], sc.regions.edges_mm, sc.regions.width_mm,
                              n, clip=True)
        np.testing.assert_array_equal(s[first], s0)
        # consecutive rows of one trial: i -> i + 1 moved by row i + 1's action
        nxt = (trial[1:] == trial[:-1]) & (k[1:] == k[:-1] + 1)
        assert nxt.sum() > 100
        np.testing.assert_array_equal(s[1:][nxt], np.clip(s[:-1][nxt] + u[1:][nxt], -n, n))
        np.testing.assert_array_equal(np.asarray(it["inserted"]), (s == 0).astype(int))
    est = np.asarray(it["estimate"])  # without_memory, the last variant
    assert v == "without_memory"
    assert np.any(s != est) and np.any(np.asarray(it["inserted"]) != (est == 0))


def test_per_iteration_series_by_hand():
    """The Fig. 7 series of two trials by hand (studies/summary.py's definitions): the MAE is the
    mean |true status| (a negative status counts by its size), the cumulative success rate adds
    each iteration's correct stops to the earlier ones, the reliability of correct estimates is
    over those only, the count of incorrect estimates only over rows with a finite reliability,
    and the mean |revision| only over the revised rows."""
    trials = {"trial": np.array([0, 1])}
    # trial 0: L2 -> M, stops (correct) at iteration 1; trial 1: M, stops (correct) at 0.
    its = {"trial": np.array([0, 1, 0]), "iteration": np.array([0, 0, 1]),
           "true_status": np.array([-2, 0, 0]), "perception": np.array([-1, 0, 0]),
           "estimate": np.array([-2, 1, 0]), "reliability": np.array([0.9, 0.6, 0.999]),
           "stop": np.array([False, True, True])}
    p = summary.per_iteration(trials, its, 3)
    nan = pytest.approx(float("nan"), nan_ok=True)
    assert p["mae"] == [pytest.approx(1.0), pytest.approx(0.0), pytest.approx(0.0)]
    assert p["cumulative_success_rate"] == [0.5, 1.0, 1.0]
    assert p["reliability_correct"][:2] == [pytest.approx(0.9), pytest.approx(0.999)]
    assert p["reliability_incorrect"][0] == pytest.approx(0.6)
    assert p["incorrect_estimates"] == [1, 0, 0]
    # revisions at iteration 0: trial 0 (-1 -> -2, size 1) and trial 1 (0 -> 1, size 1)
    assert p["revisions"][0] == 2 and p["mean_abs_revision"][0] == pytest.approx(1.0)
    assert p["mean_abs_revision"][1] == nan  # nothing revised
    # a NaN reliability (no memory) is no incorrect estimate; a revision of 2 among rows
    # that were not revised averages over the revised one only
    its2 = {"trial": np.array([0, 1]), "iteration": np.array([0, 0]),
            "true_status": np.array([1, 0]), "perception": np.array([3, 0]),
            "estimate": np.array([1, 0]), "reliability": np.array([np.nan, 0.5]),
            "stop": np.array([False, False])}
    q = summary.per_iteration(trials, its2, 1)
    assert q["incorrect_estimates"] == [0] and q["mean_abs_revision"] == [pytest.approx(2.0)]
    its3 = dict(its2, estimate=np.array([2, 0]))  # trial 0 wrong, its reliability NaN
    assert summary.per_iteration(trials, its3, 1)["incorrect_estimates"] == [0]
    its4 = dict(its3, reliability=np.array([0.7, 0.5]))  # ... now finite: one incorrect
    assert summary.per_iteration(trials, its4, 1)["incorrect_estimates"] == [1]


def test_resume_refuses_an_offset_range_changed_by_a_micrometre(tmp_path):
    """The resume identity holds the offset range to 1e-12 mm: a study whose draws start from
    other offsets is another study, however small the change (`--offset-range` given with one
    more decimal)."""
    import dataclasses as dc

    from studies.store import StoreError

    spec, _ = _spec(trials=100, unit_size=100)
    sha = scenario_hash(spec.scenario_yaml)
    StudyStore.open_for(tmp_path / "s", spec.identity(sha), spec.scenario_yaml,
                        resume=False).close()
    lo, hi = spec.offset_range_mm
    moved = dc.replace(spec, offset_range_mm=(lo + 1e-3, hi))
    with pytest.raises(StoreError, match="offset_range_mm"):
        StudyStore.open_for(tmp_path / "s", moved.identity(sha), spec.scenario_yaml, resume=True)
    StudyStore.open_for(tmp_path / "s", spec.identity(sha), spec.scenario_yaml,
                        resume=True).close()


@pytest.mark.parametrize("field, value", [("seed", 6), ("unit_size", 50), ("trials", 200)])
def test_resume_refuses_another_seed_unit_size_or_trial_count(tmp_path, field, value):
    """Resumed under another --seed the units done would mix two seeds' draws in one study;
    under another --unit-size units done under the old size would be read as new ones (trials
    never run, or an IntegrityError at the end)."""
    import dataclasses as dc

    from studies.store import StoreError

    spec, _ = _spec(trials=300, unit_size=100)
    sha = scenario_hash(spec.scenario_yaml)
    StudyStore.open_for(tmp_path / "s", spec.identity(sha), spec.scenario_yaml,
                        resume=False).close()
    other = dc.replace(spec, **{field: value})
    with pytest.raises(StoreError, match=field):
        StudyStore.open_for(tmp_path / "s", other.identity(sha), spec.scenario_yaml, resume=True)


def test_the_stored_rows_are_the_tiers_columns_in_their_own_columns(tmp_path):
    """What the store holds is what the tier computed for the planned units: offsets and seeds
    as planned, every iteration column in its own column (not only through the CLI's files)."""
    spec, _ = _spec(trials=150, unit_size=100)
    st = _run(tmp_path, "s", spec, 1)
    tier = make_tier(spec.as_dict())
    units = seeds.plan_units(spec.seed, spec.trials, spec.unit_size, spec.offset_range_mm)
    for v in spec.variants:
        cols = [tier.run_unit(u, v) for u in units]
        trials, its = st.trial_table(v), st.iteration_table(v)
        np.testing.assert_array_equal(trials["initial_offset_mm"],
                                      np.concatenate([u.offsets_mm for u in units]))
        np.testing.assert_array_equal(trials["seed"], np.concatenate([u.seeds for u in units]))
        for c in ("perception", "estimate", "true_status", "action", "stop"):
            want = np.concatenate([col.iterations[c] for col in cols]).astype(float)
            np.testing.assert_array_equal(its[c].astype(float), want, err_msg=f"{v} {c}")
    st.close()


def test_a_worker_reused_for_another_study_runs_that_studys_tier():
    """A worker process keeps its tiers between tasks (the bench runs several studies in one
    process): a task of another scenario must not get the first one's tier."""
    import dataclasses as dc

    from studies.runner import run_task

    a, sc = _spec(trials=100, unit_size=100)
    sc.memory.gamma_target = 0.9
    b = dc.replace(a, scenario_yaml=DumpScenario(sc, "Study"))
    first = run_task(a.as_dict(), 0, "with_memory")
    got = run_task(b.as_dict(), 0, "with_memory")
    unit = seeds.plan_units(b.seed, b.trials, b.unit_size, b.offset_range_mm, only=[0])[0]
    assert got[2] == make_tier(b.as_dict()).run_unit(unit, "with_memory").trial_rows(0)
    assert got[2] != first[2]  # (γ = 0.9 stops earlier: the check has teeth)


def test_the_headline_intervals_are_each_over_their_own_count():
    s = {"trials_without_fault": 10, "faults": 2, "false_stops": 1, "no_stop": 3,
         "mean_insertions_without_fault": 2.0, "mean_insertions_stopped": 1.5,
         "most_common_fault": None, "most_common_fault_count": 0}
    h = summary.headline_measured(s)
    assert h["measured_no_stop_rate"] == pytest.approx(0.3)
    assert h["measured_no_stop_ci95"] == pytest.approx(summary.clopper_pearson(3, 10))
    assert h["measured_ci95"] == pytest.approx(summary.clopper_pearson(1, 10))


@pytest.mark.parametrize("rng", [(0.0, np.inf), (-np.inf, 0.0), (0.0, np.nan), (0.2, 0.1)])
def test_the_plan_refuses_an_offset_range_that_is_not_finite_or_is_reversed(rng):
    with pytest.raises(ValueError, match="finite with lo <= hi"):
        seeds.plan_units(0, 3, 1, rng)


def test_execute_reports_each_unit_with_its_trial_count(tmp_path):
    """`on_unit(done, total, trials)` after each finished (unit, variant): the progress the
    study command shows; the last unit holds the remainder of the trials."""
    spec, _ = _spec(trials=250, unit_size=100)
    st = StudyStore.open_for(tmp_path / "s", spec.identity(scenario_hash(spec.scenario_yaml)),
                             spec.scenario_yaml, resume=False)
    calls = []
    ran = execute(spec, st, workers=1, on_unit=lambda *a: calls.append(a))
    tasks = 3 * len(spec.variants)
    assert ran["tasks_run"] == tasks and ran["busy_s"] > 0
    assert [c[:2] for c in calls] == [(i + 1, tasks) for i in range(tasks)]
    assert sorted(c[2] for c in calls) == sorted([100, 100, 50] * len(spec.variants))
