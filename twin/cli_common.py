"""Shared pieces of the `ffc-twin` subcommands: scenario options, --json, --quiet, progress.

Conventions every subcommand follows:
- `--scenario FILE` / `--scenario-name NAME` (the packaged default scenario when omitted);
- `--json`: one JSON object as the *last* line of stdout (human-readable text may precede it);
  a stdout that cannot take it (a full disk under `> file`) is an error, exit 2
  (`checked_stdout`), never a cut line with exit 0;
- long work shows progress on stderr unless `--quiet`: a tqdm bar on a terminal, else (a batch
  job's log) a plain line about every `LOG_EVERY_S` (60 s), none for shorter work; best-effort
  (a log that cannot take a line gets no more, and the work goes on);
- a user error exits 2 with a message on stderr naming the file/field/value (`CliError`);
- an output file is replaced in one piece (`atomic_output`); an output path naming standard
  output or error (/dev/stdout, /dev/fd/1, /proc/self/fd/1, a link to one, or the very file
  `> file` sends stdout to: `output_stream_fd`) is written through that stream, in order with
  the command's text; a --json line still comes last, after every output is written.
"""

import codecs
import contextlib
import io
import json
import math
import signal
import sys
import threading


class CliError(Exception):
    """A user-facing error: printed as `ffc-twin: error: ...`, exit status 2."""


class StdoutFailed(Exception):
    """Standard output could not be written (a full disk or file-size limit under `> file`):
    raised by `checked_stdout`'s stream in place of the OSError (its __cause__). Not an OSError:
    a command's handler of its own files' errors (`atomic_output`, a report's) must not take
    it for one of theirs. `twin.cli` says so in one line, exit 2."""

    def __init__(self, error: OSError):
        super().__init__(error.strerror or str(error))
        self.errno, self.strerror = error.errno, error.strerror or str(error)

    def __reduce__(self):  # (picklable, should a worker's print raise it)
        return (StdoutFailed, (OSError(self.errno, self.strerror),))

    @classmethod
    def closed(cls) -> "StdoutFailed":
        """The error of a stdout that was closed when the program started (EBADF)."""
        import errno
        import os

        return cls(OSError(errno.EBADF, os.strerror(errno.EBADF)))


class _ClosedStdout(io.TextIOBase):
    """sys.stdout of an `ffc-twin` started with stdout closed (`>&-`, where Python sets it to
    None and print() drops the text with exit 0): the first write raises StdoutFailed
    (EBADF), as a --json line's did."""

    def writable(self):
        return True

    def write(self, s):
        if not s:
            return 0
        raise StdoutFailed.closed()


class _CheckedStdout(io.TextIOWrapper):
    """sys.stdout of the `ffc-twin` program (`checked_stdout`): a write or flush that fails
    raises StdoutFailed (a BrokenPipeError stays one: the reader left, `ffc-twin ... | head`);
    `unbuffered` (PYTHONUNBUFFERED, -u) flushes every write, as the stream it replaces did."""

    def __init__(self, buffer, *, unbuffered: bool, **kwargs):
        super().__init__(buffer, **kwargs)
        self._unbuffered = unbuffered

    def write(self, s):
        try:
            n = super().write(s)
            if self._unbuffered:
                super().flush()
            return n
        except BrokenPipeError:
            raise
        except OSError as e:
            raise StdoutFailed(e) from e

    def flush(self):
        try:
            super().flush()
        except BrokenPipeError:
            raise
        except OSError as e:
            raise StdoutFailed(e) from e


def _escape_or_backslash(error):
    if not isinstance(error, UnicodeEncodeError):
        raise error
    out = b""
    for ch in error.object[error.start:error.end]:  # (a run may hold both kinds)
        if "\udc80" <= ch <= "\udcff":  # an undecodable byte, as surrogateescape made it
            out += bytes([ord(ch) - 0xDC00])
        else:  # a character the encoding lacks
            out += ch.encode("ascii", "backslashreplace")
    return out, error.end


_STDOUT_ERRORS = "ffc-twin-stdout"
codecs.register_error(_STDOUT_ERRORS, _escape_or_backslash)


def checked_stdout() -> None:
    """sys.stdout replaced, for the `ffc-twin` program, by one whose failed writes raise
    StdoutFailed. Under PYTHONUNBUFFERED Python's stdout writes to the raw file, and a short
    write there (a full disk, a file-size limit: the last part of a --json line) was dropped
    without an error (CPython issue 85393: exit 0, a cut line); a BufferedWriter writes the
    rest or raises. Without it the error named no stream ('cannot write an output'). The stream
    it replaces (sys.__stdout__) stays open on the same file; a closed one (None) becomes
    `_ClosedStdout`; one that is not Python's own (a test's capture) is left as it is."""
    old = sys.stdout
    if old is None and sys.__stdout__ is None:
        sys.stdout = _ClosedStdout()
        return
    if old is None or old is not sys.__stdout__ or not isinstance(old, io.TextIOWrapper):
        return
    try:
        buffer = old.buffer
        old.flush()
    except (AttributeError, ValueError, OSError):
        return
    unbuffered = isinstance(buffer, io.RawIOBase)
    if unbuffered:
        buffer = io.BufferedWriter(buffer)
    # A character the stream's encoding lacks is written as stderr writes it (\u03b3), never a
    # UnicodeEncodeError: under an ASCII locale with UTF-8 mode off (PYTHONUTF8=0) the help's
    # γ ended `--help` in a traceback. A path's undecodable byte (a lone surrogate) is written
    # back as that byte, as `surrogateescape` did.
    errors = _STDOUT_ERRORS if old.errors in ("strict", "surrogateescape") else old.errors
    sys.stdout = _CheckedStdout(buffer, unbuffered=unbuffered, encoding=old.encoding,
                                errors=errors, newline="\n",
                                line_buffering=old.line_buffering)


