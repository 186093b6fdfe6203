"""The `ffc-twin` command line.

Subcommands are registered from a table: each row names a module that defines
`add_arguments(parser)` and `run(args) -> int`. The modules keep heavy imports (pydrake, torch)
inside `run`, so `ffc-twin --help` stays fast.
"""

import argparse
import errno
import importlib
import sys
import warnings

from twin.cli_common import CliError, StdoutFailed

# (command words, module, one-line help)
COMMANDS = [
    (("simulate",), "twin.cmd_simulate",
     "run one closed-loop insertion episode (Algorithm 1) and print its iteration table"),
    (("study",), "studies.cmd_study",
     "Monte Carlo reliability study, with and without memory (the main job)"),
    (("perception", "train"), "perception.cmd_train",
     "train the TCN tactile classifier on recordings and/or twin data"),
    (("perception", "evaluate"), "perception.cmd_evaluate",
     "evaluate a TCN model on a labelled folder: accuracy and confusion matrix"),
    (("perception", "export"), "perception.cmd_export",
     "export the perception probability matrix p(z|s) for the memory module"),
    (("reliability", "analyze"), "reliability.cmd_analyze",
     "exact reliability analysis of Algorithm 1 under a perception matrix"),
    (("reliability", "replay"), "reliability.cmd_replay",
     "recompute the memory filter along a recorded experiment log"),
    (("calibrate",), "twin.cmd_calibrate",
     "fit the sensor/contact model to real recordings; `calibrate edges` finds P_L, P_R"),
    (("dataset",), "twin.cmd_dataset",
     "generate synthetic tactile datasets from the twin in the published format"),
    (("view",), "twin.cmd_view", "serve the station live in meshcat"),
    (("hil",), "twin.cmd_hil", "hardware-in-the-loop: run against real I/O or the emulator"),
    (("bench",), "studies.cmd_bench",
     "benchmarks: perception, reliability, station, study (prints figures)"),
]

GROUP_HELP = {
    "perception": "the TCN classifier: train, evaluate, export p(z|s)",
    "reliability": "the memory module: exact analysis and log replay",
}


def build_parser():
    parser = argparse.ArgumentParser(
        prog="ffc-twin",
        description="Digital twin of tactile FFC insertion with a Bayesian memory module.")
    from twin import __version__

    parser.add_argument("--version", action="version", version=f"ffc-twin {__version__}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    top.required = True
    groups = {}
    for words, module_name, help_text in COMMANDS:
        if len(words) == 1:
            sub = top.add_parser(words[0], help=help_text, description=help_text)
        else:
            if words[0] not in groups:
                g = top.add_parser(words[0], help=GROUP_HELP[words[0]],
                                   description=GROUP_HELP[words[0]])
                groups[words[0]] = g.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
                groups[words[0]].required = True
            sub = groups[words[0]].add_parser(words[1], help=help_text, description=help_text)
        module = importlib.import_module(module_name)
        module.add_arguments(sub)
        sub.set_defaults(func=module.run)
        _name_parsers(sub)
    return parser


def _name_parsers(parser):
    """Each parser's `_parser` default is itself, down into the subcommands a command adds
    (`hil run`, `calibrate edges`, ...; the innermost parser's defaults win): the parser whose
    usage an unknown option's error prints."""
    parser.set_defaults(_parser=parser)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _name_parsers(child)


_OWN_PACKAGES = ("perception", "reliability", "studies", "twin")
# OSErrors of the storage itself (full disk or quota, read-only, I/O error, file too large).
_STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG})


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """The project's own warnings (a repaired NaN sample, ...) as one `ffc-twin: warning:` line,
    without the source location a library user would want; others keep Python's format."""
    stream = file if file is not None else sys.stderr
    if stream is None:  # (no stderr at all: Python's own showwarning drops it too)
        return
    if category.__module__.split(".")[0] in _OWN_PACKAGES:
        stream.write(f"ffc-twin: warning: {message}\n")
    else:
        stream.write(warnings.formatwarning(message, category, filename, lineno, line))


