"""The pure pieces of twin.meshcat_viz: stroke font, labels, layout, bars, ghosts, traces."""

import math

import numpy as np
import pytest

pytest.importorskip("pydrake")

from twin import meshcat_viz as mv  # noqa: E402
from twin.regions import status_of_offset  # noqa: E402
from twin.scenario import LoadScenario  # noqa: E402


@pytest.fixture(scope="module")
def scenario():
    return LoadScenario()


def test_every_glyph_stays_in_its_cell():
    for ch, strokes in mv._GLYPHS.items():
        for poly in strokes:
            assert len(poly) >= 2, ch
            for u, v in poly:
                assert 0 <= u <= 4 and -1 <= v <= 6, (ch, u, v)


def test_text_segments_geometry():
    st, en = mv.text_segments("M1", 6e-3, origin=(1.0, 2.0, 3.0))
    assert st.shape == en.shape and st.shape[0] == 3
    assert st.shape[1] == 4 + 3  # M: one 5-point polyline; 1: 3 points + 2 points
    pts = np.hstack([st, en])
    assert np.allclose(pts[1], 2.0)  # in the x–z plane at y = origin y
    assert pts[0].min() == pytest.approx(1.0) and pts[2].min() == pytest.approx(3.0)
    assert pts[2].max() == pytest.approx(3.0 + 6e-3)
    # the second character starts one advance (6 units = 6 mm here) to the right
    assert pts[0].max() == pytest.approx(1.0 + 6e-3 + 3e-3)
    lo, _ = mv.text_segments("m", 6e-3)
    up, _ = mv.text_segments("M", 6e-3)
    assert np.array_equal(lo, up)
    unknown, _ = mv.text_segments("γ", 6e-3)
    question, _ = mv.text_segments("?", 6e-3)
    assert np.array_equal(unknown, question)
    empty = mv.text_segments("   ", 1e-3)
    assert empty[0].shape == (3, 0)
    assert mv.text_width("ABC", 6e-3) == pytest.approx(18e-3)


def test_status_labels_match_published_names():
    assert [mv.status_label(s, 3) for s in range(-3, 4)] == [
        "L3", "L2", "L1", "M", "R1", "R2", "R3"]
    assert mv.status_label(5, 3) == "?5"


def test_region_centres_lie_in_their_regions(scenario):
    r = scenario.regions
    centres = mv.region_centres_mm(r)
    assert len(centres) == 2 * r.n + 1
    for s, c in zip(range(-r.n, r.n + 1), centres, strict=True):
        assert status_of_offset(c, r.edges_mm, r.width_mm, r.n) == s
    assert np.all(np.diff(centres) > 0)


def test_layout_keeps_the_panel_clear_of_the_ffc(scenario):
    L = mv.make_layout(scenario)
    f, k, m = scenario.ffc, scenario.socket, scenario.motion
    # bars start above the hanging FFC and its pad, text above the bars, plot right of them
    assert L.bar_base_z > k.housing_height + m.approach_height + f.free_length
    assert L.text_origin[2] > L.bar_base_z + L.bar_height
    assert L.plot_origin[0] > L.bar_x(scenario.regions.n) + 0.5 * L.bar_pitch
    assert L.panel_y < -0.5 * k.housing_depth  # between the camera and the gripper
    assert L.camera[1] < L.panel_y  # the camera looks from -y
    assert L.ghost_size[0] == pytest.approx(f.width)


def test_bar_heights(scenario):
    L = mv.make_layout(scenario)
    h = mv.bar_heights([0.0, 0.5, 1.0, 2.0, -1.0], L)
    assert h[1] == pytest.approx(0.5 * L.bar_height)
    assert h[2] == pytest.approx(L.bar_height) and h[3] == pytest.approx(L.bar_height)
    assert h[0] > 0 and h[4] > 0  # never a singular scale
    assert h[0] < 0.01 * L.bar_height


def test_ghost_levels():
    b = [0.0, 0.01, 0.05, 0.2, 0.5, 0.24, 0.0]
    lev = mv.ghost_levels(b, estimate=1, n=3)
    top = len(mv.GHOST_ALPHAS) - 1
    assert lev[4] == top  # ŝ = R1 is the near-opaque one
    assert lev[0] == -1 and lev[1] == -1 and lev[6] == -1  # below 2 %: hidden
    assert lev[2] == 0 and lev[3] == 1 and lev[5] == 1
    assert all(x < top for i, x in enumerate(lev) if i != 4)
    # opacity grows with belief
    assert mv.GHOST_ALPHAS == tuple(sorted(mv.GHOST_ALPHAS))
    assert mv.ghost_levels([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9], -3, 3)[6] == top - 1


def test_overlay_lines():
    a = mv.overlay_lines(2, 0, 0.99912, -1, 3, stopped=True)
    assert a == ["ITER 2  EST M  GAMMA 0.9991", "PERCEPTION L1  STOP"]
    b = mv.overlay_lines(None, 1, math.nan, None, 3)
    assert b == ["ITER -  EST R1  GAMMA -", "PERCEPTION -"]


def test_trace_polylines_scale_and_time():
    samples = np.array([[10.0, 0, 0, 0], [10.5, 50, -100, 25], [11.0, 0, 0, 100]])
    x, y, z = mv.trace_polylines(samples, origin=(1.0, 2.0, 3.0), size=(4.0, 2.0))
    assert x.shape == (3, 3)
    assert np.allclose(x[0], [1.0, 3.0, 5.0])  # time span mapped onto the width
    assert np.allclose(x[1], 2.0)
    # full scale = the largest |count| (100): zero in the middle, ±100 at the edges
    assert np.allclose(x[2], [4.0, 4.5, 4.0])
    assert np.allclose(y[2], [4.0, 3.0, 4.0])
    assert np.allclose(z[2], [4.0, 4.25, 5.0])
    # with a fixed window the partial stroke covers part of the width only
    xw, _, _ = mv.trace_polylines(samples, (0, 0, 0), (4.0, 2.0), duration=4.0)
    assert np.allclose(xw[0], [0.0, 0.5, 1.0])
    assert mv.trace_polylines(np.zeros((0, 4)), (0, 0, 0), (1, 1))[0].shape == (3, 0)
