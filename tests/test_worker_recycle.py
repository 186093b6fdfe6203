"""Worker recycling of `twin.parallel.imap_unordered` (pydrake never frees a diagram holding a
Python LeafSystem, so a long-lived worker grows by every episode it builds): workers are really
replaced, each runs its initializer once, no more than W tasks run at a time across a switch,
and a study's results do not depend on the recycling."""

import collections
import multiprocessing as mp
import os
import signal
import time

import pytest

import twin.parallel as par
from twin.parallel import imap_unordered

_RUNNING = None  # shared counters set by a test before the pool forks: [now, most]
_INIT_LOG = None  # a file each worker's initializer appends its pid to


def _pid_after_a_nap(x):
    if _RUNNING is not None:
        with _RUNNING.get_lock():
            _RUNNING[0] += 1
            _RUNNING[1] = max(_RUNNING[1], _RUNNING[0])
    time.sleep(0.02)
    if _RUNNING is not None:
        with _RUNNING.get_lock():
            _RUNNING[0] -= 1
    return x, os.getpid()


def _append_line(path, text):
    # one os.write per line: workers append to the same file at once
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    try:
        os.write(fd, f"{text}\n".encode())
    finally:
        os.close(fd)


def _log_init():
    _append_line(_INIT_LOG, os.getpid())


def test_workers_are_replaced_after_their_share_of_tasks(tmp_path, monkeypatch):
    global _INIT_LOG
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 2)
    _INIT_LOG = str(tmp_path / "init.txt")
    try:
        got = list(imap_unordered(_pid_after_a_nap, range(24), 2, initializer=_log_init))
    finally:
        _INIT_LOG_path, _INIT_LOG = _INIT_LOG, None
    assert sorted(x for x, _ in got) == list(range(24))
    per_pid = collections.Counter(pid for _, pid in got)
    # 24 tasks, 2 workers, 2 tasks each: 6 generations of 2 workers, each generation's 4
    # tasks shared among its two.
    assert len(per_pid) >= 6 and max(per_pid.values()) <= 4, per_pid
    assert os.getpid() not in per_pid
    inits = [int(line) for line in open(_INIT_LOG_path).read().split()]
    assert len(inits) == len(set(inits)), "an initializer ran twice in one worker"
    assert set(per_pid) <= set(inits)


def test_without_recycling_the_same_workers_run_everything(monkeypatch):
    monkeypatch.setattr(par, "TASKS_PER_WORKER", None)
    got = list(imap_unordered(_pid_after_a_nap, range(24), 2))
    assert sorted(x for x, _ in got) == list(range(24))
    assert len({pid for _, pid in got}) <= 2
    assert par.runs_in_process(1, 10**6)


def test_no_more_than_w_tasks_run_at_once_across_generations():
    """The next generation starts while the previous one's last tasks run, with only the free
    cores' worth of tasks: W at a time, never W plus the old generation's tail."""
    global _RUNNING
    _RUNNING = mp.Array("i", 2)
    try:
        got = list(imap_unordered(_pid_after_a_nap, range(30), 3, tasks_per_worker=1))
        most = _RUNNING[1]
    finally:
        _RUNNING = None
    assert sorted(x for x, _ in got) == list(range(30))
    assert len({pid for _, pid in got}) >= 10
    assert 1 <= most <= 3


def test_a_bad_recycle_count_is_refused():
    with pytest.raises(ValueError, match="tasks_per_worker = 0: must be >= 1"):
        list(imap_unordered(_pid_after_a_nap, [1], 1, tasks_per_worker=0))


