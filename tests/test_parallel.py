"""`twin.parallel.imap_unordered`: every result once, a killed worker named, prompt stops."""

import os
import signal
import time

import pytest

from twin.parallel import WorkerDied, imap_unordered


def _square(x):
    return x, x * x


def _die_on_three(x):
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # as the kernel's OOM killer would
    return x


def _slow_after_the_first(x):
    if x > 0:
        time.sleep(30)
    return x


def test_every_result_once_whatever_the_order():
    got = dict(imap_unordered(_square, range(40), 2))
    assert got == {x: x * x for x in range(40)}


def test_no_more_workers_than_tasks_and_a_bounded_count():
    """fork starts every worker at the first submit: 40 processes for 7 tasks once."""
    import multiprocessing as mp

    from twin.parallel import MAX_WORKERS

    stream = imap_unordered(_square, [1, 2, 3], 40)
    first = next(stream)
    alive = len(mp.active_children())
    rest = list(stream)
    assert sorted([first, *rest]) == [(1, 1), (2, 4), (3, 9)]
    assert 1 <= alive <= 3
    with pytest.raises(ValueError, match=rf"workers = {MAX_WORKERS + 1}: must be "
                                         rf"1\.\.{MAX_WORKERS}"):
        list(imap_unordered(_square, [1], MAX_WORKERS + 1))


def test_a_killed_worker_is_an_error_not_a_hang():
    seen = []
    with pytest.raises(WorkerDied, match="a test worker process died") as exc:
        for x in imap_unordered(_die_on_three, range(20), 2, what="test worker"):
            seen.append(x)
    assert 3 not in seen
    # how it ended, and the tasks whose results had not come (the dead one's among them)
    assert "killed by SIGKILL" in str(exc.value), exc.value
    assert 3 in exc.value.in_flight and not set(exc.value.in_flight) & set(seen)


def test_the_killed_worker_is_named_not_the_survivor_the_executor_terminated(monkeypatch):
    """The broken executor SIGTERMs the survivors while its manager thread reaps the dead
    worker, whose exitcode then reads None in the caller's thread for a moment: the message
    named a survivor's SIGTERM (1 run in 10). Here that moment is stretched: the caller sees the
    SIGKILL only 0.1 s after it has seen a SIGTERM (0.5 s at most)."""
    import threading
    from multiprocessing import popen_fork

    real_poll = popen_fork.Popen.poll
    first = {}  # exit code -> when the caller's thread first saw it

    def late_poll(self, *args, **kwargs):
        code = real_poll(self, *args, **kwargs)
        if threading.current_thread() is not threading.main_thread():
            return code
        now = time.monotonic()
        if code is not None:
            first.setdefault(code, now)
        term = first.get(-signal.SIGTERM)
        if code == -signal.SIGKILL and now - first[code] < 0.5 \
                and (term is None or now - term < 0.1):
            return None  # reaped by the manager thread, its status not yet stored
        return code

    monkeypatch.setattr(popen_fork.Popen, "poll", late_poll)
    with pytest.raises(WorkerDied, match="a test worker process died") as exc:
        list(imap_unordered(_die_on_three, range(20), 2, what="test worker"))
    assert "killed by SIGKILL" in str(exc.value) and "SIGTERM" not in str(exc.value), exc.value


def _die_after_recycling(x):
    if x == 0:
        time.sleep(0.3)
    elif x == 2:
        time.sleep(0.6)
        os.kill(os.getpid(), signal.SIGKILL)
    return x


def test_retired_workers_exiting_normally_are_not_named_as_the_death():
    """Recycled pools (tasks_per_worker, as a study's and dataset generate's): the retired
    generation's workers exit with status 0 on the shutdown sentinel; taken for causes they
    ended the grace before the SIGKILL was seen (3 runs in 5 named only 'exited with status
    0')."""
    for _ in range(3):
        with pytest.raises(WorkerDied) as e:
            list(imap_unordered(_die_after_recycling, list(range(6)), 2, tasks_per_worker=1,
                                what="test worker"))
        assert "killed by SIGKILL" in str(e.value) and "status 0" not in str(e.value)


def test_a_stopped_stream_kills_its_workers_at_once():
    """Leaving the loop (a KeyboardInterrupt in the caller) closes the stream: the workers busy
    with 30 s tasks are killed, not waited for."""
    stream = imap_unordered(_slow_after_the_first, range(8), 2)
    t0 = time.monotonic()
    assert next(stream) == 0
    stream.close()
    assert time.monotonic() - t0 < 15


def _broken_init():
    raise ValueError("cannot read weights from model.safetensors")