def sigterm_handler(pid: int):
    """SIGTERM handler of the command running in process `pid`: it ends the command as Ctrl-C
    does (cleanly, results kept). A process forked from it (a `twin.parallel` worker) inherits
    the handler; there SIGTERM keeps its default and ends the process, as a killed worker
    should (one raising KeyboardInterrupt instead could hang the pool's shutdown)."""
    return _Interrupts(pid).handle


def _in_import(frame) -> bool:
    """Whether `frame` runs inside an import (importlib's frames are on its stack)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib._bootstrap"):
            return True
        frame = frame.f_back
    return False


class _Interrupts:
    """SIGINT and SIGTERM of the command in process `pid`, raised as KeyboardInterrupt /
    Terminated, except while a module is being imported: an exception raised inside a
    compiled module's initialisation (pydrake, torch: pybind11) comes out as ImportError — a
    traceback and exit 1 for a Ctrl-C in a command's first second — or is swallowed by a
    library's optional-import guard (a SIGTERM once lost). There the first signal is held and
    re-sent (raise_signal: whatever mask and handler are in place by then, e.g. a block that
    holds interrupts, apply) by a SIGALRM retry once the import is done, every 50 ms; a second
    one while it is held is raised at once (an import that hangs can still be stopped), and
    `escalated` says so for the ImportError it may become."""

    RETRY_S = 0.05

    def __init__(self, pid: int):
        self.pid = pid
        self.pending = None
        self.escalated = None
        # the signal last raised as an interrupt: a compiled library that turns the Terminated
        # raised inside it into a plain KeyboardInterrupt (Ray's ray.wait) loses its class
        self.raised = None

    def handle(self, signum, frame):
        import os
        import signal

        if os.getpid() != self.pid:  # a forked worker: SIGTERM's default, SIGINT as Python's
            if signum != signal.SIGTERM:
                raise KeyboardInterrupt
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        if self.pending is not None:  # asked twice: now, whatever it interrupts
            self.pending, self.escalated = None, signum
            # The retry has nothing left to send: disarmed, or it could come after the
            # process's exit began (Python's SIGALRM handler gone, the default kills: -14).
            signal.setitimer(signal.ITIMER_REAL, 0)
            self.raised = signum
            self._raise(signum)
        if _in_import(frame):
            self.pending = signum
            if signal.getsignal(signal.SIGALRM) != self.retry:
                signal.signal(signal.SIGALRM, self.retry)
            signal.setitimer(signal.ITIMER_REAL, self.RETRY_S)
            return
        self.raised = signum
        self._raise(signum)

    def retry(self, signum, frame):
        import signal

        if self.pending is None:
            return
        if _in_import(frame):
            signal.setitimer(signal.ITIMER_REAL, self.RETRY_S)
            return
        held, self.pending = self.pending, None
        signal.raise_signal(held)

    @staticmethod
    def _raise(signum):
        import signal

        if signum == signal.SIGTERM:
            raise Terminated()
        raise KeyboardInterrupt


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises KeyboardInterrupt (so every command's cleanup runs);
    the command then exits 143 (128 + SIGTERM), not 130."""

    signum = 15  # signal.SIGTERM on every POSIX system


