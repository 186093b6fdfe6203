"""Meshcat views of an insertion episode: the study's Fig. 5 drawn in the scene, live.

What sits in the scene (all under `/ffc_twin`, beside the station's `/drake/illustration` geometry):

- `belief/bar_<k>`: one bar per region L_n..R_n above the socket (in front of the gripper),
  height = the memory's current P(s); `belief/marker` sits under the estimated status ŝ and
  `belief/target` is the γ_target line (a stop needs the M bar above it).
- `ghosts/s<k>/a<j>`: optional translucent FFCs at the region centres (the candidate offsets).
  Meshcat animations can switch `visible` but not opacity, so each ghost has a few copies of
  rising opacity and the belief picks which one shows; ŝ's ghost is the most opaque one.
- `overlay/text<i>`: iteration, ŝ, γ and the last perception as stroke-font line segments (Drake's
  Meshcat has no text object); a new object per distinct text, the older one hidden, so the
  recorded replay switches text with `visible` keyframes.
- `tactile/`: a small x/y/z plot of the current stroke's counts: `live/` grows while the stroke
  records, `stroke<seq>` holds each completed stroke. In a recording each stroke's trace is shown
  from that stroke's start (its keyframes are written when the stroke completes).

Everything drawn in a recording passes the context time as `time_in_recording`, so the same
systems serve the live view and `twin.meshcat_replay`'s self-contained HTML. Units: the scene is
in metres (world frame of CONTRIBUTING.md: slot centre at the origin, z up, FFC width along x).

`StartMeshcat` opens Meshcat on loopback, moving to the next free port if the asked one is busy.
`AddEpisodeVisualization` adds the systems to a builder and connects them to the station /
memory / perception ports it finds by name. pydrake is imported at module level: the CLI modules
import this file only inside `run`.
"""

import dataclasses as dc
import math
import sys

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Meshcat, MeshcatParams, Rgba
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from twin import ports
from twin.regions import region_interval

ROOT = "/ffc_twin"
BELIEF = f"{ROOT}/belief"
GHOSTS = f"{ROOT}/ghosts"
OVERLAY = f"{ROOT}/overlay"
TACTILE = f"{ROOT}/tactile"

# Port names this module reads from the controller's systems (reliability/system.py,
# perception/system.py); `AddEpisodeVisualization` connects whichever exist.
MEMORY_BELIEF = "memory.belief"  # vector 2n+1: P(s) for s = -n..n
MEMORY_ESTIMATE = "memory.estimate"  # vector 1: ŝ
MEMORY_RELIABILITY = "memory.reliability"  # vector 1: γ = P(ŝ)
PERCEPTION_STATUS = "perception.status"  # vector 2: [stroke_seq, z] of the last stroke
MEMORY_ITERATION = "memory.iteration"  # vector 1: strokes processed so far
MEMORY_STOP = "memory.stop"  # vector 1: 1 once the policy stopped

# Opacity steps of a ghost FFC (belief thresholds below); the last one is ŝ's.
GHOST_ALPHAS = (0.05, 0.10, 0.18, 0.30)
GHOST_THRESHOLDS = (0.02, 0.10, 0.35)

BAR_COLOUR = Rgba(0.35, 0.55, 0.85, 0.9)
BAR_M_COLOUR = Rgba(0.2, 0.75, 0.3, 0.9)
MARKER_COLOUR = Rgba(1.0, 0.85, 0.0, 1.0)
TARGET_COLOUR = Rgba(0.85, 0.1, 0.1, 1.0)
TEXT_COLOUR = Rgba(0.05, 0.05, 0.05, 1.0)
GHOST_COLOUR = (0.65, 0.3, 0.95)  # violet: apart from the gold FFC, orange pad
AXIS_COLOUR = Rgba(0.3, 0.3, 0.3, 1.0)
TRACE_COLOURS = (Rgba(0.85, 0.1, 0.1, 1.0), Rgba(0.1, 0.6, 0.1, 1.0), Rgba(0.1, 0.2, 0.9, 1.0))


# --------------------------------------------------------------------------------------------
# Meshcat on loopback, busy port -> next free one
# --------------------------------------------------------------------------------------------
def _new_meshcat(params) -> Meshcat:
    """Drake logs from C++ while it starts the server: a Ctrl-C or SIGTERM raised inside that
    logging callback was swallowed by spdlog, and the command ran on to exit 0 (replacing its
    --record). Held for the start, raised after it."""
    from twin.cli_common import interrupts_held

    with interrupts_held():
        return Meshcat(params)


def StartMeshcat(host: str = "127.0.0.1", port=None, tries: int = 50, stream=None) -> Meshcat:
    """A Meshcat server on `host`; with `port` busy, the next free one, saying so on `stream`.

    `port=None` lets Drake pick the first free port from 7000. No display is needed: the server
    only serves the page; rendering happens in whatever browser connects.
    """
    stream = stream or sys.stderr
    pattern = web_url_pattern(host)
    if port is None:
        return _new_meshcat(MeshcatParams(host=host, web_url_pattern=pattern))
    port = int(port)
    if not (port == 0 or 1024 <= port <= 65535):
        raise ValueError(f"meshcat port must be 0 or 1024..65535, got {port}")
    last_port = min(port + tries, 65536) - 1  # (the ports end at 65535)
    last = None
    for candidate in ([0] if port == 0 else range(port, last_port + 1)):
        try:
            meshcat = _new_meshcat(MeshcatParams(host=host, port=candidate,
                                                 web_url_pattern=pattern))
        except RuntimeError as e:
            last = e
            continue
        if candidate != port:
            print(f"meshcat: port {port} is busy; using {meshcat.port()} instead",
                  file=stream)
        return meshcat
    where = "" if port == 0 else f" in {port}..{last_port}" if last_port > port else f" {port}"
    raise RuntimeError(f"meshcat: no free port{where} on {host}: {last}")


