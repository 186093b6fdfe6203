"""Outputs replaced in one piece: a full disk or an error mid-write leaves the old file as it
was (a user's scenario file, a p(z|s)), never a cut or empty one, and names the path."""

import errno
import os

import pytest

from twin.cli_common import atomic_output, write_atomic


def _full_disk(monkeypatch):
    def fsync(fd):
        raise OSError(errno.ENOSPC, "No space left on device")  # (no filename, as a write's)

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "out.txt"
    path.write_text("old\n")
    os.chmod(path, 0o640)
    with pytest.raises(RuntimeError), atomic_output(path) as f:
        f.write("half")
        raise RuntimeError("the writer failed")
    assert path.read_text() == "old\n" and os.listdir(tmp_path) == ["out.txt"]
    _full_disk(monkeypatch)
    with pytest.raises(OSError) as e:
        write_atomic(path, "new\n")
    assert e.value.filename == str(path) and e.value.errno == errno.ENOSPC
    assert path.read_text() == "old\n" and os.listdir(tmp_path) == ["out.txt"]
    monkeypatch.undo()
    write_atomic(path, b"new\n")
    assert path.read_bytes() == b"new\n" and os.stat(path).st_mode & 0o777 == 0o640


# Writes argv[1] through atomic_output and is killed (SIGKILL) inside the block, its temporary
# written: what a kill -9 of a command leaves.
_KILLED_WRITER = """\
import os, signal, sys
from twin.cli_common import atomic_output
with atomic_output(sys.argv[1]) as f:
    f.write("half")
    f.flush()
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _killed_writer(path) -> tuple[int, str]:
    """(pid, temporary's name) of a writer of `path` killed mid-write."""
    import signal
    import subprocess
    import sys

    before = set(os.listdir(path.parent))
    writer = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)])
    assert writer.wait(timeout=120) == -signal.SIGKILL
    [left] = set(os.listdir(path.parent)) - before
    assert left.startswith(".") and f".{writer.pid}." in left and left.endswith(".tmp")
    _age(path.parent / left)
    return writer.pid, left


def _age(path) -> None:
    """`path` untouched for longer than a live writer's temporary can be (STALE_TEMPORARY_S)."""
    from twin.cli_common import STALE_TEMPORARY_S

    old = os.stat(path).st_mtime - STALE_TEMPORARY_S - 60
    os.utime(path, (old, old))


def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path):
    """A kill -9 while an output was written left its hidden temporary beside it for good (a
    study's `.fig7_A.png.3pzu5btc.tmp` after a successful --resume, one beside the user's
    scenario after `calibrate edges --write`). The writer's pid is in the name now, and the next
    write of that file removes those of writers that are gone; a live writer's, another file's,
    a name of another pattern and a folder stay."""
    path = tmp_path / "s.yaml"
    path.write_text("old\n")
    dead, left = _killed_writer(path)
    assert left.startswith(f".s.yaml.{dead}.") and len(left) == len(f".s.yaml.{dead}.") + 12
    assert path.read_text() == "old\n"
    kept = [f".s.yaml.{os.getppid()}.abcdefgh.tmp",  # a live writer's (pytest's parent)
            f".s.yaml.{os.getpid()}.abcdefgh.tmp",  # this process's
            f".t.yaml.{dead}.abcdefgh.tmp",  # another file's
            f".s.yaml.{dead}.abc.tmp", f".s.yaml.{dead}.abcdefgh.tmp.bak",  # not a temporary
            ".s.yaml.abcdefgh.tmp",  # an earlier version's: no pid to tell whose
            ".s.yaml.99999999999999999999.abcdefgh.tmp"]  # no pid (os.kill overflowed)
    for name in kept:
        (tmp_path / name).write_text("not mine\n")
        _age(tmp_path / name)
    (tmp_path / f".s.yaml.{dead}.folder00.tmp").mkdir()
    kept.append(f".s.yaml.{dead}.folder00.tmp")
    # A pid dead here, written to just now: another host's live writer on a shared folder.
    kept.append(f".s.yaml.{dead}.abcdef12.tmp")
    (tmp_path / kept[-1]).write_text("host B's, being written\n")
    write_atomic(path, "new\n")
    assert path.read_text() == "new\n"
    assert sorted(os.listdir(tmp_path)) == sorted(["s.yaml", *kept])


