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
plus the animation into one file (~2.5 MB: the viewer's JavaScript is inlined).
"""

import sys
from pathlib import Path


class Recorder:
    """Record what a diagram draws into `meshcat` and write it as a standalone HTML file."""

    def __init__(self, meshcat, diagram=None, fps: float = None):
        from twin.meshcat_viz import find_meshcat_visualizers

        self._meshcat = meshcat
        self._visualizers = find_meshcat_visualizers(diagram) if diagram is not None else []
        self._fps = fps
        self._started = False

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

    def write(self, out_html) -> Path:
        """Stop, publish the animation to the page and write the self-contained HTML."""
        if not self._started:
            raise RuntimeError("Recorder.write() before start(): nothing was recorded")
        out = Path(out_html)
        if out.suffix.lower() not in (".html", ".htm"):
            raise ValueError(f"replay file {out} must end in .html")
        if out.parent and not out.parent.exists():
            raise FileNotFoundError(f"replay folder {out.parent} does not exist (for {out})")
        self._meshcat.StopRecording()
        animation = self._meshcat.get_mutable_recording()
        animation.set_autoplay(True)
        self._meshcat.PublishRecording()
        out.write_text(self._meshcat.StaticHtml(), encoding="utf-8")
        return out


def record_episode_html(scenario, offset_mm: float, seed: int, variant: str, out_html,
                        meshcat=None, ghosts: bool = True, stream=None) -> Path:
    """Run one physics episode and write its self-contained replay to `out_html`; its path.

    `variant` is the controller variant of `twin.episode` ("with_memory" / "without_memory" /
    ...). A Meshcat on loopback is started when none is given (and closed with this function).
    """
    from twin import episode

    stream = stream or sys.stderr
    out = Path(out_html)
    if out.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"replay file {out} must end in .html")
    if meshcat is None:
        from twin.meshcat_viz import StartMeshcat

        meshcat = StartMeshcat(stream=stream)
    run = episode.run_episode(scenario, offset_mm, seed, variant, meshcat=meshcat,
                              record_html=out, ghosts=ghosts)
    del run
    return out