def listens_on_all_interfaces(host: str) -> bool:
    """`host` is a wildcard address (0.0.0.0, ::): the server listens on every interface."""
    import ipaddress

    try:
        return ipaddress.ip_address(str(host).split("%")[0]).is_unspecified
    except ValueError:
        return False


def web_url_pattern(host: str) -> str:
    """Drake's MeshcatParams.web_url_pattern for `host`: an IPv6 address goes in brackets
    (http://[::1]:7000; Drake's default gives http://::1:7000, which no browser opens), its
    zone index "%" written %25 as a URL needs (RFC 6874). A wildcard host (0.0.0.0, ::) is
    no address to open: its URL names loopback (127.0.0.1, [::1]), where the server also
    listens. Drake fills {port}, and {host}."""
    host = str(host)
    if listens_on_all_interfaces(host):
        return "http://[::1]:{port}" if ":" in host else "http://127.0.0.1:{port}"
    if ":" in host and not host.startswith("["):
        return "http://[" + host.replace("%", "%25") + "]:{port}"
    return "http://{host}:{port}"


# --------------------------------------------------------------------------------------------
# A tiny stroke font (line segments), since Drake's Meshcat has no text object
# --------------------------------------------------------------------------------------------
_BOX = [(0, 0), (4, 0), (4, 6), (0, 6), (0, 0)]
_GLYPHS = {
    "0": [_BOX, [(0, 1), (4, 5)]],
    "1": [[(1, 5), (2, 6), (2, 0)], [(1, 0), (3, 0)]],
    "2": [[(0, 6), (4, 6), (4, 3), (0, 3), (0, 0), (4, 0)]],
    "3": [[(0, 6), (4, 6), (4, 0), (0, 0)], [(1, 3), (4, 3)]],
    "4": [[(0, 6), (0, 3), (4, 3)], [(4, 6), (4, 0)]],
    "5": [[(4, 6), (0, 6), (0, 3), (4, 3), (4, 0), (0, 0)]],
    "6": [[(4, 6), (0, 6), (0, 0), (4, 0), (4, 3), (0, 3)]],
    "7": [[(0, 6), (4, 6), (1, 0)]],
    "8": [_BOX, [(0, 3), (4, 3)]],
    "9": [[(4, 3), (0, 3), (0, 6), (4, 6), (4, 0), (0, 0)]],
    "A": [[(0, 0), (0, 4), (2, 6), (4, 4), (4, 0)], [(0, 3), (4, 3)]],
    "B": [[(0, 0), (0, 6), (3, 6), (4, 5), (4, 4), (3, 3), (0, 3)],
          [(3, 3), (4, 2), (4, 1), (3, 0), (0, 0)]],
    "C": [[(4, 6), (0, 6), (0, 0), (4, 0)]],
    "D": [[(0, 0), (0, 6), (2, 6), (4, 4), (4, 2), (2, 0), (0, 0)]],
    "E": [[(4, 6), (0, 6), (0, 0), (4, 0)], [(0, 3), (3, 3)]],
    "F": [[(4, 6), (0, 6), (0, 0)], [(0, 3), (3, 3)]],
    "G": [[(4, 6), (0, 6), (0, 0), (4, 0), (4, 3), (2, 3)]],
    "H": [[(0, 6), (0, 0)], [(4, 6), (4, 0)], [(0, 3), (4, 3)]],
    "I": [[(1, 6), (3, 6)], [(2, 6), (2, 0)], [(1, 0), (3, 0)]],
    "J": [[(4, 6), (4, 0), (0, 0), (0, 2)]],
    "K": [[(0, 6), (0, 0)], [(4, 6), (0, 3), (4, 0)]],
    "L": [[(0, 6), (0, 0), (4, 0)]],
    "M": [[(0, 0), (0, 6), (2, 3), (4, 6), (4, 0)]],
    "N": [[(0, 0), (0, 6), (4, 0), (4, 6)]],
    "O": [_BOX],
    "P": [[(0, 0), (0, 6), (4, 6), (4, 3), (0, 3)]],
    "Q": [_BOX, [(2, 2), (4, -1)]],
    "R": [[(0, 0), (0, 6), (4, 6), (4, 3), (0, 3), (4, 0)]],
    "S": [[(4, 6), (0, 6), (0, 3), (4, 3), (4, 0), (0, 0)]],
    "T": [[(0, 6), (4, 6)], [(2, 6), (2, 0)]],
    "U": [[(0, 6), (0, 0), (4, 0), (4, 6)]],
    "V": [[(0, 6), (2, 0), (4, 6)]],
    "W": [[(0, 6), (1, 0), (2, 3), (3, 0), (4, 6)]],
    "X": [[(0, 6), (4, 0)], [(0, 0), (4, 6)]],
    "Y": [[(0, 6), (2, 3), (4, 6)], [(2, 3), (2, 0)]],
    "Z": [[(0, 6), (4, 6), (0, 0), (4, 0)]],
    ".": [[(2, 0), (2, 0.6)]],
    ",": [[(2, 0.6), (1.5, -1)]],
    "=": [[(0, 2), (4, 2)], [(0, 4), (4, 4)]],
    "-": [[(0, 3), (4, 3)]],
    "+": [[(0, 3), (4, 3)], [(2, 1), (2, 5)]],
    ":": [[(2, 1), (2, 1.6)], [(2, 4), (2, 4.6)]],
    "^": [[(0, 4), (2, 6), (4, 4)]],
    "/": [[(0, 0), (4, 6)]],
    "(": [[(3, 6), (1, 4), (1, 2), (3, 0)]],
    ")": [[(1, 6), (3, 4), (3, 2), (1, 0)]],
    "%": [[(0, 0), (4, 6)], [(0, 6), (1, 6), (1, 5), (0, 5), (0, 6)],
          [(3, 1), (4, 1), (4, 0), (3, 0), (3, 1)]],
    "_": [[(0, 0), (4, 0)]],
    "?": [[(0, 5), (1, 6), (3, 6), (4, 5), (4, 4), (2, 3), (2, 2)], [(2, 0), (2, 0.6)]],
    " ": [],
}
GLYPH_ADVANCE = 6.0  # font units per character (glyphs are 4 wide, 6 high)


