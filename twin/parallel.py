"""Process-parallel map for the study runner and dataset generation, robust to dying workers.

`imap_unordered(fn, tasks, workers)` yields `fn(task)` in completion order from a
`concurrent.futures.ProcessPoolExecutor` on the fork start method (spawn pays the pydrake /
torch import in every worker), with at most `window`·W tasks in flight so results are not all
held at once. Callers make results independent of the order (each task carries its own seed).

Why not `multiprocessing.Pool`: a worker killed outright (out of memory) left `imap_unordered`
waiting for its task for ever, and a SIGTERM to the whole process group (Slurm's scancel) could
deadlock `Pool.terminate()`. Here a dead worker raises `WorkerDied`; an interrupt (Ctrl-C, or
SIGTERM through `twin.cli`'s handler) kills the workers at once and frees the executor's manager
thread, which the interpreter joins at exit (`_stop_all`).

Workers ignore SIGINT (Ctrl-C is the parent's to handle: it keeps what has finished) and keep
SIGTERM's default, so a stopped run ends without a traceback per worker. A parent killed outright
(`kill -9`, the OOM killer) can run no cleanup: on Linux each worker asks the kernel for SIGKILL
when its parent dies (`PR_SET_PDEATHSIG`), so no orphan keeps a core and its pipes.

Workers are recycled: pydrake (1.51) never frees a Diagram holding a Python LeafSystem (Drake
issue #22515), so a process that builds a diagram per episode or per stroke grows by ~3 MB per
episode without bound. Each executor ("generation") of W workers takes `tasks_per_worker`·W
tasks, shared among its workers as they come free, then is shut down and replaced by a fresh
one, so a worker's memory is bounded by one generation's tasks whatever the number of tasks.
(`ProcessPoolExecutor(max_tasks_per_child=)` refuses the fork start method.) The next
generation starts as soon as the previous one has fewer tasks left than workers (a core would
idle), and until the previous one has drained it gets only as many tasks as there are free
cores: W tasks run at a time across generations. At most two generations exist: a third
starts only once the older of two has no task left and its workers have exited (they get the
executor's exit sentinel when its last result is taken; they are joined and their pipes
closed on a later pass, or waited for before a new generation forks), so at most 2·W worker
processes exist. The price: one slow task keeps its
whole generation (W-1 idle workers and their leaked memory) alive, and once the younger
generation has had its share, the idle cores wait for that task rather than start a third.
Which worker runs a task, and when, never changes its result: callers make every task carry
its own seed.
"""

import errno
import multiprocessing as mp
import os
import signal
import time

# More worker processes than any machine this runs on has cores for: a typo (--workers 100000)
# would fork that many. The pool never starts more workers than there are tasks either.
MAX_WORKERS = 1024

# Diagram-building episodes (physics episodes, physics strokes) per worker process before it is
# replaced (see the module's docstring): at most ~150 MB of leaked diagrams (~3 MB an episode)
# against a fork and its initializer (the physics tier's imports and TCN load: ~2 s CPU,
# measured) per 50 episodes of ~2 s: ~2 % of the CPU. A caller whose task runs k episodes
# passes `tasks_per_worker` = TASKS_PER_WORKER // k (studies.runner.worker_share).
TASKS_PER_WORKER = 50


class WorkerDied(RuntimeError):
    """A worker process ended abruptly (killed, out of memory); results yielded before it are
    the caller's to keep. `in_flight`: the tasks submitted whose results had not come (the
    dead worker's among them), for the caller to name."""

    def __init__(self, message: str, in_flight=()):
        super().__init__(message)
        self.in_flight = list(in_flight)


class WorkersUnavailable(RuntimeError):
    """The system refuses the pool's worker processes or their queues (no writable /dev/shm
    for the POSIX semaphores, a process limit refusing the fork); results yielded before it
    (a later generation's fork) are the caller's to keep."""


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


# Held off while a generation forks (see fill in imap_unordered): a process-group Ctrl-C inside
# os.fork or its at-fork hooks was swallowed (the run hung, 2 in 15 switches under a storm of
# them) or killed a worker in its initializer (a false WorkerDied).
_FORK_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _worker_init(initializer, initargs, parent):
    global _INIT_ERROR
    # Forked with SIGINT/SIGTERM blocked (imap_unordered's fill): the handlers are set before
    # they are let through, so a Ctrl-C to the process group cannot land in a half-made worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _FORK_SIGNALS)
    _die_with_parent(parent)
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread per worker: W workers, W cores
    if initializer is not None:
        # An initializer that raises would break the executor ("a worker died"); kept, it is
        # the first task's error instead, the same as with one in-process worker.
        try:
            initializer(*initargs)
        except Exception as e:  # noqa: BLE001 - re-raised by _call, in the parent
            _INIT_ERROR = e


