"""Run a study: plan units, run them on a process pool (or Ray), stream them into the store.

The parent process plans nothing heavy and builds no diagram: each worker gets the study `spec`
(scenario YAML text + options, picklable), builds its tier once (`studies.tiers.make_tier`) and
then runs `(unit, variant)` tasks, re-deriving the unit's offsets and seeds from the study seed
(`studies.seeds`). The parent is the store's only writer and commits each unit as it arrives.
Because every unit is a pure function of (spec, unit index, variant), the summary is the same
for 1 or W workers, for the process pool or Ray, and for an interrupted-and-resumed study.

Backends:
- `process` (default): `twin.parallel.imap_unordered` (a fork ProcessPoolExecutor, at most 2·W
  tasks in flight). pydrake never frees a physics episode's diagram (~3 MB each), so for the
  physics tier the worker processes are replaced after `twin.parallel.TASKS_PER_WORKER`
  episodes each: `TASKS_PER_WORKER // unit_size` tasks (units), at least one (`worker_share`);
  the matrix and bank tiers build no diagram and keep their workers. W = 1 runs in-process,
  but a physics study of more episodes than one worker's share runs in one recycled worker. A
  worker that dies (killed, out of memory) ends the study with `WorkerDied`, the finished units
  kept; an interrupt (also a process-group SIGTERM) stops the workers at once.
- `ray`: the same task function as Ray tasks (`ray_session`); `ray.init(address=RAY_ADDRESS)`
  joins a cluster (`--ray-address`, or the `RAY_ADDRESS` environment variable) and runs at most
  W tasks there at once, else starts a local Ray with W CPUs whose servers listen on 127.0.0.1
  only. For the physics tier each Ray worker process is replaced after the same share of
  tasks (`max_calls`), for the same leak. A task whose worker process (or node) dies is retried
  by Ray (the task's `max_retries`, 3 by default); once it is spent the study ends with the
  same `WorkerDied` (`RAY_WORKER_DEATHS`). A Ctrl-C or SIGTERM while Ray starts is acted on
  once the Ray started is shut down again (`_kept_signal_handlers`). A local Ray keeps its
  session folder (logs, sockets) in a temporary folder of its own, removed after the study
  but where its tasks failed or Ray did not start: then kept and named (`_ray_temp_dir`).
  Install with `pip install 'ffc-twin[cluster]'`.
"""

import contextlib
import dataclasses as dc
import importlib
import itertools
import os
import socket
import time
import warnings

from studies import seeds as seeds_mod
from studies.store import StudyStore
from studies.tiers import make_tier, run_unit_timed
from twin import parallel

_WORKER = {}  # per-process cache: spec key -> tier


class UnitOutOfMemory(RuntimeError):
    """A (unit, variant) ran out of memory (a MemoryError, in a worker or in process); the
    units finished before it are in the store."""


class RayUnavailable(RuntimeError):
    """Ray cannot be imported, or its cluster cannot be reached or started (said before any
    work: `ray_session` runs before the study store is made)."""


class WorkerDied(parallel.WorkerDied):
    """A study worker process ended abruptly; the units finished before it are in the store
    (the message says to --resume)."""


@dc.dataclass
class StudySpec:
    scenario_yaml: str
    scenario_name: str
    tier: str
    trials: int
    seed: int
    unit_size: int
    offset_range_mm: tuple
    variants: tuple = ("with_memory", "without_memory")
    model_dir: str = ""
    bank_dir: str = ""
    bank_neighbors: int = 5
    bank_cache: bool = True
    torch_threads: int = 1

    def as_dict(self):
        d = dc.asdict(self)
        d["offset_range_mm"] = list(self.offset_range_mm)
        d["variants"] = list(self.variants)
        return d

    def identity(self, scenario_sha: str, model_id: str = "", bank_id: str = "",
                 memory_counts: str = "study") -> dict:
        """`memory_counts`: SHA-256 of the memory's p(z|s) file, "study" for the study's counts."""
        from studies.store import SCHEMA_VERSION, identity_json

        return {"schema": SCHEMA_VERSION, "scenario_sha256": scenario_sha, "tier": self.tier,
                "seed": self.seed, "trials": self.trials, "unit_size": self.unit_size,
                "variants": identity_json(list(self.variants)),
                "offset_range_mm": identity_json([round(x, 12) for x in self.offset_range_mm]),
                "model": model_id, "bank": bank_id, "memory_counts": memory_counts}