INTERRUPTS = frozenset({signal.SIGINT, signal.SIGTERM})  # how a command is stopped from outside


@contextlib.contextmanager
def signals_blocked():
    """SIGINT and SIGTERM blocked in the main thread for the block (a no-op elsewhere), for a
    block that swaps the signal handlers themselves (`twin.episode.episode_signals`): none
    lands between two swaps of the main thread's; pending ones are delivered after it (or
    consumed with sigtimedwait). It does not hold a signal the kernel hands to another thread
    (`interrupts_held` does)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, INTERRUPTS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, INTERRUPTS)


@contextlib.contextmanager
def interrupts_held():
    """SIGINT and SIGTERM held for the block and delivered after it, in the main thread (a
    no-op elsewhere: Python runs handlers in the main thread alone). For steps that must not be
    cut in two: files moved into place (a block that swaps handlers uses `signals_blocked`).
    Blocking them in the main thread is not enough once other threads run (torch's pool): the
    kernel hands the signal to one of those and Python still ran the handler inside the block.
    So the Python handlers are also swapped, for the block, for one that notes the signal,
    raised again after it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted = []

    def note(signum, frame):
        noted.append(signum)

    saved = {s: signal.getsignal(s) for s in INTERRUPTS}
    for s, handler in saved.items():
        if handler not in (signal.SIG_IGN, None):  # (an ignored one stays ignored)
            signal.signal(s, note)
    signal.pthread_sigmask(signal.SIG_BLOCK, INTERRUPTS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, INTERRUPTS)
        for s, handler in saved.items():
            if signal.getsignal(s) is note:
                signal.signal(s, handler)
        for s in dict.fromkeys(noted):  # (a held one: delivered now, to its own handler)
            signal.raise_signal(s)


def same_file(a, b) -> bool:
    """`a` and `b` name one file: os.path.samefile where both exist (a link, `./`, a hard
    link), else the same resolved path. For an output refused over its own input."""
    import os
    from pathlib import Path

    try:
        if os.path.exists(a) and os.path.exists(b):
            return os.path.samefile(a, b)
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, RuntimeError):  # (RuntimeError: a symlink loop on older Pythons)
        return False


def refuse_out_dir_onto_inputs(out_dir, option: str, inputs, markers, outputs: str) -> None:
    """CliError where output folder `out_dir` (named by `option`) is one of the command's input
    folders (`inputs`: (what names it, folder) pairs, "" for none) or holds any of `markers`
    ((file name, what it marks): a model's weights, a dataset's index.txt): the command's
    files (`outputs`, as the message names them) were written among the input's without a
    word (as `dataset generate` refuses a folder its series would be mixed into). A folder
    inside one is a folder of its own: allowed. --force or not."""
    from pathlib import Path

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return
    advice = "give another folder (a new one, or one holding this command's own output)"
    for what, folder in inputs:
        if folder and Path(folder).is_dir() and same_file(out_dir, folder):
            raise CliError(f"{option} {out_dir} is the folder of {what} ({folder}): {outputs} "
                           f"would be mixed with its files, so it is refused; {advice}")
    for name, what in markers:
        if (out_dir / name).is_file():
            raise CliError(f"{option} {out_dir} holds {what} ({out_dir / name}): {outputs} "
                           f"would be mixed with its files, so it is refused; {advice}")


def _umask() -> int:
    """The process's umask, read without setting it (os.umask would, racing other threads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


# mkstemp's random part of a name (tempfile._RandomNameSequence: 8 characters of these)
_MKSTEMP_RANDOM = 8
_MKSTEMP_CHARACTERS = "[a-z0-9_]"
_TEMP_SUFFIX = ".tmp"
# Digits kept for the writer's pid in a temporary's name: Linux's pids stay below its
# PID_MAX_LIMIT, 2**22 (4194304: 7 digits). Fixed, so that a name is cut the same whatever the
# pid of its writer, and a later run finds a killed one's (`_remove_dead_temporaries`).
_PID_DIGITS = 7


def _temp_stem(folder, name: str, suffix: str = _TEMP_SUFFIX) -> str:
    """`name` as the temporaries of it in `folder` hold it (`temp_prefix`): cut short, by
    characters (no UTF-8 sequence cut), so that the whole name, with a pid of `_PID_DIGITS`,
    fits the folder's limit on one name (NAME_MAX: 255 bytes on most)."""
    import os

    try:
        limit = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = None
    if not limit or limit < 0:  # (no limit known: the common one)
        limit = 255
    digits = max(_PID_DIGITS, len(str(os.getpid())))
    # (3: the dots around the pid and the leading one)
    room = max(limit - 3 - digits - _MKSTEMP_RANDOM - len(os.fsencode(suffix)), 0)
    stem = name
    while stem and len(os.fsencode(stem)) > room:
        stem = stem[:-1]
    return stem