def _new_pool(workers, initializer, initargs, parent):
    import concurrent.futures as cf

    try:
        return cf.ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("fork"),
            initializer=_worker_init, initargs=(initializer, initargs, parent))
    except OSError as e:  # its queues' semaphores live in /dev/shm (the error names no path)
        raise _unavailable(workers, e) from e


def _unavailable(workers: int, e: OSError) -> WorkersUnavailable:
    why = ("their queues need POSIX semaphores, i.e. a writable /dev/shm"
           if e.errno != errno.EAGAIN else "the system refused to fork: a process limit?")
    return WorkersUnavailable(
        f"cannot start {workers} worker processes: {e.strerror or e} ({why}); run with one "
        "worker (--workers 1 or the scenario's workers field): the results are the same for "
        "any number")


def _call(fn, task):
    if _INIT_ERROR is not None:
        raise _INIT_ERROR
    return fn(task)


def runs_in_process(workers: int, n_episodes: int) -> bool:
    """Whether a caller may run `n_episodes` diagram-building episodes (physics episodes or
    strokes) itself, in-process, for `workers` = 1: only when they fit in one worker's share
    (`TASKS_PER_WORKER` episodes), so no process builds more diagrams than a recycled worker
    would; otherwise `imap_unordered` with one worker process runs them, that process
    replaced as it goes."""
    per = TASKS_PER_WORKER
    return workers <= 1 and (per is None or n_episodes <= per)


LIVENESS_POLL_S = 0.5  # s between looks at the worker processes while no task finishes
RETIRE_WAIT_S = 30.0  # s to wait for a retired generation's idle workers to exit, then kill
STOP_WAIT_S = 5.0  # s to wait for a killed worker, and then for its executor's manager thread


class _Generation:
    """One executor of the recycled pool, the count of its tasks, and the parts of it that
    hold processes, a thread and pipes: `shutdown` drops the executor's references to them, so
    they are kept here to be stopped and freed (CPython 3.11's executor; private fields, read
    guarded)."""

    def __init__(self, ex):
        self.ex = ex
        self.submitted = 0
        self.outstanding = 0  # submitted, result not yet taken
        self.processes = getattr(ex, "_processes", None)  # pid -> Process, filled at 1st submit
        if self.processes is None:
            self.processes = {}
        self.result_queue = getattr(ex, "_result_queue", None)
        self.manager = None  # the executor's manager thread, started at the first submit
        self.known = {}  # pid -> Process, every worker seen (`note_workers`)

    def keep_manager(self):
        if self.manager is None:
            self.manager = getattr(self.ex, "_executor_manager_thread", None)

    def workers(self):
        return list(self.processes.values())

    def note_workers(self):
        """Remember the worker processes: a broken executor forgets them (and SIGTERMs the
        survivors) before its error reaches us."""
        self.known.update(self.processes)

    def deaths(self) -> list[tuple[int, str]]:
        """How the workers that have exited ended, each as (exit code, 'pid 12 killed by
        SIGKILL' / 'pid 13 exited with status 1'): a SIGTERM is most likely the broken
        executor's own, sent to the survivors (imap_unordered's `died` prefers the others)."""
        out = []
        for pid, proc in list({**self.known, **self.processes}.items()):
            code = proc.exitcode
            if code is None:
                continue
            if code < 0:
                try:
                    how = f"killed by {signal.Signals(-code).name}"
                except ValueError:
                    how = f"killed by signal {-code}"
            else:
                how = f"exited with status {code}"
            out.append((code, f"pid {pid} {how}"))
        return out

    def a_worker_died(self) -> bool:
        """True when a worker has exited before `shutdown`: the executor starts them once and
        replaces none (fork), so that is a death."""
        return any(p.exitcode is not None for p in self.workers())

    def kill(self):
        for proc in self.workers():
            if proc.exitcode is None:
                proc.kill()

    def close_writer(self):
        """Close the parent's end of the result pipe: a manager blocked reading the rest of a
        message from a killed worker then reads EOF, which it handles as a broken pool, once
        no other process holds that end (a younger generation's workers, forked later, hold a
        copy: they are killed first)."""
        writer = getattr(self.result_queue, "_writer", None)
        if writer is not None:
            try:
                writer.close()
            except OSError:
                pass

    def ended(self, wait: float) -> bool:
        """Whether the manager thread has ended (it joins the workers first), waiting up to
        `wait` s."""
        if self.manager is not None and self.manager.ident is not None:  # started
            self.manager.join(timeout=wait)
            return not self.manager.is_alive()
        return True

    def release(self):
        """Free the workers' sentinels and, once the manager has ended (no thread reads it),
        the result pipe."""
        for proc in self.workers():
            proc.join(timeout=0)
            if proc.exitcode is not None:
                proc.close()
        if self.manager is None or not self.manager.is_alive():
            close = getattr(self.result_queue, "close", None)
            if close is not None:
                try:
                    close()
                except OSError:
                    pass
        self.processes = {}
        self.known = {}

    def stop(self, wait: float):
        """A shut-down generation: wait up to `wait` s for its workers (idle, told to exit) and
        its manager to end, kill what is left, free what it held."""
        if not self.ended(wait):
            self.kill()
            self.ended(STOP_WAIT_S)
        self.release()