def _fds():
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="counts /proc/self/fd (Linux)")
@pytest.mark.parametrize("workers", [1, 2])
def test_retired_generations_give_back_their_file_descriptors(workers):
    """Each retired generation kept its workers' sentinels and its result pipe until the stream
    ended (~3.4 fds a generation at W = 1, ~6 at W = 2: EMFILE at `ulimit -n 1024` after 12,600
    results). 200 generations of one task a worker: the count stays where it was after the
    first few, and is back to the start once the stream is done."""
    before = _fds()
    counts = [_fds() for _ in imap_unordered(_identity, range(200 * workers), workers,
                                             tasks_per_worker=1)]
    warm = max(counts[:10 * workers])
    assert max(counts) <= warm + 4 * workers, (warm, max(counts))
    assert _fds() == before


def _identity(x):
    return x


_FLAG = None  # a file whose existence releases the slow tasks
_COUNT_LOG = None  # a file each worker's initializer appends the parent's live children to


def _live_children(pid):
    """The child processes of `pid` that have not exited (zombies left out), from /proc."""
    kids = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                kids += [int(c) for c in f.read().split()]
        except OSError:
            pass
    alive = []
    for kid in kids:
        try:
            with open(f"/proc/{kid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                    alive.append(kid)
        except (OSError, IndexError):
            pass
    return alive


def _count_siblings():
    # Counted by each new worker: the count only grows at a fork, and the last worker of a
    # generation is forked after the others, so the largest count is the most that existed.
    _append_line(_COUNT_LOG, len(_live_children(os.getppid())))


def _every_third_waits(x):
    if x % 3 == 0:
        deadline = time.monotonic() + 60
        while not os.path.exists(_FLAG) and time.monotonic() < deadline:
            time.sleep(0.01)
    return x


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts /proc children (Linux)")
def test_a_slow_task_keeps_the_pool_to_two_generations(tmp_path):
    """One slow task kept its whole generation alive while later ones started: W = 4 reached 16
    workers. With every third task held back, W = 3 and one task a worker, the first two
    generations each hold one; no third starts until one of them is done, so no more than
    2·W = 6 workers ever exist."""
    global _FLAG, _COUNT_LOG
    _FLAG, _COUNT_LOG = str(tmp_path / "go"), str(tmp_path / "counts.txt")
    try:
        got, fast = [], 0
        for x in imap_unordered(_every_third_waits, range(15), 3, tasks_per_worker=1,
                                initializer=_count_siblings):
            got.append(x)
            fast += x % 3 != 0
            if fast == 4 and not os.path.exists(_FLAG):
                # Tasks 1, 2, 4, 5 are done and generations 1 and 2 each hold a slow task
                # (0, 3); a third generation forked now would meet both still alive.
                open(_FLAG, "w").close()
        counts = [int(c) for c in open(_COUNT_LOG).read().split()]
    finally:
        _FLAG = _COUNT_LOG = None
    assert sorted(got) == list(range(15))
    assert len(counts) >= 5 * 3  # 15 tasks, one a worker: at least 5 generations of 3
    assert max(counts) <= 2 * 3, counts


def _half_send_then_die(x):
    """Task 3 writes the length of a result it never sends to its result pipe and dies, as a
    worker killed while sending a large result: its executor's manager is left reading the
    rest. It waits until the next generation's workers exist (forked after its own, they hold
    a copy of that pipe's writing end); the others run long."""
    import struct
    import sys

    if x == 3:
        deadline = time.monotonic() + 60
        while len(open(_INIT_LOG).read().split()) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        frame = sys._getframe()
        while frame is not None and "result_queue" not in frame.f_locals:
            frame = frame.f_back
        writer = frame.f_locals["result_queue"]._writer
        os.write(writer.fileno(), struct.pack("!i", 1 << 20))
        os.kill(os.getpid(), signal.SIGKILL)
    if x > 3:
        time.sleep(60)
    return x


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts /proc children (Linux)")
def test_a_worker_killed_mid_send_ends_every_generation_at_once(tmp_path, monkeypatch):
    """A worker of the older generation dies in the middle of a result while the younger one
    runs: WorkerDied, and afterwards no worker process and no manager thread is left (the
    younger generation's workers held the older one's result-pipe writer, so its manager saw
    no EOF until they were killed too)."""
    import threading

    global _INIT_LOG
    monkeypatch.setattr(par, "LIVENESS_POLL_S", 0.05)
    _INIT_LOG = str(tmp_path / "init.txt")
    threads = set(threading.enumerate())
    seen = []
    try:
        stream = imap_unordered(_half_send_then_die, range(12), 2, tasks_per_worker=2,
                                initializer=_log_init)
        with pytest.raises(par.WorkerDied, match="process died"):
            for x in stream:
                seen.append(x)
        inits = open(_INIT_LOG).read().split()
    finally:
        _INIT_LOG = None
    assert sorted(seen) == [0, 1, 2]
    assert len(inits) == 4  # two generations of two workers overlapped
    assert _live_children(os.getpid()) == []
    assert set(threading.enumerate()) == threads
    assert mp.active_children() == []


def _raise_on_five(x):
    if x == 5:
        raise ValueError("task 5 failed")
    time.sleep(0.05 if x < 5 else 60)
    return x


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts /proc children (Linux)")
def test_a_failed_task_stops_every_generation(monkeypatch):
    """A task's exception while two generations overlap: the error is the task's, and every
    worker of both generations is gone, no thread left."""
    import threading

    threads = set(threading.enumerate())
    seen = []
    with pytest.raises(ValueError, match="task 5 failed"):
        for x in imap_unordered(_raise_on_five, range(12), 2, tasks_per_worker=2):
            seen.append(x)
    assert set(seen) <= {0, 1, 2, 3, 4}
    assert _live_children(os.getpid()) == []
    assert set(threading.enumerate()) == threads


def _signal_state(x):
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    return (signal.getsignal(signal.SIGINT) == signal.SIG_IGN,
            bool({signal.SIGINT, signal.SIGTERM} & blocked))


def test_generations_fork_with_signals_held_and_workers_let_them_through(monkeypatch):
    """A process-group Ctrl-C at a switch landed inside os.fork (swallowed: a hang) or in a
    worker before its handlers were set (a false WorkerDied): forks happen with SIGINT/SIGTERM
    blocked, each worker sets its handlers and then unblocks them, and the caller's mask is
    restored."""
    fork, masks = os.fork, []

    def recording_fork():
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, [])
        pid = fork()
        if pid:
            masks.append(mask)
        return pid

    monkeypatch.setattr(os, "fork", recording_fork)
    before = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    states = set(imap_unordered(_signal_state, range(8), 2, tasks_per_worker=1))
    assert len(masks) == 8 and all({signal.SIGINT, signal.SIGTERM} <= m for m in masks)
    assert states == {(True, False)}  # SIGINT ignored, nothing blocked, in every generation
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == before