def main(argv=None) -> int:
    import os
    import signal
    import threading

    _STDOUT_REPORTED.clear()
    try:
        os.getcwd()
    except FileNotFoundError:
        # (torch's MKL then aborts the import with 'Cannot load libtorch_cpu.so', exit 2)
        print("ffc-twin: error: the working directory no longer exists (deleted since the "
              "shell entered it): cd to a folder that does and rerun", file=sys.stderr)
        return 2
    # SIGTERM while the parser is built (~0.3 s of imports, before the command's handlers
    # below exist) killed the process by its default action (-15, no message, no cleanup);
    # it raises Terminated there, as Ctrl-C raises KeyboardInterrupt.
    early = []

    def terminate(signum, frame):
        early.append(signum)
        raise Terminated()

    main_thread = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGTERM, terminate) if main_thread else None
    try:
        # (imports every subcommand's module, scipy's among them: ~0.5 s before the handlers
        # below exist, where a Ctrl-C printed a traceback)
        parser = build_parser()
        # The top parser would report an unknown option with its own one-line usage: the
        # command's parser reports it instead, with the command's usage (as a bad value does).
        args, unknown = parser.parse_known_args(argv)
        if unknown:
            args._parser.error(f"unrecognized arguments: {' '.join(unknown)}")
        del args._parser
        encoding = _non_utf8_locale()
        if encoding and _drake_unreadable(encoding):
            # Every command reads its scenario through Drake, whose import under this locale
            # printed a 40-line stack of its own (a CRITICAL log) before the error _run names.
            print(f"ffc-twin: error: {_LOCALE_ADVICE.format(encoding=encoding)}",
                  file=sys.stderr)
            return 2
    except KeyboardInterrupt as e:
        return _interrupted(isinstance(e, Terminated))
    except ImportError:
        if early:  # (pybind11 reports an exception raised inside its import as ImportError)
            return _interrupted(True)
        raise
    finally:
        if main_thread and before is not None:  # (None: set outside Python, not restorable)
            signal.signal(signal.SIGTERM, before)
    global _ACTIVE
    previous, warnings.showwarning = warnings.showwarning, _show_warning
    saved, interrupts = {}, None
    if threading.current_thread() is threading.main_thread():
        interrupts = _ACTIVE = _Interrupts(os.getpid())
        saved[signal.SIGALRM] = signal.signal(signal.SIGALRM, interrupts.retry)
        saved[signal.SIGTERM] = signal.signal(signal.SIGTERM, interrupts.handle)
        # Ctrl-C only where Python would raise it (not inherited as ignored: nohup, `cmd &`)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            saved[signal.SIGINT] = signal.signal(signal.SIGINT, interrupts.handle)
    try:
        rc = _run(args)
    finally:
        warnings.showwarning = previous
        if saved:
            signal.setitimer(signal.ITIMER_REAL, 0)
        for signum, handler in saved.items():
            signal.signal(signum, handler)
        _ACTIVE = None
    if interrupts is not None and interrupts.pending is not None:
        # held during an import the command finished before the retry came: still its end
        return _interrupted(interrupts.pending == signal.SIGTERM)
    return rc


_ACTIVE = None  # the running command's _Interrupts (main thread), for _run


def console_main() -> int:
    """The `ffc-twin` program (`python -m twin.cli` too): `main`, then Ctrl-C and SIGTERM
    ignored while the interpreter shuts down, its result and message already out (a second
    Ctrl-C landing in torch's exit hooks printed 'Exception ignored in atexit callback' and a
    traceback). Its stdout reports a failed write (`twin.cli_common.checked_stdout`: a full
    disk under `> file` once cut the --json line with exit 0): one line, exit 2.
    `main` itself restores the handlers it found, for a caller in the same process."""
    import signal

    from twin.cli_common import checked_stdout

    def ignore_interrupts():
        # SIGTERM too: by default it killed the process there (-15 to a parent, not 143, and
        # the exit hooks skipped); a shutdown that hangs still yields to SIGKILL.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)

    _stderr_to_devnull()
    checked_stdout()
    try:
        # stdout flushed here, not by the interpreter's exit: a failure there printed
        # 'Exception ignored in: <_io.TextIOWrapper name='<stdout>'>' and exited 120. The
        # result is out by then, so the interrupts are ignored first, as at the exit (a
        # Ctrl-C into a flush blocked on a pipe's reader gave a traceback, a SIGTERM killed
        # the process and lost the output's end).
        try:
            rc = main()
        except SystemExit:  # (argparse's: its --help and --version are on stdout too)
            ignore_interrupts()
            _flush_stdout()
            raise
        ignore_interrupts()
        _flush_stdout()
        return rc
    except StdoutFailed as e:  # (one _run had not seen: argparse's --help, the last flush)
        return _stdout_failed(e)
    except BrokenPipeError:  # (the reader left before the last flush)
        _stdout_to_devnull()
        return 141
    finally:  # (also after argparse's SystemExit: --help, a usage error)
        ignore_interrupts()