def _tier_for(spec: dict):
    key = repr(sorted(spec.items()))
    tier = _WORKER.get(key)
    if tier is None:
        _WORKER.clear()
        tier = _WORKER[key] = make_tier(spec)
    return tier


def run_task(spec: dict, unit_index: int, variant: str):
    """One (unit, variant): returns (unit_index, variant, trial rows, iteration rows, wall_s)."""
    from reliability.analysis import GammaCeilingWarning
    from twin.scenario_fit import ScenarioFitWarning

    try:
        with warnings.catch_warnings():
            # `ffc-twin study` checked the scenario once and keeps the warnings as report
            # notes; each episode's controller would repeat them per worker.
            warnings.simplefilter("ignore", ScenarioFitWarning)
            warnings.simplefilter("ignore", GammaCeilingWarning)
            tier = _tier_for(spec)
            (unit,) = seeds_mod.plan_units(spec["seed"], spec["trials"], spec["unit_size"],
                                           spec["offset_range_mm"], only=[unit_index])
            cols, wall = run_unit_timed(tier, unit, variant)
            return (unit_index, variant, cols.trial_rows(unit_index), cols.iteration_rows(),
                    wall)
    except MemoryError as e:  # (numpy's names the allocation; sent back whole, pickled)
        raise UnitOutOfMemory(f"unit {unit_index} ({variant}) ran out of memory "
                              f"({e or type(e).__name__})") from None


def _pool_init(spec):
    # (twin.parallel's worker setup ran first: one thread, SIGINT ignored, SIGTERM default.)
    _tier_for(spec)


def _pool_task(args):
    spec, unit_index, variant = args
    return run_task(spec, unit_index, variant)