def text_segments(text: str, height: float, origin=(0.0, 0.0, 0.0)):
    """Line segments (start 3×N, end 3×N, metres) spelling `text` in the world x–z plane.

    Characters are `height` tall, written along +x from `origin` (the bottom-left corner), facing
    a viewer on the -y side. Lower case is drawn as upper case; unknown characters as '?'.
    """
    s = height / 6.0
    ox, oy, oz = (float(v) for v in origin)
    starts, ends = [], []
    for i, ch in enumerate(str(text).upper()):
        strokes = _GLYPHS.get(ch, _GLYPHS["?"])
        x0 = ox + i * GLYPH_ADVANCE * s
        for poly in strokes:
            for (u0, v0), (u1, v1) in zip(poly[:-1], poly[1:], strict=True):
                starts.append((x0 + u0 * s, oy, oz + v0 * s))
                ends.append((x0 + u1 * s, oy, oz + v1 * s))
    if not starts:
        return np.zeros((3, 0)), np.zeros((3, 0))
    return np.asarray(starts, float).T.copy(), np.asarray(ends, float).T.copy()


def text_width(text: str, height: float) -> float:
    return len(str(text)) * GLYPH_ADVANCE * height / 6.0


# --------------------------------------------------------------------------------------------
# Layout and pure helpers (tested directly; the LeafSystems are thin wrappers)
# --------------------------------------------------------------------------------------------
def status_label(s: int, n: int) -> str:
    """'L3'..'L1', 'M', 'R1'..'R3' as in the published labels (negative = left)."""
    s = int(s)
    if s == 0:
        return "M"
    return f"{'L' if s < 0 else 'R'}{abs(s)}" if abs(s) <= n else f"?{s}"


def region_centres_mm(regions) -> np.ndarray:
    """Centre (mm, world x) of each region s = -n..n: where a ghost FFC of that status sits."""
    return np.array([0.5 * sum(region_interval(s, regions.edges_mm, regions.width_mm))
                     for s in range(-regions.n, regions.n + 1)])


@dc.dataclass(frozen=True)
class SceneLayout:
    """Where the visual aids sit (m, world frame), derived from the scenario's geometry."""

    n: int
    bar_pitch: float
    bar_width: float
    bar_depth: float
    bar_height: float  # the height of a bar at P(s) = 1
    bar_base_z: float
    panel_y: float  # the panel plane, between the camera (at -y) and the gripper
    label_height: float
    text_origin: tuple
    text_height: float
    line_pitch: float
    plot_origin: tuple  # bottom-left of the tactile plot
    plot_size: tuple  # (width along x, height along z)
    ghost_z: float  # centre height of a ghost FFC box
    ghost_size: tuple
    camera: tuple
    target: tuple

    def bar_x(self, k: int) -> float:
        """World x of the bar of status k (k = -n..n)."""
        return k * self.bar_pitch


def make_layout(scenario) -> SceneLayout:
    """Bars above the hanging FFC and its pad, the overlay above them, the plot to their right."""
    n = scenario.regions.n
    k = scenario.socket
    f = scenario.ffc
    top = k.housing_height
    half = max(0.7 * k.housing_width, (n + 0.5) * 3.5e-3)
    pitch = 2.0 * half / (2 * n + 1)
    ghost_top = top + scenario.motion.approach_height + f.free_length
    # Above the pad that holds the FFC (pad.size = [x, z, y]) and in front of the gripper (the
    # camera looks from -y), so neither hides the bars.
    pad_size = getattr(scenario.pad, "size", None) or [0.0, 10.0e-3, 0.0]
    bar_base = ghost_top + float(pad_size[1]) + 3.0e-3
    bar_h = 14.0e-3
    panel_y = -0.5 * k.housing_depth - 6.0e-3
    text_h = 1.4e-3
    text_origin = (-half, panel_y, bar_base + bar_h + 3.5e-3)
    plot_w, plot_h = 26.0e-3, 14.0e-3
    plot_origin = (half + 5.0e-3, panel_y, bar_base)
    ghost_z = top + scenario.motion.approach_height + 0.5 * f.free_length
    cx = 0.5 * (-half + plot_origin[0] + plot_w)
    cz = 0.5 * (top + text_origin[2] + 2 * text_h)
    width_span = plot_origin[0] + plot_w + half
    distance = 0.8 * width_span + 0.03
    return SceneLayout(
        n=n, bar_pitch=pitch, bar_width=0.75 * pitch, bar_depth=1.0e-3, bar_height=bar_h,
        bar_base_z=bar_base, panel_y=panel_y, label_height=1.2e-3,
        text_origin=text_origin, text_height=text_h, line_pitch=2.0 * text_h,
        plot_origin=plot_origin, plot_size=(plot_w, plot_h), ghost_z=ghost_z,
        ghost_size=(f.width, max(f.thickness, 0.2e-3), f.free_length),
        camera=(cx, panel_y - distance, cz + 0.3 * distance), target=(cx, 0.0, cz))