def imap_unordered(fn, tasks, workers: int, *, initializer=None, initargs=(), window: int = 2,
                   what: str = "worker", tasks_per_worker: int | None | str = "default"):
    """Yield `fn(task)` for every task, in completion order, from `workers` processes. `fn` and
    the tasks must be picklable; `initializer(*initargs)` runs once per worker process. `what`
    names the workers in `WorkerDied`'s message. The worker processes are replaced every
    `tasks_per_worker`·`workers` tasks ("default": `TASKS_PER_WORKER` as it is at the call;
    None: never, for tasks that build no diagram; module docstring)."""
    import concurrent.futures as cf
    from concurrent.futures.process import BrokenProcessPool

    if not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers = {workers}: must be 1..{MAX_WORKERS}")
    if isinstance(tasks_per_worker, str) and tasks_per_worker == "default":
        tasks_per_worker = TASKS_PER_WORKER
    if tasks_per_worker is not None and (isinstance(tasks_per_worker, bool)
                                         or not isinstance(tasks_per_worker, int)
                                         or tasks_per_worker < 1):
        raise ValueError(f"tasks_per_worker = {tasks_per_worker!r}: must be >= 1, None or "
                         "'default'")
    if hasattr(tasks, "__len__"):  # fork starts every worker at the first submit
        workers = max(1, min(workers, len(tasks)))
    quota = None if tasks_per_worker is None else tasks_per_worker * workers
    parent = os.getpid()
    todo = iter(tasks)
    taken = []  # a task drawn from `todo` and not yet submitted
    gens = []  # generations with tasks outstanding (at most 2); the last one takes new tasks
    retired = []  # generations whose tasks are all done, shut down, workers on their way out
    pending = {}  # future -> its generation
    task_of = {}  # future -> its task (named in WorkerDied)

    def is_full(gen):
        return quota is not None and gen.submitted >= quota

    def reap():
        # Every loop pass: a retired generation kept to the stream's end holds ~3 fds a
        # worker (sentinels, result pipe), so 1,024 fds last ~250 generations.
        for gen in list(retired):
            if gen.ended(0):
                gen.release()
                retired.remove(gen)

    def fill():
        while len(pending) < window * workers:
            cur = gens[-1] if gens else None
            new = cur is None or is_full(cur)
            older = sum(g.outstanding for g in (gens if new else gens[:-1]))
            if new and older >= workers:
                return  # every worker of the current generation still has a task
            if not new and older and older + cur.outstanding >= workers:
                return  # an older generation is draining: W tasks at a time, no more
            if new and len(gens) >= 2:
                return  # a slow task holds the older one: no third generation (docstring)
            if not taken:
                try:
                    taken.append(next(todo))
                except StopIteration:
                    return
            if new:
                # The retired generations' idle workers exit within milliseconds of their
                # shutdown; waiting for them keeps the processes to two generations' worth.
                # (Each stays listed until stopped: an interrupt meanwhile still kills it.)
                while retired:
                    retired[0].stop(RETIRE_WAIT_S)
                    del retired[0]
                # Its first submit forks the workers from this thread (the caller's), the
                # thread that PR_SET_PDEATHSIG follows.
                gens.append(_Generation(_new_pool(workers, initializer, initargs, parent)))
                cur = gens[-1]
            if new:
                # The first submit forks the workers and starts the manager thread: signals
                # wait until both exist (the workers unblock them once their handlers are set;
                # the manager keeps them blocked, so they reach the main thread).
                old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _FORK_SIGNALS)
                try:
                    task = taken.pop()
                    try:
                        fut = cur.ex.submit(_call, fn, task)
                    except OSError as e:  # the fork refused (EAGAIN: a process limit)
                        raise _unavailable(workers, e) from e
                    cur.keep_manager()
                finally:
                    signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
            else:
                task = taken.pop()
                fut = cur.ex.submit(_call, fn, task)
            cur.submitted += 1
            cur.outstanding += 1
            pending[fut] = cur
            task_of[fut] = task
            cur.note_workers()

    def retire(gen):
        # Its workers get the executor's exit sentinel and end on their own (not a death: only
        # the generations in `gens` are watched); its manager thread joins them, then `reap`
        # frees what it held.
        gen.keep_manager()
        gen.ex.shutdown(wait=False)
        gens.remove(gen)
        retired.append(gen)

    finished = False

    def died():
        # A moment's grace to say how it ended: a broken pipe can reach the executor before
        # the dead worker can be waited for, and while the broken executor SIGTERMs the
        # survivors its manager thread reaps the dead one, whose exitcode then reads None
        # here for a moment (our waitpid gets ECHILD before the manager stores the status):
        # the survivors' SIGTERMs alone (1 run in 10) named the wrong death. So look again
        # until a cause other than a SIGTERM is seen (a SIGTERM from outside is named at the
        # end of the grace).
        deadline = time.monotonic() + 1.0
        while True:
            # (a retired generation's workers exit with status 0 on the shutdown sentinel:
            # not a death, and taken for a cause it ended the grace before the SIGKILL showed)
            found = [d for g in gens for d in g.deaths()] + [
                (code, text) for g in retired for code, text in g.deaths() if code != 0]
            how = [text for code, text in found if code != -signal.SIGTERM]
            if how or time.monotonic() >= deadline:
                break
            time.sleep(0.02)
        how = how or [text for _, text in found]
        return WorkerDied(f"a {what} process died ({'; '.join(how) or 'killed'}: out of "
                          "memory, or stopped by someone?)", list(task_of.values()))
    try:
        fill()
        while pending:
            reap()
            done, _ = cf.wait(list(pending), timeout=LIVENESS_POLL_S,
                              return_when=cf.FIRST_COMPLETED)
            if not done:
                # The executor sees a dead worker only when its manager thread is free; one
                # killed while sending a result leaves the manager reading the rest of that
                # message for ever (1 run in 6 hung so), so look at the processes too.
                if any(g.a_worker_died() for g in gens):
                    raise died()
                continue
            # The finished results first: a failed task's error then loses none of them.
            for fut in sorted(done, key=lambda f: f.exception() is not None):
                gen = pending.pop(fut)
                gen.outstanding -= 1
                if gen.outstanding == 0 and (gen is not gens[-1] or is_full(gen)):
                    retire(gen)
                result = fut.result()  # (a broken pool raises here: its task stays named)
                del task_of[fut]
                yield result
            fill()
        finished = True
    except BrokenProcessPool:
        raise died() from None
    finally:
        _stop_all(gens, retired, finished)


def _stop_all(gens, retired, finished):
    """End every generation. Finished: each one's idle workers exit on their own (a bounded
    wait, then a kill). Otherwise (interrupted, broken, abandoned) stop now, without waiting
    for running tasks, and free the manager threads, which the interpreter joins at exit: kill
    every worker of every generation first, since a younger generation's workers, forked
    later, hold copies of an older one's result-pipe writer, then close the parent's writers
    (a manager blocked in a half-sent result reads EOF: `_Generation.close_writer`)."""
    for gen in gens:
        gen.keep_manager()
    everyone = gens + retired
    if finished:
        for gen in gens:
            gen.ex.shutdown(wait=False)
        for gen in everyone:
            gen.stop(RETIRE_WAIT_S)
        return
    for gen in everyone:
        gen.kill()
    for gen in gens:
        gen.ex.shutdown(wait=False, cancel_futures=True)
    for gen in everyone:
        for proc in gen.workers():
            proc.join(timeout=STOP_WAIT_S)
    for gen in everyone:
        gen.close_writer()
    for gen in everyone:
        gen.ended(STOP_WAIT_S)
        gen.release()
