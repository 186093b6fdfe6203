"""Run a study: plan units, run them on a process pool (or Ray), stream them into the store.

The parent process plans nothing heavy and builds no diagram: each worker gets the study `spec`
(scenario YAML text + options, picklable), builds its tier once (`studies.tiers.make_tier`) and
then runs `(unit, variant)` tasks, re-deriving the unit's offsets and seeds from the study seed
(`studies.seeds`). The parent is the store's only writer and commits each unit as it arrives.
Because every unit is a pure function of (spec, unit index, variant), the summary is the same
for 1 or W workers, for the process pool or Ray, and for an interrupted-and-resumed study.

Backends:
- `process` (default): a `concurrent.futures.ProcessPoolExecutor` on the fork start method (spawn
  pays the pydrake / torch import in every worker), at most 2·W tasks in flight; W = 1 runs
  in-process. A worker that dies (killed, out of memory) ends the study with `WorkerDied`, the
  finished units kept; a `multiprocessing.Pool` waited for its lost task forever, and one whose
  workers a process-group SIGTERM killed deadlocked in `terminate()`.
- `ray`: the same task function as Ray tasks; `ray.init(address=RAY_ADDRESS)` joins a cluster
  (`--ray-address`, or the `RAY_ADDRESS` environment variable), else starts a local Ray with W
  CPUs. Install with `pip install 'ffc-twin[cluster]'`.
"""

import dataclasses as dc
import multiprocessing as mp
import os
import time

from studies import seeds as seeds_mod
from studies.store import StudyStore
from studies.tiers import make_tier, run_unit_timed

_WORKER = {}  # per-process cache: spec key -> tier


class WorkerDied(RuntimeError):
    """A study worker process ended abruptly; the units finished before it are in the store."""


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
    tier = _tier_for(spec)
    (unit,) = seeds_mod.plan_units(spec["seed"], spec["trials"], spec["unit_size"],
                                   spec["offset_range_mm"], only=[unit_index])
    cols, wall = run_unit_timed(tier, unit, variant)
    return unit_index, variant, cols.trial_rows(unit_index), cols.iteration_rows(), wall


def _pool_init(spec):
    import signal

    # One thread per worker process: W workers on W cores, no oversubscription.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # Ctrl-C / SIGTERM are the parent's to handle (it keeps the finished units and stops the
    # pool); a worker just ends, without a traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _tier_for(spec)


def _pool_task(args):
    spec, unit_index, variant = args
    return run_task(spec, unit_index, variant)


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
            if workers <= 1:
                for u, v in tasks:
                    accept(run_task(sd, u, v))
            else:
                _execute_pool(sd, tasks, workers, accept)
        else:
            raise ValueError(f"unknown backend {backend!r} (process | ray)")
    return {"tasks_run": len(tasks), "wall_s": time.perf_counter() - t0, "busy_s": busy}


def _execute_pool(sd, tasks, workers, accept):
    import concurrent.futures as cf
    from concurrent.futures.process import BrokenProcessPool

    ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"),
                                initializer=_pool_init, initargs=(sd,))
    todo = iter(tasks)
    pending = set()

    def fill():  # a bounded window: results are not all held in memory at once
        for u, v in todo:
            pending.add(ex.submit(_pool_task, (sd, u, v)))
            if len(pending) >= 2 * workers:
                return

    finished = False
    try:
        fill()
        while pending:
            done, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                accept(fut.result())
            fill()
        finished = True
    except BrokenProcessPool:
        raise WorkerDied("a study worker process died (killed, or out of memory?); the "
                         "finished units are kept: run the same command with --resume to "
                         "finish the study") from None
    finally:
        if finished:
            ex.shutdown(wait=True)
        else:  # interrupted or broken: stop now, do not wait for the running units
            _kill_executor(ex)


def _kill_executor(ex):
    """Stop a ProcessPoolExecutor at once: kill its workers and free its manager thread, which
    the interpreter joins at exit. A worker killed while sending a result (a process-group
    SIGTERM reaches the workers too) leaves the manager blocked reading the rest of that
    message for ever; closing the parent's end of the result pipe turns that read into EOF,
    which the manager handles as a broken pool. (CPython 3.11's executor; private fields,
    used only on this path and guarded.)"""
    processes = list((getattr(ex, "_processes", None) or {}).values())
    manager = getattr(ex, "_executor_manager_thread", None)
    writer = getattr(getattr(ex, "_result_queue", None), "_writer", None)  # shutdown drops it
    ex.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.kill()
    for proc in processes:
        proc.join(timeout=5)
    if writer is not None:
        try:
            writer.close()
        except OSError:
            pass
    if manager is not None:
        manager.join(timeout=5)


def _execute_ray(sd, tasks, workers, ray_address, accept):
    try:
        import ray
    except ImportError:
        raise RuntimeError("--backend ray needs the `ray` package: pip install "
                           "'ffc-twin[cluster]'") from None
    address = ray_address or os.environ.get("RAY_ADDRESS")
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_task)
        spec_ref = ray.put(sd)
        pending = [remote.remote(spec_ref, u, v) for u, v in tasks]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                accept(ray.get(ref))
    finally:
        if started:
            ray.shutdown()
