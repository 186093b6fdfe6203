"""Self-contained meshcat replays (one HTML file that opens from disk with no server).

`record_episode_html(scenario, offset_mm, seed, variant, out_html) -> Path` runs one closed-loop
episode of the physics twin (`twin.episode.BuildEpisodeDiagram`) with the station's meshcat
geometry and this project's overlays (`twin.meshcat_viz`), records it and writes
`Meshcat.StaticHtml()`; `ffc-twin study` embeds such a file in report.html and `--record
FILE.html` of `ffc-twin simulate` / `ffc-twin view` writes one.

How the recording works: the MeshcatVisualizers of the diagram record the plant's poses
(`StartRecording`, frames at 1/publish_period); the overlay systems pass their context time as
`time_in_recording`, so bars, ghosts, texts and traces are keyframes in the same animation.
`PublishRecording` turns it into the page's animation and `StaticHtml` snapshots the scene tree
plus the animation into one file. Measured: 2.42 MB for an episode cut after 0.06 s (the
viewer's JavaScript is inlined), then about 0.1 MB per simulated second of an episode, some
0.2 MB per stroke: 2.80 MB for a 2-stroke episode of 4.1 s, 2.99 MB for a 3-stroke one.
"""

import os
import sys
import threading
from pathlib import Path


class Recorder:
    """Record what a diagram draws into `meshcat` and write it as a standalone HTML file."""

    def __init__(self, meshcat, diagram=None, fps: float = None):
        from twin.meshcat_viz import find_meshcat_visualizers

        self._meshcat = meshcat
        self._visualizers = find_meshcat_visualizers(diagram) if diagram is not None else []
        self._fps = fps
        self._started = False
        self._published = False

    def start(self) -> None:
        """Call before `Simulator.Initialize()` so the first frame is in the animation."""
        if self._visualizers:
            for v in self._visualizers:
                v.StartRecording(set_transforms_while_recording=True)
            if self._fps is not None:
                self._meshcat.StartRecording(self._fps, True)
        else:
            self._meshcat.StartRecording(self._fps or 32.0, True)
        self._started = True

    def publish(self) -> None:
        """Stop recording and send the animation to the page (live browsers can replay it)."""
        if not self._started:
            raise RuntimeError("Recorder.publish() before start(): nothing was recorded")
        self._meshcat.StopRecording()
        self._meshcat.get_mutable_recording().set_autoplay(True)
        self._meshcat.PublishRecording()
        self._published = True

    def write(self, out_html) -> Path:
        """Publish (if not yet) and write the self-contained HTML; its path."""
        out = check_html_path(out_html)
        if not self._published:
            self.publish()
        return write_static_html(self._meshcat, out)


def check_html_path(out_html) -> Path:
    """The replay path, refused before any work if it cannot be an HTML file we can write."""
    if not str(out_html).strip():
        raise ValueError("replay file: the path is empty")
    out = Path(out_html)
    if out.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"replay file {out}: the name must end in .html")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"replay file {out}: folder {parent} does not exist")
    if out.is_dir():
        raise IsADirectoryError(f"replay file {out} is a folder")
    existed = out.exists()
    try:  # (a read-only folder or file, /proc: refused now, not after the episode)
        with open(out, "a", encoding="utf-8"):
            pass
    except OSError as e:
        raise OSError(f"replay file {out}: cannot write it ({e.strerror or e})") from None
    if not existed:
        out.unlink(missing_ok=True)
    return out


def save_replay(meshcat, out_html, stream=None) -> bool:
    """`write_static_html`, saying where it went on `stream` (default stderr); a write that
    fails (a full disk) is one `ffc-twin: error:` line and False, so the command still
    prints its results (the episode's table and --json line) before exiting non-zero."""
    stream = sys.stderr if stream is None else stream
    try:
        path = write_static_html(meshcat, out_html)
    except OSError as e:
        print(f"ffc-twin: error: --record {out_html}: cannot write the replay "
              f"({e.strerror or e}); the episode's results are unaffected", file=sys.stderr)
        return False
    print(f"meshcat: replay written to {path}", file=stream, flush=True)
    return True


def write_static_html(meshcat, out_html) -> Path:
    """Meshcat's current scene + published animation as one HTML file (no server needed)."""
    from twin.cli_common import write_atomic

    out = check_html_path(out_html)
    # (in one piece: a full disk left a 1 MB cut page, the old replay destroyed)
    write_atomic(out, meshcat.StaticHtml().encode("utf-8"))
    return out


# The Meshcat that `record_episode_html` records into where the caller gives none: (pid, it),
# one per process, its runs one at a time. pydrake never frees a diagram holding Python systems
# (Drake #22515) and the diagram keeps its Meshcat's server alive: a new server per call left
# a listening port (7000, 7001, ...), a thread, 5 fds and ~8 MB behind each, and ~200 calls
# used up 1024 fds. (Keyed by pid: a forked child has the object but not its server thread.)
_PROCESS_MESHCAT = None
_PROCESS_MESHCAT_LOCK = threading.Lock()


def _process_meshcat(stream):
    """This process's replay Meshcat, its scene and recording cleared for a new run."""
    global _PROCESS_MESHCAT
    if _PROCESS_MESHCAT is not None and _PROCESS_MESHCAT[0] == os.getpid():
        meshcat = _PROCESS_MESHCAT[1]
        # Clear what the last run left (also one cut short: a fault, Ctrl-C): its recording
        # (the next publish replaces the animation the server holds), the station's /drake
        # geometry and this project's overlays; the properties and camera every run sets
        # again. The page is then the one a new server gives, but for the three.js object
        # uuids (Drake numbers them per server from a fixed seed, never reset).
        from twin.meshcat_viz import ROOT

        meshcat.StopRecording()
        meshcat.DeleteRecording()
        meshcat.Delete()
        meshcat.Delete(ROOT)
        return meshcat
    from twin.meshcat_viz import StartMeshcat

    meshcat = StartMeshcat(stream=stream or sys.stderr)
    _PROCESS_MESHCAT = (os.getpid(), meshcat)
    return meshcat


def record_episode_html(scenario, offset_mm: float, seed: int, variant: str, out_html,
                        meshcat=None, classifier=None, stream=None) -> Path:
    """Run one physics episode and write its self-contained replay to `out_html`; its path.

    `variant` is a controller variant of `twin.episode` ("with_memory", "without_memory", ...).
    Without `meshcat`, the process's own is used: started on loopback (first free port from
    7000) at the first such call and reused by the later ones (one at a time), cleared before
    each run; its replays are a new server's but for the three.js object uuids.
    `classifier` replaces the scenario's perception model (see `twin.episode.run_episode`).
    A faulted episode still writes its replay (up to the fault), so it can be inspected.
    """
    from twin.episode import run_episode

    out = check_html_path(out_html)
    if meshcat is not None:
        run_episode(scenario, offset_mm, seed, variant, meshcat=meshcat, classifier=classifier)
        return write_static_html(meshcat, out)
    with _PROCESS_MESHCAT_LOCK:
        meshcat = _process_meshcat(stream)
        run_episode(scenario, offset_mm, seed, variant, meshcat=meshcat, classifier=classifier)
        return write_static_html(meshcat, out)
