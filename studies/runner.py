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
- `ray`: the same task function as Ray tasks; `ray.init(address=RAY_ADDRESS)` joins a cluster
  (`--ray-address`, or the `RAY_ADDRESS` environment variable), else starts a local Ray with W
  CPUs. For the physics tier each Ray worker process is replaced after the same share of
  tasks (`max_calls`), for the same leak. Install with `pip install 'ffc-twin[cluster]'`.
"""

import dataclasses as dc
import os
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
    from twin.scenario_fit import ScenarioFitWarning

    try:
        with warnings.catch_warnings():
            # `ffc-twin study` checked the scenario once and keeps the warnings as report
            # notes; each episode's controller would repeat them per worker.
            warnings.simplefilter("ignore", ScenarioFitWarning)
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
        units = sorted((u, v) for _, u, v in e.in_flight)
        named = ", ".join(f"{u} ({v})" for u, v in units[:8]) + (" ..." if len(units) > 8
                                                                 else "")
        flight = f"; unit(s) then unfinished, the one it ran among them: {named}" if units \
            else ""
        # (one worker that dies, e.g. killed for memory, with --workers 1: more memory only)
        fewer = "fewer --workers or " if workers > 1 else ""
        raise WorkerDied(f"{e}{flight}; the finished units are kept: run the same command "
                         "with --resume to finish the study (if one unit runs out of memory "
                         f"every time: {fewer}more memory; a smaller --unit-size is a new "
                         "study)", e.in_flight) from None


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
        share = worker_share(sd)  # (max_calls=0: never replaced)
        remote = ray.remote(num_cpus=1, max_calls=share or 0)(run_task)
        spec_ref = ray.put(sd)
        pending = [remote.remote(spec_ref, u, v) for u, v in tasks]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                accept(ray.get(ref))
    finally:
        if started:
            ray.shutdown()