def test_an_interrupt_as_a_generation_starts_stops_cleanly(monkeypatch):
    """Ctrl-C as a new executor's manager thread is being started (not yet running): the
    interrupt, not `RuntimeError: cannot join thread before it is started`, and no worker
    left."""
    import concurrent.futures.process as cfp

    start = cfp._ExecutorManagerThread.start
    calls = [0]

    def interrupted_start(self):
        calls[0] += 1
        if calls[0] == 3:  # the third generation's
            raise KeyboardInterrupt
        return start(self)

    monkeypatch.setattr(cfp._ExecutorManagerThread, "start", interrupted_start)
    with pytest.raises(KeyboardInterrupt):
        for _ in imap_unordered(_pid_after_a_nap, range(20), 2, tasks_per_worker=1):
            pass
    assert calls[0] == 3 and _live_children(os.getpid()) == []


def test_none_means_never_recycled_whatever_the_default(monkeypatch):
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 2)
    got = list(imap_unordered(_pid_after_a_nap, range(24), 2, tasks_per_worker=None))
    assert sorted(x for x, _ in got) == list(range(24))
    assert len({pid for _, pid in got}) <= 2


def _dump(st):
    return (st.conn.execute("SELECT * FROM trials ORDER BY variant, trial").fetchall(),
            st.conn.execute("SELECT * FROM iterations ORDER BY variant, trial, iteration")
            .fetchall())