def _stderr_to_devnull() -> None:
    """A program started with stderr closed (`2>&-`, where Python sets sys.stderr to None) gets
    one on /dev/null: print(..., file=None) writes to stdout, so every message (a warning, a
    fault line, a note) went there, after the --json line that must come last, and a library
    that writes to sys.stderr (tqdm: its isatty) ended the command in a traceback (exit 1).
    Descriptor 2, where closed, is /dev/null too (a worker, a library writing to it directly,
    or a file opened later that took its number and got their text)."""
    import os

    if sys.stderr is not None:
        return
    try:
        os.fstat(2)
        closed = False
    except OSError:
        closed = True
    try:
        if closed:
            fd = os.open(os.devnull, os.O_WRONLY)
            if fd != 2:
                os.dup2(fd, 2)
                os.close(fd)
            sys.stderr = open(2, "w", errors="backslashreplace", closefd=False)
        else:  # (2 taken since by a file of this process: left to it)
            sys.stderr = open(os.devnull, "w", errors="backslashreplace")
    except OSError:
        pass  # (no /dev/null: each guard on a None stderr still holds)


def _interrupted(terminated: bool) -> int:
    if terminated:
        print("ffc-twin: terminated (SIGTERM)", file=sys.stderr)
        return 143
    print("ffc-twin: interrupted", file=sys.stderr)
    return 130


def _flush_stdout() -> None:
    if sys.stdout is not None:  # (None: started with stdout closed)
        sys.stdout.flush()


def _stdout_to_devnull() -> None:
    """Standard output pointed at /dev/null: what is left in its buffer, flushed as the
    interpreter exits, goes there rather than raising again (and printing 'Exception
    ignored')."""
    import os

    try:
        fd = sys.stdout.fileno()
        devnull = os.open(os.devnull, os.O_WRONLY)
        if devnull != fd:  # (a closed stdout's descriptor is the one open() hands out)
            os.dup2(devnull, fd)
            os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass  # (a captured stdout in tests has no descriptor)


_STDOUT_REPORTED = []  # _stdout_failed said it, this `main` (the last flush may fail again)


def _stdout_failed(e: StdoutFailed) -> int:
    if not _STDOUT_REPORTED:
        _STDOUT_REPORTED.append(e)
        print(f"ffc-twin: error: cannot write standard output ({e.strerror}): what the "
              "command printed there is cut short; the output files it had finished are "
              "whole, those it had not are left as they were (free the space or send stdout "
              "elsewhere; a rerun into the same output takes --resume or --force)",
              file=sys.stderr)
    _stdout_to_devnull()
    return 2