def temp_prefix(folder, name: str, suffix: str = _TEMP_SUFFIX) -> str:
    """mkstemp's prefix for this process's temporary of file `name` in `folder` (which exists):
    `.{name}.{pid}.`, the name cut short (`_temp_stem`) so that the temporary's whole name (the
    prefix, mkstemp's 8 random characters, `suffix`) fits the folder's file-system limit on
    one name (NAME_MAX: 255 bytes on most). A `name` of 242-255 bytes, itself valid, once made
    a temporary name too long: refused only after the work ('File name too long', exit 2).
    The pid says whose it is: one a killed writer left (kill -9) is removed by the next write
    of `name` (`_remove_dead_temporaries`)."""
    import os

    return f".{_temp_stem(folder, name, suffix)}.{os.getpid()}."


STALE_TEMPORARY_S = 600.0  # a killed writer's temporary, untouched this long (s), is removed


def _remove_dead_temporaries(folder, name: str, suffix: str = _TEMP_SUFFIX) -> None:
    """The temporaries of file `name` in `folder` that writers left when they were killed
    (kill -9, a power loss: `atomic_output` removes its own otherwise) removed: a regular file
    named exactly as `temp_prefix` names one of `name`, `.{name}.{pid}.XXXXXXXX.tmp`, whose pid
    runs no process (`dead_pid`). Hidden, they never read as outputs, but piled up beside the
    user's files (a scenario YAML, a study's figures). One of a live writer, of this process,
    or of any other name is left alone (but two names alike in their first 233 bytes, cut to
    one `_temp_stem` under a 255-byte limit: a dead writer's temporary of either goes).
    Only one untouched for `STALE_TEMPORARY_S`: the pid is this host's, and a writer on
    another host sharing the folder (NFS, a container's volume) writes its live one now.
    Best-effort: a folder that cannot be listed, a file that cannot be removed, left as is."""
    import os
    import re
    import time

    pattern = re.compile(re.escape(f".{_temp_stem(folder, name, suffix)}.") + r"([0-9]+)\."
                         + f"{_MKSTEMP_CHARACTERS}{{{_MKSTEMP_RANDOM}}}" + re.escape(suffix))
    try:
        with os.scandir(folder) as entries:
            found = [(e.path, m.group(1), e.stat(follow_symlinks=False).st_mtime)
                     for e in entries
                     if (m := pattern.fullmatch(e.name)) and e.is_file(follow_symlinks=False)]
    except OSError:
        return
    stale = time.time() - STALE_TEMPORARY_S
    for path, pid, mtime in found:
        if mtime < stale and dead_pid(pid):
            try:
                os.unlink(path)
            except OSError:  # (gone meanwhile: another run removed it)
                pass


def _fd_named(path) -> int | None:
    """The descriptor that path `path` names as written (/dev/stdout 1, /dev/stderr 2,
    /dev/fd/N, /proc/self/fd/N, /proc/thread-self/fd/N, /proc/PID/fd/N of this process), else
    None."""
    import os
    import re

    text = os.path.normpath(os.path.abspath(os.fspath(path)))
    named = {"/dev/stdout": 1, "/dev/stderr": 2}
    if text in named:
        return named[text]
    m = re.fullmatch(r"/(?:dev/fd|proc/(self|thread-self|\d+)/fd)/(\d+)", text)
    if m and m.group(1) in (None, "self", "thread-self", str(os.getpid())):
        return int(m.group(2))
    return None


def output_stream_fd(path) -> int | None:
    """The descriptor of this process that output path `path` is written through, else None:
    standard output or error where `path` is the same open file (/dev/stdout, /dev/fd/1, a link
    to one, or the file `> file` sent stdout to: `os.stat` of the path as given, links
    followed, against the descriptor's), or descriptor N of a path that names it (/dev/fd/N,
    /proc/self/fd/N). Such a path is never replaced by a rename (`atomic_output`): through
    the link it resolves to the file the shell opened, and a file renamed over that one took
    the command's later stdout (its summary, its --json line) to an unlinked file."""
    import os

    named = _fd_named(path)
    try:
        st = os.stat(path)
    except (OSError, ValueError):  # (missing, a dangling /proc/self/fd/N: a closed one)
        return None
    if named is None and _is_devnull(st):
        # Every open of /dev/null is one file: `--log /dev/null >/dev/null` read as the
        # log being standard output (hil run refused it, silently under 2>/dev/null).
        return None
    for fd in dict.fromkeys([named, 1, 2]):
        if fd is None:
            continue
        try:
            if os.path.samestat(st, os.fstat(fd)):
                return fd
        except OSError:  # (that descriptor is closed)
            pass
    return None