def test_a_killed_writers_temporary_of_a_name_at_the_limit_is_removed_too(tmp_path):
    """(The name is cut for its temporary, the same for any writer's pid.)"""
    path = tmp_path / ("n" * 255)
    dead, left = _killed_writer(path)
    assert len(os.fsencode(left)) <= 255
    write_atomic(path, "x\n")
    assert os.listdir(tmp_path) == [path.name]


def test_edges_write_and_the_matrix_export_keep_the_old_file_on_a_full_disk(tmp_path,
                                                                           monkeypatch):
    """`calibrate edges --write` rewrote the user's scenario file in place (a full disk cut it
    mid-line, unloadable); `perception export` left a 0-byte p(z|s) that then blocked a
    rerun."""
    from perception.export import write_matrix
    from twin.edges import write_edges

    scenario = tmp_path / "s.yaml"
    text = "Default: {}\nOther:\n  random_seed: 3\n"
    scenario.write_text(text)
    matrix = tmp_path / "pm.json"
    matrix.write_text('{"old": true}\n')
    _full_disk(monkeypatch)
    with pytest.raises(OSError, match="No space left"):
        write_edges(scenario, "Default", [-0.4, 0.4])
    with pytest.raises(OSError, match="No space left"):
        write_matrix({"new": True}, matrix)
    assert scenario.read_text() == text and matrix.read_text() == '{"old": true}\n'
    assert sorted(os.listdir(tmp_path)) == ["pm.json", "s.yaml"]
    monkeypatch.undo()
    write_edges(scenario, "Default", [-0.4, 0.4])
    from twin.scenario import LoadScenario

    assert LoadScenario(filename=scenario).regions.edges_mm == [-0.4, 0.4]
    assert LoadScenario(filename=scenario, scenario_name="Other").random_seed == 3


def test_a_device_is_written_to_not_replaced(tmp_path):
    """An output named /dev/null (or a FIFO, /dev/stdout) is written as it is: a rename over it
    would have replaced the device with a regular file (as root, /dev/full once)."""
    import stat

    write_atomic("/dev/null", "discarded\n")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    with pytest.raises(OSError) as e:
        write_atomic("/dev/full", "x" * 10000)
    assert e.value.filename == "/dev/full" and e.value.errno == errno.ENOSPC
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)


def test_a_full_disk_is_one_line_naming_the_output(tmp_path, capsys):
    """A write's ENOSPC carries no filename: the command tracebacked (`reliability replay --out
    /dev/full`); now one line, exit 2."""
    from twin.cli import main

    log = tmp_path / "log.csv"
    log.write_text("test,iteration,action,perception\n0,0,0,0\n")
    assert main(["reliability", "replay", "--log", str(log), "--out", "/dev/full"]) == 2
    err = capsys.readouterr().err
    assert "ffc-twin: error:" in err and "No space left on device" in err, err
    assert "Traceback" not in err


def test_a_symlinked_output_replaces_the_file_it_names(tmp_path):
    """Renamed over, the link itself became a regular file and the file it named kept the old
    contents."""
    target = tmp_path / "real.json"
    target.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_atomic(link, "new\n")
    assert link.is_symlink() and target.read_text() == "new\n"


