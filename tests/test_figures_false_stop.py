"""The report's false-stop figures, checked through the artists they draw (not pixels): the
measured curve spans every bin's full width, bins without trials are gaps (not a [0, 1] band),
and a study from one fixed offset draws a point, its error bar and the analysis marker (it once
drew empty axes)."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from studies import figures, summary  # noqa: E402

LO, HI = -1.919, 1.919  # the default offset range (regions L3..R3)


def _axes():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    return fig, ax


def _trials(offsets, false_every=7):
    offsets = np.asarray(offsets, dtype=float)
    outcome = np.array(["correct_stop"] * offsets.size, dtype=object)
    outcome[::false_every] = "false_stop"
    return {"initial_offset_mm": offsets, "outcome": outcome}


def _x_extent(artists):
    xs = np.concatenate([np.asarray(a.get_path().vertices)[:, 0] for a in artists])
    xs = xs[np.isfinite(xs)]
    return xs.min(), xs.max()


def _measured_patches(ax):
    from matplotlib.patches import StepPatch

    return [p for p in ax.patches if isinstance(p, StepPatch)]


def test_the_measured_curve_spans_the_outer_bins_in_full():
    """7 bins over [-1.919, 1.919]: the curve and its band run edge to edge (where="mid" drew
    the outer bins at half width, from -1.645 to 1.645)."""
    rng = np.random.default_rng(0)
    b = summary.false_stop_by_offset(_trials(rng.uniform(LO, HI, 700)), LO, HI, (HI - LO) / 7)
    fig, ax = _axes()
    figures.draw_false_stop_vs_offset(ax, {"with_memory": b}, {}, [])
    line = [p for p in _measured_patches(ax) if not p.get_fill()]
    band = [p for p in _measured_patches(ax) if p.get_fill()]
    assert line and band
    assert _x_extent(line) == pytest.approx((LO, HI))
    assert _x_extent(band) == pytest.approx((LO, HI))
    (stairs,) = line
    np.testing.assert_allclose(stairs.get_data().values, b["rate"])
    fig.clf()


def test_bins_without_trials_are_gaps_not_a_full_band():
    """Trials only left of 0: nothing is drawn over the empty bins right of 0 (a [0, 1] band
    once covered them)."""
    rng = np.random.default_rng(1)
    b = summary.false_stop_by_offset(_trials(rng.uniform(LO, 0.0, 400)), LO, HI, (HI - LO) / 8)
    assert (b["n"][4:] == 0).all() and (b["n"][:4] > 0).all()
    fig, ax = _axes()
    figures.draw_false_stop_vs_offset(ax, {"with_memory": b}, {}, [])
    patches = _measured_patches(ax)
    assert patches and _x_extent(patches)[1] == pytest.approx(0.0, abs=1e-9)
    assert not ax.collections  # (fill_between over the empty bins drew a PolyCollection)
    fig.clf()


def test_a_fixed_offset_study_draws_a_point_its_error_bar_and_the_analysis():
    b = summary.false_stop_by_offset(_trials(np.full(500, 0.6)), 0.6, 0.6, 1.0)
    assert b["n"].tolist() == [500]
    fig, ax = _axes()
    figures.draw_false_stop_vs_offset(ax, {"with_memory": b}, {"with_memory": [(0.6, 0.6, 0.1)]},
                                      [])
    markers = {ln.get_marker(): ln for ln in ax.lines if len(ln.get_xdata()) == 1}
    assert "o" in markers and "D" in markers
    point, analysis = markers["o"], markers["D"]
    assert list(point.get_xdata()) == [0.6]
    assert point.get_ydata()[0] == pytest.approx(b["rate"][0])
    assert list(analysis.get_xdata()) == [0.6] and list(analysis.get_ydata()) == [0.1]
    # the error bar is the CP interval of that bin
    (bar,) = [c for c in ax.collections if len(c.get_segments()) == 1]
    (seg,) = bar.get_segments()
    assert seg[:, 0].tolist() == [0.6, 0.6]
    assert sorted(seg[:, 1]) == pytest.approx([b["lo"][0], b["hi"][0]])
    lo, hi = ax.get_xlim()
    assert lo < 0.6 < hi and hi - lo >= 0.4  # not a zero-width view
    labels = ax.get_legend_handles_labels()[1]
    assert "measured, with memory" in labels and "exact analysis, with memory" in labels
    fig.clf()


def test_within_region_leaves_empty_bins_out():
    """A fixed-offset study fills one bin of one panel: that bin is a point with its error bar,
    the other bins draw nothing (each had a [0, 1] band) and the empty panel says so."""
    from twin.scenario import LoadScenario

    r = LoadScenario().regions
    w = summary.false_stop_within_region(_trials(np.full(500, 0.6)), r.edges_mm, r.width_mm,
                                         r.n)
    assert int(np.count_nonzero(w["outside_M"]["n"])) == 1 and not w["M"]["n"].any()
    within = {"with_memory": w}
    fig, ax = _axes()
    figures.draw_false_stop_within_region(ax, "outside_M", within)
    k = int(np.flatnonzero(w["outside_M"]["n"])[0])
    (point,) = [ln for ln in ax.lines if ln.get_marker() == "o"]
    assert point.get_xdata()[0] == pytest.approx(w["outside_M"]["centres"][k])
    for c in ax.collections:  # only the error bar: no band reaching 1
        for path in c.get_paths():
            assert path.vertices[:, 1].max() <= w["outside_M"]["hi"][k] + 1e-12 < 1.0
    fig.clf()
    fig, ax = _axes()
    figures.draw_false_stop_within_region(ax, "M", within)
    assert not ax.collections and not [ln for ln in ax.lines if ln.get_marker() == "o"]
    assert [t.get_text() for t in ax.texts] == ["no trials started here"]
    fig.clf()


def test_the_figures_write_pngs_for_a_fixed_offset(tmp_path):
    b = summary.false_stop_by_offset(_trials(np.full(50, 0.6)), 0.6, 0.6, 1.0)
    p = figures.false_stop_vs_offset({"with_memory": b}, {"with_memory": [(0.6, 0.6, 0.05)]},
                                     [], tmp_path / "f.png", "fixed")
    assert p.stat().st_size > 1000


def test_plotting_leaves_the_callers_matplotlib_backend_alone(tmp_path):
    """The library's plots switched the process to Agg (`matplotlib.use`), so a notebook's
    inline figures stopped showing after one call; they draw on off-screen Figures now. In a
    subprocess: the backend is process-wide."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import matplotlib
        matplotlib.use("svg")
        import numpy as np
        from perception.evaluate import write_heatmap
        from reliability.analysis import frontier, plot_frontier
        from reliability.filter import STUDY_COUNTS
        from studies import figures, summary
        out = {str(tmp_path)!r}
        write_heatmap(np.eye(7, dtype=int) * 5, out + "/h.png")
        plot_frontier(frontier(STUDY_COUNTS, gammas=(0.99,), alphas=(0.0,), max_iterations=4),
                      out + "/f.png")
        trials = {{"initial_offset_mm": np.linspace(-1.9, 1.9, 70),
                   "outcome": np.array(["correct_stop"] * 70, dtype=object)}}
        b = summary.false_stop_by_offset(trials, -1.919, 1.919, 3.838 / 7)
        figures.false_stop_vs_offset({{"with_memory": b}}, {{}}, [], out + "/o.png", "t")
        print(matplotlib.get_backend())
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split()[-1] == "svg"
    assert all((tmp_path / f).stat().st_size > 1000 for f in ("h.png", "f.png", "o.png"))