def _is_devnull(st) -> bool:
    import os
    import stat

    try:
        null = os.stat(os.devnull)
    except OSError:
        return False
    return stat.S_ISCHR(st.st_mode) and st.st_rdev == null.st_rdev


def existing_output_file(path) -> bool:
    """`path` is an existing regular file that writing the output would replace (what a
    command refuses without --force): not a device, a FIFO or standard output
    (`output_stream_fd`), which are written to as they are, and not a folder."""
    import os
    import stat

    if output_stream_fd(path) is not None:
        return False
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except (OSError, ValueError):
        return False


@contextlib.contextmanager
def _through_descriptor(fd: int, mode: str, **open_kwargs):
    """A file object writing through a duplicate of descriptor `fd` (`output_stream_fd`): at
    the stream's own position, after what Python's stdout/stderr on it hold is flushed (so the
    output comes after the text printed before it, in order)."""
    import os

    for stream in (sys.stdout, sys.stderr):
        try:
            on_fd = stream is not None and stream.fileno() == fd
        except (AttributeError, ValueError, OSError):  # (a test's capture has no descriptor)
            on_fd = False
        if on_fd:
            stream.flush()  # (stdout's failure: StdoutFailed, as any print's)
    with os.fdopen(os.dup(fd), mode, **open_kwargs) as f:
        yield f
        f.flush()


