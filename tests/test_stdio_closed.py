"""`ffc-twin` started with standard error closed (`2>&-`, where Python sets sys.stderr to None):
the commands run as with it open. print(..., file=None) writes to stdout, so every message went
there, after the --json line that must come last; tqdm's `sys.stderr.isatty()` and the warning
format's `stream.write` raised AttributeError (exit 1, no study, no dataset, no JSON line).
The program points stderr at /dev/null at start-up (`twin.cli._stderr_to_devnull`)."""

import json
import subprocess
import sys

import numpy as np


def _closed_stderr(*argv, cwd=None):
    """The program run with descriptor 2 closed, as the shell's `2>&-` does (a DEVNULL or
    PIPE stderr is open): its CompletedProcess, stdout as text."""
    return subprocess.run(["sh", "-c", 'exec "$@" 2>&-', "sh", sys.executable, "-m",
                           "twin.cli", *map(str, argv)], stdout=subprocess.PIPE, text=True,
                          timeout=300, cwd=cwd)


def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def test_a_warning_with_stderr_closed_is_no_crash_and_not_on_stdout():
    # (analyze's actuation-noise warning: twin.cli._show_warning wrote it to None)
    r = _closed_stderr("reliability", "analyze", "--sigma", "0.1", "--max-iter", "2", "--json")
    assert r.returncode == 0, r.stdout
    assert _last_json(r.stdout)["gamma_ceiling"] < 0.999
    assert "warning" not in r.stdout and "Traceback" not in r.stdout


def test_progress_with_stderr_closed_is_no_crash(tmp_path):
    # (`dataset generate` shows progress: tqdm's isatty on None)
    out = tmp_path / "ds"
    r = _closed_stderr("dataset", "generate", "--engine", "surrogate", "--per-region", 1,
                       "--out", out)
    assert r.returncode == 0, r.stdout
    assert (out / "index.txt").is_file() and "Traceback" not in r.stdout


def test_a_note_for_stderr_does_not_fall_through_to_stdout(tmp_path):
    # (evaluate's note on sessions the model never trained on: print(file=None) is stdout's)
    from perception import data as D

    rng = np.random.default_rng(1)
    names = ["240799-1.txt", "240799-2.txt", "240623-9001.txt"]
    folder = D.write_folder(tmp_path / "rec", [rng.normal(size=(68, 3)) for _ in names],
                            [0, 1, 2], names=names)
    r = _closed_stderr("perception", "evaluate", "--data", folder, "--json")
    assert r.returncode == 0, r.stdout
    assert _last_json(r.stdout)["sessions_not_trained_on"] == {"240799": 2}
    assert "note:" not in r.stdout


def test_descriptor_2_is_devnull_for_what_writes_to_it_directly(tmp_path):
    """A library or child process writing to descriptor 2 itself (not sys.stderr) reaches
    /dev/null, not a file this process opened later under that number."""
    script = ("import os, sys, twin.cli as c\n"
              "c.main = lambda: (print(os.path.realpath('/proc/self/fd/2')), "
              "print('to stderr', file=sys.stderr), 0)[-1]\n"
              "sys.exit(c.console_main())\n")
    r = subprocess.run(["sh", "-c", 'exec "$@" 2>&-', "sh", sys.executable, "-c", script],
                       stdout=subprocess.PIPE, text=True, timeout=60)
    assert r.returncode == 0
    assert r.stdout == "/dev/null\n"


def test_the_guards_hold_where_stderr_is_none(monkeypatch):
    """A caller of `main` in a process whose stderr is None (not the program, which points it
    at /dev/null): progress is the log's (which skips its lines), a warning is dropped."""
    import warnings

    from twin import cli
    from twin.cli_common import _LogProgress, progress

    monkeypatch.setattr(sys, "stderr", None)
    bar = progress(total=3, desc="x")
    assert isinstance(bar, _LogProgress)
    monkeypatch.setattr("twin.cli_common.LOG_EVERY_S", 0.0)
    bar.update(1)  # (its line has nowhere to go: no more, the work goes on)
    assert bar.broken
    from reliability.analysis import GammaCeilingWarning

    cli._show_warning("w", GammaCeilingWarning, "f.py", 1)
    cli._show_warning("w", UserWarning, "f.py", 1)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        monkeypatch.setattr(warnings, "showwarning", cli._show_warning)
        warnings.warn("dropped", GammaCeilingWarning, stacklevel=2)