def worker_share(sd: dict):
    """Tasks a worker process runs before it is replaced (`twin.parallel`), None for never. A
    physics task is a unit of `unit_size` episodes, each leaving its diagram in memory: a worker
    runs `TASKS_PER_WORKER` episodes' worth of units, at least one. The matrix and bank tiers
    build no diagram."""
    per = parallel.TASKS_PER_WORKER
    if sd["tier"] != "physics" or per is None:
        return None
    return max(1, per // int(sd["unit_size"]))


def _episodes(spec: StudySpec, tasks) -> int:
    """Trials (one episode each) in the (unit, variant) tasks; the last unit may be short."""
    return sum(min(spec.unit_size, spec.trials - u * spec.unit_size) for u, _ in tasks)


def pending_tasks(spec: StudySpec, done: set):
    count = seeds_mod.n_units(spec.trials, spec.unit_size)
    return [(u, v) for u in range(count) for v in spec.variants if (u, v) not in done]


def execute(spec: StudySpec, store: StudyStore, *, workers: int = 1, backend: str = "process",
            ray_address: str = None, on_unit=None) -> dict:
    """Run every unfinished (unit, variant) of the study into `store`. Returns run figures."""
    tasks = pending_tasks(spec, store.done_units())
    sd = spec.as_dict()
    t0 = time.perf_counter()
    busy = 0.0
    n_done = 0

    def accept(result):
        nonlocal busy, n_done
        unit_index, variant, trial_rows, iter_rows, wall = result
        store.write_rows(unit_index, variant, trial_rows, iter_rows, wall)
        busy += wall
        n_done += 1
        if on_unit is not None:
            on_unit(n_done, len(tasks), len(trial_rows))

    if tasks:
        if backend == "ray":
            _execute_ray(sd, tasks, workers, ray_address, accept)
        elif backend == "process":
            # W = 1: in-process, except a physics study of more episodes than one worker's
            # share, which runs in one recycled worker (its diagrams leak; the other tiers
            # build none)
            if workers <= 1 and (spec.tier != "physics"
                                 or parallel.runs_in_process(workers, _episodes(spec, tasks))):
                for u, v in tasks:
                    accept(run_task(sd, u, v))
            else:
                _execute_pool(sd, tasks, workers, accept)
        else:
            raise ValueError(f"unknown backend {backend!r} (process | ray)")
    return {"tasks_run": len(tasks), "wall_s": time.perf_counter() - t0, "busy_s": busy}


def _execute_pool(sd, tasks, workers, accept):
    from contextlib import closing

    results = parallel.imap_unordered(_pool_task, [(sd, u, v) for u, v in tasks], workers,
                                      initializer=_pool_init, initargs=(sd,),
                                      what="study worker", tasks_per_worker=worker_share(sd))
    try:
        with closing(results):
            for result in results:
                accept(result)
    except parallel.WorkerDied as e:
        raise _worker_died(str(e), e.in_flight, workers) from None


def _worker_died(what: str, in_flight, workers: int) -> WorkerDied:
    """The study's WorkerDied: `what` died, the (spec, unit, variant) tasks `in_flight` then
    unfinished named (the dead worker's among them), and --resume advised."""
    units = sorted((u, v) for _, u, v in in_flight)
    named = ", ".join(f"{u} ({v})" for u, v in units[:8]) + (" ..." if len(units) > 8 else "")
    flight = f"; unit(s) then unfinished, the one it ran among them: {named}" if units else ""
    # (one worker that dies, e.g. killed for memory, with --workers 1: more memory only)
    fewer = "fewer --workers or " if workers > 1 else ""
    return WorkerDied(f"{what}{flight}; the finished units are kept: run the same command "
                      "with --resume to finish the study (if one unit runs out of memory "
                      f"every time: {fewer}more memory; a smaller --unit-size is a new "
                      "study)", list(in_flight))


RAY_CONNECT_TIMEOUT_S = 10.0  # a TCP connect to the cluster's address, before ray.init
LOOPBACK = "127.0.0.1"


def ray_address_of(ray_address: str = None):
    """The Ray cluster a `--backend ray` study joins (`--ray-address`, else $RAY_ADDRESS), None
    for a local Ray (`local` is Ray's name for one too)."""
    address = ray_address or os.environ.get("RAY_ADDRESS") or None
    return None if address == "local" else address


def _import_ray():
    try:
        import ray
    except ImportError as e:  # (also a ray whose own import fails: its message is named)
        raise RayUnavailable(f"--backend ray needs the `ray` package, which cannot be imported "
                             f"here ({e}): pip install 'ffc-twin[cluster]'") from None
    return ray


@contextlib.contextmanager
def _kept_signal_handlers():
    """Around ray.init: a SIGINT or SIGTERM is recorded, not acted on, and the command's
    handlers are put back after it; yields the list of the signals received (the caller acts
    on them once Ray is shut down again: `_raise_interrupt`). A second one while it runs
    raises KeyboardInterrupt at once (a ray.init that hangs can still be stopped; the caller
    shuts Ray down).

    ray.init sets its own SIGTERM handler (sys.exit(15): a SystemExit from inside ray.init,
    its processes left running) and its core worker a native failure handler on SIGTERM among
    others (a stack dump, then whatever handler was there; once a segfault, exit 139): neither
    is set here (Ray's `set_sigterm_handler`, and `RAY_DISABLE_FAILURE_SIGNAL_HANDLER` for
    this process's core worker, so a crash of this process in Ray's C++ code dumps no stack;
    its workers, other processes, keep theirs). twin.cli: SIGTERM ends a study as Ctrl-C does,
    exit 143 and the --resume message."""
    import signal
    import threading

    from twin.cli_common import INTERRUPTS

    if threading.current_thread() is not threading.main_thread():
        yield []
        return
    got = []

    def record(signum, frame):
        got.append(signum)
        if len(got) > 1:  # asked twice: stop ray.init now
            e = KeyboardInterrupt()
            e.terminated = signal.SIGTERM in got  # (twin.cli: exit 143)
            raise e

    saved = {s: signal.getsignal(s) for s in INTERRUPTS}
    undo = []
    try:
        for signum, handler in saved.items():
            # (None: set outside Python, not restorable; SIG_IGN: ignored, as it stays)
            if handler is not None and handler != signal.SIG_IGN:
                signal.signal(signum, record)
        for module, name, value in (("ray._private.utils", "set_sigterm_handler",
                                     lambda handler: None),
                                    ("ray._private.ray_constants",
                                     "RAY_DISABLE_FAILURE_SIGNAL_HANDLER", True)):
            try:
                target = importlib.import_module(module)
            except ImportError:
                continue
            if hasattr(target, name):  # (Ray 2.x; another version: as it does)
                undo.append((target, name, getattr(target, name)))
                setattr(target, name, value)
        yield got
    finally:
        for target, name, value in reversed(undo):
            setattr(target, name, value)
        for signum, handler in saved.items():
            if handler is not None:
                signal.signal(signum, handler)


def _raise_interrupt(got):
    """The interrupt `_kept_signal_handlers` recorded, raised the usual way: sent again to the
    command's own handler (twin.cli's: KeyboardInterrupt, or Terminated for SIGTERM, exit
    143; Python's default: KeyboardInterrupt; SIGTERM's default ends the process). A handler
    that does not raise: KeyboardInterrupt, `terminated` set for SIGTERM (twin.cli's exit 143)."""
    import signal

    signum = signal.SIGTERM if signal.SIGTERM in got else got[0]
    signal.raise_signal(signum)
    e = KeyboardInterrupt()
    e.terminated = signum == signal.SIGTERM
    raise e


@contextlib.contextmanager
def _loopback_node():
    """A local Ray node on 127.0.0.1: Ray replaces a loopback node IP by the machine's
    routable one (`services.resolve_ip_for_localhost`) unless clusters are off (its Windows /
    macOS setting, `ENABLE_RAY_CLUSTER`); with 127.0.0.1 as the node IP its GCS, raylet and
    worker servers bind 127.0.0.1 instead of every interface. Ray 2.x; without the setting
    nothing changes (`ray_session` checks the node IP Ray took)."""
    try:
        from ray._private import ray_constants
    except ImportError:
        yield
        return
    if not hasattr(ray_constants, "ENABLE_RAY_CLUSTER"):
        yield
        return
    saved = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved


def _check_reachable(address: str):
    """A TCP connect to a `HOST:PORT` (or `ray://HOST:PORT`) address, bounded: ray.init itself
    retries an address where nothing listens for minutes, saying nothing. `auto` is Ray's
    own lookup, which fails at once where no cluster runs."""
    host, sep, port = address.split("://", 1)[-1].rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)),
                                      timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as e:
        why = (f"no answer in {RAY_CONNECT_TIMEOUT_S:g} s" if isinstance(e, TimeoutError)
               else e.strerror or str(e))
        raise RayUnavailable(
            f"cannot reach a Ray cluster at {address} ({why}): "
            "start it (`ray start --head` on the head node) or fix --ray-address / "
            "RAY_ADDRESS; on one machine --backend process needs no Ray") from None