def AddStationVisualization(builder, meshcat: Meshcat, scenario, plant=None, scene_graph=None,
                            contacts: bool = None):
    """MeshcatVisualizers and the ContactVisualizer of the station's plant, as
    `scenario.visualization` asks.

    Used instead of `ApplyVisualizationConfig`, which with the scenario's `lcm_bus: ""` (no LCM
    here) refuses to build and otherwise adds LCM publishers; the fields map as Drake maps
    them: `publish_illustration` (prefix `illustration`, `default_illustration_color`),
    `publish_proximity` (prefix `proximity`, hidden until switched on in meshcat's controls,
    hydroelastic meshes shown, `default_proximity_color`, `initial_proximity_alpha`),
    `publish_contacts`, and `publish_period`, `delete_on_initialization_event`,
    `enable_alpha_sliders` for each (the fields that have no effect are refused by
    twin.scenario). Contact arrows are scaled for the station's forces (~0.1–5 N): 200 N per
    metre, 5 mm per mN·m. `contacts` overrides `publish_contacts`. Returns (illustration
    visualizer, contact visualizer), None for one not asked for.
    """
    from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams, Role
    from pydrake.multibody.meshcat import ContactVisualizer, ContactVisualizerParams

    if scene_graph is None:
        scene_graph = builder.GetSubsystemByName("scene_graph")
    if plant is None:
        plant = builder.GetSubsystemByName("plant")
    v = scenario.visualization
    contacts = v.publish_contacts if contacts is None else bool(contacts)
    common = dict(publish_period=v.publish_period,
                  delete_on_initialization_event=v.delete_on_initialization_event,
                  enable_alpha_slider=v.enable_alpha_sliders)
    vis = None
    if v.publish_illustration:
        vis = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat,
            MeshcatVisualizerParams(role=Role.kIllustration, prefix="illustration",
                                    default_color=v.default_illustration_color, **common))
    if v.publish_proximity:
        MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat,
            MeshcatVisualizerParams(role=Role.kProximity, prefix="proximity",
                                    default_color=v.default_proximity_color,
                                    initial_alpha_slider_value=v.initial_proximity_alpha,
                                    visible_by_default=False, show_hydroelastic=True,
                                    **common))
    contact = None
    if contacts:
        contact = ContactVisualizer.AddToBuilder(
            builder, plant, meshcat,
            ContactVisualizerParams(publish_period=v.publish_period, newtons_per_meter=200.0,
                                    newton_meters_per_meter=5.0, radius=0.3e-3,
                                    force_threshold=0.02, moment_threshold=1e-4,
                                    delete_on_initialization_event=(
                                        v.delete_on_initialization_event)))
    frame_socket(meshcat, scenario)
    return vis, contact


def frame_socket(meshcat: Meshcat, scenario, layout: SceneLayout = None) -> None:
    """Point the camera at the socket, the belief bars and the tactile plot."""
    layout = layout or make_layout(scenario)
    meshcat.SetCameraPose(np.array(layout.camera), np.array(layout.target))
    # The world axes (1 m long) would cut through the millimetre-scale panel.
    meshcat.SetProperty("/Axes", "visible", False)


def bar_heights(belief, layout: SceneLayout) -> np.ndarray:
    """Bar heights (m) for P(s); never exactly 0 (a zero scale would be a singular transform)."""
    b = np.clip(np.asarray(belief, float), 0.0, 1.0)
    return np.maximum(b, 1e-3) * layout.bar_height


def ghost_levels(belief, estimate, n: int) -> list:
    """Per status s = -n..n the opacity step shown (index into GHOST_ALPHAS) or -1 (hidden).

    ŝ's ghost is the most opaque; `estimate` None (no ŝ, e.g. the idle station) gives none
    that step."""
    b = np.asarray(belief, float)
    levels = []
    for i, p in enumerate(b):
        if estimate is not None and i - n == int(estimate):
            levels.append(len(GHOST_ALPHAS) - 1)
        elif p < GHOST_THRESHOLDS[0]:
            levels.append(-1)
        else:
            levels.append(min(int(np.searchsorted(GHOST_THRESHOLDS, p, side="right")) - 1,
                              len(GHOST_ALPHAS) - 2))
    return levels


def overlay_lines(iteration, estimate, reliability, perception, n: int, stopped=None) -> list:
    """The overlay's text lines: iteration, ŝ, γ (reliability) and the last perception z."""
    def lab(v):
        return status_label(int(v), n) if v is not None and math.isfinite(v) else "-"

    it = "-" if iteration is None or iteration < 0 else str(int(iteration))
    if reliability is None or not math.isfinite(reliability):
        gamma = "-"
    else:
        gamma = f"{reliability:.4f}"
    first = f"ITER {it}  EST {lab(estimate)}  GAMMA {gamma}"
    second = f"PERCEPTION {lab(perception)}"
    if stopped:
        second += "  STOP"
    return [first, second]


def trace_polylines(samples, origin, size, full_scale=None, duration=None):
    """Plot coordinates (three 3×T arrays, x/y/z channels) of a stroke's counts.

    `samples` is (T, 4): time (s) then x y z counts. Time runs along +x over `duration`
    (default: the samples' span), counts along z, symmetric about the plot's middle, scaled to
    ±`full_scale` (default: the largest |count|, at least 1).
    """
    a = np.asarray(samples, float).reshape(-1, 4)
    ox, oy, oz = origin
    w, h = size
    if len(a) == 0:
        return [np.zeros((3, 0))] * 3
    t = a[:, 0] - a[0, 0]
    span = duration if duration else max(float(t[-1]), 1e-9)
    fs = full_scale or max(float(np.max(np.abs(a[:, 1:]))), 1.0)
    x = ox + np.clip(t / span, 0.0, 1.0) * w
    lines = []
    for c in range(3):
        z = oz + 0.5 * h + 0.5 * h * np.clip(a[:, 1 + c] / fs, -1.0, 1.0)
        lines.append(np.vstack([x, np.full_like(x, oy), z]))
    return lines


