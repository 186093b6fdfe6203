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

    class Ref:
        def __init__(self, args):
            self.args = args

    class FakeRay:
        in_flight = []

        @staticmethod
        def is_initialized():
            return True  # (as joined: nothing started, nothing shut down)

        @staticmethod
        def remote(**kw):
            class Remote:
                @staticmethod
                def remote(*args):
                    return Ref(args)
            return lambda fn: Remote

        @staticmethod
        def put(x):
            return x

        @classmethod
        def wait(cls, pending, num_returns):
            cls.in_flight.append(len(pending))
            return pending[:num_returns], pending[num_returns:]

        @staticmethod
        def get(ref):
            return runner.run_task(*ref.args)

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
def test_local_ray_listens_on_loopback_and_keeps_the_handlers(tmp_path, monkeypatch, capsys):
    """While the study runs: every TCP listener of this process and its children (the GCS,
    the raylet, Ray's workers) is on loopback (they bound every interface), and SIGTERM is
    still `ffc-twin`'s handler (ray.init replaced it: exit 15 and a native stack dump instead
    of 143 and the --resume message)."""
    import signal

    import twin.cli as cli
    from studies.store import StudyStore

    if not Path("/proc/net/tcp").is_file():
        pytest.skip("needs Linux /proc to list listening sockets")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    seen = {}
    write_rows = StudyStore.write_rows

    def spy(self, *args):
        if not seen:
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


def _tree_listeners(root: int):
    """Local addresses (hex, as /proc/net/tcp* give them) of the TCP sockets that `root` and
    its descendants listen on."""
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