# A local Ray keeps its logs, sockets and session files in a temporary folder: Ray's default,
# $RAY_TMPDIR/ray (else $TMPDIR/ray, /tmp/ray), gathered a session_<time>_<pid> folder of
# ~220 kB per study (178 of them once). A Ray this process starts gets a folder of its own,
# ffc-ray-XXXXXXXX in Ray's root, removed after its shutdown, unless the study's Ray tasks
# ended in an error or Ray did not start: then it is kept for its logs, and named. Ray's
# unix sockets live in it (<folder>/session_<date>_<time>_<us>_<pid>/sockets/plasma_store,
# ~81 characters past the root) and a socket path longer than ~107 bytes cannot be bound:
# a root longer than RAY_TEMP_ROOT_MAX_CHARS is replaced by /tmp.
RAY_TEMP_ROOT_MAX_CHARS = 24
_RAY_RUN = {"failed": False}  # set by `_execute_ray` when its tasks end in an error


def _ray_temp_dir() -> str:
    """A new folder for the Ray this process starts (see RAY_TEMP_ROOT_MAX_CHARS)."""
    import sys
    import tempfile

    root = os.environ.get("RAY_TMPDIR") or (os.environ.get("TMPDIR")
                                             if sys.platform.startswith("linux") else None)
    if not root or len(os.path.abspath(root)) > RAY_TEMP_ROOT_MAX_CHARS \
            or not os.path.isdir(root):
        root = "/tmp"
    try:
        return tempfile.mkdtemp(prefix="ffc-ray-", dir=os.path.abspath(root))
    except OSError as e:  # (a read-only or full root: Ray could not have started there)
        raise RayUnavailable(f"cannot start a local Ray: no folder for its logs and sockets "
                             f"in {root} ({e.strerror or e}; RAY_TMPDIR names another)") \
            from None