# --------------------------------------------------------------------------------------------
# Belief bars, ghosts and the overlay text
# --------------------------------------------------------------------------------------------
@dc.dataclass(frozen=True)
class _BeliefState:
    key: tuple = ()  # what was last drawn (belief, estimate, ...), () = nothing yet
    text_count: int = 0
    text: tuple = ()
    levels: tuple = ()


class BeliefVisualizer(LeafSystem):
    """Draws P(s) as bars above the socket, the ghosts and the overlay text, at `period`.

    Inputs (each optional; an unconnected one shows as '-'): `memory.belief` (2n+1),
    `memory.estimate` (1), `memory.reliability` (1), `perception.status` (2: [seq, z]),
    `memory.iteration` (1: strokes processed; else `arm.status` (4) completed_seq),
    `memory.stop` (1, > 0.5 = the policy stopped). Without a belief input the bars stay uniform;
    without an estimate input there is no ŝ: '-' in the overlay, no marker, no ŝ ghost.
    `reliability=False` (a policy that gives no γ, e.g. without_memory) shows γ as '-' from the
    start, where the memory's output holds the prior's max until the first stroke.
    Redraws only when a value changes; what it drew last lives in abstract state.
    """

    def __init__(self, meshcat: Meshcat, scenario, period: float = None, ghosts: bool = True,
                 gamma_target: float = None, reliability: bool = True):
        super().__init__()
        self._meshcat = meshcat
        self._n = scenario.regions.n
        self._layout = make_layout(scenario)
        self._ghosts = bool(ghosts)
        self._reliability = bool(reliability)
        self._centres_m = 1e-3 * region_centres_mm(scenario.regions)
        self._gamma_target = (scenario.memory.gamma_target if gamma_target is None
                              else float(gamma_target))
        period = period or scenario.visualization.publish_period
        self._period = period
        m = 2 * self._n + 1
        self.belief_input = self.DeclareVectorInputPort(MEMORY_BELIEF, m)
        self.estimate_input = self.DeclareVectorInputPort(MEMORY_ESTIMATE, 1)
        self.reliability_input = self.DeclareVectorInputPort(MEMORY_RELIABILITY, 1)
        self.perception_input = self.DeclareVectorInputPort(PERCEPTION_STATUS, 2)
        self.iteration_input = self.DeclareVectorInputPort(MEMORY_ITERATION, 1)
        self.arm_status_input = self.DeclareVectorInputPort(ports.ARM_STATUS, 4)
        self.stop_input = self.DeclareVectorInputPort(MEMORY_STOP, 1)
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(_BeliefState()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._DoInitialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._DoDraw)

    # -- helpers -------------------------------------------------------------------------------
    def _read(self, port, context, default=None):
        if not port.HasValue(context):
            return default
        return np.asarray(port.Eval(context), float)

    def _scene(self):
        mc, L, n = self._meshcat, self._layout, self._n
        for k in range(-n, n + 1):
            path = f"{BELIEF}/bar_{k + n}"
            mc.SetObject(f"{path}/box", Box(L.bar_width, L.bar_depth, 1.0),
                         BAR_M_COLOUR if k == 0 else BAR_COLOUR)
            label = status_label(k, n)
            w = text_width(label, L.label_height)
            st, en = text_segments(label, L.label_height,
                                   (L.bar_x(k) - 0.5 * w, L.panel_y - L.bar_depth,
                                    L.bar_base_z - 1.8 * L.label_height))
            mc.SetLineSegments(f"{BELIEF}/labels/{label}", st, en, 2.0, TEXT_COLOUR)
        # Baseline and the γ_target line across all bars.
        span = (2 * n + 1) * L.bar_pitch
        mc.SetObject(f"{BELIEF}/baseline", Box(span, L.bar_depth, 0.15e-3), AXIS_COLOUR)
        mc.SetTransform(f"{BELIEF}/baseline",
                        RigidTransform([0.0, L.panel_y, L.bar_base_z - 0.075e-3]))
        mc.SetObject(f"{BELIEF}/target", Box(span, 0.3 * L.bar_depth, 0.12e-3), TARGET_COLOUR)
        mc.SetTransform(f"{BELIEF}/target", RigidTransform(
            [0.0, L.panel_y - L.bar_depth, L.bar_base_z + self._gamma_target * L.bar_height]))
        mc.SetObject(f"{BELIEF}/marker", Box(L.bar_pitch * 0.95, 1.2 * L.bar_depth, 0.5e-3),
                     MARKER_COLOUR)
        if self._ghosts:
            gx, gy, gz = L.ghost_size
            for i in range(2 * n + 1):
                for j, alpha in enumerate(GHOST_ALPHAS):
                    path = f"{GHOSTS}/s{i - n}/a{j}"
                    mc.SetObject(path, Box(gx, gy, gz), Rgba(*GHOST_COLOUR, alpha))
                    # Just in front of the real FFC (camera side), not coplanar with it.
                    mc.SetTransform(path, RigidTransform(
                        [self._centres_m[i], -(gy + 0.3e-3), L.ghost_z]))

    def set_gamma_target(self, meshcat_time: float, gamma_target: float) -> None:
        """Move the γ_target line (operator slider); recorded at `meshcat_time`."""
        L = self._layout
        self._meshcat.SetTransform(f"{BELIEF}/target", RigidTransform(
            [0.0, L.panel_y - L.bar_depth, L.bar_base_z + float(gamma_target) * L.bar_height]),
            meshcat_time)

    def _draw_bars(self, belief, est, t):
        mc, L, n = self._meshcat, self._layout, self._n
        # The group's scale stretches the unit-high box; its translation keeps the bottom on the
        # baseline.
        for i, h in enumerate(bar_heights(belief, L)):
            path = f"{BELIEF}/bar_{i}"
            mc.SetTransform(path, RigidTransform([L.bar_x(i - n), L.panel_y,
                                                  L.bar_base_z + 0.5 * h]), t)
            mc.SetProperty(path, "scale", [1.0, 1.0, float(h)], t)
        # No ŝ (no memory.estimate input): the marker hidden, not parked under L_n.
        mc.SetProperty(f"{BELIEF}/marker", "visible", est is not None, t)
        if est is not None:
            mc.SetTransform(f"{BELIEF}/marker", RigidTransform(
                [L.bar_x(max(-n, min(n, int(est)))), L.panel_y, L.bar_base_z - 0.25e-3]), t)

    # -- events --------------------------------------------------------------------------------
    def _DoInitialize(self, context, state):
        # A fresh episode on a reused Meshcat: drop the previous one's texts and ghosts.
        for path in (BELIEF, GHOSTS, OVERLAY):
            self._meshcat.Delete(path)
        self._scene()
        state.get_mutable_abstract_state(self._state_index).set_value(_BeliefState())
        self._DoDraw(context, state)

    def _DoDraw(self, context, state):
        n, t, mc, L = self._n, context.get_time(), self._meshcat, self._layout
        old = context.get_abstract_state(self._state_index).get_value()
        belief = self._read(self.belief_input, context)
        if belief is None:
            belief = np.full(2 * n + 1, 1.0 / (2 * n + 1))
        est = self._read(self.estimate_input, context)
        est = int(round(est[0])) if est is not None else None
        rel = self._read(self.reliability_input, context) if self._reliability else None
        rel = float(rel[0]) if rel is not None else None
        z = self._read(self.perception_input, context)
        z = float(z[1]) if z is not None and z[0] > 0 else None
        # Shown 0-based (the study's "iteration 0" is the first stroke); -1 = none yet.
        done = self._read(self.iteration_input, context)
        if done is None:
            done = self._read(self.arm_status_input, context)
        iteration = int(done[0]) - 1 if done is not None else None
        stop = self._read(self.stop_input, context)
        stopped = bool(stop is not None and stop[0] > 0.5)
        key = (tuple(np.round(belief, 6)), est, rel, z, iteration, stopped)
        if key == old.key:
            return
        # A replay interpolates scale and position between keyframes: hold the old bars until
        # one frame (= our period, the recording's frame rate) before the change.
        if old.key and t - self._period > 0:
            self._draw_bars(np.asarray(old.key[0]), old.key[1], t - self._period)
        self._draw_bars(belief, est, t)
        levels = tuple(ghost_levels(belief, est, n)) if self._ghosts else ()
        for i, lev in enumerate(levels):
            if old.levels and old.levels[i] == lev:
                continue
            for j in range(len(GHOST_ALPHAS)):
                mc.SetProperty(f"{GHOSTS}/s{i - n}/a{j}", "visible", j == lev, t)
        text = tuple(overlay_lines(iteration, est, rel, z, n, stopped))
        count = old.text_count
        if text != old.text:
            path = f"{OVERLAY}/text{count}"
            x0, y0, z0 = L.text_origin
            sts, ens = [], []
            for row, line in enumerate(text):
                st, en = text_segments(line, L.text_height, (x0, y0, z0 - row * L.line_pitch))
                sts.append(st)
                ens.append(en)
            mc.SetLineSegments(path, np.hstack(sts), np.hstack(ens), 2.0, TEXT_COLOUR)
            # Hidden before now in a replay, shown from now; the previous text hidden from now.
            if t > 0:
                mc.SetProperty(path, "visible", False, 0.0)
            mc.SetProperty(path, "visible", True, t)
            if count > 0:
                mc.SetProperty(f"{OVERLAY}/text{count - 1}", "visible", False, t)
            count += 1
        state.get_mutable_abstract_state(self._state_index).set_value(
            _BeliefState(key=key, text_count=count, text=text, levels=levels))


