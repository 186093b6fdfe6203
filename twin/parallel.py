"""Process-parallel map for the study runner and dataset generation, robust to dying workers.

`imap_unordered(fn, tasks, workers)` yields `fn(task)` in completion order from a
`concurrent.futures.ProcessPoolExecutor` on the fork start method (spawn pays the pydrake /
torch import in every worker), with at most `window`·W tasks in flight so results are not all
held at once. Callers make results independent of the order (each task carries its own seed).

Why not `multiprocessing.Pool`: a worker killed outright (out of memory) left `imap_unordered`
waiting for its task for ever, and a SIGTERM to the whole process group (Slurm's scancel) could
deadlock `Pool.terminate()`. Here a dead worker raises `WorkerDied`; an interrupt (Ctrl-C, or
SIGTERM through `twin.cli`'s handler) kills the workers at once and frees the executor's manager
thread, which the interpreter joins at exit (`_kill_executor`).

Workers ignore SIGINT (Ctrl-C is the parent's to handle: it keeps what has finished) and keep
SIGTERM's default, so a stopped run ends without a traceback per worker. A parent killed outright
(`kill -9`, the OOM killer) can run no cleanup: on Linux each worker asks the kernel for SIGKILL
when its parent dies (`PR_SET_PDEATHSIG`), so no orphan keeps a core and its pipes.
"""

import multiprocessing as mp
import os
import signal

# More worker processes than any machine this runs on has cores for: a typo (--workers 100000)
# would fork that many. The pool never starts more workers than there are tasks either.
MAX_WORKERS = 1024


class WorkerDied(RuntimeError):
    """A worker process ended abruptly (killed, out of memory); results yielded before it are
    the caller's to keep."""


_INIT_ERROR = None  # per worker: what its initializer raised, re-raised by every task


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent: int) -> None:
    """Have the kernel SIGKILL this process when `parent` dies (Linux; elsewhere nothing). The
    signal follows the thread that forked us: the pool forks from the caller's thread, the one
    that iterates `imap_unordered` until the pool is shut down."""
    import sys

    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before the request took effect
        os._exit(1)


def _worker_init(initializer, initargs, parent):
    global _INIT_ERROR
    _die_with_parent(parent)
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread per worker: W workers, W cores
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if initializer is not None:
        # An initializer that raises would break the executor ("a worker died"); kept, it is
        # the first task's error instead, the same as with one in-process worker.
        try:
            initializer(*initargs)
        except Exception as e:  # noqa: BLE001 - re-raised by _call, in the parent
            _INIT_ERROR = e


def _call(fn, task):
    if _INIT_ERROR is not None:
        raise _INIT_ERROR
    return fn(task)


def imap_unordered(fn, tasks, workers: int, *, initializer=None, initargs=(), window: int = 2,
                   what: str = "worker"):
    """Yield `fn(task)` for every task, in completion order, from `workers` processes. `fn` and
    the tasks must be picklable; `initializer(*initargs)` runs once per worker. `what` names the
    workers in `WorkerDied`'s message."""
    import concurrent.futures as cf
    from concurrent.futures.process import BrokenProcessPool

    if not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers = {workers}: must be 1..{MAX_WORKERS}")
    if hasattr(tasks, "__len__"):  # fork starts every worker at the first submit
        workers = max(1, min(workers, len(tasks)))
    ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"),
                                initializer=_worker_init,
                                initargs=(initializer, initargs, os.getpid()))
    todo = iter(tasks)
    pending = set()

    def fill():
        for task in todo:
            pending.add(ex.submit(_call, fn, task))
            if len(pending) >= window * workers:
                return

    finished = False
    died = f"a {what} process died (killed, or out of memory?)"
    try:
        fill()
        while pending:
            done, pending = cf.wait(pending, timeout=LIVENESS_POLL_S,
                                    return_when=cf.FIRST_COMPLETED)
            if not done:
                # The executor sees a dead worker only when its manager thread is free; one
                # killed while sending a result leaves the manager reading the rest of that
                # message for ever (1 run in 6 hung so), so look at the processes too.
                if _a_worker_died(ex):
                    raise WorkerDied(died)
                continue
            # The finished results first: a failed task's error then loses none of them.
            for fut in sorted(done, key=lambda f: f.exception() is not None):
                yield fut.result()
            fill()
        finished = True
    except BrokenProcessPool:
        raise WorkerDied(died) from None
    finally:
        if finished:
            ex.shutdown(wait=True)
        else:  # interrupted, broken or abandoned: stop now, do not wait for running tasks
            _kill_executor(ex)


LIVENESS_POLL_S = 0.5  # s between looks at the worker processes while no task finishes


def _a_worker_died(ex) -> bool:
    """True when a worker of `ex` has exited: the executor starts them once and replaces none,
    so an exit before shutdown is a death (a private field, guarded: False when absent)."""
    processes = (getattr(ex, "_processes", None) or {}).values()
    return any(p.exitcode is not None for p in list(processes))


def _kill_executor(ex):
    """Stop a ProcessPoolExecutor at once: kill its workers and free its manager thread, which
    the interpreter joins at exit. A worker killed while sending a result (a process-group
    SIGTERM reaches the workers too) leaves the manager blocked reading the rest of that
    message for ever; closing the parent's end of the result pipe turns that read into EOF,
    which the manager handles as a broken pool. (CPython 3.11's executor; private fields,
    read before `shutdown` drops them, used only on this path and guarded.)"""
    processes = list((getattr(ex, "_processes", None) or {}).values())
    manager = getattr(ex, "_executor_manager_thread", None)
    writer = getattr(getattr(ex, "_result_queue", None), "_writer", None)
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
