"""Output paths the user names: standard output named as a file (/dev/stdout under `> file` or
a pipe), names near the file system's limit, a quoted `~`, an existing replay output, and the
one-line error of a locale Drake cannot start under (twin.cli_common, reliability replay,
twin.cli)."""

import argparse
import json
import os
import subprocess
import sys

import pytest

from twin.cli import main
from twin.cli_common import (
    atomic_output,
    existing_output_file,
    out_dir_type,
    out_file_type,
    output_stream_fd,
    temp_prefix,
    write_atomic,
)

LOG = "test,iteration,action,perception,actual\n1,0,0,2,2\n1,1,-2,0,0\n"

# Writes "before", the output through atomic_output, then "after" on stdout (stdout: the file
# or pipe the test gave); argv[1] the output path. Only twin.cli_common: no Drake, fast.
WRITER = """\
import sys
from twin.cli_common import atomic_output, out_file_type
out_file_type(sys.argv[1])
print("before")
with atomic_output(sys.argv[1]) as f:
    f.write("a,b\\n1,2\\n")
print("after")
"""


def _python(args, repo_root, **kwargs):
    return subprocess.run([sys.executable, *args], cwd=repo_root, timeout=120, **kwargs)


@pytest.mark.parametrize("name", ["/dev/stdout", "/dev/fd/1", "/proc/self/fd/1", "link", "same"])
def test_stdout_named_as_the_output_is_written_through_it_in_order(tmp_path, repo_root, name):
    """Under `> file`, /dev/stdout resolved to the file, which the rename replaced: the text
    printed after it went to the unlinked file (exit 0, the --json line lost). Now the output is
    written through stdout itself, between what was printed before and after."""
    captured = tmp_path / "stdout.txt"
    if name == "link":  # a link to /dev/stdout
        (tmp_path / "link").symlink_to("/dev/stdout")
        name = str(tmp_path / "link")
    elif name == "same":  # the very file `> file` sends stdout to
        name = str(captured)
    with open(captured, "w") as out:
        inode = os.fstat(out.fileno()).st_ino
        r = _python(["-c", WRITER, name], repo_root, stdout=out, stderr=subprocess.PIPE,
                    text=True)
    assert r.returncode == 0, r.stderr
    assert captured.read_text() == "before\na,b\n1,2\nafter\n"
    assert os.stat(captured).st_ino == inode  # never renamed over
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_stdout_to_a_pipe_is_accepted_and_written(repo_root):
    """`--out /dev/stdout | head` was refused: 'cannot write in /proc/PID/fd' (realpath of the
    pipe's link is no path)."""
    r = _python(["-c", WRITER, "/dev/stdout"], repo_root, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "before\na,b\n1,2\nafter\n"


def test_a_descriptor_open_for_reading_only_is_refused_before_the_work(tmp_path, repo_root):
    src = tmp_path / "in.txt"
    src.write_text("x\n")
    code = ("import os, sys, argparse\nfrom twin.cli_common import out_file_type\n"
            "fd = os.open(sys.argv[1], os.O_RDONLY)\n"
            "try:\n    out_file_type(f'/dev/fd/{fd}')\n"
            "except argparse.ArgumentTypeError as e:\n    print(e)\n")
    r = _python(["-c", code, str(src)], repo_root, capture_output=True, text=True)
    assert "open for reading only" in r.stdout, (r.stdout, r.stderr)
    assert src.read_text() == "x\n"


def test_a_closed_descriptor_is_named(repo_root):
    code = ("import argparse\nfrom twin.cli_common import out_file_type\n"
            "try:\n    out_file_type('/dev/fd/97')\n"
            "except argparse.ArgumentTypeError as e:\n    print(e)\n")
    r = _python(["-c", code], repo_root, capture_output=True, text=True)
    assert "descriptor 97 is not open" in r.stdout, (r.stdout, r.stderr)


def test_replay_out_dev_stdout_keeps_the_summary_and_the_json_line_last(tmp_path, repo_root):
    """The reported case: `reliability replay --out /dev/stdout --json > file` left a CSV row as
    the last line (the summary and the JSON line gone, exit 0)."""
    log = tmp_path / "log.csv"
    log.write_text(LOG)
    captured = tmp_path / "r.txt"
    with open(captured, "w") as out:
        r = _python(["-m", "twin.cli", "reliability", "replay", "--log", str(log), "--out",
                     "/dev/stdout", "--json"], repo_root, stdout=out, stderr=subprocess.PIPE,
                    text=True)
    assert r.returncode == 0, r.stderr
    lines = captured.read_text().splitlines()
    assert json.loads(lines[-1])["tests"] == 1
    head = next(i for i, x in enumerate(lines) if x.startswith("test,iteration,"))
    assert lines[head + 1].startswith("1,0,0,2,2,") and lines[head + 2].startswith("1,1,-2,0,0,")
    assert any(x.startswith("replayed 1 tests") for x in lines[head + 3:-1])


def test_devices_and_stdout_are_not_existing_outputs(tmp_path):
    f = tmp_path / "f.csv"
    assert not existing_output_file(f)
    f.write_text("x\n")
    assert existing_output_file(f) and not existing_output_file(tmp_path)
    assert not existing_output_file("/dev/null")
    assert output_stream_fd("/dev/null") is None and output_stream_fd(f) is None


@pytest.mark.parametrize("length", [242, 250, 255])
def test_a_name_near_the_limit_is_written(tmp_path, length):
    """The temporary `.{name}.{pid}.XXXXXXXX.tmp` is up to 22 bytes longer than the name: one of
    242-255 bytes passed the check, then failed after the work (File name too long)."""
    path = tmp_path / ("n" * length)
    write_atomic(path, "x\n")
    assert path.read_text() == "x\n"
    assert os.listdir(tmp_path) == [path.name]


def test_the_temporary_name_fits_for_multibyte_names(tmp_path):
    name = "é" * 127  # 254 bytes in UTF-8
    prefix = temp_prefix(tmp_path, name)
    assert len(os.fsencode(prefix)) + 8 + len(".tmp") <= os.pathconf(tmp_path, "PC_NAME_MAX")
    prefix.encode("utf-8")  # (cut between characters, not inside one)
    with atomic_output(tmp_path / name) as f:
        f.write("x")
    assert (tmp_path / name).read_text() == "x"
    assert temp_prefix(tmp_path, "short.csv") == f".short.csv.{os.getpid()}."


@pytest.mark.parametrize("name", ["n" * 255, "é" * 127, "short.csv"])
def test_the_temporary_name_fits_for_any_pid_and_cuts_the_name_alike(tmp_path, monkeypatch,
                                                                     name):
    """The writer's pid is in the temporary's name (a killed one's is found by it and removed):
    the name still fits with the longest pid Linux gives (below 2**22: 7 digits), and it is cut
    the same for every pid, so a later writer finds the name it looks for."""
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    prefixes = []
    for pid in (1, os.getpid(), 2**22 - 1):
        monkeypatch.setattr(os, "getpid", lambda pid=pid: pid)
        prefix = temp_prefix(tmp_path, name)
        assert prefix.endswith(f".{pid}.")
        assert len(os.fsencode(prefix)) + 8 + len(".tmp") <= limit
        prefixes.append(prefix[:-len(f"{pid}.")])
    assert len(set(prefixes)) == 1 and name.startswith(prefixes[0][1:-1])


def test_a_name_over_the_limit_is_refused_before_the_work(tmp_path):
    with pytest.raises(argparse.ArgumentTypeError, match="too long"):
        out_file_type(str(tmp_path / ("n" * 256)))


def test_replay_writes_an_output_name_near_the_limit(tmp_path, capsys):
    log = tmp_path / "log.csv"
    log.write_text(LOG)
    out = tmp_path / ("n" * 250)
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out)]) == 0
    assert out.read_text().startswith("test,iteration,")


