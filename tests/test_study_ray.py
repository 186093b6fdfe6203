"""`--backend ray`: refusals before the study store exists, the local Ray on loopback with the
command's signal handlers kept, and the tasks in flight on a cluster."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from twin.cli import main

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY,
                               reason="ray is not installed (the optional `cluster` extra)")
MATRIX = ["study", "--quiet", "--perception", "matrix", "--trials", "2000", "--backend", "ray"]


def test_unimportable_ray_is_refused_before_the_store(tmp_path):
    """A `ray` that is found but fails to import (a broken install, a shadowing folder) is a
    one-line refusal, exit 2, and no study.sqlite (it was found by find_spec and failed later,
    a traceback after an empty store)."""
    shadow = tmp_path / "shadow" / "ray"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text(
        'raise ModuleNotFoundError("No module named ray", name="ray")\n')
    out = tmp_path / "out"
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(shadow.parent), str(root)]))
    env.pop("RAY_ADDRESS", None)
    r = subprocess.run([sys.executable, "-m", "twin.cli", *MATRIX, "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "needs the `ray` package" in err[0], r.stderr
    assert "Traceback" not in r.stderr and not (out / "study.sqlite").exists()


def test_local_ray_workers_are_capped(tmp_path, monkeypatch, capsys):
    from twin.parallel import MAX_WORKERS

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "out"
    rc = main(MATRIX + ["--workers", str(MAX_WORKERS + 1), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and f"must be 1..{MAX_WORKERS} with --backend ray and no --ray-address" in err
    assert not out.exists()


@needs_ray
def test_unreachable_ray_address_is_refused_before_the_store(tmp_path, monkeypatch, capsys):
    """Nothing listens on port 1: said at once (ray.init retried it for minutes in silence, an
    empty study.sqlite made first). A cluster may take more --workers than a local pool."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "out"
    rc = main(MATRIX + ["--workers", "5000", "--ray-address", "127.0.0.1:1", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 2 and "cannot reach a Ray cluster at 127.0.0.1:1" in captured.err
    assert "connecting to the cluster at 127.0.0.1:1" in captured.out
    assert not out.exists()


def test_cluster_runs_at_most_workers_tasks_at_once(tmp_path, monkeypatch):
    """With a cluster, --workers W bounds the tasks in flight (it was ignored: every task was
    submitted at once); a local Ray of W CPUs gets 2·W queued. Ray stands in as a fake here."""
    import studies.runner as runner
    from studies.store import StudyStore, scenario_hash
    from twin.regions import offset_range
    from twin.scenario import DumpScenario, LoadScenario

    FakeRay = _fake_ray()
    FakeRay.up = True  # (as joined: nothing started, nothing shut down)
    FakeRay.in_flight = []
    wait = FakeRay.wait

    def counted_wait(pending, num_returns):
        FakeRay.in_flight.append(len(pending))
        return wait(pending, num_returns)

    FakeRay.wait = counted_wait
    monkeypatch.setitem(sys.modules, "ray", FakeRay)
    sc = LoadScenario()
    y = DumpScenario(sc, "Study")
    spec = runner.StudySpec(scenario_yaml=y, scenario_name="Study", tier="matrix", trials=2000,
                            seed=5, unit_size=100, offset_range_mm=offset_range(
                                sc.regions.edges_mm, sc.study.offset_margin_mm))
    for address, workers, most in (("10.0.0.1:6379", 3, 3), (None, 3, 6)):
        if address:
            monkeypatch.setenv("RAY_ADDRESS", address)
        else:
            monkeypatch.delenv("RAY_ADDRESS", raising=False)
        FakeRay.in_flight = []
        store = StudyStore.open_for(tmp_path / str(workers * most),
                                    spec.identity(scenario_hash(y)), y, resume=False)
        fig = runner.execute(spec, store, workers=workers, backend="ray")
        assert fig["tasks_run"] == 40 and len(store.done_units()) == 40
        assert max(FakeRay.in_flight) == most
        store.close()


# Starts a local Ray (a few seconds).
@needs_ray
def test_local_ray_listens_on_loopback_and_keeps_the_handlers(tmp_path, monkeypatch, capsys,
                                                               ray_temp_dir):
    """While the study runs: every TCP listener of this process and its children (the GCS,
    the raylet, Ray's workers) is on loopback (they bound every interface), and SIGTERM is
    still `ffc-twin`'s handler (ray.init replaced it: exit 15 and a native stack dump instead
    of 143 and the --resume message). Ray's session folder is one of the study's own in Ray's
    root ($RAY_TMPDIR, here the suite's), gone after it (each study left a session_* behind
    in $RAY_TMPDIR/ray)."""
    import signal

    import twin.cli as cli
    from studies.store import StudyStore

    if not Path("/proc/net/tcp").is_file():
        pytest.skip("needs Linux /proc to list listening sockets")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    seen = {}
    write_rows = StudyStore.write_rows
    before = set(ray_temp_dir.iterdir())

    def spy(self, *args):
        if not seen:
            seen["temp"] = set(ray_temp_dir.iterdir()) - before
            seen["logs"] = [p for d in seen["temp"] for p in d.glob("session_*/logs")]
            seen["listeners"] = _tree_listeners(os.getpid())
            seen["sigterm_kept"] = signal.getsignal(signal.SIGTERM) == cli._ACTIVE.handle
        return write_rows(self, *args)

    monkeypatch.setattr(StudyStore, "write_rows", spy)
    rc = main(MATRIX + ["--workers", "1", "--unit-size", "1000", "--out", str(tmp_path / "o")])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "listening on 127.0.0.1 only" in captured.out
    assert seen["sigterm_kept"]
    assert seen["listeners"], "no listening socket of Ray found"
    outside = [a for a in seen["listeners"] if not _loopback(a)]
    assert not outside, f"Ray listens beyond loopback: {outside}"
    (own,) = seen["temp"]
    assert own.name.startswith("ffc-ray-") and seen["logs"], seen
    assert set(ray_temp_dir.iterdir()) == before


def _tree_listeners(root: int):
    """Local addresses (hex, as /proc/net/tcp* give them) of the TCP sockets that `root` and
    its descendants listen on."""
    tree = {root, *_descendants(root)}
    inodes = set()
    for pid in tree:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                link = os.readlink(fd)
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:
            continue
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            next(f)
            for line in f:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # 0A: TCP_LISTEN
                    found.append(cols[1])
    return found


def _loopback(local: str) -> bool:
    addr = local.split(":")[0]
    if len(addr) == 8:  # IPv4, little-endian: 127.x.x.x ends in 7F
        return addr.endswith("7F")
    return addr in ("00000000000000000000000001000000",  # ::1
                    "0000000000000000FFFF00000100007F")  # ::ffff:127.0.0.1



def _fake_ray(init=None, get=None):
    """A stand-in `ray` module: tasks run in this process (`runner.run_task`) unless `get`
    says otherwise; `init` is ray.init (Ray counted as running once it returns); `calls`
    records init and shutdown."""
    import types

    import studies.runner as runner

    class Ref:
        def __init__(self, args):
            self.args = args

    class Ctx:
        address_info = {"node_ip_address": "127.0.0.1"}

    calls = []
    ray = types.SimpleNamespace(calls=calls, up=False)

    def fake_init(**kw):
        calls.append("init")
        if init is not None:
            init()
        ray.up = True
        return Ctx()

    def shutdown():
        calls.append("shutdown")
        ray.up = False

    def remote(**kw):
        class Remote:
            @staticmethod
            def remote(*args):
                return Ref(args)
        return lambda fn: Remote

    ray.is_initialized = lambda: ray.up
    ray.init = fake_init
    ray.shutdown = shutdown
    ray.remote = remote
    ray.put = lambda x: x
    ray.wait = lambda pending, num_returns: (pending[:num_returns], pending[num_returns:])
    ray.get = get or (lambda ref: runner.run_task(*ref.args))
    ray.exceptions = types.SimpleNamespace()
    return ray


@pytest.mark.parametrize("signals, error, rc, line", [
    (["SIGTERM"], None, 143, "terminated (SIGTERM)"),
    (["SIGINT"], None, 130, "interrupted"),
    (["SIGTERM"], RuntimeError("failed while stopped"), 143, "terminated (SIGTERM)"),
    (["SIGINT", "SIGTERM"], None, 143, "terminated (SIGTERM)"),  # asked twice: init stopped
])
def test_an_interrupt_while_ray_starts_stops_the_study_and_ray(tmp_path, monkeypatch, capsys,
                                                               signals, error, rc, line):
    """A Ctrl-C or SIGTERM inside ray.init acted through Ray's handlers (sys.exit(15), exit 15;
    a native stack dump, exit 139) or was lost, and ray.shutdown never ran (Ray's agents left
    running, orphaned). It is recorded while ray.init runs, Ray is shut down, and the study
    ends as one stopped anywhere else does, before its store is made."""
    import signal
    import time

    def init():
        for name in signals:
            os.kill(os.getpid(), getattr(signal, name))
            time.sleep(0.05)  # (the handler runs between bytecodes, as in ray.init's Python)
        if error is not None:
            raise error

    ray = _fake_ray(init)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "o"
    assert main(MATRIX + ["--workers", "1", "--out", str(out)]) == rc
    assert capsys.readouterr().err.splitlines() == [f"ffc-twin: {line}"]
    assert ray.calls == ["init", "shutdown"] and not out.exists()


def test_an_interrupt_recorded_as_the_handlers_come_back_still_shuts_ray_down(monkeypatch):
    """A signal recorded after ray.init returned, while `_kept_signal_handlers` put the
    command's handlers back, was raised with the Ray started still running (its shutdown was
    decided inside the block)."""
    import contextlib
    import signal

    import studies.runner as runner

    @contextlib.contextmanager
    def late():
        got = []
        yield got
        got.append(signal.SIGINT)  # (recorded by the last step of the restore)

    ray = _fake_ray(lambda: None)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(runner, "_kept_signal_handlers", late)
    with pytest.raises(KeyboardInterrupt):
        with runner.ray_session(1):
            pytest.fail("the study ran after the interrupt")
    assert ray.calls == ["init", "shutdown"]


def test_a_baseexception_from_ray_init_shuts_ray_down(monkeypatch):
    """A SystemExit (Ray's own SIGTERM handler's sys.exit) or KeyboardInterrupt raised out of
    ray.init passed `except Exception`: ray.shutdown never ran."""
    import studies.runner as runner

    for error in (SystemExit(15), KeyboardInterrupt()):
        def init(error=error):
            raise error

        ray = _fake_ray(init)
        monkeypatch.setitem(sys.modules, "ray", ray)
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
        with pytest.raises(type(error)):
            with runner.ray_session(1):
                pass
        assert ray.calls == ["init", "shutdown"]


@pytest.mark.parametrize("outcome", ["finished", "worker died", "interrupted", "no start"])
def test_a_local_rays_folder_is_the_studys_own_and_kept_only_where_it_failed(
        tmp_path, monkeypatch, capsys, ray_temp_dir, outcome):
    """ray.init wrote its session (logs, sockets) into $RAY_TMPDIR/ray (else /tmp/ray), one
    session_* left per study, finished or not. A Ray the study starts gets an ffc-ray-*
    folder in that root, removed after its shutdown; a study whose Ray tasks failed, or a
    Ray that did not start, keeps it for its logs and names it."""
    import signal
    import time

    import studies.runner as runner

    folders = []

    def init():
        folder = Path(folders[-1])
        (folder / "session_1").mkdir()
        (folder / "session_1" / "raylet.out").write_text("a log line\n")
        if outcome == "interrupted":
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        elif outcome == "no start":
            raise RuntimeError("raylet failed")

    def get(ref):
        if outcome == "worker died" and ref.args[1] == 1:
            raise ray.exceptions.WorkerCrashedError("The worker died unexpectedly.")
        return runner.run_task(*ref.args)

    ray = _fake_ray(init, get)
    ray.exceptions.WorkerCrashedError = type("WorkerCrashedError", (Exception,), {})
    fake_init = ray.init

    def recorded_init(**kw):
        folders.append(kw["_temp_dir"])
        return fake_init(**kw)

    ray.init = recorded_init
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    before = set(ray_temp_dir.iterdir())
    rc = main(MATRIX + ["--workers", "1", "--unit-size", "1000", "--out", str(tmp_path / "o")])
    cap = capsys.readouterr()
    (folder,) = folders
    assert Path(folder).parent == ray_temp_dir and Path(folder).name.startswith("ffc-ray-")
    assert ray.calls == ["init", "shutdown"]
    if outcome == "finished":
        assert rc == 0, cap.err
        assert set(ray_temp_dir.iterdir()) == before and folder not in cap.out + cap.err
    elif outcome == "interrupted":
        assert rc == 130
        assert set(ray_temp_dir.iterdir()) == before and folder not in cap.out + cap.err
    else:
        assert (Path(folder) / "session_1" / "raylet.out").is_file()
        if outcome == "worker died":
            assert rc == 1 and "a Ray worker running unit 1" in cap.err
            assert f"ray: its logs are kept in {folder} (the study's Ray tasks failed" \
                in cap.out
        else:
            assert rc == 2 and f"cannot start a local Ray: RuntimeError: raylet failed (its " \
                f"logs: {folder})" in cap.err


def test_a_local_rays_folder_root_stays_short_for_its_sockets(monkeypatch, tmp_path):
    """Ray's unix sockets lie ~81 characters below the folder, and a socket path over ~107
    bytes cannot be bound: a long $RAY_TMPDIR (or $TMPDIR) root is replaced by /tmp."""
    import shutil

    import studies.runner as runner

    long_root = tmp_path / ("x" * 40)
    long_root.mkdir()
    for name, value in (("RAY_TMPDIR", str(long_root)), ("TMPDIR", str(long_root))):
        monkeypatch.delenv("RAY_TMPDIR", raising=False)
        monkeypatch.setenv(name, value)
        folder = runner._ray_temp_dir()
        try:
            assert os.path.dirname(folder) == "/tmp"
            socket = f"{folder}/session_2026-12-25_02-06-17_841787_4194304/sockets/plasma_store"
            assert len(socket) <= 107, socket
        finally:
            shutil.rmtree(folder)


@pytest.mark.parametrize("death", ["WorkerCrashedError", "LocalRayletDiedError"])
def test_a_ray_worker_death_is_the_pools_one_line_naming_the_unfinished_runs(
        tmp_path, monkeypatch, capsys, death):
    """A Ray worker killed (SIGKILL, out of memory) ended, after Ray's retries, in a 35-line
    traceback of ray.exceptions.WorkerCrashedError, exit 1; the process pool's one line names
    the unfinished (unit, variant) runs and says --resume. Ray's is that line now, and so is
    the local raylet's death (LocalRayletDiedError: killed, e.g. for memory)."""
    import studies.runner as runner

    real_ray = importlib.import_module("ray") if HAVE_RAY else None
    WorkerCrashedError = type(death, (Exception,), {})

    def get(ref):
        _, unit, variant = ref.args
        if unit == 3:
            raise WorkerCrashedError("The worker died unexpectedly while executing this "
                                     "task. Check python-core-worker-*.log files for more "
                                     "information.\nmore lines")
        return runner.run_task(*ref.args)

    ray = _fake_ray(get=get)
    setattr(ray.exceptions, death, WorkerCrashedError)
    monkeypatch.setitem(sys.modules, "ray", ray)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "o"
    rc = main(MATRIX + ["--workers", "2", "--unit-size", "100", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert (f"a Ray worker running unit 3 (with_memory) died ({death}: The worker "
            "died unexpectedly while executing this task. Check python-core-worker-*.log files "
            "for more information), after Ray's retries of the task; unit(s) then unfinished, "
            "the one it ran among them: 3 (with_memory), ") in err, err
    assert "run the same command with --resume" in err
    assert "(6 (unit, variant) runs finished, in" in err, err
    # ... and the other worker deaths, each of which the installed Ray has
    assert runner.RAY_WORKER_DEATHS == ("WorkerCrashedError", "OutOfMemoryError",
                                        "NodeDiedError", "LocalRayletDiedError")
    if real_ray is not None:
        assert {t.__name__ for t in runner._ray_worker_deaths(real_ray)} == set(
            runner.RAY_WORKER_DEATHS)


# Starts a local Ray (a few seconds).
@needs_ray
def test_a_sigterm_once_rays_core_worker_exists_is_143_and_leaves_no_ray_process(
        tmp_path, monkeypatch, capfd):
    """Late in ray.init the core worker's native handler took SIGTERM (a stack dump, exit 15
    or a segfault, 139) and Ray's processes outlived the study (ray::DashboardAgent,
    ray::RuntimeEnvAgent, reparented to init). Now: the usual line, exit 143, Ray shut down."""
    import signal
    import time

    import ray
    import ray._private.worker as ray_worker

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    started = {}
    connect = ray_worker.connect

    def connect_then_sigterm(*args, **kwargs):
        result = connect(*args, **kwargs)
        started["pids"] = _descendants(os.getpid())
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.2)  # (inside ray.init still)
        return result

    monkeypatch.setattr(ray_worker, "connect", connect_then_sigterm)
    out = tmp_path / "o"
    assert main(MATRIX + ["--workers", "1", "--out", str(out)]) == 143
    err = capfd.readouterr().err
    # (not "no Traceback": Ray's log handler may hold an earlier test's closed capture stream,
    # a "--- Logging error ---" of pytest's making)
    assert err.rstrip().endswith("ffc-twin: terminated (SIGTERM)"), err
    assert "SIGTERM received" not in err, err  # (the native handler's stack dump)
    assert not ray.is_initialized() and not out.exists()
    assert started["pids"], "no Ray process found"
    deadline = time.monotonic() + 20
    while (alive := [p for p in started["pids"] if _alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive, f"Ray processes left running: {alive}"


def _descendants(root: int):
    """The pids of `root`'s descendants (Linux /proc)."""
    parents = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parents[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    tree, grew = {root}, True
    while grew:
        more = {p for p, pp in parents.items() if pp in tree} - tree
        tree |= more
        grew = bool(more)
    return sorted(tree - {root})


def _alive(pid: int) -> bool:
    """Running, not a zombie waiting to be reaped."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