def test_interrupts_held_defers_ctrl_c_while_other_threads_run():
    """Blocking the signal in the main thread alone did not hold it once another thread ran
    (torch's pool): the kernel handed it to that thread and Python raised KeyboardInterrupt
    inside the held block."""
    import signal
    import threading
    import time

    from twin.cli_common import interrupts_held

    stop = threading.Event()
    others = [threading.Thread(target=stop.wait) for _ in range(4)]
    for t in others:
        t.start()
    done = []
    try:
        with pytest.raises(KeyboardInterrupt), interrupts_held():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)  # (time for a handler to run, were it to)
            done.append("the block ran to its end")
    finally:
        stop.set()
        for t in others:
            t.join()
    assert done == ["the block ran to its end"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_staging_folder_is_removed_after_and_a_killed_runs_before(tmp_path):
    """Staging folders of killed runs (SIGKILL, or a second Ctrl-C during the clean-up) were
    never removed and piled up; one of a live run is left alone."""
    import subprocess
    import sys

    from twin.cli_common import staging_folder

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".writing-{dead.pid}-abcd"
    stale.mkdir()
    (stale / "twin-00001.txt").write_text("1 2 3\n")
    live = tmp_path / f".writing-{os.getpid()}-efgh"  # (this process: alive)
    live.mkdir()
    with staging_folder(tmp_path, ".writing-") as stage:
        assert stage.parent == tmp_path and stage.name.startswith(f".writing-{os.getpid()}-")
        (stage / "x").write_text("y")
        assert not stale.exists() and live.exists()
    assert not stage.exists() and live.exists()


def test_a_staging_folder_leaves_what_only_looks_like_a_dead_runs(tmp_path):
    """A name whose pid part is beyond any pid stopped every command that stages its output
    (os.kill's OverflowError, a traceback); `perception train`'s backup of the old model (kept
    after a swap cut short: the old model's only copy) is no staging folder, dead run or not."""
    import subprocess
    import sys

    from twin.cli_common import staging_folder

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    backup = tmp_path / f".training-backup-{dead.pid}-abcdefgh"
    backup.mkdir()
    (backup / "model.safetensors").write_bytes(b"old weights")
    odd = [tmp_path / f".training-{n}-abcdefgh" for n in ("99999999999999999999", "\u00b2", "0")]
    for folder in odd:
        folder.mkdir()
    stale = tmp_path / f".training-{dead.pid}-abcdefgh"
    stale.mkdir()
    with staging_folder(tmp_path, ".training-"):
        assert not stale.exists()
        assert (backup / "model.safetensors").read_bytes() == b"old weights"
        assert all(folder.is_dir() for folder in odd)


def test_the_frontiers_table_and_figure_change_together(tmp_path, monkeypatch, capsys):
    """A Ctrl-C after PREFIX.csv was in place and before PREFIX.png left the new table beside
    the old figure: both are written with interrupts held, the Ctrl-C comes after."""
    import signal

    from reliability import analysis
    from twin.cli import main

    prefix = tmp_path / "fr"
    sweep = ["reliability", "analyze", "--quiet", "--frontier", str(prefix),
             "--frontier-gammas", "0.9", "0.99", "--max-iter", "4"]
    assert main([*sweep, "--frontier-alphas", "0"]) == 0
    old = {p: (tmp_path / p).read_bytes() for p in ("fr.csv", "fr.png")}
    real_plot = analysis.plot_frontier

    def plot(rows, path, **kw):
        os.kill(os.getpid(), signal.SIGINT)  # while the figure is drawn, the table written
        real_plot(rows, path, **kw)

    monkeypatch.setattr(analysis, "plot_frontier", plot)
    assert main([*sweep, "--frontier-alphas", "1"]) == 130
    new = {p: (tmp_path / p).read_bytes() for p in ("fr.csv", "fr.png")}
    assert new["fr.csv"] != old["fr.csv"] and new["fr.png"] != old["fr.png"]
    assert sorted(os.listdir(tmp_path)) == ["fr.csv", "fr.png"]


def test_a_ctrl_c_while_meshcat_starts_is_not_swallowed(monkeypatch):
    """Drake logs from C++ while it starts Meshcat, and spdlog swallowed the KeyboardInterrupt
    raised in that logging callback: the command ran on to exit 0."""
    import signal

    from twin import meshcat_viz

    def swallowing_start(params):
        try:  # as spdlog around a Python logging call
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(10000):  # (the handler runs between bytecodes)
                pass
        except BaseException:  # noqa: BLE001
            pass
        return object()

    monkeypatch.setattr(meshcat_viz, "Meshcat", swallowing_start)
    with pytest.raises(KeyboardInterrupt):
        meshcat_viz.StartMeshcat()


def test_progress_bars_start_no_monitor_thread():
    """tqdm's monitor thread (started even for a disabled bar) ran the garbage collector off
    the main thread, where collecting a Meshcat aborted the test process once. In a fresh
    interpreter: the monitor is process-wide."""
    import subprocess
    import sys

    code = ("import threading\n"
            "from twin.cli_common import progress\n"
            "for _ in progress(range(3), quiet=True):\n"
            "    pass\n"
            "print(sorted(type(t).__name__ for t in threading.enumerate()))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert "TMonitor" not in res.stdout, res.stdout


def test_a_temporary_that_cannot_be_made_is_reported_for_the_output(tmp_path, monkeypatch):
    """mkstemp's refusal named the hidden temporary (`.rep.csv.l3q9p3mt.tmp: Permission
    denied`), a file the user never named."""
    import tempfile

    def refuse(prefix="", suffix="", dir=None):
        raise PermissionError(errno.EACCES, "Permission denied", f"{dir}/{prefix}x{suffix}")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    out = tmp_path / "rep.csv"
    with pytest.raises(PermissionError) as exc:
        write_atomic(out, "a\n")
    assert exc.value.filename == str(out) and "temporary file beside it" in str(exc.value)


@pytest.mark.skipif(not os.path.isfile("/proc/self/comm"), reason="needs Linux /proc (a file "
                    "one may write in a folder no one can create files in, root included)")
def test_a_writable_file_in_a_folder_one_cannot_write_is_refused_before_the_work(tmp_path,
                                                                                 capsys):
    """The probe opened an existing output for writing and stopped there; the atomic writer
    then could not make its temporary beside it, after the work (results lost)."""
    import argparse

    from twin.cli import main
    from twin.cli_common import out_file_type

    with pytest.raises(argparse.ArgumentTypeError, match=r"cannot write in /proc/self .*"
                       "replaced in one piece"):
        out_file_type("/proc/self/comm")
    # through a link in a folder one can write: the file it names is what gets replaced
    for target in ("/proc/self/comm", "/proc/self/ffc-twin-no-such-output.csv"):
        link = tmp_path / "link.csv"
        link.unlink(missing_ok=True)
        link.symlink_to(target)
        with pytest.raises(argparse.ArgumentTypeError, match=r"cannot write in /proc/"):
            out_file_type(str(link))
    log = tmp_path / "log.csv"
    log.write_text("test,iteration,action,perception\n0,0,0,0\n")
    with pytest.raises(SystemExit) as exc:
        main(["reliability", "replay", "--log", str(log), "--out", "/proc/self/comm"])
    assert exc.value.code == 2 and "cannot write in /proc/self" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["out_file_type", "out_dir_type"])
def test_an_output_path_that_cannot_be_looked_at_is_an_argument_error(tmp_path, kind):
    """A name over 255 bytes (or a folder above it without search permission) raised OSError
    out of argparse: a traceback."""
    import argparse

    import twin.cli_common as cc

    too_long = str(tmp_path / ("a" * 300))
    with pytest.raises(argparse.ArgumentTypeError, match="File name too long"):
        getattr(cc, kind)(too_long)


def test_progress_in_a_log_is_a_plain_line_now_and_then(monkeypatch, capsys):
    """With stderr not a terminal (a batch job) an hours-long study said nothing until its
    end; a tqdm bar there would be carriage returns on one line."""
    import twin.cli_common as cc

    monkeypatch.setattr(cc, "LOG_EVERY_S", 0.0)
    bar = cc.progress(total=4, desc="study")
    for _ in range(2):
        bar.update(1)
    bar.close()
    assert [line.split(",")[0] for line in capsys.readouterr().err.splitlines()] == \
        ["study: 1/4 (25 %)", "study: 2/4 (50 %)"]
    seen = []
    epochs = cc.progress(range(3), desc="epochs")
    for e in epochs:
        epochs.set_postfix(loss="0.123")
        seen.append(e)
    err = capsys.readouterr().err
    assert seen == [0, 1, 2] and err.count("\n") == 3 and "; loss 0.123" in err and "\r" not in err
    assert list(cc.progress(range(3), quiet=True)) == [0, 1, 2]
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(cc, "LOG_EVERY_S", 3600.0)  # a short run: no line at all
    list(cc.progress(range(3), desc="x"))
    assert capsys.readouterr().err == ""


def test_a_link_to_an_existing_file_is_an_existing_output(tmp_path):
    """--out naming a symbolic link to a file replaces that file (the write follows the link),
    so it needs --force as the file itself does; a dangling link replaces nothing."""
    from twin.cli_common import existing_output_file

    target = tmp_path / "matrix.json"
    target.write_text("{}\n")
    link = tmp_path / "link.json"
    os.symlink(target, link)
    assert existing_output_file(target) and existing_output_file(link)
    dangling = tmp_path / "dangling.json"
    os.symlink(tmp_path / "nowhere.json", dangling)
    assert not existing_output_file(dangling)
