"""Writes that fail part-way (a full disk, a file-size limit): standard output under `> file`
(PYTHONUNBUFFERED cut the --json line with exit 0), a study's figures and the frontier's pair
(a cut or mismatched file left in place of the old), and a progress line (it stopped a study)."""

import errno
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


def _limited(kib):
    """preexec_fn: files this process writes stop at `kib` KiB (RLIMIT_FSIZE: Python ignores
    SIGXFSZ, so the write past it fails with EFBIG, as on a full disk)."""
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))
    return limit


def _program(argv, stdout, kib=None, unbuffered=False):
    """`python -m twin.cli argv` (the program: console_main), stdout to the file object
    `stdout`; (exit status, stderr)."""
    env = dict(os.environ)
    env.pop("PYTHONUNBUFFERED", None)
    if unbuffered:
        env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.run([sys.executable, "-m", "twin.cli", *argv], stdout=stdout,
                          stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT, timeout=120,
                          preexec_fn=None if kib is None else _limited(kib))
    return proc.returncode, proc.stderr


@pytest.mark.parametrize("unbuffered", [True, False], ids=["PYTHONUNBUFFERED", "buffered"])
def test_a_json_line_that_does_not_fit_is_one_line_naming_stdout(tmp_path, unbuffered):
    """Under PYTHONUNBUFFERED the raw stdout dropped a short write's tail (CPython issue
    85393): exit 0, the --json line cut at 1 KiB, nothing said. Buffered, exit 120 with
    'cannot write an output' (no stream named) and 'Exception ignored in: <stdout>' lines."""
    with open(tmp_path / "out.txt", "w") as out:
        rc, err = _program(["reliability", "analyze", "--json"], out, kib=1,
                           unbuffered=unbuffered)
    assert rc == 2, err
    assert err.startswith("ffc-twin: error: cannot write standard output (File too large)")
    assert err.count("\n") == 1 and "Exception ignored" not in err, err


@pytest.mark.parametrize("argv", [["reliability", "analyze", "--json"], ["--help"]],
                         ids=["json", "help"])
def test_stdout_on_a_full_device_is_one_line(argv):
    """/dev/full (ENOSPC): argparse's --help once ended 0, its text lost in silence."""
    with open("/dev/full", "w") as out:
        rc, err = _program(argv, out)
    assert rc == 2, err
    assert err.startswith("ffc-twin: error: cannot write standard output (No space left")
    assert err.count("\n") == 1, err