@contextlib.contextmanager
def atomic_output(path, mode: str = "w", **open_kwargs):
    """A file object writing `path` in one piece: a temporary file beside it (same folder, so
    the rename is atomic; its name `temp_prefix`'s, within the file system's limit), flushed to
    disk, then moved over `path` with interrupts held. A full disk, an interrupt or an error in
    the block leaves the old file (or none) as it was, never a cut one; the temporary file is
    removed (one a killed writer left, kill -9, by the next write of `path`:
    `_remove_dead_temporaries`). An OSError carries `path` as its filename (a write's ENOSPC
    names none).
    A path that is not a regular file is written to as it is, never replaced: standard output
    or error (`output_stream_fd`: /dev/stdout, also under `> file`) through its descriptor, in
    order with the command's text; a device or FIFO opened by its name."""
    import os
    import stat
    import tempfile
    from pathlib import Path

    given = shown = path  # (shown: the path errors name, a link's the file it names)
    tmp = None
    try:
        fd = output_stream_fd(given)
        if fd is not None:
            with _through_descriptor(fd, mode, **open_kwargs) as f:
                yield f
            return
        try:
            st = os.stat(given)  # (the path as given, links followed)
        except (FileNotFoundError, NotADirectoryError):
            st = None
        if st is not None and not stat.S_ISREG(st.st_mode):
            # A device or FIFO the user named: written to as it is, never replaced by a
            # regular file.
            with open(given, mode, **open_kwargs) as f:
                yield f
            return
        path = Path(given)
        if path.is_symlink():  # the file it names is replaced, the link stays a link
            path = Path(os.path.realpath(path))
        shown = path
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_dead_temporaries(path.parent, path.name)
        try:
            with interrupts_held():  # (a signal as mkstemp returned left the file behind)
                fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path.parent, path.name),
                                           suffix=_TEMP_SUFFIX, dir=path.parent)
        except OSError as e:  # named for the user's path, not the hidden temporary's
            raise OSError(e.errno, f"{e.strerror or e} (it is replaced in one piece through "
                                   f"a temporary file beside it, in {path.parent})",
                          str(path)) from e
        with os.fdopen(fd, mode, **open_kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        if path.exists():  # (keep the old file's permissions, not mkstemp's 0600)
            os.chmod(tmp, path.stat().st_mode & 0o7777)
        else:
            os.chmod(tmp, 0o666 & ~_umask())
        with interrupts_held():
            os.replace(tmp, path)
    except OSError as e:
        # A write's error names no file (ENOSPC), the temporary's names a hidden one: both
        # are about `path`. (An error about another file, the folder above, stays as it is.)
        if e.filename is None or (tmp is not None and e.filename == tmp):
            raise OSError(e.errno, e.strerror or str(e), str(shown)) from e
        raise
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def pid_alive(pid: int) -> bool:
    """Process `pid` runs (another user's counts: alive)."""
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def dead_pid(text: str) -> bool:
    """`text`, the pid part of a hidden name (a staging folder's, a temporary's), is the id of
    no running process: what a killed run left, to be removed. Not decimal digits, 0, or beyond
    any pid (a name that only looks like one: `os.kill` overflowed): not a dead run's."""
    if not (text.isascii() and text.isdigit()) or int(text) == 0:  # ('²' is a "digit")
        return False
    try:
        return not pid_alive(int(text))
    except OverflowError:
        return False


_HELD = {}  # realpath of a lock file this process holds -> [lock fd, depth]
_FORK_HOOK = False  # _close_held_in_child registered


def _close_held_in_child():
    # A forked worker holds no lock of ours: were it to outlive a killed parent, its copy of the
    # descriptor kept the folder locked (the parent's copy keeps the lock while it runs).
    import os

    for fd, _ in _HELD.values():
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


@contextlib.contextmanager
def output_lock(folder, lock_name: str, holder: str, error=CliError, refusal=None):
    """The output folder `folder` locked for the block (made if it is missing, and removed after
    it if this call made it and it is empty): an exclusive flock on its `lock_name` file, which
    holds this process's id and host (`pid host`). `error` (its message naming `holder`, the
    command that writes the folder, and the other run's pid: `lock_holder`) at once where
    another process holds it; `refusal(who)`, where given, is that message (`who`: "pid N",
    "pid N on HOST" or ""). The kernel drops a flock when its process dies, so a killed run's
    lock blocks no one; the file is removed as the block ends. Re-entrant within a process.
    (`twin.dataset.output_lock`, `calibrate fit`'s --out, `studies.store`'s study lock.)"""
    import os
    from pathlib import Path

    folder = Path(folder)
    lock = folder / lock_name
    key = os.path.realpath(lock)
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    global _FORK_HOOK
    if not _FORK_HOOK:
        os.register_at_fork(after_in_child=_close_held_in_child)
        _FORK_HOOK = True
    # The folder and any of its parents this lock makes, innermost first: removed again when
    # they stay empty (a refusal under the lock once left `--out`'s missing parents behind).
    created = []
    for made in (folder, *folder.parents):
        if made.exists():
            break
        created.append(made)
    fd = None
    try:
        # (held: a signal between the open and the bookkeeping left it open; one noted there is
        # raised as the block ends, inside this try)
        with interrupts_held():
            fd = _acquire(folder, lock, holder, error, refusal)
            _HELD[key] = [fd, 0]
        yield
    finally:
        with interrupts_held():
            if fd is not None:
                del _HELD[key]
                # Removed while still held: a run that opened it meanwhile finds it gone and
                # locks a new one (the samestat check in _acquire).
                lock.unlink(missing_ok=True)
                os.close(fd)
            for made in created:
                try:
                    made.rmdir()  # only when nothing else is in it
                except OSError:
                    break


def _host() -> str:
    """This machine's name, as a lock file records it (`output_lock`)."""
    import os

    return os.uname().nodename


def lock_holder(text: str) -> str:
    """Who holds a lock whose file reads `text` (`output_lock`'s `pid host`; an earlier
    version's file, a bare `pid`, is this host's): "pid N", "pid N on HOST" where another
    machine's run wrote it (a folder on a shared file system), "" where it names none (empty:
    its holder has not written it yet) or a process of this host that is gone (a killed run's
    file, read just before the new holder wrote its own: not the holder)."""
    fields = text.split(maxsplit=1)
    pid = fields[0] if fields else ""
    if not (pid.isascii() and pid.isdigit()):
        return ""
    host = fields[1].strip() if len(fields) > 1 else ""
    if host and host != _host():
        return f"pid {pid} on {host}"
    return "" if dead_pid(pid) else f"pid {pid}"


def _acquire(folder, lock, holder: str, error, refusal=None) -> int:
    """output_lock's lock: the descriptor of `lock`, flocked, holding this process's id and
    host."""
    import fcntl
    import os

    for _ in range(100):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise error(f"{folder}: cannot create it ({e.strerror or e})") from None
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except FileNotFoundError:  # the folder went meanwhile (another run's cleanup)
            continue
        except OSError as e:
            raise error(f"{folder}: cannot create its lock file {lock.name} "
                        f"({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                who = lock_holder(os.fsdecode(os.pread(fd, 320, 0)))
            finally:
                os.close(fd)
            if refusal is not None:
                raise error(refusal(who)) from None
            raise error(f"another {holder}{f' ({who})' if who else ''} is writing {folder}: "
                        "wait for it to end, or choose another --out") from None
        except OSError:
            pass  # a file system without flock (ENOLCK): written unlocked, as before
        try:
            if os.path.samestat(os.fstat(fd), os.stat(lock)):
                os.ftruncate(fd, 0)
                os.pwrite(fd, os.fsencode(f"{os.getpid()} {_host()}\n"), 0)
                return fd
        except FileNotFoundError:
            pass
        except OSError as e:
            os.close(fd)
            raise error(f"{lock}: cannot write it ({e.strerror or e})") from None
        # The file was a finishing run's, removed as it ended: lock the one now there.
        os.close(fd)
    raise error(f"{folder}: could not lock it (its {lock.name} kept changing)")


def staged_error(e: OSError, stage, out, default=None, note: str = "") -> OSError:
    """OSError `e` of writing into the staging folder `stage` (`staging_folder`), about the
    path of `out` it stands for: the system named no file (a write's ENOSPC, found at write or
    close: then `default`, else `out`) or the hidden staged one. One about another path is
    returned as it is. `note` follows the reason (what was left as it was)."""
    from pathlib import Path

    where = Path(default if default is not None else out)
    if e.filename is not None:
        inside = Path(e.filename).resolve()
        if not inside.is_relative_to(Path(stage).resolve()):
            return e
        where = Path(out) / inside.relative_to(Path(stage).resolve())
    return OSError(e.errno, f"{e.strerror or e}{note}", str(where))


@contextlib.contextmanager
def staging_folder(out, prefix: str):
    """A hidden folder `{prefix}{pid}-XXXX` inside folder `out` (the same file system, so its
    files move into `out` by rename) for the block, removed after it with interrupts held (a
    second Ctrl-C cut the removal short and left it). Those of `prefix` that killed runs left
    (their process is gone: `dead_pid`) are removed first: hidden, they never read as
    results, but piled up. Only those named so, the pid right after `prefix`: another hidden
    folder under `prefix` is not a staging folder and stays, a `.training-backup-{pid}-XXXX`
    of `perception train` above all (`perception.train._swap`: after a swap cut short, by kill
    -9 or a failed undo, it holds the old model's files, their only copy; train removes it
    itself once it holds none)."""
    import os
    import shutil
    import tempfile
    from pathlib import Path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob(f"{prefix}*"):
        pid = old.name[len(prefix):].split("-", 1)[0]
        if old.is_dir() and dead_pid(pid):
            shutil.rmtree(old, ignore_errors=True)
    stage = None
    try:
        with interrupts_held():  # (a signal as mkdtemp returned left the folder behind)
            stage = Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", dir=out))
        yield stage
    finally:
        if stage is not None:
            with interrupts_held():
                shutil.rmtree(stage, ignore_errors=True)


def write_atomic(path, data) -> None:
    """`path` holds `data` (str or bytes) whole, or is left as it was (see atomic_output)."""
    with atomic_output(path, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)


def _int_at_least(minimum: int, maximum: int | None = None, what: str = "an integer"):
    """argparse type of an integer in [minimum, maximum] (no upper bound when None)."""
    bounds = f">= {minimum}" if maximum is None else f"{minimum}..{maximum}"

    def parse(text: str) -> int:
        import argparse

        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what} {bounds}, got {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"must be {what} {bounds}, got {value}")
        return value

    return parse


# argparse type of every `--seed`: numpy's SeedSequence takes integers >= 0 only, so a negative
# seed is refused before any output is written; above 2**63 - 1 the seed no longer fits the
# stores' SQLite INTEGER (int64), and `simulate` lost its record after the run (`SEED_MAX`, the
# same bound as the scenario's `random_seed`).
SEED_MAX = 2**63 - 1
seed_type = _int_at_least(0, SEED_MAX)
# argparse type of a count that must be >= 1 (trials, repeats, threads, ...).
positive_int = _int_at_least(1)
# ... and of one where 0 means "skip".
count_or_zero = _int_at_least(0)
# torch threads (`--threads`): beyond this a typo, and torch's pool crashed (100,000: a
# segmentation fault) or stalled the machine (4,096) rather than refusing it.
MAX_THREADS = 256
thread_count = _int_at_least(1, MAX_THREADS, "a thread count")


def _float_where(ok, what: str):
    def parse(text: str) -> float:
        import argparse

        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not (math.isfinite(value) and ok(value)):
            raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
        return value

    return parse


finite_float = _float_where(lambda v: True, "a finite number")
positive_float = _float_where(lambda v: v > 0, "a finite number > 0")
nonnegative_float = _float_where(lambda v: v >= 0, "a finite number >= 0")


listen_port_type = _int_at_least(0, 65535, "a TCP port")  # 0 = any free port
port_type = _int_at_least(1, 65535, "a TCP port")


def int_between(minimum: int, maximum: int, what: str = "an integer"):
    """argparse type of an integer in [minimum, maximum], for a count whose typo (1e20) would
    otherwise run without end or allocate beyond any memory."""
    return _int_at_least(minimum, maximum, what)


def float_between(minimum: float, maximum: float, what: str = "a number"):
    """argparse type of a finite number in [minimum, maximum]."""
    return _float_where(lambda v: minimum <= v <= maximum,
                        f"{what} in [{minimum:g}, {maximum:g}]")


def in_path_type(text: str) -> str:
    """argparse type of an input file or folder: an empty value is refused (Path("") is the
    working directory, and "" in place of an option once meant its default in silence)."""
    import argparse

    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path (it stands for no default: name the "
                                         "file or folder; `.` is the working directory)")
    return text


def host_type(text: str) -> str:
    """argparse type of a host name or address: an empty one is refused (it once meant the
    default host in silence)."""
    import argparse

    if not text.strip():
        raise argparse.ArgumentTypeError("an empty host (give a name or address, e.g. "
                                         "127.0.0.1)")
    return text


def _file_above(path) -> str:
    """The nearest existing ancestor of `path` that is not a folder ('' if none): a path under
    a file cannot be created."""
    from pathlib import Path

    for parent in Path(path).parents:
        if parent.exists():
            return "" if parent.is_dir() else str(parent)
    return ""


def _unwritable(text: str, folder: bool) -> str:
    """Why output path `text` cannot be written ("" = it can), found by trying: a probe file in
    the nearest existing folder (an existing output file: opened for writing, unchanged). A
    read-only mount, /proc or a folder without write permission once failed only after the
    work, with a traceback and the results lost."""
    import os
    import stat
    import tempfile
    from pathlib import Path

    if not folder:
        fd = output_stream_fd(text)
        if fd is not None:  # written through the descriptor (`atomic_output`), if it writes
            import fcntl

            try:
                reads_only = fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_ACCMODE == os.O_RDONLY
            except OSError:
                reads_only = False
            return (f"{text}: cannot write it (descriptor {fd} is open for reading only)"
                    if reads_only else "")
        named = _fd_named(text)
        if named is not None and not os.path.exists(text):
            return f"{text}: cannot write it (descriptor {named} is not open)"
        try:
            st = os.stat(text)  # (the path as given, links followed)
        except (FileNotFoundError, NotADirectoryError):
            st = None
        # A regular file only: opening a FIFO would wake its reader with an end of file, and a
        # terminal or a device is the user's to give.
        if st is not None and not stat.S_ISREG(st.st_mode):
            return ""
    path = Path(text)
    if not folder and path.is_symlink():
        # `atomic_output` replaces the file the link names, through a temporary beside it
        # (a dangling link: the file it would name)
        path = Path(os.path.realpath(path))
    replaced = ""
    if not folder and path.exists():
        # O_WRONLY without O_TRUNC: unchanged.
        try:
            os.close(os.open(path, os.O_WRONLY))
        except OSError as e:
            return f"{text}: cannot write it ({e.strerror or e})"
        # It is replaced through a temporary file beside it (`atomic_output`): its folder too.
        replaced = " (the file is replaced in one piece through a temporary file beside it)"
        where = path.parent
    else:
        where = path if path.is_dir() else next((q for q in path.parents if q.exists()),
                                                Path("."))
    try:
        fd, probe = tempfile.mkstemp(prefix=".ffc-twin-probe-", dir=where)
    except OSError as e:
        return f"{text}: cannot write in {where} ({e.strerror or e}){replaced}"
    os.close(fd)
    os.unlink(probe)
    return ""


def _tilde(text: str) -> str:
    """Why output path `text` is refused for its leading `~` ("" = it is not): the shell
    expands `~` only unquoted, at the start of a word; a quoted one (`'~/x'`, `"~/x"`) reached
    the command as written and made a folder named `~` in the working directory, without a
    word (an input path's note: `perception.data.path_note`)."""
    if not text.startswith("~"):
        return ""
    import os

    first = text.split(os.sep, 1)[0]
    return (f"{text}: '~' is not expanded here (the shell expands it only unquoted, at the "
            f"start of a word): write the path unquoted or in full, or ./{text} for a "
            f"folder named {first!r} in the working directory {os.getcwd()}")


def out_dir_type(text: str) -> str:
    """argparse type of an output folder: refused at once when the path (or a folder above it)
    is a file, before any work whose results would then have nowhere to go; a leading `~` the
    shell left unexpanded is refused (`_tilde`)."""
    import argparse
    from pathlib import Path

    if not text.strip():
        # Path("") is the working directory: a study would write all its files there.
        raise argparse.ArgumentTypeError("an empty path (give a folder; `.` is the working "
                                         "directory)")
    if why := _tilde(text):
        raise argparse.ArgumentTypeError(why)
    try:
        if Path(text).exists() and not Path(text).is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a file, not a folder")
        above = _file_above(text)
        if above:
            raise argparse.ArgumentTypeError(f"{text}: {above} is a file, not a folder")
        why = _unwritable(text, folder=True)
    except OSError as e:  # a folder above it that cannot be searched, a name too long, ...
        raise argparse.ArgumentTypeError(_stat_error(text, e)) from None
    if why:
        raise argparse.ArgumentTypeError(why)
    return text


def _stat_error(text: str, e: OSError) -> str:
    where = "" if e.filename in (None, text) else f" ({e.filename})"
    return f"{text}: cannot look at it{where}: {e.strerror or e}"


def out_file_type(text: str) -> str:
    """argparse type of an output file: refused at once when the path is a folder or lies under
    a file; a leading `~` the shell left unexpanded is refused (`_tilde`). Standard output
    (/dev/stdout, ...) is accepted where it can be written (`atomic_output` writes through it)."""
    import argparse
    from pathlib import Path

    if not text.strip():
        raise argparse.ArgumentTypeError("the path is empty")
    if why := _tilde(text):
        raise argparse.ArgumentTypeError(why)
    try:
        if Path(text).is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a folder, not a file")
        above = _file_above(text)
        if above:
            raise argparse.ArgumentTypeError(f"{text}: {above} is a file, not a folder")
        why = _unwritable(text, folder=False)
    except OSError as e:
        raise argparse.ArgumentTypeError(_stat_error(text, e)) from None
    if why:
        raise argparse.ArgumentTypeError(why)
    return text


def add_scenario_arguments(parser):
    parser.add_argument("--scenario", metavar="FILE", default=None,
                        help="scenario YAML file (default: the packaged default.yaml)")
    parser.add_argument("--scenario-name", metavar="NAME", default=None,
                        help="top-level scenario name in FILE (default: Default)")


def add_json_argument(parser):
    parser.add_argument("--json", action="store_true",
                        help="print the figures as one JSON object on the last stdout line")


def add_quiet_argument(parser):
    parser.add_argument("--quiet", action="store_true",
                        help="no progress output (neither the bar nor a batch job's log lines)")


def note_offset_beyond_regions(scenario, offset_mm: float) -> str:
    """Say (stderr) when `offset_mm` lies beyond the 2n+1 regions: there every stroke reads as
    the outermost region, so one move of n regions cannot reach M and later moves may pass the
    arm's lateral limit. Returns the note ("" when none), for a --json record's `notes`."""
    from twin.regions import offset_range

    r = scenario.regions
    lo, hi = offset_range(r.edges_mm, r.n * r.width_mm)  # the statuses -n..n
    if lo <= offset_mm <= hi:
        return ""
    note = (f"--offset {offset_mm} mm is beyond the {2 * r.n + 1} regions [{lo:.3g}, {hi:.3g}] "
            "mm the perception and memory are built for: its outcome says little about them")
    print(f"note: {note}", file=sys.stderr)
    return note


def load_scenario_from_args(args):
    from twin.scenario import LoadScenario

    return LoadScenario(filename=getattr(args, "scenario", None),
                        scenario_name=getattr(args, "scenario_name", None))


def _jsonable(obj):
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def strict_json(obj, indent=None, default=None) -> str:
    """`obj` as strict JSON text: NaN/inf become null (bare NaN is not JSON; other readers
    refuse it), numpy values plain numbers; `default` as json.dumps's (what to write for an
    object JSON has no type for)."""
    return json.dumps(_jsonable(obj), allow_nan=False, indent=indent, default=default)


def emit_json(obj, stream=None):
    """Print `obj` as one JSON line (NaN/inf become null so the line is strict JSON)."""
    stream = stream or sys.stdout
    if stream is None:  # (started with stdout closed, `>&-`: print drops it, this traceback'd)
        raise StdoutFailed.closed()
    stream.write(strict_json(obj) + "\n")
    stream.flush()


def progress(iterable=None, *, total=None, desc=None, quiet=False):
    """A tqdm bar on stderr when it is a terminal; a plain line every `LOG_EVERY_S` s when it
    is not (a batch job's log: a bar's carriage returns would be one endless line, and no
    output at all left an hours-long study silent to its end); nothing when quiet. Each has
    tqdm's `update`, `set_postfix` and `close` and passes `iterable` through."""
    # (a stderr of None, started with it closed outside the `ffc-twin` program, which points it
    # at /dev/null: no terminal, the log's lines, which skip it; isatty on None was a traceback)
    if not quiet and (sys.stderr is None or not sys.stderr.isatty()):
        return _LogProgress(iterable, total, desc)
    from tqdm import tqdm

    # No monitor thread (tqdm starts one per process, even for a disabled bar, to retune
    # miniters): its wake-ups ran Python's garbage collector off the main thread, where
    # collecting a Drake object (Meshcat) aborts the whole process (seen once in the suite).
    tqdm.monitor_interval = 0
    return tqdm(iterable, total=total, desc=desc, disable=quiet, file=sys.stderr,
                dynamic_ncols=True, leave=False)


LOG_EVERY_S = 60.0  # s between progress lines in a log (`progress`)


class _LogProgress:
    def __init__(self, iterable, total, desc):
        import time

        self.iterable = iterable
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.desc, self.n, self.postfix = total, desc or "progress", 0, ""
        self.t0 = self.last = time.monotonic()
        self.broken = False  # a progress line could not be written: no more (update)

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)

    def update(self, n=1):
        import time

        self.n += n
        now = time.monotonic()
        if now - self.last >= LOG_EVERY_S and not self.broken:
            self.last = now
            try:
                if sys.stderr is None:  # (started with stderr closed: print's None is stdout)
                    raise OSError("no stderr")
                print(self._line(now - self.t0), file=sys.stderr, flush=True)
            except OSError:
                # Progress is for the eye, best-effort: a log that cannot take a line (a full
                # disk, a closed stderr) stopped a study with nothing said (exit 1); the work
                # goes on, its results in their files, with no more progress lines.
                self.broken = True

    def set_postfix(self, **values):
        self.postfix = ", ".join(f"{k} {v}" for k, v in values.items())

    def close(self):
        pass

    def _line(self, elapsed: float) -> str:
        def clock(s):
            s = int(round(s))
            return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"

        done = f"{self.n}"
        if self.total:
            left = elapsed * (self.total - self.n) / self.n if self.n else float("nan")
            done += (f"/{self.total} ({100 * self.n / self.total:.0f} %), {clock(elapsed)} "
                     "elapsed" + (f", ~{clock(left)} left" if math.isfinite(left) else ""))
        else:
            done += f", {clock(elapsed)} elapsed"
        return f"{self.desc}: {done}" + (f"; {self.postfix}" if self.postfix else "")
