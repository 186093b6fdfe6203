import fnmatch
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PUBLISHED = Path(os.environ.get("FFC_TWIN_PUBLISHED", REPO.parent / "shared" / "data" / "published"))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session", autouse=True)
def ray_temp_dir():
    """A folder of this run's own for the local Rays its tests start (`--backend ray`, in this
    process or a command's, which inherits the environment), removed at the end: each start
    left a /tmp/ray/session_* behind (177 had gathered). Ray takes RAY_TMPDIR before TMPDIR
    and /tmp (`ray._common.utils.get_default_system_temp_dir`, Ray 2.61). Short and under
    /tmp, not in pytest's tmp_path: Ray's unix sockets live in it, and a socket path longer
    than ~107 characters cannot be bound."""
    before = os.environ.get("RAY_TMPDIR")
    folder = tempfile.mkdtemp(prefix="ffc-ray-", dir="/tmp")
    os.environ["RAY_TMPDIR"] = folder
    try:
        yield Path(folder)
    finally:
        ray = sys.modules.get("ray")
        if ray is not None and ray.is_initialized():  # (a test that left it up: its processes
            ray.shutdown()  # would write into the folder removed below)
        if before is None:
            os.environ.pop("RAY_TMPDIR", None)
        else:
            os.environ["RAY_TMPDIR"] = before
        shutil.rmtree(folder, ignore_errors=True)


_NOT_SOURCE = (".venv", "build", "__pycache__", ".pytest_cache", ".ruff_cache")


def source_files(root: Path, *patterns: str, untracked: bool = True) -> list[str]:
    """The files under `root` (relative, sorted) that match `patterns` (git pathspecs, where
    `*` matches `/` too, as in fnmatch; none: all): a checkout's tracked files, plus the
    untracked ones git does not ignore unless `untracked=False`. Where `root` is not a git
    checkout's top (an unpacked sdist, MANIFEST.in: a source tree the tests run from), every
    file but build and test-run leftovers: `git ls-files` failed there and stopped the
    suite's collection."""
    root = Path(root)
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root,
                             capture_output=True, text=True, timeout=60)
        in_git = top.returncode == 0 and Path(top.stdout.strip()).resolve() == root.resolve()
    except OSError:  # no git installed
        in_git = False
    if in_git:
        r = subprocess.run(["git", "ls-files", "-z", *(["-co", "--exclude-standard"]
                                                       if untracked else []),
                            "--", *patterns], cwd=root, capture_output=True, timeout=60,
                           check=True)
        return sorted(f for f in r.stdout.decode().split("\0") if f)
    found = (str(p.relative_to(root)) for p in root.rglob("*")
             if p.is_file() and not any(part in _NOT_SOURCE or part.endswith(".egg-info")
                                        for part in p.relative_to(root).parts))
    return sorted(f for f in found
                  if not patterns or any(fnmatch.fnmatchcase(f, pat) for pat in patterns))


@pytest.fixture(scope="module")
def meshcat():
    """A Meshcat server on loopback, one per test module (its scene is that module's).

    pytest drops its value at the module's end, and Meshcat's destructor stops the server
    once nothing else holds it. Where a test handed it to a Python LeafSystem (the twin's
    BeliefVisualizer, TactileTracePlot, OperatorControls; a station built with it), pydrake
    keeps that system, its builder and diagram, and so the server, alive until the process
    exits (the immortal Python leaf systems of RobotLocomotion/drake#22515, still so with drake
    1.51.1): such a module's server listens on 127.0.0.1:7000+ for the rest of the session
    (loopback only; the next server takes the next free port)."""
    from pydrake.geometry import Meshcat, MeshcatParams

    return Meshcat(MeshcatParams(host="127.0.0.1"))


@pytest.fixture(scope="session")
def published_data() -> Path:
    """The study's published recordings (../shared/data/published relative to the repo root)."""
    if not (PUBLISHED / "train_valid_set" / "index.txt").is_file():
        pytest.skip(f"published recordings not found at {PUBLISHED} (../shared is absent)")
    return PUBLISHED
