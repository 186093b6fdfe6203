"""A guard for tests of readers that must refuse a FIFO: a read that blocks on one ends the
test with `Hung`, not the whole run.

The signal is SIGUSR1, sent to the main thread by a timer thread. It was SIGALRM, but
`twin.cli.main` installs its own SIGALRM handler (the interrupt retry, `_Interrupts`), so a
guarded test that ran the CLI in-process hung for ever on a regression instead of failing.
A blocked open() or read() is interrupted by the signal; its handler's exception ends it
(PEP 475 retries a system call only after a handler that returns)."""

import contextlib
import signal
import threading


class Hung(Exception):  # (no OSError: a reader could take a TimeoutError for its own)
    pass


@contextlib.contextmanager
def fail_if_blocked(seconds: float = 30):
    def hung(*_):
        raise Hung("blocked on a FIFO")

    armed = [True]
    lock = threading.Lock()
    main = threading.main_thread().ident

    def fire():
        with lock:  # (never after the block below has disarmed: SIGUSR1's default kills)
            if armed[0]:
                signal.pthread_kill(main, signal.SIGUSR1)

    old = signal.signal(signal.SIGUSR1, hung)
    timer = threading.Timer(seconds, fire)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        with lock:
            armed[0] = False
        timer.cancel()
        signal.signal(signal.SIGUSR1, old)
