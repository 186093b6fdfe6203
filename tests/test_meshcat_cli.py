"""`ffc-twin view` and the meshcat start-up: loopback, busy ports, bounded runs, bad input."""

import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("pydrake")

from twin.meshcat_viz import StartMeshcat  # noqa: E402

FFC_TWIN = [sys.executable, "-m", "twin.cli"]


def _busy_port():
    """A listening socket on a free loopback port (kept open by the caller)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def _free_ports_after(port, k=3):
    """True if the k ports after `port` are free (else the test's expectation is moot)."""
    for p in range(port + 1, port + 1 + k):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                return False
    return True


def test_busy_port_moves_to_the_next_free_one(capsys):
    sock, port = _busy_port()
    try:
        if port > 65000 or not _free_ports_after(port):
            pytest.skip(f"ports after {port} are not free on this machine")
        meshcat = StartMeshcat(port=port, stream=sys.stdout)
        assert meshcat.port() == port + 1
        assert meshcat.web_url() == f"http://127.0.0.1:{port + 1}"
        assert f"port {port} is busy; using {port + 1}" in capsys.readouterr().out
    finally:
        sock.close()


@pytest.mark.parametrize("host, url", [
    ("127.0.0.1", "http://127.0.0.1:7000"),
    ("localhost", "http://localhost:7000"),
    ("::1", "http://[::1]:7000"),
    ("fe80::1%eth0", "http://[fe80::1%25eth0]:7000"),
])
def test_web_url_brackets_ipv6_hosts(host, url):
    """An IPv6 host in the printed URL needs brackets (http://::1:7000 opens nowhere)."""
    from twin.meshcat_viz import web_url_pattern

    pattern = web_url_pattern(host)
    assert pattern.replace("{host}", host).replace("{port}", "7000") == url


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback on this machine")
def test_meshcat_on_ipv6_loopback_serves_at_its_printed_url():
    meshcat = StartMeshcat(host="::1", port=0)
    url = meshcat.web_url()
    assert url == f"http://[::1]:{meshcat.port()}"
    assert meshcat.ws_url() == f"ws://[::1]:{meshcat.port()}"
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with opener.open(url, timeout=10) as page:
        assert page.status == 200 and "meshcat" in page.read().decode("utf-8", "replace").lower()


def test_no_free_port_names_only_ports_that_exist(monkeypatch):
    """Near 65535 the search (and its error) stop at 65535, not at port + tries - 1."""
    from twin import meshcat_viz as mv

    asked = []

    def busy(params):
        asked.append(params.port)
        raise RuntimeError("address in use")

    monkeypatch.setattr(mv, "Meshcat", busy)
    with pytest.raises(RuntimeError, match=r"no free port in 65530\.\.65535 on 127\.0\.0\.1"):
        mv.StartMeshcat(port=65530)
    assert asked == list(range(65530, 65536))
    with pytest.raises(RuntimeError, match=r"no free port 65535 on"):
        mv.StartMeshcat(port=65535)


def test_view_help_says_port_0_takes_any_free_port():
    import argparse

    from twin import cmd_view

    parser = argparse.ArgumentParser()
    cmd_view.add_arguments(parser)
    assert "0 = any free port" in " ".join(parser.format_help().split())


def test_start_meshcat_rejects_privileged_port():
    with pytest.raises(ValueError, match="1024"):
        StartMeshcat(port=80)


def test_view_serves_on_loopback_until_duration(tmp_path):
    sock, port = _busy_port()
    proc = None
    try:
        if port > 65000 or not _free_ports_after(port):
            pytest.skip(f"ports after {port} are not free on this machine")
        env = dict(os.environ, DISPLAY="")  # no display: the server needs none
        proc = subprocess.Popen(
            FFC_TWIN + ["view", "--station-only", "--duration", "6", "--port", str(port),
                        "--record", str(tmp_path / "idle.html"), "--json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        lines = []
        url = None
        deadline = time.monotonic() + 90
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"serving the twin at (http://\S+)", line)
            if m:
                url = m.group(1)
        assert url == f"http://127.0.0.1:{port + 1}", "".join(lines)
        # No proxy: an http_proxy without no_proxy would route 127.0.0.1 elsewhere.
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(url, timeout=10) as page:
            body = page.read().decode("utf-8", "replace")
        assert page.status == 200 and "meshcat" in body.lower()
        out, err = proc.communicate(timeout=120)
    finally:
        sock.close()
        if proc is not None and proc.poll() is None:
            proc.kill()
    text = "".join(lines) + out
    assert proc.returncode == 0, err[-3000:]
    assert f"port {port} is busy; using {port + 1}" in text
    assert "stopped (--duration 6 s reached)" in text
    import json

    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["port"] == port + 1
    assert summary["episodes"][0]["sim_time"] > 0.5
    html = (tmp_path / "idle.html").read_text(encoding="utf-8")
    assert _animations(html) == 1 and len(html) > 1_000_000


def _animations(html: str) -> int:
    """How many `set_animation` commands a StaticHtml replay sends (its base64 msgpack
    messages; the viewer's inlined JavaScript names set_animation in any page)."""
    import base64

    msgs = re.findall(r'data:application/octet-binary;base64,([A-Za-z0-9+/=]+)"', html)
    return sum(b"\xadset_animation" in base64.b64decode(m) for m in msgs)


@pytest.mark.parametrize("signum, rc, reason", [(signal.SIGINT, 0, "Ctrl-C"),
                                                (signal.SIGTERM, 143, "SIGTERM")])
def test_a_signal_mid_episode_keeps_the_episode_and_its_replay(signum, rc, reason, tmp_path):
    """Ctrl-C (or SIGTERM) while an episode runs ends `view` as Stop does: the episode is in
    the --json line and printed as interrupted, and the replay holds its animation (before,
    neither, yet "replay written")."""
    import json

    proc = subprocess.Popen(
        FFC_TWIN + ["view", "--offset", "0.9", "--step", "--realtime", "0", "--port", "0",
                    "--duration", "120", "--json", "--record", str(tmp_path / "v.html")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # (as a terminal's)
    lines = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # paused mid-episode, waiting for the button
            line = proc.stdout.readline()
            lines.append(line)
            if not line or "iteration 0 done" in line:
                break
        assert "iteration 0 done" in lines[-1], "".join(lines)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines) + out
    assert proc.returncode == rc, err[-3000:]
    assert "episode 1: interrupted after 1 iteration(s)" in text
    assert f"stopped ({reason})" in text
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["stopped"] == reason
    (episode,) = summary["episodes"]
    assert episode["iterations"] == 1 and not episode["finished"] and episode["outcome"] is None
    assert _animations((tmp_path / "v.html").read_text(encoding="utf-8")) == 1


@pytest.mark.parametrize("extra, message", [
    (["--record", "replay.txt"], "must end in .html"),
    (["--record", "no_such_dir/replay.html"], "does not exist"),
    (["--duration", "-1"], "--duration -1.0"),
    (["--port", "80"], "--port 80"),
    (["--offset", "99"], "--offset 99.0"),
    (["--variant", "telepathy"], "--variant"),
])
def test_view_bad_input_exits_2(extra, message, tmp_path):
    r = subprocess.run(FFC_TWIN + ["view", "--duration", "1"] + extra, capture_output=True,
                       text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert message in r.stderr


def test_replay_path_checks(tmp_path):
    from twin.meshcat_replay import check_html_path

    assert check_html_path(tmp_path / "a.html") == Path(tmp_path / "a.html")
    with pytest.raises(ValueError, match=r"\.html"):
        check_html_path(tmp_path / "a.png")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        check_html_path(tmp_path / "missing" / "a.html")


def _browser_message(fields: dict) -> bytes:
    """A msgpack map of short strings, as the meshcat page sends on a button click."""
    out = bytes([0x80 | len(fields)])
    for k, v in fields.items():
        for x in (k, v):
            b = x.encode()
            assert len(b) < 32
            out += bytes([0xA0 | len(b)]) + b
    return out


@pytest.mark.slow
def test_view_step_mode_waits_for_the_button():
    """--step: each stroke waits for 'Run next iteration'; Stop ends the session."""
    import argparse
    import io

    from test_meshcat_browser import ConstantClassifier

    from twin import cmd_view
    from twin import meshcat_viz as mv
    from twin.scenario import LoadScenario

    scenario = LoadScenario()
    meshcat = StartMeshcat()
    controls = mv.OperatorControls(meshcat, scenario.memory.gamma_target)
    parser = argparse.ArgumentParser()
    cmd_view.add_arguments(parser)
    args = parser.parse_args(["--step", "--realtime", "0", "--offset", "0.9",
                              "--duration", "120"])
    out = io.StringIO()
    clicks = []

    def operator():
        # While the view waits: click "next" once per prompt, Stop after the second episode.
        text = out.getvalue()
        if text.count("  episode ") >= 2 or len(clicks) > 20:
            meshcat._InjectWebsocketMessage(
                _browser_message({"type": "button", "name": mv.STOP_BUTTON}))
        elif text.count("click 'Run next iteration'") > len(clicks):
            clicks.append(time.monotonic())
            meshcat._InjectWebsocketMessage(
                _browser_message({"type": "button", "name": mv.NEXT_BUTTON}))

    episodes, session, _ = cmd_view.serve(scenario, args, meshcat, controls,
                                          classifier=ConstantClassifier(), out=out,
                                          on_wait=operator)
    text = out.getvalue()
    assert session.reason == "Stop clicked", text
    assert len(episodes) >= 2 and episodes[0]["finished"], text
    assert episodes[1]["seed"] == episodes[0]["seed"] + 1
    # the first episode stopped after 2 strokes: it waited once between them
    assert episodes[0]["iterations"] == 2
    from reliability.records import OUTCOMES

    assert episodes[0]["outcome"] in OUTCOMES
    assert f"after 2 iteration(s) ({episodes[0]['outcome']})" in text
    assert "iteration 0 done; click 'Run next iteration'" in text
    assert controls.next_clicks() == len(clicks)


@pytest.mark.slow
def test_an_interrupt_inside_a_simulation_chunk_ends_the_episode_as_stop(tmp_path):
    """Ctrl-C raised inside `AdvanceTo` (here by the perception, as a signal handler would in
    any Python system): the episode is listed and its animation published, then the session
    ends with the reason "Ctrl-C" (before, no episode and no animation)."""
    import argparse
    import io

    import numpy as np
    from test_meshcat_browser import ConstantClassifier

    from twin import cmd_view
    from twin import meshcat_viz as mv
    from twin.scenario import LoadScenario

    class InterruptedClassifier(ConstantClassifier):
        calls = 0

        def predict(self, batch):
            self.calls += 1
            if self.calls == 2:
                raise KeyboardInterrupt
            return super().predict(batch)

    scenario = LoadScenario()
    meshcat = StartMeshcat()
    controls = mv.OperatorControls(meshcat, scenario.memory.gamma_target)
    parser = argparse.ArgumentParser()
    cmd_view.add_arguments(parser)
    args = parser.parse_args(["--realtime", "0", "--offset", "0.9", "--duration", "120",
                              "--record", str(tmp_path / "v.html")])
    out = io.StringIO()
    episodes, session, recorder = cmd_view.serve(scenario, args, meshcat, controls,
                                                 classifier=InterruptedClassifier(), out=out)
    text = out.getvalue()
    assert session.reason == "Ctrl-C", text
    (episode,) = episodes
    assert episode["iterations"] == 1 and not episode["finished"], text
    assert "episode 1: interrupted after 1 iteration(s)" in text
    assert recorder is not None and _animations(meshcat.StaticHtml()) == 1
    assert np.isfinite(episode["sim_time"]) and episode["sim_time"] > 0


def test_a_view_episode_that_faults_keeps_its_replay_and_json(tmp_path):
    """A stroke without contact ends the episode as a fault (as in `simulate`), and the replay
    and the --json line are still written (before, an error line and neither)."""
    import json

    (tmp_path / "s.yaml").write_text("Default:\n  sensor: {lsb: 1.0e9}\n")
    r = subprocess.run(FFC_TWIN + ["view", "--scenario", "s.yaml", "--offset", "1.0",
                                   "--duration", "60", "--realtime", "0", "--port", "0",
                                   "--json", "--record", "v.html"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 1, r.stderr[-2000:]
    (episode,) = json.loads(r.stdout.strip().splitlines()[-1])["episodes"]
    assert episode["outcome"].startswith("fault: stroke not perceived")
    assert "saw no contact" in episode["outcome"] and (tmp_path / "v.html").stat().st_size > 0


def test_a_view_stopped_before_its_first_episode_says_no_replay_was_written(tmp_path, capsys,
                                                                            monkeypatch):
    """A Ctrl-C while the first episode was built left no recorder: the command said nothing,
    exited 0 and gave the --record path in its JSON, where an older replay stayed."""
    import argparse
    import json
    import types

    from twin import cmd_view

    stale = tmp_path / "v.html"
    stale.write_text("OLD")
    monkeypatch.setattr(cmd_view, "serve", lambda scenario, args, meshcat, controls: (
        [], types.SimpleNamespace(reason="Ctrl-C"), None))
    parser = argparse.ArgumentParser()
    cmd_view.add_arguments(parser)
    args = parser.parse_args(["--port", "0", "--json", "--record", str(stale)])
    assert cmd_view.run(args) == 1
    out, err = capsys.readouterr()
    assert f"meshcat: no replay written to {stale}: stopped before an episode was shown" in err
    assert json.loads(out.strip().splitlines()[-1])["record"] is None
    assert stale.read_text() == "OLD"


def _listening_sockets() -> int:
    """TCP sockets in LISTEN this process holds (its fds' inodes in /proc/net/tcp, tcp6)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        inodes |= {r.split()[9] for r in rows if r.split()[3] == "0A"}
    held = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            held.add(link[len("socket:["):-1])
    return len(held & inodes)


def _without_uuids(path) -> list:
    """The replay's text and its base64 messages decoded, three.js object uuids masked."""
    import base64

    uuid = rb"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}"
    text = Path(path).read_text(encoding="utf-8")
    blobs = re.findall(r"base64,([A-Za-z0-9+/=]+)", text)
    return ([re.sub(uuid, b"UUID", base64.b64decode(b)) for b in blobs]
            + [re.sub(uuid.decode(), "UUID", re.sub(r"base64,[A-Za-z0-9+/=]+", "B64", text))])


@pytest.mark.slow
def test_episode_replays_without_a_meshcat_share_one_server(tmp_path):
    """record_episode_html without `meshcat=` started a server per call that the never-freed
    diagram kept alive (a port 7000, 7001, ..., a thread, 5 fds each; ~200 calls used up 1024
    fds): one per process now, cleared between runs, so a replay recorded after another
    episode is the first one's (but for the three.js uuids), and no port is added."""
    from test_meshcat_browser import ConstantClassifier

    from twin.meshcat_replay import record_episode_html
    from twin.scenario import LoadScenario

    scenario, cc = LoadScenario(), ConstantClassifier()
    quiet = open(os.devnull, "w")
    first = record_episode_html(scenario, 0.9, 1, "with_memory", tmp_path / "a.html",
                                classifier=cc, stream=quiet)
    ports = _listening_sockets()
    other = record_episode_html(scenario, -1.7, 2, "without_memory", tmp_path / "b.html",
                                classifier=cc, stream=quiet)
    again = record_episode_html(scenario, 0.9, 1, "with_memory", tmp_path / "c.html",
                                classifier=cc, stream=quiet)
    quiet.close()
    assert _listening_sockets() == ports
    assert _without_uuids(again) == _without_uuids(first)
    assert _without_uuids(other) != _without_uuids(first)