def test_every_policy_has_its_own_colour_shared_by_its_measured_and_analysis_lines():
    """`--variants bayes_stop,with_memory` drew bayes_stop's measured line in the default colour
    and its analysis line in the same blue dashes as with_memory's."""
    from matplotlib.colors import to_rgba

    from reliability.memory import POLICIES

    colors = figures.variant_colors(list(POLICIES) + ["not_a_policy"])
    assert len(set(colors.values())) == len(colors)
    rng = np.random.default_rng(2)
    b = summary.false_stop_by_offset(_trials(rng.uniform(LO, HI, 300)), LO, HI, (HI - LO) / 7)
    names = ["bayes_stop", "with_memory", "without_memory"]
    fig, ax = _axes()
    figures.draw_false_stop_vs_offset(ax, {v: b for v in names},
                                      {v: [(LO, HI, 0.01 * (k + 1))] for k, v in
                                       enumerate(names)}, [])
    line = [p for p in _measured_patches(ax) if not p.get_fill()]
    analysis = [c for c in ax.collections if c.get_linestyle()[0][1] is not None]
    assert len(line) == len(analysis) == 3
    measured = [to_rgba(p.get_edgecolor()) for p in line]
    dashed = [to_rgba(c.get_color()[0]) for c in analysis]
    assert measured == dashed  # each variant's pair in one colour ...
    assert len(set(measured)) == 3  # ... and no two variants alike
    assert measured[0] == to_rgba(figures.variant_colors(names)["bayes_stop"])
    fig.clf()
    w = summary.false_stop_within_region(_trials(rng.uniform(LO, HI, 300)),
                                         (-0.274, 0.274), 0.548, 3)
    fig, ax = _axes()
    figures.draw_false_stop_within_region(ax, "outside_M", {v: w for v in names},
                                          {v: {"outside_M": 0.1} for v in names})
    curves = [to_rgba(ln.get_color()) for ln in ax.lines if ln.get_marker() == "o"]
    levels = [to_rgba(ln.get_color()) for ln in ax.lines if ln.get_linestyle() == "--"]
    assert curves == levels and len(set(curves)) == 3
    fig.clf()


def test_an_offset_on_an_interior_bin_edge_belongs_to_the_upper_bin():
    """Bins are [a, b) but the last, which holds hi: an offset exactly on an inner edge counts in
    the bin that starts there, one at lo in the first and one at hi in the last."""
    tr = {"initial_offset_mm": np.array([0.5, 0.9, 0.0, 1.0, 0.25]),
          "outcome": np.array(["false_stop", "correct_stop", "false_stop", "false_stop",
                               "correct_stop"], dtype=object)}
    b = summary.false_stop_by_offset(tr, 0.0, 1.0, 0.5)
    np.testing.assert_allclose(b["edges"], [0.0, 0.5, 1.0])
    assert b["n"].tolist() == [2, 3] and b["k"].tolist() == [1, 2]