@pytest.mark.parametrize("per_worker", [1, None])
def test_a_studys_results_do_not_depend_on_recycling(tmp_path, monkeypatch, per_worker):
    """Each task carries its own seed: 20 tasks on 2 workers replaced after every task give
    the same trials and iterations as the same workers throughout, and as one process."""
    from studies.runner import StudySpec, execute
    from studies.store import StudyStore, scenario_hash
    from twin.regions import offset_range
    from twin.scenario import DumpScenario, LoadScenario

    sc = LoadScenario()
    y = DumpScenario(sc, "Study")
    spec = StudySpec(scenario_yaml=y, scenario_name="Study", tier="matrix", trials=300, seed=11,
                     unit_size=30, offset_range_mm=offset_range(sc.regions.edges_mm,
                                                                sc.study.offset_margin_mm))

    def run(name, workers):
        st = StudyStore.open_for(tmp_path / name, spec.identity(scenario_hash(y)), y,
                                 resume=False)
        execute(spec, st, workers=workers)
        return _dump(st)

    reference = run("w1", 1)  # (matrix tier, W = 1: in-process)
    monkeypatch.setattr(par, "TASKS_PER_WORKER", per_worker)
    recycled = run("w2", 2)
    assert len(reference[0]) == 600 and recycled == reference


class _FakeStore:
    def done_units(self):
        return set()

    def write_rows(self, *args):
        pass


def test_a_long_one_worker_physics_study_runs_in_a_recycled_worker(monkeypatch):
    """--workers 1 ran every physics episode in the parent, whose memory then grew by every
    diagram: past one worker's share it runs in one recycled worker process instead."""
    import studies.runner as runner

    pools = []
    monkeypatch.setattr(runner, "_execute_pool",
                        lambda sd, tasks, workers, accept: pools.append((len(tasks), workers)))
    monkeypatch.setattr(runner, "run_task", lambda sd, u, v: (u, v, [], [], 0.0))
    spec = runner.StudySpec(scenario_yaml="", scenario_name="S", tier="physics", trials=3,
                            seed=0, unit_size=1, offset_range_mm=(-1.0, 1.0))
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 6)
    assert runner.execute(spec, _FakeStore(), workers=1)["tasks_run"] == 6
    assert pools == []  # within one share: in-process
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 5)
    runner.execute(spec, _FakeStore(), workers=1)
    assert pools == [(6, 1)]
    matrix = runner.StudySpec(**{**spec.__dict__, "tier": "matrix"})
    runner.execute(matrix, _FakeStore(), workers=1)  # builds no diagram: in-process
    assert pools == [(6, 1)]


def test_a_long_one_worker_physics_dataset_runs_in_a_recycled_worker(monkeypatch):
    import twin.dataset as D
    from twin.scenario import LoadScenario

    calls, shares = [], []

    def fake_pool(fn, tasks, workers, **kw):
        calls.append((len(tasks), workers))
        shares.append(kw.get("tasks_per_worker", "default"))
        yield from [(t[0], t[1], 0.0, None) for t in tasks]

    monkeypatch.setattr(par, "imap_unordered", fake_pool)
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 3)
    monkeypatch.setattr(D, "generate_one", lambda t: (t[0], t[1], 0.0, "in-process"))
    got = D.generate(LoadScenario(), 1, 0, workers=1, engine="physics")
    assert calls == [(7, 1)] and [r[3] for r in got] == [None] * 7
    got = D.generate(LoadScenario(), 1, 0, workers=1, engine="surrogate")
    assert calls == [(7, 1)] and [r[3] for r in got] == ["in-process"] * 7
    D.generate(LoadScenario(), 1, 0, workers=2, engine="surrogate")
    D.generate(LoadScenario(), 1, 0, workers=2, engine="physics")
    # one stroke, one diagram: the physics strokes take the default share, the surrogate's
    # workers (no diagram) are never replaced
    assert calls[1:] == [(7, 2), (7, 2)] and shares == ["default", None, "default"]