# --------------------------------------------------------------------------------------------
# Live tactile traces of the current stroke
# --------------------------------------------------------------------------------------------
@dc.dataclass(frozen=True)
class _TraceState:
    active: bool = False
    t_start: float = 0.0
    samples: tuple = ()  # ((t, x, y, z), ...) of the stroke in progress
    last_seq: int = 0  # tactile.stroke seq drawn last
    shown: str = ""  # path of the completed-stroke trace shown now
    t_last_start: float = 0.0  # start time of the stroke `shown` belongs to


class TactileTracePlot(LeafSystem):
    """x/y/z tactile counts of the current stroke as a line plot beside the socket.

    Inputs: `tactile.counts` (3), `stroke.active` (1), `tactile.stroke` (StrokeSeries). It samples
    the counts at the sensor rate while the stroke records (the sensor's samples of the stroke,
    from its zeroed first one, a tick late) and redraws `tactile/live`; when a
    stroke completes (a new `seq` on `tactile.stroke`), its whole series becomes
    `tactile/stroke<seq>`, keyed visible from its start in a recording.
    """

    def __init__(self, meshcat: Meshcat, scenario, period: float = None):
        super().__init__()
        self._meshcat = meshcat
        self._layout = make_layout(scenario)
        m = scenario.motion
        # Expected stroke length (s): the approach gap plus the insertion depth at insert speed.
        self._window = 1.25 * (m.approach_height + m.insert_depth) / m.insert_speed
        period = period or 1.0 / scenario.sensor.sample_rate
        self.counts_input = self.DeclareVectorInputPort(ports.TACTILE_COUNTS, 3)
        self.active_input = self.DeclareVectorInputPort(ports.STROKE_ACTIVE, 1)
        self.stroke_input = self.DeclareAbstractInputPort(
            ports.TACTILE_STROKE, AbstractValue.Make(ports.StrokeSeries()))
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(_TraceState()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._DoInitialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._DoSample)

    def _axes(self):
        mc, L = self._meshcat, self._layout
        ox, oy, oz = L.plot_origin
        w, h = L.plot_size
        frame = np.array([[ox, oy, oz], [ox + w, oy, oz], [ox + w, oy, oz + h], [ox, oy, oz + h],
                          [ox, oy, oz]]).T
        mc.SetLine(f"{TACTILE}/axes/frame", frame, 1.0, AXIS_COLOUR)
        mid = np.array([[ox, oy, oz + 0.5 * h], [ox + w, oy, oz + 0.5 * h]]).T
        mc.SetLine(f"{TACTILE}/axes/zero", mid, 1.0, AXIS_COLOUR)
        st, en = text_segments("TACTILE X Y Z", L.label_height, (ox, oy, oz + h + 1.2e-3))
        mc.SetLineSegments(f"{TACTILE}/axes/title", st, en, 2.0, TEXT_COLOUR)

    def _draw(self, path, samples, duration=None):
        L = self._layout
        lines = trace_polylines(samples, L.plot_origin, L.plot_size, duration=duration)
        for c, name in enumerate("xyz"):
            if lines[c].shape[1] >= 2:
                self._meshcat.SetLine(f"{path}/{name}", lines[c], 2.0, TRACE_COLOURS[c])

    def _DoInitialize(self, context, state):
        self._meshcat.Delete(TACTILE)
        self._axes()
        # The live trace is for a live browser only: hidden throughout a replay.
        self._meshcat.SetProperty(f"{TACTILE}/live", "visible", False, 0.0)
        state.get_mutable_abstract_state(self._state_index).set_value(_TraceState())

    def _DoSample(self, context, state):
        t, mc = context.get_time(), self._meshcat
        s = context.get_abstract_state(self._state_index).get_value()
        active = (self.active_input.HasValue(context)
                  and self.active_input.Eval(context)[0] > 0.5)
        counts = (np.asarray(self.counts_input.Eval(context), float)
                  if self.counts_input.HasValue(context) else np.zeros(3))
        new = s
        # This update runs before the sensor's discrete update of the same tick, so
        # `tactile.counts` holds the sensor's previous sample: at the rising edge still the
        # last stroke's (pre-zero) reading, at the falling edge the stroke's last sample. Appended
        # while the previous tick was active, the trace holds exactly the stroke's series.
        if s.active:
            samples = s.samples + ((t, *counts),)
            new = dc.replace(new, samples=samples)
            self._draw(f"{TACTILE}/live", samples, duration=max(self._window, t - s.t_start))
        if active and not s.active:
            new = dc.replace(new, active=True, t_start=t, samples=())
            mc.SetProperty(f"{TACTILE}/live", "visible", True)
            if s.shown:
                mc.SetProperty(s.shown, "visible", False)
        elif s.active and not active:
            new = dc.replace(new, active=False)
        if self.stroke_input.HasValue(context):
            series = self.stroke_input.Eval(context)
            if int(series.seq) > s.last_seq and len(series.counts) >= 2:
                t0 = new.t_start if new.samples else float(series.t_start)
                t1 = t if not active else float(series.t_end)
                T = len(series.counts)
                times = np.linspace(t0, max(t1, t0 + 1e-6), T)
                samples = np.column_stack([times, np.asarray(series.counts, float)])
                path = f"{TACTILE}/stroke{int(series.seq)}"
                self._draw(path, samples)
                # Replay: this stroke's trace from its start; the previous one hidden then.
                if t0 > 0:
                    mc.SetProperty(path, "visible", False, 0.0)
                mc.SetProperty(path, "visible", True, t0)
                if s.shown:
                    mc.SetProperty(s.shown, "visible", False, t0)
                mc.SetProperty(f"{TACTILE}/live", "visible", False)
                new = dc.replace(new, last_seq=int(series.seq), shown=path, t_last_start=t0)
        if new is not s:
            state.get_mutable_abstract_state(self._state_index).set_value(new)


