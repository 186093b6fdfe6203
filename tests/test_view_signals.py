"""`ffc-twin view` once its session is ending: a second Ctrl-C, or a SIGTERM after the first,
is noted and loses neither the replay nor the --json line (before, one that landed while the
replay was written or the episode published raised out of `run`: no replay, no JSON, exit
130, nothing said)."""

import argparse
import json
import os
import signal
import types

import pytest

pytest.importorskip("pydrake")


@pytest.fixture
def sigterm_raises():
    """SIGTERM raised as the CLI raises it (twin.cli.Terminated), not pytest's default (the
    process's death), for the test."""
    from twin.cli import sigterm_handler

    previous = signal.signal(signal.SIGTERM, sigterm_handler(os.getpid()))
    yield
    signal.signal(signal.SIGTERM, previous)


def _view_args(*argv):
    from twin import cmd_view

    parser = argparse.ArgumentParser()
    cmd_view.add_arguments(parser)
    return parser.parse_args(["--port", "0", *argv])


@pytest.mark.parametrize("second, rc", [(signal.SIGINT, 0), (signal.SIGTERM, 143)])
def test_a_signal_while_the_replay_is_written_loses_nothing(second, rc, tmp_path, capsys,
                                                            monkeypatch, sigterm_raises):
    """The session ended by Ctrl-C; a second signal lands inside the replay's write."""
    from twin import cmd_view, meshcat_replay

    replay = tmp_path / "v.html"
    episode = {"seed": 0, "gamma_target": 0.999, "finished": False, "sim_time": 1.0,
               "iterations": 1, "outcome": None}
    monkeypatch.setattr(cmd_view, "serve", lambda scenario, args, meshcat, controls: (
        [episode], types.SimpleNamespace(reason="Ctrl-C", late=[]), object()))

    def save_replay(meshcat, out_html, stream=None):
        signal.raise_signal(second)  # (its handler runs here, as a real signal's would)
        replay.write_text("REPLAY")
        print(f"meshcat: replay written to {out_html}", file=stream)
        return True

    monkeypatch.setattr(meshcat_replay, "save_replay", save_replay)
    args = _view_args("--json", "--record", str(replay))
    try:
        got = cmd_view.run(args)
    except KeyboardInterrupt as e:
        pytest.fail(f"the second signal escaped view's run(): {e!r}")
    out, err = capsys.readouterr()
    assert got == rc
    assert replay.read_text() == "REPLAY"
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["record"] == str(replay) and summary["episodes"] == [episode]
    what = "SIGTERM" if second == signal.SIGTERM else "Ctrl-C"
    note = f"{what} while the session was ending (Ctrl-C): noted"
    assert any(n.startswith(note) for n in summary["notes"]), summary
    assert f"note: {note}" in err
    # the CLI's handlers are back once the outputs are out
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_without_a_late_signal_nothing_is_noted(tmp_path, capsys, monkeypatch):
    from twin import cmd_view, meshcat_replay

    monkeypatch.setattr(cmd_view, "serve", lambda scenario, args, meshcat, controls: (
        [], types.SimpleNamespace(reason="Stop clicked", late=[]), object()))
    monkeypatch.setattr(meshcat_replay, "save_replay", lambda meshcat, out, stream=None: True)
    assert cmd_view.run(_view_args("--json", "--record", str(tmp_path / "v.html"))) == 0
    out, err = capsys.readouterr()
    assert "notes" not in json.loads(out.strip().splitlines()[-1])
    assert "while the session was ending" not in err


@pytest.mark.slow
def test_a_second_ctrl_c_while_the_episode_is_published_keeps_its_animation(tmp_path,
                                                                           monkeypatch):
    """Ctrl-C mid-episode, then another as its animation is published: the animation is still
    published whole, the episode listed, and the second one noted as late."""
    import io

    from test_meshcat_browser import ConstantClassifier
    from test_meshcat_cli import _animations

    from twin import cmd_view
    from twin import meshcat_viz as mv
    from twin.meshcat_replay import Recorder
    from twin.scenario import LoadScenario

    class InterruptedClassifier(ConstantClassifier):
        calls = 0

        def predict(self, batch):
            self.calls += 1
            if self.calls == 2:
                raise KeyboardInterrupt  # the first Ctrl-C, inside a simulation chunk
            return super().predict(batch)

    publish = Recorder.publish

    def publish_with_a_second_ctrl_c(self):
        signal.raise_signal(signal.SIGINT)
        publish(self)

    monkeypatch.setattr(Recorder, "publish", publish_with_a_second_ctrl_c)
    scenario = LoadScenario()
    meshcat = mv.StartMeshcat()
    controls = mv.OperatorControls(meshcat, scenario.memory.gamma_target)
    args = _view_args("--realtime", "0", "--offset", "0.9", "--duration", "120",
                      "--record", str(tmp_path / "v.html"))
    out = io.StringIO()
    try:
        episodes, session, recorder = cmd_view.serve(
            scenario, args, meshcat, controls, classifier=InterruptedClassifier(), out=out)
    except KeyboardInterrupt as e:
        pytest.fail(f"the second Ctrl-C escaped serve(): {e!r}")
    assert session.reason == "Ctrl-C" and session.late == [signal.SIGINT], out.getvalue()
    (episode,) = episodes
    assert episode["iterations"] == 1 and not episode["finished"]
    assert recorder is not None and _animations(meshcat.StaticHtml()) == 1