def _holds_files(folder) -> bool:
    try:
        with os.scandir(folder) as entries:
            return any(entries)
    except OSError:
        return False


def _close_ray_temp_dir(folder, keep: bool, say) -> None:
    """Remove a self-started Ray's folder after its shutdown, or keep it (`keep`: the study
    failed) and say where its logs are."""
    import shutil

    if folder is None:
        return
    if keep and _holds_files(folder):
        say(f"ray: its logs are kept in {folder} (the study's Ray tasks failed; remove the "
            "folder when done)")
        return
    shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def ray_session(workers: int, ray_address: str = None, note=None):
    """Ray initialised for a study (joined or started, and shut down after if started here);
    where Ray already runs in this process, that one. `note(text)` is told what it does.
    Raises RayUnavailable before anything runs where Ray cannot be imported or reached.
    A Ray started here has a temporary folder of its own, removed after its shutdown but
    where its tasks failed or it did not start (`_ray_temp_dir`: its logs, then named)."""
    ray = _import_ray()
    say = note or (lambda text: None)
    address = ray_address_of(ray_address)
    started, ctx, temp_dir = False, None, None
    if not ray.is_initialized():
        if address:
            say(f"ray: connecting to the cluster at {address}")
            _check_reachable(address)
        else:
            temp_dir = _ray_temp_dir()  # (a cluster's folders are the cluster's)
        failed, shut = None, False
        # Interrupts recorded while ray.init runs (Ray's own handlers kept out) and acted on
        # once Ray is shut down again: a Ctrl-C or SIGTERM there left Ray's processes running
        # (ray::DashboardAgent, ray::RuntimeEnvAgent, orphaned) and ended in a SystemExit
        # (exit 15), a native stack dump (139), or was lost.
        with _kept_signal_handlers() as interrupts:
            try:
                if address:
                    ray.init(address=address)
                else:
                    with _loopback_node():
                        ctx = ray.init(num_cpus=max(1, workers), include_dashboard=False,
                                       _node_ip_address=LOOPBACK, _temp_dir=temp_dir)
            except BaseException as e:
                shut = True
                with contextlib.suppress(Exception):
                    ray.shutdown()
                if not isinstance(e, Exception) and not interrupts:
                    _close_ray_temp_dir(temp_dir, False, say)
                    raise
                # (ConnectionError, a malformed address, an auth refusal)
                failed = None if interrupts else e
        if interrupts:  # (the command's handlers are back; one recorded up to their return
            # counts too, so Ray is shut down here, after the block)
            if not shut:
                with contextlib.suppress(Exception):
                    ray.shutdown()
            _close_ray_temp_dir(temp_dir, False, say)
            _raise_interrupt(interrupts)
        if failed is not None:
            where = f"join the Ray cluster at {address}" if address else "start a local Ray"
            logs = ""
            if temp_dir is not None and _holds_files(temp_dir):
                logs = f" (its logs: {temp_dir})"
            else:
                _close_ray_temp_dir(temp_dir, False, say)
            raise RayUnavailable(f"cannot {where}: {type(failed).__name__}: {failed}{logs}")
        started = True
        _RAY_RUN["failed"] = False
    try:
        if ctx is not None:
            node_ip = ctx.address_info.get("node_ip_address")
            if node_ip == LOOPBACK:
                say(f"ray: a local Ray with {max(1, workers)} CPUs, listening on {LOOPBACK} "
                    "only")
            else:
                say(f"ray: note: this local Ray listens on every network interface (node IP "
                    f"{node_ip}); on one machine --backend process opens no ports")
        yield ray
    finally:
        if started:
            ray.shutdown()
            _close_ray_temp_dir(temp_dir, _RAY_RUN["failed"],
                                say if note else _say_on_stderr)