@pytest.mark.parametrize("json_flag", [["--json"], []])
def test_a_json_line_with_stdout_closed_is_one_line(json_flag):
    """Started with stdout closed (`>&-`: sys.stdout is None), emit_json's None.write was a
    traceback, and the text report was dropped by print() with exit 0; closed once Python had
    made sys.stdout, each write fails EBADF."""
    proc = subprocess.run([sys.executable, "-m", "twin.cli", "reliability", "analyze",
                           *json_flag],
                          stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=120,
                          preexec_fn=lambda: os.close(1))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("ffc-twin: error: cannot write standard output (Bad file")
    assert proc.stderr.count("\n") == 1, proc.stderr
    proc = subprocess.run(
        [sys.executable, "-c", "import os, sys; os.close(1); "
         "sys.argv = ['ffc-twin', 'reliability', 'analyze', '--json']; "
         "from twin.cli import console_main; sys.exit(console_main())"],
        capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("ffc-twin: error: cannot write standard output (Bad file")
    assert proc.stderr.count("\n") == 1, proc.stderr


def test_the_frontier_pair_stays_as_it_was_when_the_figure_does_not_fit(tmp_path):
    """The table (~3 KB) fitted under the limit and replaced the old one; the figure (~45 KB)
    did not: the new table beside the old figure, against the caller's promise."""
    prefix = tmp_path / "f"
    sweep = ["reliability", "analyze", "--quiet", "--frontier", str(prefix),
             "--frontier-alphas", "0", "--max-iter", "5"]
    rc, err = _program(sweep, subprocess.DEVNULL)
    assert rc == 0, err
    old = {p: (tmp_path / p).read_bytes() for p in ("f.csv", "f.png")}
    assert len(old["f.csv"]) < 20 * 1024 < len(old["f.png"])  # (the limit falls between)
    rc, err = _program([*sweep, "--alpha", "0.3"], subprocess.DEVNULL, kib=20)
    assert rc == 2 and f"{prefix}.png: File too large" in err, err
    assert {p: (tmp_path / p).read_bytes() for p in old} == old
    assert sorted(os.listdir(tmp_path)) == ["f.csv", "f.png"]  # (no temporary left)


def test_a_study_figure_that_does_not_fit_leaves_the_old_one_and_is_named(tmp_path, capsys,
                                                                         monkeypatch):
    """A report rewritten (--resume) on a full disk left a cut fig7.png in place of the whole
    one, and the error named the study's folder, not the figure."""
    from matplotlib.figure import Figure

    from twin.cli import main

    out = tmp_path / "r"
    argv = ["study", "--quiet", "--trials", "6", "--workers", "1", "--perception", "matrix",
            "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    old = (out / "fig7.png").read_bytes()
    real_savefig = Figure.savefig

    def savefig(fig, fname, **kw):
        # fig7.png's bytes, of which the disk takes half: the rest fails as a write's EFBIG
        name = os.readlink(f"/proc/self/fd/{fname.fileno()}") if hasattr(fname, "fileno") \
            else str(fname)  # (a file object: the temporary beside it, `.fig7.png.*.tmp`)
        if not Path(name).name.lstrip(".").startswith("fig7.png"):
            return real_savefig(fig, fname, **kw)
        import io

        buf = io.BytesIO()
        real_savefig(fig, buf, **{**kw, "format": "png"})
        data = buf.getvalue()
        if isinstance(fname, (str, os.PathLike)):
            with open(fname, "wb") as f:
                f.write(data[:len(data) // 2])
        else:
            fname.write(data[:len(data) // 2])
        raise OSError(errno.EFBIG, os.strerror(errno.EFBIG))

    monkeypatch.setattr(Figure, "savefig", savefig)
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"cannot write the report ({out / 'fig7.png'}: File too large)" in err, err
    assert (out / "fig7.png").read_bytes() == old
    assert not [p for p in os.listdir(out) if p.endswith(".tmp")]


def test_a_progress_line_that_cannot_be_written_does_not_stop_the_work(monkeypatch):
    """A log (stderr not a terminal) that could not take a progress line stopped a study with
    exit 1 and nothing said: progress is best-effort, the work goes on without it."""
    import twin.cli_common as cc

    class FullLog:
        writes = 0

        def isatty(self):
            return False

        def write(self, text):
            FullLog.writes += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def flush(self):
            pass

    monkeypatch.setattr(cc, "LOG_EVERY_S", 0.0)
    monkeypatch.setattr(sys, "stderr", FullLog())
    bar = cc.progress(range(5), desc="study")
    assert list(bar) == [0, 1, 2, 3, 4]
    bar.update(3)
    bar.close()
    assert FullLog.writes == 1  # (one try, then no more lines)


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_an_interrupt_during_the_last_stdout_flush_loses_no_output(tmp_path, sig):
    """The result is out when console_main flushes stdout itself: an interrupt then (a
    flush blocked on a pipe's slow reader) is ignored, as at the interpreter's exit. It gave a
    KeyboardInterrupt traceback (SIGINT) or killed the process, losing the output's end
    (SIGTERM)."""
    script = tmp_path / "late.py"
    script.write_text(f"""
import os, signal, sys
import reliability.cmd_analyze as m
import twin.cli as cli

def run(args):
    sys.stdout.write("x" * 70000 + "\\n")
    return 0

flush = cli._flush_stdout

def late_flush():
    os.kill(os.getpid(), signal.{sig})
    flush()

m.run = run
cli._flush_stdout = late_flush
sys.argv = ["ffc-twin", "reliability", "analyze"]
sys.exit(cli.console_main())
""")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          cwd=ROOT, timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert proc.stdout == "x" * 70000 + "\n"


def test_a_stdout_failure_pickles():
    """(should a worker's print raise it: a broken pool instead of the one error line)"""
    import pickle

    from twin.cli_common import StdoutFailed

    e = pickle.loads(pickle.dumps(StdoutFailed(OSError(errno.ENOSPC, "No space left"))))
    assert isinstance(e, StdoutFailed) and (e.errno, e.strerror) == (errno.ENOSPC,
                                                                     "No space left")