def _run(args) -> int:
    try:
        return int(args.func(args) or 0)
    except StdoutFailed as e:  # (sys.stdout of the program: twin.cli_common.checked_stdout)
        return _stdout_failed(e)
    except CliError as e:
        print(f"ffc-twin: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        import signal

        # An episode re-raises the interrupt that ended it with `terminated` set; a plain
        # KeyboardInterrupt is the signal the handler raised last (Ray's compiled ray.wait
        # raises one in place of the Terminated its wait was interrupted by).
        return _interrupted(isinstance(e, Terminated) or getattr(e, "terminated", False) or (
            type(e) is KeyboardInterrupt and _ACTIVE is not None
            and _ACTIVE.raised == signal.SIGTERM))
    except Exception as e:
        import signal

        if isinstance(e, ImportError) and _ACTIVE is not None and _ACTIVE.escalated:
            # a second Ctrl-C/SIGTERM stopped an import (pybind11 reports it as ImportError):
            # the interrupt it is
            return _interrupted(_ACTIVE.escalated == signal.SIGTERM)
        if isinstance(e, ImportError) and not isinstance(e, ModuleNotFoundError) \
                and "initialization failed" in str(e) and (encoding := _non_utf8_locale()):
            # pydrake's initialisation fails under a non-UTF-8 locale ("initialization
            # failed": a decode error inside pybind11), with nothing that says why.
            print(f"ffc-twin: error: {e}: {_LOCALE_ADVICE.format(encoding=encoding)}",
                  file=sys.stderr)
            return 2
        if isinstance(e, BrokenPipeError):
            # The reader of stdout went away (`ffc-twin ... | head`): as a shell tool does,
            # stop quietly with 128 + SIGPIPE; stdout goes to /dev/null so that the exit's
            # flush does not raise again.
            _stdout_to_devnull()
            return 141
        if isinstance(e, OSError) and e.filename is not None:
            # An OSError about a path (each reader's own: a name over 255 bytes, a full disk,
            # too many symlinks, ...): the path the user gave and what the system said of it.
            where = e.filename if e.filename2 is None else f"{e.filename} -> {e.filename2}"
            print(f"ffc-twin: error: {where}: {e.strerror or e}", file=sys.stderr)
            return 2
        if isinstance(e, OSError) and e.errno in _STORAGE_ERRNOS:
            # A write's own error names no path (a full disk found by write/flush/close): what
            # the system said, not a traceback; outputs written in one piece stay whole.
            print(f"ffc-twin: error: cannot write an output: {e.strerror or e} (free the space "
                  "or fix the folder, then rerun)", file=sys.stderr)
            return 2
        if isinstance(e, MemoryError):
            # (numpy's names the allocation and its shape; a traceback adds nothing)
            print(f"ffc-twin: error: out of memory ({e or type(e).__name__}): free memory or "
                  "ask for less (fewer --workers, a smaller batch), then rerun",
                  file=sys.stderr)
            return 1
        if isinstance(e, _user_errors()):
            print(f"ffc-twin: error: {e}", file=sys.stderr)
            return 2
        raise


_LOCALE_ADVICE = ("this locale's encoding is {encoding}, and Drake needs UTF-8: set "
                  "PYTHONUTF8=1 (or a UTF-8 locale, e.g. LC_ALL=C.UTF-8) and rerun")


def _drake_unreadable(encoding: str) -> bool:
    """Whether pydrake's import would fail under locale encoding `encoding`: it reads its
    `*_extra.py` files with the locale's encoding, and one that cannot decode them (ASCII: an
    emoji in a docstring) fails its initialisation. Found without importing pydrake (its
    package found, not run); False where it is not there (the import's own error then)."""
    import importlib.util
    from pathlib import Path

    try:
        spec = importlib.util.find_spec("pydrake")
    except (ImportError, ValueError):
        return False
    for folder in (spec.submodule_search_locations or []) if spec else []:
        for extra in Path(folder).rglob("*_extra.py"):
            try:
                extra.read_text(encoding=encoding)
            except UnicodeDecodeError:
                return True
            except (OSError, LookupError):
                continue
    return False


def _non_utf8_locale() -> str:
    """The locale's encoding when it is not UTF-8 and Python's UTF-8 mode is off, else ""."""
    import locale

    if sys.flags.utf8_mode:
        return ""
    encoding = locale.getpreferredencoding(False)
    return "" if encoding.lower().replace("-", "").replace("_", "") == "utf8" else encoding


# The project's own error types for bad input (each message names the file/field), so that
# one escaping a command is a one-line error, not a traceback: (module, class) pairs, looked
# up among the modules already imported (an error of a module never imported cannot have
# been raised; importing torch or pydrake while handling an error, out of memory, failed).
_USER_ERRORS = (
    ("twin.scenario", "ScenarioError"), ("perception.data", "DataError"),
    ("perception.export", "MatrixError"), ("perception.model", "ModelError"),
    ("reliability.filter", "FilterError"), ("studies.bank", "BankError"),
    ("studies.store", "StoreError"), ("studies.tiers", "TierError"),
    ("twin.parallel", "WorkerDied"), ("twin.parallel", "WorkersUnavailable"),
    ("perception.system", "StrokeNotPerceived"),
)


def _user_errors() -> tuple:
    """The user-error types (see _USER_ERRORS), with the OSErrors about a path the user gave
    (each names it): missing, unreadable, a folder where a file belongs or the reverse. (Any
    OSError that carries its path is one too: _run.)"""
    found = [getattr(sys.modules.get(module), name, None) for module, name in _USER_ERRORS]
    return (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
            *(t for t in found if isinstance(t, type)))


if __name__ == "__main__":
    sys.exit(console_main())