# --------------------------------------------------------------------------------------------
# Operator controls: buttons and a slider in the meshcat panel
# --------------------------------------------------------------------------------------------
NEXT_BUTTON = "Run next iteration (N)"
STOP_BUTTON = "Stop (Q)"
GAMMA_SLIDER = "gamma_target"


class OperatorControls(LeafSystem):
    """Meshcat buttons (run next iteration, stop) and a γ_target slider, read as output ports.

    Outputs: `operator.next_clicks` (1, clicks of "run next iteration" so far), `operator.stop`
    (1, 1 once "stop" was clicked), `operator.gamma_target` (1). The outputs read the browser's
    controls when evaluated (like Drake's own slider systems), uncached and stateless; plain
    Python loops can use the methods instead. `remove()` deletes the controls again.
    """

    def __init__(self, meshcat: Meshcat, gamma_target: float):
        super().__init__()
        self._meshcat = meshcat
        g = float(gamma_target)
        if not 0.0 < g < 1.0:
            raise ValueError(f"gamma_target must lie in (0, 1), got {g!r}")
        meshcat.AddButton(NEXT_BUTTON, "KeyN")
        meshcat.AddButton(STOP_BUTTON, "KeyQ")
        # The slider spans 0.5..0.9999 in steps of 1e-4, widened and refined to hold the
        # scenario's own γ_target exactly: episodes start at the stop threshold the scenario
        # names, not a clamped or rounded one.
        self._digits = next((d for d in range(4, 10) if abs(round(g, d) - g) < 1e-12), 9)
        self._scenario_gamma = g
        meshcat.AddSlider(GAMMA_SLIDER, min(0.5, g), max(0.9999, g), 10.0 ** -self._digits, g)
        self.next_output = self.DeclareVectorOutputPort(
            "operator.next_clicks", 1, self._CalcNextClicks)
        self.stop_output = self.DeclareVectorOutputPort("operator.stop", 1, self._CalcStop)
        self.gamma_output = self.DeclareVectorOutputPort(
            "operator.gamma_target", 1, self._CalcGammaTarget)
        # The values change in the browser, not in the context: never serve a cached one.
        for port in (self.next_output, self.stop_output, self.gamma_output):
            port.disable_caching_by_default()

    def _CalcNextClicks(self, context, output):
        output.SetAtIndex(0, self.next_clicks())

    def _CalcStop(self, context, output):
        output.SetAtIndex(0, float(self.stop_requested()))

    def _CalcGammaTarget(self, context, output):
        output.SetAtIndex(0, self.gamma_target())

    def next_clicks(self) -> int:
        return self._meshcat.GetButtonClicks(NEXT_BUTTON)

    def stop_requested(self) -> bool:
        return self._meshcat.GetButtonClicks(STOP_BUTTON) > 0

    def gamma_target(self) -> float:
        # Rounded to the slider's step: the browser's value is min + k·step in floating point.
        # A γ with more digits than the slider's 9 (0.9999999999) reads back as the scenario's
        # own while the slider stands there; rounded, it would be 1.0, which no filter takes.
        value = round(float(self._meshcat.GetSliderValue(GAMMA_SLIDER)), self._digits)
        return self._scenario_gamma if value == round(self._scenario_gamma, self._digits) \
            else value

    def remove(self) -> None:
        for name in (NEXT_BUTTON, STOP_BUTTON):
            self._meshcat.DeleteButton(name)
        self._meshcat.DeleteSlider(GAMMA_SLIDER)


