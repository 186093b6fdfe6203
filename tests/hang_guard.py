"""A guard for tests of readers that must refuse a FIFO: a read that blocks on one ends the
test with `Hung` (SIGALRM), not the whole run."""

import contextlib
import signal


class Hung(Exception):  # (no OSError: a reader could take a TimeoutError for its own)
    pass


@contextlib.contextmanager
def fail_if_blocked(seconds: int = 30):
    def hung(*_):
        raise Hung("blocked on a FIFO")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
