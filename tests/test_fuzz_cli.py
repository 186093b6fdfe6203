"""User errors the QA fuzzing found escaping as tracebacks: an OSError about a path (a name over
255 bytes), a scenario nested thousands of levels deep, a bank meta.csv that is not UTF-8 text
or writes its offsets as float() alone reads them."""

import errno
import os

import pytest

from studies.bank import BankError, _read_meta
from twin.cli import main

LONG = "a" * 300  # one path component over NAME_MAX (255)


@pytest.mark.parametrize("argv", [
    ["perception", "evaluate", "--data", LONG],
    ["reliability", "analyze", "--counts", LONG],
    ["reliability", "replay", "--log", LONG, "--out", "x.csv"],
    ["simulate", "--scenario", LONG, "--offset", "0"],
])
def test_a_file_name_too_long_is_a_user_error(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"ffc-twin: error: {LONG}: {os.strerror(errno.ENAMETOOLONG)}" in err
    assert not list(tmp_path.iterdir())  # nothing written


def test_an_oserror_with_its_path_from_any_reader_is_a_user_error(monkeypatch, capsys):
    import reliability.cmd_analyze as cmd

    def fail(args):
        raise OSError(errno.ELOOP, "Too many levels of symbolic links", "/x/loop")

    monkeypatch.setattr(cmd, "run", fail)
    assert main(["reliability", "analyze"]) == 2
    assert "ffc-twin: error: /x/loop: Too many levels of symbolic links" in \
        capsys.readouterr().err

    def bug(args):
        raise OSError("an OSError about no path is no user error")

    monkeypatch.setattr(cmd, "run", bug)
    with pytest.raises(OSError, match="about no path"):
        main(["reliability", "analyze"])


def test_a_scenario_nested_too_deeply_names_the_file(tmp_path, capsys):
    deep = tmp_path / "deep.yaml"
    deep.write_text("Default:\n  a: " + "[" * 3000 + "]" * 3000 + "\n")
    assert main(["simulate", "--scenario", str(deep), "--offset", "0"]) == 2
    assert f"ffc-twin: error: {deep}: nested too deeply" in capsys.readouterr().err


@pytest.mark.parametrize("raw, line", [(b"file,offset_mm\na.txt,0.1\nb\xe9.txt,0.2\n", 3),
                                       (b"file,offset_mm\ra.txt,0.1\rb\xe9.txt,0.2\r", 3),
                                       ("file,offset_mm\n".encode("utf-16"), 1)])
def test_bank_meta_that_is_not_utf8_names_file_and_line(tmp_path, raw, line):
    (tmp_path / "meta.csv").write_bytes(raw)
    with pytest.raises(BankError, match=rf"meta\.csv:{line}: not UTF-8 text"):
        _read_meta(tmp_path)


def test_bank_meta_reads_as_before(tmp_path):
    (tmp_path / "meta.csv").write_bytes(b"\xef\xbb\xbf# offsets\r\nfile,offset_mm\r\n"
                                        b"a.txt,0.1\r\n\r\nb.txt,-2e-1\r\n")
    assert _read_meta(tmp_path) == {"a.txt": 0.1, "b.txt": -0.2}


@pytest.mark.parametrize("text", ["0_1", "\uff10.1", "1_0e-1"])
def test_bank_meta_offsets_use_the_series_loaders_number_syntax(tmp_path, text):
    (tmp_path / "meta.csv").write_text(f"file,offset_mm\na.txt,0.1\nb.txt,{text}\n",
                                       encoding="utf-8")
    with pytest.raises(BankError, match=rf"meta\.csv:3: offset_mm {text!r} is not a number"):
        _read_meta(tmp_path)