@pytest.mark.parametrize("check", [out_file_type, out_dir_type])
def test_a_quoted_tilde_is_refused_and_a_dotted_one_taken(tmp_path, monkeypatch, check):
    """`--out '~/pm.json'` made ./~/pm.json and said 'to ~/pm.json'."""
    monkeypatch.chdir(tmp_path)
    for text in ("~/pm.json", "~", "~user/x"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"not expanded.*\./~"):
            check(text)
    assert check("./~x/pm.json") == "./~x/pm.json"
    assert check("a/~b") == "a/~b"  # (only a leading one is the shell's)
    assert not (tmp_path / "~").exists()


def test_replay_refuses_a_quoted_tilde_without_making_a_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "log.csv").write_text(LOG)
    with pytest.raises(SystemExit) as e:
        main(["reliability", "replay", "--log", "log.csv", "--out", "~/o.csv"])
    assert e.value.code == 2
    assert "'~' is not expanded" in capsys.readouterr().err
    assert not (tmp_path / "~").exists()


def test_replay_refuses_an_existing_output_without_force(tmp_path, capsys):
    """`reliability replay --out study/trials.csv` replaced the study's own table unasked."""
    log, out = tmp_path / "log.csv", tmp_path / "trials.csv"
    log.write_text(LOG)
    out.write_text("the study's table\n")
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert out.read_text() == "the study's table\n"
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--force"]) == 0
    assert out.read_text().startswith("test,iteration,")
    # a device is no existing file: written without --force
    assert main(["reliability", "replay", "--log", str(log), "--out", "/dev/null"]) == 0


