import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from twin.cli import COMMANDS, build_parser, main

TOP = sorted({w[0] for w, _, _ in COMMANDS})


def _run(*argv):
    return subprocess.run([sys.executable, "-m", "twin.cli", *argv], capture_output=True,
                          text=True, timeout=120)


def test_help_lists_every_subcommand():
    r = _run("--help")
    assert r.returncode == 0
    for name in TOP:
        assert name in r.stdout


@pytest.mark.parametrize("words", [w for w, _, _ in COMMANDS])
def test_each_subcommand_has_help(words):
    r = _run(*words, "--help")
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def test_scenario_options_on_scenario_commands():
    parser = build_parser()
    for words in (["simulate"], ["study"]):
        sub = parser._subparsers._group_actions[0].choices[words[0]]
        opts = {o for a in sub._actions for o in a.option_strings}
        assert "--scenario" in opts and "--scenario-name" in opts


def test_emit_json_is_last_line_and_strict(capsys):
    from twin.cli_common import emit_json

    print("a readable report line")
    emit_json({"x": float("nan"), "y": [1, 2]})
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == {"x": None, "y": [1, 2]}


def test_bench_passes_arguments_and_json(monkeypatch, capsys):
    import studies.bench as pkg
    import studies.cmd_bench as cmd_bench

    seen = {}

    def fake_run_one(name, argv):
        seen["name"], seen["argv"] = name, argv
        return {"figure": 1.5}

    monkeypatch.setattr(cmd_bench, "_run_one", fake_run_one)
    assert pkg is not None
    assert main(["bench", "reliability", "--json", "--", "--beliefs", "10"]) == 0
    assert seen == {"name": "reliability", "argv": ["--beliefs", "10"]}
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == {"figure": 1.5}
    # --json after `--` is ours too (a module without its own --json would refuse it).
    assert main(["bench", "study", "--", "--trials", "5", "--json"]) == 0
    assert seen == {"name": "study", "argv": ["--trials", "5"]}
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == {"figure": 1.5}
    # `all` runs benchmarks with different options: one list for all of them is refused first
    # (it failed in the first benchmark lacking an option, after the others ran).
    seen.clear()
    assert main(["bench", "all", "--", "--beliefs", "10"]) == 2
    assert seen == {} and "bench all takes no benchmark options" in capsys.readouterr().err


@pytest.mark.parametrize("words", [["study", "--trials", "1"], ["simulate", "--offset", "0.3"],
                                   ["dataset", "generate", "--per-region", "1"],
                                   ["perception", "train", "--data", "x"]])
