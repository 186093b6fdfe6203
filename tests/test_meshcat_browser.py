"""A recorded replay opened from disk in headless Chromium: the scene must really render.

Chromium comes from Debian (`apt-get install -y chromium`, done by .ci/run); where it is absent the
test is skipped with that reason. It runs with a fresh `--user-data-dir`, no network, no GPU
(SwiftShader renders WebGL on the CPU), lets the replay's animation play to its end in virtual
time, then checks (1) the page's scene tree (meshcat's controls list every path as a folder) holds
the FFC, the socket and this project's overlays, and (2) the screenshot is not blank and shows the
gold FFC, the socket's dark housing and the belief bars.
"""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

CHROMIUM = next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser"))
                 if p), None)
REPLAY_SECONDS = 3.2


def _chromium(args, tmp_path, timeout=120, attempts=2):
    """Run headless Chromium; software WebGL on 2 busy cores can stall a first start, so a
    timed-out run is retried once with a fresh profile and twice the time."""
    for attempt in range(attempts):
        profile = tmp_path / f"profile{attempt}"
        profile.mkdir(exist_ok=True)
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
               "--disable-background-networking", "--no-first-run", "--disable-extensions",
               f"--user-data-dir={profile}", *args]
        try:
            return subprocess.run(cmd, capture_output=True, text=True,
                                  timeout=timeout * (attempt + 1), check=False)
        except subprocess.TimeoutExpired:
            if attempt == attempts - 1:
                raise


@pytest.fixture(scope="module")
def replay_html(tmp_path_factory):
    sys.path.insert(0, str(Path(__file__).parent))
    from pydrake.geometry import Meshcat, MeshcatParams
    from pydrake.systems.analysis import Simulator
    from test_meshcat_scene import build_scene

    from twin.meshcat_replay import Recorder
    from twin.scenario import LoadScenario

    out = tmp_path_factory.mktemp("replay") / "episode.html"
    meshcat = Meshcat(MeshcatParams(host="127.0.0.1"))
    diagram, _, _ = build_scene(meshcat, LoadScenario())
    rec = Recorder(meshcat, diagram)
    rec.start()
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(REPLAY_SECONDS)
    rec.write(out)
    return out


def test_replay_is_self_contained(replay_html):
    text = replay_html.read_text(encoding="utf-8")
    assert text.lstrip().lower().startswith("<!doctype html") or "<html" in text[:500].lower()
    # No server needed: no websocket URL to connect to and no external scripts.
    assert not re.search(r"<script[^>]+src=[\"']https?://", text)
    assert "ws://127.0.0.1" not in text
    assert "set_animation" in text


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install -y chromium)")
def test_replay_renders_in_headless_chromium(replay_html, tmp_path):
    budget = str(int(1000 * (REPLAY_SECONDS + 3.0)))
    url = replay_html.resolve().as_uri()
    dom = _chromium([f"--virtual-time-budget={budget}", "--dump-dom", url], tmp_path)
    assert dom.returncode == 0, dom.stderr[-2000:]
    titles = set(re.findall(r'<li class="title">([^<]*)</li>', dom.stdout))
    for name in ("ffc_twin", "belief", "ghosts", "overlay", "tactile", "ffc_link0",
                 "socket_wall+1", "socket_wall-1", "illustration"):
        assert name in titles, f"scene tree lacks {name!r}; has {sorted(titles)[:40]}"

    shot = tmp_path / "shot.png"
    # 960×600: SwiftShader renders every virtual-time frame on the CPU, so the area sets the cost
    # (1280×800 stalled past 4 min on a busy 2-core machine).
    res = _chromium([f"--virtual-time-budget={budget}", "--window-size=960,600",
                     f"--screenshot={shot}", url], tmp_path)
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    import matplotlib.image

    img = matplotlib.image.imread(str(shot))[..., :3]
    assert img.shape[0] >= 550 and img.shape[1] >= 900
    flat = img.reshape(-1, 3)
    assert flat.std(axis=0).max() > 0.05, "screenshot is blank"
    r, g, b = flat[:, 0], flat[:, 1], flat[:, 2]
    gold = (r > 0.45) & (r - b > 0.25) & (g - b > 0.15) & (r >= g)  # the FFC (0.85, 0.75, 0.3)
    dark = (r < 0.25) & (g < 0.25) & (b < 0.3) & (np.abs(r - g) < 0.06)  # socket (0.25,0.25,0.3)
    blue = (b > 0.6) & (b - r > 0.25) & (g > 0.35)  # belief bars (0.35, 0.55, 0.85)
    assert gold.sum() > 200, f"no FFC in the screenshot ({gold.sum()} gold pixels)"
    assert dark.sum() > 200, f"no socket in the screenshot ({dark.sum()} dark pixels)"
    assert blue.sum() > 30, f"no belief bars in the screenshot ({blue.sum()} blue pixels)"


class ConstantClassifier:
    """Perceives M on every stroke: a stand-in for the TCN so the loop runs without a model."""

    n = 3

    def predict(self, batch):
        z = np.zeros(len(batch), dtype=int)
        probs = np.zeros((len(batch), 2 * self.n + 1), dtype=np.float32)
        probs[:, self.n] = 1.0
        return z, probs


@pytest.mark.slow
def test_physics_episode_replay(tmp_path):
    """record_episode_html on the real station + controller; the replay holds their paths."""
    from twin.meshcat_replay import record_episode_html
    from twin.scenario import LoadScenario

    out = record_episode_html(LoadScenario(), 0.9, 1, "with_memory", tmp_path / "ep.html",
                              classifier=ConstantClassifier())
    text = out.read_text(encoding="utf-8")
    assert len(text) > 1_000_000 and "set_animation" in text
    if CHROMIUM is None:
        pytest.skip("chromium not installed (apt-get install -y chromium): DOM not checked")
    dom = _chromium(["--virtual-time-budget=15000", "--dump-dom", out.resolve().as_uri()],
                    tmp_path)
    titles = set(re.findall(r'<li class="title">([^<]*)</li>', dom.stdout))
    assert {"ffc_twin", "belief", "overlay", "tactile", "illustration", "ffc"} <= titles, \
        sorted(titles)[:60]
    assert any(t.startswith("ffc_link") for t in titles), sorted(titles)[:60]
    assert any(t.startswith("socket_") for t in titles), sorted(titles)[:60]
    assert any(t.startswith("stroke") for t in titles), sorted(titles)[:60]