def test_an_initializer_error_is_the_tasks_error_not_a_dead_worker():
    """As with one in-process worker: a model that does not load is named, not "a worker died"."""
    with pytest.raises(ValueError, match="cannot read weights"):
        list(imap_unordered(_square, range(4), 2, initializer=_broken_init))


def _sleep_and_report(x):
    time.sleep(0.2 if x else 30)
    return os.getpid()


def test_a_dead_worker_is_seen_without_the_executors_help(monkeypatch):
    """A worker killed while sending its result left the executor's manager thread reading the
    rest of the message for ever (it never marks the pool broken: the study hung 1 run in 6).
    The pool looks at its processes itself: here the executor is blinded (it never breaks)
    and a worker killed from outside still ends the stream with WorkerDied."""
    import concurrent.futures.process as cfp

    import twin.parallel as par

    monkeypatch.setattr(par, "LIVENESS_POLL_S", 0.05)
    # The manager thread never learns of a death: as when blocked in a half-sent result.
    monkeypatch.setattr(cfp._ExecutorManagerThread, "terminate_broken",
                        lambda self, cause: None, raising=False)
    monkeypatch.setattr(cfp._ExecutorManagerThread, "flag_executor_shutting_down",
                        lambda self: None, raising=False)
    stream = imap_unordered(_sleep_and_report, [1, 0, 0], 2)
    victim = next(stream)  # the worker that ran task 1 is idle now, then killed
    os.kill(victim, signal.SIGKILL)
    t0 = time.monotonic()
    with pytest.raises(WorkerDied, match="process died"):
        list(stream)
    assert time.monotonic() - t0 < 10


_ORPHAN_SCRIPT = """
import os, sys, time
sys.path.insert(0, {root!r})
from twin.parallel import imap_unordered

def work(x):
    # each worker names itself once it runs a task, in one write (print's text and its line
    # end are two writes, which two workers interleave on the shared pipe)
    os.write(1, (str(os.getpid()) + "\\n").encode())
    time.sleep(60)
    return x

for _ in imap_unordered(work, range(2), 2):
    pass
"""


@pytest.mark.skipif(not os.uname().sysname == "Linux", reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_a_parent_killed_outright(tmp_path):
    """kill -9 of the parent (or the OOM killer) runs no cleanup: the workers must not stay
    blocked on their pipes for ever, holding cores and the caller's stdout."""
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "orphans.py"
    script.write_text(_ORPHAN_SCRIPT.format(root=str(Path(__file__).resolve().parents[1])))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        workers = {int(proc.stdout.readline()) for _ in range(2)}
        assert len(workers) == 2
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        alive = set(workers)
        while alive and time.monotonic() < deadline:
            alive = {pid for pid in alive if _alive(pid)}
            time.sleep(0.1)
        assert not alive, f"workers {sorted(alive)} outlived their parent"
    finally:
        proc.kill()
        for pid in workers if "workers" in locals() else ():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (reaped by init or not yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def test_a_system_without_semaphores_is_a_clear_error_not_a_write_failure(monkeypatch, capsys,
                                                                           tmp_path):
    """Without a writable /dev/shm the pool's queues cannot be made: an OSError naming no path,
    which the CLI then reported as a full disk ('cannot write an output: Read-only file
    system')."""
    import concurrent.futures as cf
    import errno

    from twin.cli import main
    from twin.parallel import WorkersUnavailable

    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(cf, "ProcessPoolExecutor", refuse)
    with pytest.raises(WorkersUnavailable, match="writable /dev/shm.*--workers 1"):
        list(imap_unordered(_square, range(4), workers=2))
    argv = ["dataset", "generate", "--engine", "surrogate", "--per-region", "2", "--quiet"]
    assert main([*argv, "--workers", "2", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "cannot start 2 worker processes" in err and "cannot write an output" not in err
    assert main([*argv, "--workers", "1", "--out", str(tmp_path / "b")]) == 0  # as it says


def test_a_refused_fork_is_a_clear_error(monkeypatch):
    """The workers fork at the first submit, past the pool's constructor: a fork refused by a
    process limit (EAGAIN) came out as a BlockingIOError traceback."""
    import errno
    from multiprocessing import popen_fork

    from twin.parallel import WorkersUnavailable

    def refuse(self, process_obj):
        raise BlockingIOError(errno.EAGAIN, "Resource temporarily unavailable")

    monkeypatch.setattr(popen_fork.Popen, "_launch", refuse)
    with pytest.raises(WorkersUnavailable, match="refused to fork.*--workers 1"):
        list(imap_unordered(_square, range(4), workers=2))