@pytest.mark.parametrize("seed", ["-1", str(2**63)])
def test_out_of_range_seed_is_refused_before_any_output(tmp_path, words, seed, capsys):
    # 2**63: past the stores' int64, `simulate` ran and then lost its record in a traceback.
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main([*words, "--out", str(out), "--seed", seed] if words[0] != "simulate"
             else [*words, "--seed", seed])
    assert exc.value.code == 2
    assert (f"--seed: must be an integer 0..9223372036854775807, got {seed}"
            in capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize("words", [["study"], ["perception", "evaluate", "--data", "x"],
                                   ["reliability", "analyze"], ["hil", "run"],
                                   ["calibrate", "edges"],
                                   ["dataset", "generate", "--per-region", "1", "--out", "x"]])
def test_an_unknown_option_prints_the_commands_usage(words, capsys):
    """As a malformed value does (the top parser alone would print its one-line usage)."""
    with pytest.raises(SystemExit) as exc:
        main([*words, "--bogus", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    name = " ".join(w for w in words if w.isalpha() and w != "x")
    assert f"usage: ffc-twin {name} " in err
    assert err.rstrip().endswith(f"ffc-twin {name}: error: unrecognized arguments: --bogus 1")


def test_own_warnings_print_as_one_line(tmp_path, capsys):
    from perception import data as D

    rng = np.random.default_rng(0)
    series = [rng.normal(size=(70, 3)) for _ in range(3)]
    folder = D.write_folder(tmp_path / "rec", series, [0, 1, -1])
    lines = (folder / "00001.txt").read_text().splitlines()
    lines[5] = "nan 1.0 2.0"
    (folder / "00001.txt").write_text("\n".join(lines) + "\n")
    assert main(["perception", "evaluate", "--data", str(folder)]) == 0
    err = capsys.readouterr().err
    assert "ffc-twin: warning: " in err and "repaired 1 NaN/inf sample(s)" in err
    assert "RepairWarning" not in err and "cmd_common.py" not in err


def test_evaluate_notes_sessions_the_model_never_trained_on(tmp_path, capsys):
    from perception import data as D

    rng = np.random.default_rng(1)
    names = ["240799-1.txt", "240799-2.txt", "240623-9001.txt"]
    folder = D.write_folder(tmp_path / "rec", [rng.normal(size=(68, 3)) for _ in names],
                            [0, 1, 2], names=names)
    assert main(["perception", "evaluate", "--data", str(folder), "--json"]) == 0
    out, err = capsys.readouterr()
    res = json.loads(out.strip().splitlines()[-1])
    # The default model maps five published sessions; 240799 is not one of them.
    assert res["sessions_not_trained_on"] == {"240799": 2}
    assert "note: recording session(s) 240799 (2 series) not trained on" in err
    assert res["in_training_split"] == 0 and "training split" not in err
    assert "its model card's leave-one-session-out figure" in err
    # evaluate's --json line is a counts file for the memory (its confusion): every key it
    # writes is one the loader knows (by_session and the identical-file keys were refused)
    from reliability.memory import load_counts_file

    line = tmp_path / "evaluate.json"
    line.write_text(out.strip().splitlines()[-1] + "\n")
    kind, counts = load_counts_file(line)
    assert kind == "counts" and counts.tolist() == res["confusion"]


def test_evaluate_names_sessions_a_single_scale_model_never_trained_on(tmp_path, capsys):
    """A model without session maps reads every session on its one scale; the sessions its
    split.json's training side never held are still not trained on (null: no split.json)."""
    import shutil

    from perception import data as D

    rng = np.random.default_rng(3)
    names = [f"240701-{i}.txt" for i in range(14)]
    train = D.write_folder(tmp_path / "train", [rng.normal(size=(68, 3)) for _ in names],
                           [i % 7 - 3 for i in range(14)], names=names)
    model = tmp_path / "m"
    assert main(["perception", "train", "--data", str(train), "--out", str(model), "--seed",
                 "0", "--epochs", "1", "--threads", "1", "--quiet"]) == 0
    other = D.write_folder(tmp_path / "rec", [rng.normal(size=(68, 3)) for _ in range(3)],
                           [0, 1, 2], names=["240799-1.txt", "240799-2.txt", "240701-99.txt"])
    capsys.readouterr()
    assert main(["perception", "evaluate", "--data", str(other), "--model", str(model),
                 "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out.strip().splitlines()[-1])["sessions_not_trained_on"] == {"240799": 2}
    assert ("note: recording session(s) 240799 (2 series) not trained on: not in this model's "
            "training split (split.json), read on its one scale") in err
    assert "`perception train --cv-sessions` measures by how much" in err
    bare = tmp_path / "bare"
    shutil.copytree(model, bare)
    (bare / "split.json").unlink()
    assert main(["perception", "evaluate", "--data", str(other), "--model", str(bare),
                 "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out.strip().splitlines()[-1])["sessions_not_trained_on"] is None
    assert "not trained on" not in err


def test_a_folder_named_session_trained_from_inside_its_folder_is_known(tmp_path, capsys,
                                                                        monkeypatch):
    """split.json keeps paths relative to the training's working directory: trained with
    `--data .`, the folder's session read as "not trained on" from anywhere else."""
    from perception import data as D

    rng = np.random.default_rng(4)
    rig = D.write_folder(tmp_path / "rig1", [rng.normal(size=(68, 3)) for _ in range(14)],
                         [i % 7 - 3 for i in range(14)],
                         names=[f"stroke{i}.txt" for i in range(14)])
    monkeypatch.chdir(rig)
    assert main(["perception", "train", "--data", ".", "--out", str(tmp_path / "m"), "--seed",
                 "0", "--epochs", "1", "--threads", "1", "--quiet"]) == 0
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["perception", "evaluate", "--data", "rig1", "--model", "m", "--json"]) == 0
    out, err = capsys.readouterr()
    res = json.loads(out.strip().splitlines()[-1])
    assert res["sessions_not_trained_on"] == {} and res["in_training_split"] > 0
    assert "not trained on" not in err


def test_evaluate_scores_every_listed_file_and_names_each_sessions_map(tmp_path, capsys):
    """A measurer's n is the index's line count: a file repeating another's values is scored
    (and reported), `--deduplicate` counts it once; each session says which labels it was read
    in and whether a file name or the folder named it (a folder named for a training session
    puts its series on that session's map)."""
    from perception import data as D

    rng = np.random.default_rng(2)
    series = [rng.normal(size=(68, 3)) for _ in range(3)]
    names = ["240799-1.txt", "240623-9001.txt", "other.txt", "copy.txt"]
    folder = D.write_folder(tmp_path / "240624", series + [series[0]], [0, 1, 2, -1],
                            names=names)
    assert main(["perception", "evaluate", "--data", str(folder), "--json"]) == 0
    out, err = capsys.readouterr()
    res = json.loads(out.strip().splitlines()[-1])
    assert res["n"] == 4 and sum(map(sum, res["confusion"])) == 4
    assert res["identical_files"] == 1 and res["duplicates_dropped"] == 0
    assert "identical series: 1 file(s) repeat the values of another listed file" in out
    assert "identical values, two labels: " in out and "copy.txt (-1)" in out
    ((f, lab, g, other),) = res["identical_label_conflicts"]
    assert (f.endswith("copy.txt"), lab, g.endswith("240799-1.txt"), other) == (True, -1, True, 0)
    by = res["by_session"]
    assert {k: (v["n"], v["map"], v["named_by"]) for k, v in by.items()} == {
        "240623": (1, "own", ["file name"]), "240624": (2, "own", ["folder"]),
        "240799": (1, "anchor", ["file name"])}
    assert "240624 " in out and "(2, own, by folder)" in out and "(1, anchor)" in out
    assert res["sessions_not_trained_on"] == {"240799": 1}
    assert "else the folder's name" in err
    assert main(["perception", "evaluate", "--data", str(folder), "--json",
                 "--deduplicate"]) == 2
    assert "copy.txt: labelled -1, but its values are identical to" in capsys.readouterr().err
    D.write_folder(tmp_path / "same", series + [series[0]], [0, 1, 2, 0], names=names)
    assert main(["perception", "evaluate", "--data", str(tmp_path / "same"), "--json",
                 "--deduplicate"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["n"] == 3 and res["duplicates_dropped"] == 1 and res["identical_files"] == 0


def test_evaluate_help_states_how_a_session_is_named(capsys):
    with pytest.raises(SystemExit):
        main(["perception", "evaluate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "the YYMMDD of a `YYMMDD-N.txt` file name, else the name of the folder" in text


def test_a_file_in_the_working_folder_is_named_for_that_folder(tmp_path, monkeypatch):
    from perception import data as D

    monkeypatch.chdir(tmp_path)
    assert D.session_of("x.txt") == tmp_path.name and D.session_named_by("x.txt") == "folder"
    assert D.session_of("240623-5.txt") == "240623"
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path / "sub")
    assert D.session_of("../x.txt") == tmp_path.name
    assert D.session_of("a/../x.txt") == "sub"
    assert D.session_named_by("sub/240623-5.txt") == "file name"


def _documented_commands():
    """Every `ffc-twin ...` command in the project's fenced code blocks and scenario comments,
    as (where, words): the examples a user copies must parse."""
    import re
    import shlex
    from pathlib import Path

    from conftest import source_files

    repo = Path(__file__).resolve().parents[1]
    # the tracked ones (an unpacked sdist's, where there is no git: `git ls-files` stopped the
    # suite's collection there)
    tracked = source_files(repo, "*.md", "studies/scenarios/*.yaml", untracked=False)
    found = []
    for rel in tracked:
        text = (repo / rel).read_text()
        if rel.endswith(".md"):
            blocks = [(m.start(), m.group(1)) for m in re.finditer(r"```[a-z]*\n(.*?)```", text,
                                                                   re.S)]
        else:
            blocks = [(0, "\n".join(line.lstrip("# ") for line in text.splitlines()))]
        for start, block in blocks:
            first = text[:start].count("\n") + 2
            for k, line in enumerate(block.splitlines()):
                for part in re.split(r"&&|;", line):
                    part = part.split(" #")[0].strip().rstrip("&").strip()
                    if part.startswith("ffc-twin ") and "..." not in part:
                        found.append((f"{rel}:{first + k}", shlex.split(part)[1:]))
    return found


@pytest.mark.parametrize("where, words", _documented_commands(), ids=lambda v: str(v)[:60])
def test_documented_commands_parse(where, words):
    try:
        build_parser().parse_args(words)
    except SystemExit as e:
        pytest.fail(f"{where}: `ffc-twin {' '.join(words)}` does not parse (exit {e.code})")


@pytest.mark.parametrize("words", [["perception", "train", "--data", "x"],
                                   ["dataset", "generate", "--per-region", "1"],
                                   ["calibrate", "fit", "--data", "x"], ["study"]])
def test_out_that_is_a_file_is_refused_before_any_work(tmp_path, words, capsys):
    afile = tmp_path / "results"
    afile.write_text("not a folder")
    with pytest.raises(SystemExit) as exc:
        main([*words, "--out", str(afile)])
    assert exc.value.code == 2
    assert f"--out: {afile} is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("words", [["perception", "export", "--from-cv"],
                                   ["reliability", "replay", "--log", "x.csv"]])
def test_out_file_that_is_a_folder_is_refused(tmp_path, words, capsys):
    with pytest.raises(SystemExit):
        main([*words, "--out", str(tmp_path)])
    assert f"--out: {tmp_path} is a folder, not a file" in capsys.readouterr().err


@pytest.mark.parametrize("words,option", [
    (["study"], "--out"), (["perception", "train", "--data", "x"], "--out"),
    (["perception", "export", "--data", "x"], "--out"),
    (["perception", "evaluate", "--data", "x"], "--heatmap"),
    (["reliability", "analyze"], "--frontier"), (["reliability", "replay", "--log", "x"], "--out"),
    (["dataset", "generate", "--per-region", "1"], "--out"), (["calibrate", "edges"], "--write"),
    (["hil", "run"], "--log"), (["hil", "emulator"], "--ready-file"),
    (["hil", "emulator"], "--journal"), (["simulate", "--offset", "0"], "--record"),
    (["view"], "--record")])
def test_outputs_under_a_file_are_refused_before_any_work(tmp_path, words, option, capsys):
    afile = tmp_path / "plain"
    afile.write_text("a file, not a folder")
    target = afile / "sub" / "out.png"
    with pytest.raises(SystemExit) as exc:
        main([*words, option, str(target)])
    assert exc.value.code == 2
    assert f"{target}: {afile} is a file, not a folder" in capsys.readouterr().err


def test_heatmap_needs_an_image_name_and_replay_log_a_file(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["perception", "evaluate", "--data", "x", "--heatmap", str(tmp_path / "h.txt")])
    assert "not an image file name" in capsys.readouterr().err
    assert main(["reliability", "replay", "--log", str(tmp_path), "--out",
                 str(tmp_path / "r.csv")]) == 2
    assert "is a folder, not a log file" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["hil", "emulator", "--port", "70000"], "--port: must be a TCP port 0..65535"),
    (["hil", "emulator", "--offset", "nan"], "--offset: must be a finite number"),
    (["hil", "emulator", "--speed", "0"], "--speed: must be a finite number > 0"),
    (["hil", "emulator", "--rate", "-1"], "--rate: must be a finite number >= 0"),
    (["hil", "emulator", "--fault-stroke", "0"], "--fault-stroke: must be an integer >= 1"),
    (["hil", "emulator", "--max-seconds", "-1"], "--max-seconds: must be a finite number >= 0"),
    (["hil", "run", "--arm-port", "0"], "--arm-port: must be a TCP port 1..65535"),
])
def test_hil_numeric_options_are_checked(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc (a folder "
                    "no one can write in, root included)")
@pytest.mark.parametrize("argv", [
    ["dataset", "generate", "--per-region", "1", "--out", "/proc/ffc-twin-test/ds"],
    ["perception", "export", "--from-cv", "--out", "/proc/ffc-twin-test.json"],
    ["calibrate", "edges", "--write", "/proc/ffc-twin-test.yaml"],
    ["study", "--out", "/proc/ffc-twin-test"],
])
def test_an_output_that_cannot_be_written_is_refused_before_the_work(argv, capsys):
    """A read-only mount or /proc once failed with a traceback after the work (the generated
    series, the fit or the bisection lost)."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and "cannot write in /proc" in capsys.readouterr().err


def test_the_write_probe_leaves_pipes_terminals_and_files_alone(tmp_path):
    """The probe once opened an existing output read-write: /dev/stdout and FIFOs were refused
    ("not seekable"), and a reader waiting on a FIFO saw an end of file."""
    from twin.cli_common import out_dir_type, out_file_type

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert out_file_type(str(fifo)) == str(fifo)  # returns at once: never opened
    assert out_file_type("/dev/stdout") == "/dev/stdout"
    f = tmp_path / "kept.json"
    f.write_text("{}")
    assert out_file_type(str(f)) == str(f) and f.read_text() == "{}"
    assert out_file_type(str(tmp_path / "new" / "deeper.json"))  # folders made later
    assert out_dir_type("rel/out") == "rel/out" and out_dir_type(".") == "."
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ffc-twin-probe")]


def test_an_unreadable_input_is_an_error_not_a_traceback(tmp_path, capsys):
    f = tmp_path / "noperm.json"
    f.write_text("{}")
    f.chmod(0)
    if os.access(f, os.R_OK):  # root reads it anyway: stand in with a folder for a file
        f = tmp_path
    assert main(["reliability", "analyze", "--counts", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ffc-twin: error: ") and "Traceback" not in err


_IMPORT_SCRIPT = """
import os, signal, sys, time
sys.path.insert(0, {folder!r})
from twin.cli import _Interrupts
from twin.cli_common import interrupts_held
h = _Interrupts(os.getpid())
signal.signal(signal.SIGTERM, h.handle)  # SIGALRM's retry: installed by the handler itself
try:
    import slowmod
    with interrupts_held():  # a block that must not be cut in two
        time.sleep(0.2)
        print("block done")
    time.sleep(5)
    print("not interrupted")
except KeyboardInterrupt as e:
    print(type(e).__name__, getattr(sys.modules.get("slowmod"), "DONE", False))
    # nothing left armed: a retry after the exit began is SIGALRM's default (killed, -14)
    print("timer", signal.getitimer(signal.ITIMER_REAL)[0])
"""


@pytest.mark.parametrize("signals, expected", [
    (1, ["block done", "Terminated True", "timer 0.0"]),  # held until the import is done,
    (2, ["Terminated False", "timer 0.0"]),  # then the block's; asked twice: import stopped
])
def test_an_interrupt_during_an_import_waits_for_the_import(tmp_path, signals, expected):
    """Raised inside a compiled module's initialisation (pydrake, torch), a Ctrl-C or SIGTERM
    came out as ImportError (a traceback, exit 1) or was swallowed by a library's optional-
    import guard; held until the import is done, it ends the command as usual, and respects
    a block that holds interrupts. A second one stops even an import that hangs."""
    (tmp_path / "slowmod.py").write_text(
        "import os, signal, time\n"
        + f"for _ in range({signals}):\n"
        + "    os.kill(os.getpid(), signal.SIGTERM)\n"
        + "    time.sleep(0.1)\n"
        + "time.sleep(0.3)\n"
        + "DONE = True\n")
    out = subprocess.run([sys.executable, "-c", _IMPORT_SCRIPT.format(folder=str(tmp_path))],
                         capture_output=True, text=True, timeout=60)
    assert out.stdout.split("\n")[:-1] == expected, out.stderr
    assert out.returncode == 0, out.stderr


def test_sigterm_handler_interrupts_the_command_but_kills_a_forked_worker():
    """A multiprocessing worker forked from a running command inherits its SIGTERM handler;
    it must die on SIGTERM (Pool.terminate) instead of raising KeyboardInterrupt."""
    import os
    import signal
    import time

    from twin.cli import sigterm_handler

    handler = sigterm_handler(os.getpid())
    with pytest.raises(KeyboardInterrupt):
        handler(signal.SIGTERM, None)
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        child = os.fork()
        if child == 0:  # the worker: wait to be terminated
            time.sleep(30)
            os._exit(0)
        time.sleep(0.2)
        os.kill(child, signal.SIGTERM)
        _, status = os.waitpid(child, 0)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGTERM


@pytest.mark.parametrize("signame, rc, line", [("SIGTERM", 143, "terminated (SIGTERM)"),
                                                ("SIGINT", 130, "interrupted")])
def test_an_interrupt_a_library_reraises_as_a_plain_keyboardinterrupt_keeps_its_signal(
        monkeypatch, capsys, signame, rc, line):
    """Ray's compiled ray.wait turns the Terminated a SIGTERM raised inside it into a plain
    KeyboardInterrupt: a Ray study stopped by SIGTERM exited 130, 'interrupted'. The signal
    the handler raised last decides."""
    import os
    import signal
    import time

    import reliability.cmd_analyze
    from twin import cli

    def run(args):
        try:
            os.kill(os.getpid(), getattr(signal, signame))
            time.sleep(5)
        except KeyboardInterrupt:
            raise KeyboardInterrupt from None  # (what the compiled wait raises instead)
        return 0

    monkeypatch.setattr(reliability.cmd_analyze, "run", run)
    assert cli.main(["reliability", "analyze"]) == rc
    assert capsys.readouterr().err == f"ffc-twin: {line}\n"


@pytest.mark.parametrize("signame, rc, line", [("SIGTERM", 143, "terminated (SIGTERM)"),
                                                ("SIGINT", 130, "interrupted")])
def test_an_interrupt_while_the_parser_is_built_is_the_usual_exit(monkeypatch, capsys,
                                                                  signame, rc, line):
    """A SIGTERM in a command's first ~0.3 s (the subcommands' imports of build_parser, before
    the command's handlers exist) killed the process (-15, no message); Ctrl-C there was 130."""
    import os
    import signal

    from twin import cli

    built = cli.build_parser

    def build():
        os.kill(os.getpid(), getattr(signal, signame))
        return built()

    class Killed(Exception):
        pass

    def killed(signum, frame):  # (SIGTERM's default here would end the test run itself)
        raise Killed()

    monkeypatch.setattr(cli, "build_parser", build)
    outer = signal.signal(signal.SIGTERM, killed)
    try:
        assert cli.main(["reliability", "analyze"]) == rc
        assert signal.getsignal(signal.SIGTERM) is killed  # (put back)
    finally:
        signal.signal(signal.SIGTERM, outer)
    assert capsys.readouterr().err == f"ffc-twin: {line}\n"


def test_a_closed_stdout_pipe_ends_quietly_with_128_plus_sigpipe(tmp_path):
    """`ffc-twin ... | head` ended in a BrokenPipeError traceback once the reader left."""
    import subprocess
    import sys

    script = tmp_path / "pipe.py"
    # A command whose output outruns a reader that has gone: every write after it fails.
    script.write_text(
        "import sys\n"
        "from twin import cli\n"
        "def flood(args):\n"
        "    for _ in range(100000):\n"
        "        print('x' * 80)\n"
        "args = cli.build_parser().parse_args(['reliability', 'analyze'])\n"
        "args.func = flood\n"
        "sys.exit(cli._run(args))\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.readline()
    proc.stdout.close()  # the reader goes, as `head -1` does
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 141, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_a_ctrl_c_while_the_commands_load_is_the_usual_line(monkeypatch, capsys):
    """Before the handlers exist, building the parser imports every subcommand (~0.5 s): a
    Ctrl-C there printed a traceback instead of `ffc-twin: interrupted`, exit 130."""
    from twin import cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["study", "--help"]) == 130
    assert capsys.readouterr().err == "ffc-twin: interrupted\n"


def test_pydrakes_failure_under_a_non_utf8_locale_says_what_to_set(monkeypatch, capsys):
    """Under an ISO-8859-1 locale pydrake's import fails with a bare 'initialization failed'
    (a traceback); the command now says the locale is the cause and what to set."""
    import locale

    import twin.cmd_simulate

    def fails(args):
        raise ImportError("initialization failed")

    monkeypatch.setattr(twin.cmd_simulate, "run", fails)
    monkeypatch.setattr(locale, "getpreferredencoding", lambda do_setlocale=True: "ISO-8859-1")
    assert main(["simulate", "--offset", "0.9"]) == 2
    err = capsys.readouterr().err
    assert "initialization failed: this locale's encoding is ISO-8859-1" in err
    assert "PYTHONUTF8=1" in err
    monkeypatch.setattr(locale, "getpreferredencoding", lambda do_setlocale=True: "UTF-8")
    with pytest.raises(ImportError):  # under UTF-8 an ImportError is a real one: not hidden
        main(["simulate", "--offset", "0.9"])

    def missing(args):
        import ffc_twin_no_such_module  # noqa: F401

    monkeypatch.setattr(locale, "getpreferredencoding", lambda do_setlocale=True: "ISO-8859-1")
    monkeypatch.setattr(twin.cmd_simulate, "run", missing)
    with pytest.raises(ModuleNotFoundError):  # not Drake's locale trouble: as it is
        main(["simulate", "--offset", "0.9"])


@pytest.mark.parametrize("field", ["perception:\n    model_dir", "memory:\n    counts_file"])
def test_a_tilde_path_in_a_scenario_says_it_is_not_expanded(tmp_path, capsys, field):
    """`model_dir: ~/models/x` was 'not found (a relative path, read from the working
    directory)' or, for counts_file, named nothing of where it was looked for."""
    sc = tmp_path / "tilde.yaml"
    sc.write_text(f"Default:\n  {field}: ~/ffc-twin-no-such/x\n")
    assert main(["simulate", "--offset", "0.9", "--scenario", str(sc)]) == 2
    err = capsys.readouterr().err
    assert "~/ffc-twin-no-such/x" in err and "'~' is not expanded" in err, err


def test_a_deleted_working_directory_is_one_line(tmp_path):
    """In a folder deleted since the shell entered it, torch's MKL aborted the import
    ('Intel oneMKL FATAL ERROR: Cannot load libtorch_cpu.so'), naming nothing of the cause."""
    gone = tmp_path / "gone"
    gone.mkdir()
    script = (f"import os, sys; sys.path.insert(0, {str(Path(__file__).parents[1])!r}); "
              f"os.chdir({str(gone)!r}); os.rmdir({str(gone)!r}); "
              "from twin.cli import main; sys.exit(main(['reliability', 'analyze']))")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2, out.stderr
    assert "the working directory no longer exists" in out.stderr


def test_out_of_memory_is_one_line(monkeypatch, capsys):
    import twin.cmd_simulate

    def fails(args):
        raise MemoryError("Unable to allocate 8.00 GiB for an array with shape (1000000, 1000)")

    monkeypatch.setattr(twin.cmd_simulate, "run", fails)
    assert main(["simulate", "--offset", "0.9"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("ffc-twin: error: out of memory (Unable to allocate 8.00 GiB")
    assert "Traceback" not in err


def test_the_program_ignores_ctrl_c_while_the_interpreter_shuts_down():
    """A second Ctrl-C landing in torch's exit hooks, after the command's result and message,
    printed 'Exception ignored in atexit callback' and a traceback: the program (console
    script, `python -m twin.cli`) ignores SIGINT once `main` returned."""
    script = ("import signal, sys, twin.cli as c; c.main = lambda: 0; rc = c.console_main(); "
              "print(rc, signal.getsignal(signal.SIGINT) is signal.SIG_IGN, "
              "signal.getsignal(signal.SIGTERM) is signal.SIG_IGN)")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).parents[1])
    assert out.stdout.split() == ["0", "True", "True"], out.stderr
    toml = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    assert 'ffc-twin = "twin.cli:console_main"' in toml


def test_only_a_leading_tilde_gets_the_not_expanded_note(tmp_path, monkeypatch):
    """`/tmp/~pub` (absolute) and `x/~y` were told '~' is not expanded and that they were read
    from the working directory: only a relative path's first component is a shell's `~`."""
    from perception.data import path_note

    monkeypatch.chdir(tmp_path)
    assert "'~' is not expanded" in path_note("~/data")
    assert "'~' is not expanded" in path_note("~user/data")
    assert path_note(tmp_path / "~pub") == ""
    assert path_note("x/~y") == f" (a relative path, read from the working directory {tmp_path})"


@pytest.mark.parametrize("argv", [
    ["simulate", "--offset", "1", "--scenario", "~/ffc-twin-no-such.yaml"],
    ["reliability", "replay", "--log", "~/ffc-twin-no-such.csv", "--out", "{tmp}/r.csv"],
    ["study", "--perception", "matrix", "--trials", "1", "--out", "{tmp}/s",
     "--counts", "~/ffc-twin-no-such.json"],
    ["reliability", "analyze", "--counts", "~/ffc-twin-no-such.json"],
    ["study", "--sensor", "bank:~/ffc-twin-no-such", "--trials", "1", "--out", "{tmp}/b"],
])
def test_a_missing_scenario_log_or_counts_file_with_a_tilde_says_so(argv, tmp_path, capsys):
    """The model, data and bank folders said '~' is not expanded; these files did not."""
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as e:  # (an argparse refusal would be another defect: shown below)
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and "'~' is not expanded" in err, err


@pytest.fixture
def caller_threads():
    """torch on 3 threads, a count no command sets (theirs: --threads, default 1), for the
    test; the process's own count back after it."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(3)
    yield 3
    torch.set_num_threads(before)


@pytest.mark.parametrize("words", [["perception", "evaluate"], ["perception", "export"],
                                   ["perception", "train"]])
def test_a_refused_perception_command_leaves_the_callers_torch_threads(words, tmp_path, capsys,
                                                                        caller_threads):
    """Run in process (a notebook's `main([...])`, the tests), a command refused for its --data
    left torch on its own thread count: every later computation of the process ran on it."""
    import torch

    out = ["--out", str(tmp_path / ("m" if words[1] == "train" else "p.json"))]
    rc = main([*words, "--data", str(tmp_path / "none"), *(out if words[1] != "evaluate" else [])])
    assert rc == 2 and "data folder not found" in capsys.readouterr().err
    assert torch.get_num_threads() == caller_threads


def test_an_evaluation_leaves_the_callers_torch_threads(tmp_path, capsys, caller_threads):
    import torch

    from perception import data as D

    rng = np.random.default_rng(0)
    folder = D.write_folder(tmp_path / "rec", [rng.normal(size=(70, 3)) for _ in range(3)],
                            [0, 1, -1])
    assert main(["perception", "evaluate", "--data", str(folder), "--threads", "2"]) == 0
    assert "3 series" in capsys.readouterr().out
    assert torch.get_num_threads() == caller_threads


def test_training_defaults_to_one_torch_thread():
    # The shipped models' thread count: the same command gives the same weights on any machine.
    args = build_parser().parse_args(["perception", "train", "--data", "d", "--out", "m"])
    assert args.threads == 1


def test_one_scenario_record_for_every_output(tmp_path, monkeypatch):
    """training.json, `simulate --json` and `hil run --json` record the scenario they loaded
    by one helper (twin.provenance.scenario_record): {file, name, sha256}, the file absolute
    however given, the packaged default.yaml's sha256 where no file was given, None for a file
    that can no longer be read (training's was relative and named, simulate's absolute with
    `scenario_name` and no sha256)."""
    import hashlib

    from twin.provenance import scenario_record
    from twin.scenario import default_scenario_file

    (tmp_path / "hil.yaml").write_text("Hil: {}\n")
    monkeypatch.chdir(tmp_path)
    assert scenario_record("hil.yaml", "Hil") == {
        "file": str((tmp_path / "hil.yaml").resolve()), "name": "Hil",
        "sha256": hashlib.sha256(b"Hil: {}\n").hexdigest()}
    packaged = hashlib.sha256(default_scenario_file().read_bytes()).hexdigest()
    assert scenario_record(None, None) == {"file": None, "name": "Default", "sha256": packaged}
    assert scenario_record("gone.yaml", None) == {"file": str(tmp_path.resolve() / "gone.yaml"),
                                                  "name": "Default", "sha256": None}


def test_the_meshcat_prompt_goes_to_stderr_and_waits_only_where_it_is_seen(monkeypatch,
                                                                           capsys):
    """`simulate --meshcat --json` from a terminal wrote 'meshcat: press Enter to exit' on
    stdout (input()), after the JSON line that must come last; with stderr sent away (`2>
    /dev/null`) it waited for an Enter nobody was asked for. The prompt is on stderr, and
    the command waits only where stdin and stderr are terminals."""
    import io

    import twin.episode
    import twin.meshcat_viz

    pytest.importorskip("pydrake")

    class FakeMeshcat:
        def web_url(self):
            return "http://127.0.0.1:7000"

    real, episodes = twin.episode.run_episode, []

    def episode(scenario, offset, seed, variant, meshcat=None):  # (the viewer left out)
        if not episodes:
            episodes.append(real(scenario, offset, seed, variant))
        return episodes[0]

    class Terminal(io.StringIO):
        def isatty(self):
            return True

        def readline(self, *a):
            reads.append(1)
            return "\n"

    monkeypatch.setattr(twin.meshcat_viz, "StartMeshcat", lambda host: FakeMeshcat())
    monkeypatch.setattr(twin.episode, "run_episode", episode)
    monkeypatch.setattr(sys, "stdin", Terminal())
    for stderr_tty in (True, False):
        reads = []
        monkeypatch.setattr(sys.stderr, "isatty", lambda tty=stderr_tty: tty)
        assert main(["simulate", "--offset", "0.9", "--meshcat", "--json"]) == 0
        cap = capsys.readouterr()
        record = json.loads(cap.out.strip().splitlines()[-1])  # the last stdout line
        assert record["outcome"] == "correct_stop" and "press Enter" not in cap.out
        assert ("meshcat: press Enter to exit " in cap.err) == stderr_tty, cap.err
        assert reads == ([1] if stderr_tty else [])


def test_simulate_and_hil_run_warn_of_the_pz_s_only_where_a_memory_reads_it(tmp_path,
                                                                           capsys, repo_root):
    """A counts file counted on the model's training series (`in_training_split` > 0) is
    warned of where the memory takes it; `simulate --no-memory` (its --json: counts_file
    null, "memory p(z|s): not used") and `hil run --no-memory` read none, and warned of it
    all the same."""
    files = {}
    for model in ("twin_model", "default_model"):  # (simulate's strokes, the rig's)
        doc = json.loads((repo_root / f"perception/{model}/perception_matrix.json").read_text())
        files[model] = tmp_path / f"{model}.json"
        files[model].write_text(json.dumps(dict(doc, in_training_split=doc["n_series"] - 1)))
    scenarios = {}
    for model, f in files.items():
        scenarios[model] = tmp_path / f"{model}.yaml"
        scenarios[model].write_text(f"Default:\n  memory: {{counts_file: '{f}'}}\n")
    said = "the p(z|s) counted"
    warnings.simplefilter("always")  # (a warning said once is not said again in one process)
    for no_memory in (["--no-memory"], []):
        rc = main(["simulate", "--offset", "0.1", "--seed", "1", "--json", "--scenario",
                   str(scenarios["twin_model"]), *no_memory])
        out, err = capsys.readouterr()
        assert rc == 0, err
        record = json.loads(out.strip().splitlines()[-1])
        if no_memory:
            assert record["counts_file"] is None and "memory p(z|s): not used" in out
            assert said not in err, err
        else:
            assert record["counts_file"] == str(files["twin_model"])
            assert f"ffc-twin: warning: {files['twin_model']}: {said} " in err, err
        # (the rig's run: its perception and p(z|s) picked before the sensor, which fails)
        rc = main(["hil", "run", "--sensor-device", "/dev/null", "--scenario",
                   str(scenarios["default_model"]), *no_memory])
        err = capsys.readouterr().err
        assert rc == 1 and "SENSOR_LINK" in err, err
        assert (f"ffc-twin: warning: {files['default_model']}: {said} " in err) is not \
            bool(no_memory), err