# Ray's errors of a task whose worker process (or node) died rather than raised: its process
# crashed or was killed (SIGKILL, the kernel's OOM killer), Ray's memory monitor killed it, its
# node died. Ray retries such a task first (the task's max_retries: Ray's default, 3; its
# memory monitor's kills by its own count): these come once the retries are spent. This
# process's own raylet lost (killed, e.g. for memory) ends the study alike: the finished units
# are kept, --resume finishes it. (Not RaySystemError: Ray raises it too for a result the
# driver cannot unpickle, which no worker death explains and --resume would meet again.)
RAY_WORKER_DEATHS = ("WorkerCrashedError", "OutOfMemoryError", "NodeDiedError",
                     "LocalRayletDiedError")


def _ray_worker_deaths(ray) -> tuple:
    """The RAY_WORKER_DEATHS classes the installed Ray has."""
    found = (getattr(getattr(ray, "exceptions", None), name, None) for name in RAY_WORKER_DEATHS)
    return tuple(t for t in found if isinstance(t, type) and issubclass(t, BaseException))


def _say_on_stderr(text):
    import sys

    print(f"ffc-twin: {text}", file=sys.stderr)


def _execute_ray(sd, tasks, workers, ray_address, accept):
    with ray_session(workers, ray_address) as ray:
        try:
            _run_ray_tasks(ray, sd, tasks, workers, ray_address, accept)
        except Exception:  # (an interrupt is no failure: the folder goes)
            _RAY_RUN["failed"] = True  # (a Ray this process started keeps its logs)
            raise


def _run_ray_tasks(ray, sd, tasks, workers, ray_address, accept):
    deaths = _ray_worker_deaths(ray)
    share = worker_share(sd)  # (max_calls=0: never replaced)
    remote = ray.remote(num_cpus=1, max_calls=share or 0)(run_task)
    spec_ref = ray.put(sd)
    # In flight: on a cluster --workers tasks at once; a local Ray has W CPUs and runs W
    # at a time anyway, 2·W keep them busy (as the process pool does)
    limit = max(1, workers) * (1 if ray_address_of(ray_address) else 2)
    todo = iter(tasks)
    pending, task_of = [], {}
    while True:
        for u, v in itertools.islice(todo, limit - len(pending)):
            ref = remote.remote(spec_ref, u, v)
            task_of[_ref_key(ref)] = (sd, u, v)
            pending.append(ref)
        if not pending:
            break
        ready, pending = ray.wait(pending, num_returns=1)
        for ref in ready:
            try:
                result = ray.get(ref)
            except deaths as e:
                # (a traceback of Ray's internals, 35 lines, said nothing the pool's one
                # line does not)
                (first, *_) = str(e).strip().splitlines() or [""]
                (u, v) = task_of[_ref_key(ref)][1:]
                raise _worker_died(
                    f"a Ray worker running unit {u} ({v}) died ({type(e).__name__}: "
                    f"{first.strip().rstrip('.') or 'no message'}), after Ray's retries "
                    "of the task", [task_of[_ref_key(r)] for r in (ref, *pending)],
                    workers) from None
            del task_of[_ref_key(ref)]
            accept(result)


def _ref_key(ref):
    """A task's key by its object ref (hashed by its object id; a stand-in's unhashable ref:
    the object itself, alive while pending)."""
    try:
        hash(ref)
    except TypeError:
        return id(ref)
    return ref