# --------------------------------------------------------------------------------------------
# Wiring into a diagram
# --------------------------------------------------------------------------------------------
@dc.dataclass
class EpisodeVisualization:
    belief: BeliefVisualizer
    tactile: TactileTracePlot
    connected: dict  # input port name -> "subsystem.port" it was connected to


def _policy_gives_gamma(systems) -> bool:
    """False where a MemorySystem in `systems` (or their sub-diagrams) runs a policy whose step
    gives γ = nan (without_memory): its `memory.reliability` is the prior's max only until the
    first stroke, then nan. True otherwise (no memory found: the output is shown as it is)."""
    from pydrake.systems.framework import Diagram

    from reliability.system import MemorySystem

    stack = list(systems)
    while stack:
        sys_ = stack.pop()
        if isinstance(sys_, Diagram):
            stack.extend(sys_.GetSystems())
        elif isinstance(sys_, MemorySystem):
            policy = sys_.policy
            gamma = policy.step(policy.initial_belief(), 0, 0)[2]
            return bool(np.isfinite(gamma))
    return True


def _find_output(systems, name):
    for sys_ in systems:
        if sys_.HasOutputPort(name):
            return sys_, sys_.GetOutputPort(name)
    return None, None


def AddEpisodeVisualization(builder, scenario, meshcat: Meshcat, sources=(), ghosts=True,
                            frame_camera=True) -> EpisodeVisualization:
    """Add the belief bars/ghosts/overlay and the tactile plot, fed from `sources`.

    `sources` are systems already in `builder` (the station, the memory, perception, ...); each
    input is connected to the first source exporting an output of the same name
    (`memory.belief`, `memory.estimate`, `memory.reliability`, `perception.status`,
    `arm.status`, `tactile.counts`, `stroke.active`, `tactile.stroke`). Inputs nobody exports
    stay unconnected and show as '-'; so does γ where the memory's policy gives none.
    """
    belief = builder.AddSystem(BeliefVisualizer(meshcat, scenario, ghosts=ghosts,
                                                reliability=_policy_gives_gamma(sources)))
    belief.set_name("meshcat_belief")
    tactile = builder.AddSystem(TactileTracePlot(meshcat, scenario))
    tactile.set_name("meshcat_tactile")
    connected = {}
    for sys_ in (belief, tactile):
        for i in range(sys_.num_input_ports()):
            port = sys_.get_input_port(i)
            src, out = _find_output(sources, port.get_name())
            if out is None:
                continue
            builder.Connect(out, port)
            connected[port.get_name()] = f"{src.get_name()}.{out.get_name()}"
    if frame_camera:
        frame_socket(meshcat, scenario)
    return EpisodeVisualization(belief=belief, tactile=tactile, connected=connected)


def find_meshcat_visualizers(system) -> list:
    """Every MeshcatVisualizer inside `system` (recursing into sub-diagrams)."""
    from pydrake.geometry import MeshcatVisualizer
    from pydrake.systems.framework import Diagram

    found = []
    if isinstance(system, MeshcatVisualizer):
        found.append(system)
    if isinstance(system, Diagram):
        for sub in system.GetSystems():
            found.extend(find_meshcat_visualizers(sub))
    return found