def test_an_ascii_locale_is_one_line_before_drake_starts(tmp_path, repo_root):
    """Under PYTHONUTF8=0 and LC_ALL=C, pydrake's import printed a 40-line stack of its own
    before the command's error."""
    from twin.cli import _drake_unreadable

    if not _drake_unreadable("ascii"):
        pytest.skip("this pydrake imports under ASCII")
    env = dict(os.environ, LC_ALL="C", PYTHONUTF8="0")
    env.pop("LANG", None)
    r = _python(["-m", "twin.cli", "reliability", "analyze", "--max-iter", "3"], repo_root,
                capture_output=True, text=True, env=env)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "Drake needs UTF-8" in r.stderr, r.stderr
    assert "PYTHONUTF8=1" in r.stderr


def test_export_writes_to_a_device_without_force(repo_root, capsys):
    """`perception export --out /dev/stdout` was refused ('exists; pass --force'): a device or
    stdout is no file an export would replace."""
    model = repo_root / "perception" / "twin_model"
    assert main(["perception", "export", "--from-cv", "--model", str(model), "--out",
                 "/dev/null"]) == 0


def test_a_frontier_prefix_whose_partial_file_is_too_long_is_refused_before_the_sweep(
        tmp_path, capsys):
    """PREFIX.csv and .png fitted, PREFIX.partial.csv (8 bytes longer) did not: the sweep ran,
    then failed with 'File name too long'."""
    prefix = tmp_path / ("n" * 244)  # .csv: 248 bytes, .partial.csv: 256
    assert main(["reliability", "analyze", "--max-iter", "2", "--frontier", str(prefix),
                 "--frontier-alphas", "0", "--frontier-gammas", "0.9", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "partial.csv" in err and "too long" in err
    assert list(tmp_path.iterdir()) == []


def test_help_under_an_ascii_locale_escapes_what_it_cannot_encode(repo_root):
    """With UTF-8 mode off, `--help`'s γ was a UnicodeEncodeError traceback (exit 1)."""
    env = dict(os.environ, LC_ALL="C", PYTHONUTF8="0")
    env.pop("LANG", None)
    r = _python(["-m", "twin.cli", "reliability", "analyze", "--help"], repo_root,
                capture_output=True, env=env)
    assert r.returncode == 0, r.stderr
    assert b"\\u03b3" in r.stdout and b"Traceback" not in r.stderr


def test_stdout_escapes_what_its_encoding_lacks_and_keeps_undecodable_bytes():
    import codecs

    from twin.cli_common import _STDOUT_ERRORS

    text = "a\u03b3\udce4b"  # γ, then a path's undecodable byte 0xe4 (surrogateescape)
    assert codecs.encode(text, "ascii", _STDOUT_ERRORS) == b"a\\u03b3\xe4b"
    assert codecs.encode(text, "utf-8", _STDOUT_ERRORS) == b"a\xce\xb3\xe4b"


def test_a_strict_stdout_prints_a_path_that_is_no_utf8_as_its_bytes(repo_root):
    """Under a strict UTF-8 stdout (en_US.UTF-8's; C.UTF-8's is surrogateescape) printing a
    path read from a Latin-1 folder name ('\\udce4') was a UnicodeEncodeError after the work."""
    code = ("from twin.cli_common import checked_stdout\nchecked_stdout()\n"
            "print('report: lat\\udce4n/report.html \\u03b3')\n")
    env = dict(os.environ, PYTHONIOENCODING="utf-8:strict")
    r = _python(["-c", code], repo_root, capture_output=True, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "report: lat\udce4n/report.html γ\n".encode("utf-8", "surrogateescape")


def test_dev_null_is_no_standard_stream_when_they_go_there_too(repo_root):
    """Every open of /dev/null is one file: `hil run --log /dev/null >/dev/null` was refused as
    logging to its own standard output (silently under 2>/dev/null)."""
    code = ("import sys\nfrom twin.cli_common import output_stream_fd\n"
            "sys.stderr.write(repr((output_stream_fd('/dev/null'), "
            "output_stream_fd('/dev/stdout'))))\n")
    r = _python(["-c", code], repo_root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                text=True)
    assert r.stderr == "(None, 1)"