def _recording_pool(calls):
    def pool(fn, tasks, workers, **kw):
        calls.append((len(tasks), workers, kw.get("tasks_per_worker", "default")))
        for _, u, v in tasks:
            yield u, v, [], [], 0.0

    return pool


def test_a_physics_worker_is_recycled_by_episodes_not_by_units(monkeypatch):
    """A task is a unit of `unit_size` episodes: --unit-size 100 gave a worker 50 units, 5,000
    episodes, before its replacement, and a W = 1 study of 4 units of 10 episodes (40 > 5)
    ran in-process. The share counts episodes; the matrix and bank tiers are not recycled."""
    import studies.runner as runner

    calls = []
    monkeypatch.setattr(par, "imap_unordered", _recording_pool(calls))
    monkeypatch.setattr(runner, "run_task", lambda sd, u, v: (u, v, [], [], 0.0))
    spec = runner.StudySpec(scenario_yaml="", scenario_name="S", tier="physics", trials=20,
                            seed=0, unit_size=10, offset_range_mm=(-1.0, 1.0))
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 5)
    assert runner.execute(spec, _FakeStore(), workers=1)["tasks_run"] == 4
    assert calls == [(4, 1, 1)]  # 40 episodes: a recycled worker, one 10-episode unit each
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 40)
    runner.execute(spec, _FakeStore(), workers=1)  # 40 episodes fit one share: in-process
    assert calls == [(4, 1, 1)]
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 50)
    runner.execute(spec, _FakeStore(), workers=2)
    assert calls[-1] == (4, 2, 5)  # 50 episodes a worker: 5 units of 10
    short = runner.StudySpec(**{**spec.__dict__, "trials": 25})  # units of 10, 10 and 5
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 50)
    runner.execute(short, _FakeStore(), workers=1)  # 2 × 25 = 50 episodes: in-process
    assert len(calls) == 2
    for tier in ("matrix", "bank"):
        other = runner.StudySpec(**{**spec.__dict__, "tier": tier})
        runner.execute(other, _FakeStore(), workers=2)
        assert calls[-1] == (4, 2, None), tier  # no diagram: the same workers throughout
    assert runner.worker_share({"tier": "physics", "unit_size": 100}) == 1
    monkeypatch.setattr(par, "TASKS_PER_WORKER", None)
    assert runner.worker_share({"tier": "physics", "unit_size": 1}) is None


def test_ray_workers_are_replaced_for_the_physics_tier_only(monkeypatch):
    """Ray's `max_calls` is the same share of tasks (0: never replaced)."""
    import sys
    import types

    import studies.runner as runner

    made = []
    fake = types.ModuleType("ray")
    fake.is_initialized = lambda: True

    def remote(**options):
        made.append(options["max_calls"])

        def wrap(fn):
            return types.SimpleNamespace(remote=lambda *a: fn(*a))

        return wrap

    fake.remote = remote
    fake.put = lambda x: x
    fake.wait = lambda pending, num_returns: (pending[:1], pending[1:])
    fake.get = lambda ref: ref
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setattr(runner, "run_task", lambda sd, u, v: (u, v, [], [], 0.0))
    monkeypatch.setattr(par, "TASKS_PER_WORKER", 50)
    spec = runner.StudySpec(scenario_yaml="", scenario_name="S", tier="physics", trials=20,
                            seed=0, unit_size=10, offset_range_mm=(-1.0, 1.0))
    assert runner.execute(spec, _FakeStore(), workers=2, backend="ray")["tasks_run"] == 4
    matrix = runner.StudySpec(**{**spec.__dict__, "tier": "matrix"})
    runner.execute(matrix, _FakeStore(), workers=2, backend="ray")
    assert made == [5, 0]
