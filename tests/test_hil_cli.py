"""`ffc-twin simulate` and `ffc-twin hil run|emulator` from the command line."""

import hashlib
import json
import subprocess
import sys
import time

import pytest

from twin.cli import main


def test_simulate_refuses_offsets_outside_the_workspace(capsys):
    assert main(["simulate", "--offset", "99"]) == 2
    assert "outside the lateral workspace" in capsys.readouterr().err


@pytest.mark.slow
def test_simulate_notes_an_offset_beyond_the_regions(capsys):
    rc = main(["simulate", "--offset", "3.5", "--seed", "0", "--json"])
    out, err = capsys.readouterr()
    assert "note: --offset 3.5 mm is beyond the 7 regions [-1.92, 1.92] mm" in err
    # ... and a --json consumer, who reads no stderr, gets it with the record.
    record = json.loads(out.strip().splitlines()[-1])
    (note,) = record["notes"]
    # README: a false stop is an episode outcome, not a failure: exit 0
    assert (record["outcome"], rc) == ("false_stop", 0)
    assert note.startswith("--offset 3.5 mm is beyond the 7 regions")


def test_simulate_notes_strokes_whose_label_the_physics_contradicts(tmp_path, capsys):
    """A stiff socket blocks a stroke labelled M: the outcome (by the label) read "correct
    stop" and nothing said the physics disagreed, which a physics study does say (the same
    check, `StudyStore.truth_disagreements`). The default scenario gets no such note."""
    sc = tmp_path / "stiff.yaml"
    sc.write_text("Default:\n  socket: {contact_modulus: 1.0e+6}\n")
    rc = main(["simulate", "--scenario", str(sc), "--offset", "0.9", "--json"])
    out, err = capsys.readouterr()
    record = json.loads(out.strip().splitlines()[-1])
    last = record["iterations"][-1]
    assert (last["true_status"], last["inserted"]) == (0, 0)  # M, but blocked
    assert record["outcome"] == "correct_stop" and rc == 0  # classify_outcome: the label's
    assert "note: truth: 1 of 2 strokes farther than 0.01 mm from the edges have a label " \
        "the physics contradicts" in err and "the outcome (correct stop) is the label's" in err
    (note,) = record["notes"]
    assert note.startswith("truth: 1 of 2 strokes") and "calibrate edges --write" in note
    assert main(["simulate", "--offset", "0.9", "--json"]) == 0
    out, err = capsys.readouterr()
    assert "truth:" not in err and "notes" not in json.loads(out.strip().splitlines()[-1])


def test_simulate_exits_1_on_a_fault(tmp_path, capsys):
    """README: exit 1 means the command ran and its result failed, `simulate` on a fault; no
    test looked at the code (a `return 0` passed them all). A threshold no simulated stroke
    reaches makes the first stroke "not perceived"."""
    sc = tmp_path / "deaf.yaml"
    sc.write_text("Default:\n  hardware: {min_stroke_peak_counts: 1.0e+6}\n")
    rc = main(["simulate", "--scenario", str(sc), "--offset", "0.1", "--seed", "1", "--json"])
    out = capsys.readouterr().out
    record = json.loads(out.strip().splitlines()[-1])
    assert (record["outcome"], record["insertions"], rc) == ("fault", 0, 1), record
    assert "stroke not perceived" in record["fault"] and "min_stroke_peak_counts" in record["fault"]
    assert "outcome: FAULT after 0 insertion(s)" in out


def test_simulate_requires_an_offset(capsys):
    with pytest.raises(SystemExit) as e:
        main(["simulate"])
    assert e.value.code == 2 and "--offset" in capsys.readouterr().err


def test_hil_run_names_a_missing_emulator_info_file(tmp_path, capsys):
    assert main(["hil", "run", "--emulator-info", str(tmp_path / "none.json")]) == 2
    assert "none.json" in capsys.readouterr().err


def test_hil_run_checks_a_ready_files_host_like_the_scenarios(tmp_path, capsys):
    """Loopback only, unless hardware.allow_remote: a ready file's host is no way around it."""
    ready = tmp_path / "ready.json"
    ready.write_text(json.dumps({"serial": "/dev/null", "arm_port": 30010, "host": "192.0.2.1"}))
    assert main(["hil", "run", "--emulator-info", str(ready)]) == 2
    err = capsys.readouterr().err
    assert "hardware.arm_host" in err and "192.0.2.1" in err and "--emulator-info" in err


def test_hil_run_leaves_the_log_and_its_folder_to_the_episode(tmp_path, monkeypatch, capsys):
    """The CLI only checks the log can be written; the episode makes its folders and the file
    when it starts (a run refused before once left an empty log and folders:
    tests/test_hil_safety.py)."""
    from reliability.records import EpisodeRecord
    from twin import episode

    seen = {}

    def fake_episode(scenario, variant, **_):
        seen["log_folder_made"] = (tmp_path / "new" / "deeper").exists()
        seen["log_file"] = scenario.hardware.log_file
        return EpisodeRecord(variant=variant, initial_offset_mm=float("nan"), seed=0,
                             outcome="fault", insertions=0, fault="no arm here")

    monkeypatch.setattr(episode, "run_hardware_episode", fake_episode)
    log = str(tmp_path / "new" / "deeper" / "log.jsonl")
    rc = main(["hil", "run", "--sensor-device", "/dev/null", "--log", log])
    assert rc == 1 and seen == {"log_folder_made": False, "log_file": log}
    assert "no arm here" in capsys.readouterr().err


def test_hil_emulator_names_a_bad_replay_folder(tmp_path, capsys):
    assert main(["hil", "emulator", "--data", str(tmp_path), "--port", "0", "--serial-link",
                 "", "--max-seconds", "1"]) == 2
    assert "index.txt: file not found" in capsys.readouterr().err


def test_hil_emulator_says_where_a_relative_replay_folder_led(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["hil", "emulator", "--data", "../no/such/offset_sweep", "--port", "0",
                 "--serial-link", "", "--max-seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert "../no/such/offset_sweep: data folder not found" in err
    assert f"working directory {tmp_path}" in err


def test_hil_emulator_replay_folder_errors_name_file_and_line(tmp_path, capsys):
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "index.txt").write_text("a.txt 0\r\n")
    (folder / "a.txt").write_text("1 2 3\r\n4 x 6\r\n")
    assert main(["hil", "emulator", "--data", str(folder), "--port", "0", "--serial-link", "",
                 "--max-seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert "a.txt:2" in err and "'x'" in err


@pytest.mark.slow
def test_hil_run_cli_against_the_replay_emulator(tmp_path, published_data):
    from twin.hil_emulator import EmulatorProcess

    # The emulator streams at 300 Hz, not sensor.sample_rate's 45: no rate check.
    scenario = tmp_path / "fast.yaml"
    scenario.write_text("Default:\n  hardware:\n    min_sample_fraction: 0.0\n")
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "0.6",
                          "--rate", "300", "--speed", "5", "--port", "0", "--serial-link", ""],
                         tmp_path) as emu:
        out = subprocess.run(
            [sys.executable, "-m", "twin.cli", "hil", "run", "--emulator-info",
             str(emu.ready_file), "--log", str(tmp_path / "log.jsonl"), "--json",
             "--scenario", str(scenario)],
            capture_output=True, text=True, timeout=120)
    assert out.returncode in (0, 1), out.stderr
    assert "streams faster" not in out.stderr
    # offset_sweep is mostly the default model's training series: the run says so
    assert "ffc-twin: warning: --emulator-info" in out.stderr
    assert "of its 360 series are ones the perception model" in out.stderr
    record = json.loads(out.stdout.strip().splitlines()[-1])
    # (the replay's timing decides the outcome; exit 1 is a fault's, any stop's is 0)
    assert out.returncode == (1 if record["outcome"] == "fault" else 0), record["outcome"]
    assert "outcome:" in out.stdout and "true e (mm)" in out.stdout
    log = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert log[0]["event"] == "start" and log[-1]["event"] == "end"
    assert log[-1]["outcome"] == record["outcome"]
    assert sum(e["event"] == "iteration" for e in log) == record["insertions"]
    # The start event keeps the p(z|s) the memory used: the real-data model's export.
    from perception.model import default_model_dir

    matrix = default_model_dir() / "perception_matrix.json"
    assert log[0]["memory_counts_file"] == str(matrix)
    assert log[0]["memory_counts_text"] == matrix.read_text()
    # ... and the run says so, as `simulate` does (text and JSON)
    assert record["perception_model"] == str(default_model_dir())
    assert record["counts_file"] == str(matrix)
    assert f"perception: {default_model_dir()}; memory p(z|s): {matrix}" in out.stdout
    assert log[0]["variant"] == "with_memory" and "Hil:" in log[0]["scenario_yaml"]
    # what made the episode: the versions, the model's weights by their fingerprint (the
    # folder's path names no weights once retrained), in the log and the --json record
    from perception.model import weights_fingerprint
    from twin.provenance import versions

    for made in (log[0], record):
        assert {k: made[k] for k in versions()} == versions()
        assert made["model_sha256"] == weights_fingerprint(default_model_dir())
    assert record["scenario"] == {"file": str(scenario.resolve()), "name": "Default",
                                  "sha256": hashlib.sha256(scenario.read_bytes()).hexdigest()}
    # `reliability replay` reads the log as written, with those settings and no options: the
    # controller's own actions, estimates, reliabilities and stop come out again.
    out = subprocess.run(
        [sys.executable, "-m", "twin.cli", "reliability", "replay", "--log",
         str(tmp_path / "log.jsonl"), "--out", str(tmp_path / "replayed.csv"), "--json"],
        capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "stored in its start event" in out.stdout
    replayed = json.loads(out.stdout.strip().splitlines()[-1])
    assert replayed["tests"] == 1 and replayed["rows"] == record["insertions"]
    assert replayed["rows_with_recorded_decisions"] == record["insertions"]
    for key in ("action", "estimate", "reliability", "stop"):
        assert replayed[f"{key}_mismatches"] == 0, replayed


@pytest.mark.slow
def test_simulate_cli_prints_the_table_and_json(capsys):
    rc = main(["simulate", "--offset", "0.1", "--seed", "1", "--json"])
    out = capsys.readouterr().out
    record = json.loads(out.strip().splitlines()[-1])
    assert (record["outcome"], rc) == ("correct_stop", 0)  # (seed 1 at 0.1 mm: a correct stop)
    assert record["insertions"] == len(record["iterations"]) >= 1
    assert "outcome:" in out
    # which model perceived and which p(z|s) the memory believed (the packaged twin model's)
    assert record["perception_model"].endswith("twin_model")
    assert record["counts_file"].endswith("twin_model/perception_matrix.json")
    assert f"perception: {record['perception_model']}; memory p(z|s): " \
        f"{record['counts_file']}" in out
    # what made it: the versions, the model's weights, the scenario (the packaged one: no file)
    from perception.model import weights_fingerprint
    from twin.provenance import versions

    assert {k: record[k] for k in versions()} == versions()
    assert record["model_sha256"] == weights_fingerprint(record["perception_model"])
    from twin.scenario import default_scenario_file

    assert record["scenario"] == {"file": None, "name": "Default", "sha256": hashlib.sha256(
        default_scenario_file().read_bytes()).hexdigest()}
    # the baseline has no belief: no p(z|s) is named for it
    assert main(["simulate", "--offset", "0.1", "--seed", "1", "--json", "--no-memory"]) == 0
    out = capsys.readouterr().out
    assert json.loads(out.strip().splitlines()[-1])["counts_file"] is None
    assert "memory p(z|s): not used (without_memory)" in out


def test_simulate_runs_every_variant_a_study_runs(capsys, tmp_path):
    """`study --variants` and `view --variant` take bayes_stop; simulate had only --no-memory:
    a bayes_stop study trial could not be run again alone. Smoothing is said where applied."""
    sc = tmp_path / "a.yaml"
    sc.write_text("Default:\n  memory: {alpha: 0.5}\n")
    rc = main(["simulate", "--offset", "0.1", "--seed", "1", "--json", "--variant",
               "bayes_stop", "--scenario", str(sc)])
    out = capsys.readouterr().out
    record = json.loads(out.strip().splitlines()[-1])
    assert (record["outcome"], rc) == ("correct_stop", 0)
    assert record["variant"] == "bayes_stop" and record["alpha"] == 0.5
    assert record["scenario"] == {"file": str(sc.resolve()), "name": "Default",
                                  "sha256": hashlib.sha256(sc.read_bytes()).hexdigest()}
    assert record["ffc_twin_version"] and record["drake_version"]  # (twin.provenance)
    assert ", smoothed by memory.alpha = 0.5" in out
    for argv, text in ((["--variant", "sideways"], "--variant 'sideways': must be one of"),
                       (["--variant", "bayes_stop", "--no-memory"],
                        "--no-memory is --variant without_memory: not with --variant bayes_stop")):
        assert main(["simulate", "--offset", "0.1", *argv]) == 2
        assert text in capsys.readouterr().err


@pytest.mark.parametrize("content, message", [
    ("[1, 2]", "not a ready file of `hil emulator` (a JSON object with serial, arm_port, host, "
               "pid), got list"),
    ("null", "got NoneType"),
    ('{"serial": 5, "arm_port": 30010, "host": "127.0.0.1"}', "`serial` must be text, got 5"),
    ('{"serial": "/dev/null", "arm_port": 30999.7, "host": "127.0.0.1"}',
     "`arm_port` must be an integer, got 30999.7"),
    # 0 and -1 signal a process group, or every process; a huge one overflowed os.kill.
    ('{"serial": "/dev/null", "arm_port": 30010, "host": "127.0.0.1", "pid": 0}',
     "`pid` = 0 is not a process id"),
    ('{"serial": "/dev/null", "arm_port": 30010, "host": "127.0.0.1", "pid": 99999999999}',
     "`pid` = 99999999999 is not a process id"),
])
def test_hil_run_refuses_a_malformed_ready_file(tmp_path, capsys, content, message):
    ready = tmp_path / "ready.json"
    ready.write_text(content)
    assert main(["hil", "run", "--emulator-info", str(ready)]) == 2
    assert message in capsys.readouterr().err


def test_hil_run_refuses_a_ready_file_that_is_no_regular_file_unopened(tmp_path, capsys):
    """`hil run --emulator-info FIFO` blocked for ever in the ready file's open: refused by
    its kind before it is opened (the emulator writes a regular file); a folder, a symlink loop
    and a missing file are named too. (The FIFO in a process of its own, with a timeout: a
    regression fails there however the command treats its signals.)"""
    import os

    fifo = tmp_path / "ready.json"
    os.mkfifo(fifo)
    r = subprocess.run([sys.executable, "-m", "twin.cli", "hil", "run", "--emulator-info",
                        str(fifo)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert (f"ffc-twin: error: --emulator-info {fifo}: not a regular file (a FIFO): not a "
            "ready file of `hil emulator`") in r.stderr
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    for path, message in ((tmp_path, "not a regular file (a folder)"),
                          (loop, "cannot read it: Too many levels of symbolic links"),
                          (tmp_path / "gone.json", "not found (the emulator writes it once it "
                                                   "serves")):
        assert main(["hil", "run", "--emulator-info", str(path)]) == 2
        assert f"ffc-twin: error: --emulator-info {path}: {message}" in capsys.readouterr().err


def test_hil_run_refuses_a_stale_ready_file(tmp_path, capsys):
    """A ready file left by an emulator that is gone names a pty another process may hold now:
    opening it switched that terminal to raw mode."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    ready = tmp_path / "ready.json"
    ready.write_text(json.dumps({"serial": "/dev/null", "arm_port": 30010, "host": "127.0.0.1",
                                 "pid": gone.pid}))
    assert main(["hil", "run", "--emulator-info", str(ready)]) == 2
    err = capsys.readouterr().err
    assert f"its emulator (pid {gone.pid}) is not running: a stale file" in err


def test_hil_run_refuses_a_log_it_cannot_write(tmp_path, capsys):
    """Refused before the model loads or the arm moves (a traceback before). The tests run as
    root, which writes anywhere: a folder in the log's place stands for an unwritable file."""
    folder = tmp_path / "a_folder.jsonl"
    folder.mkdir()
    scenario = tmp_path / "s.yaml"
    scenario.write_text(f"Default:\n  hardware: {{log_file: {folder}}}\n")
    assert main(["hil", "run", "--scenario", str(scenario)]) == 2
    err = capsys.readouterr().err
    assert f"--log / hardware.log_file {folder}: cannot write" in err, err


@pytest.mark.parametrize("log, shell", [
    ("/dev/stdout", "> {out}"),  # the table and --json line overwrote the log's start line
    ("/dev/stdout", "| cat > {out}"),  # "cannot write (underlying stream is not seekable)"
    ("/dev/fd/1", "> {out}"),
    ("{out}", "> {out}"),  # the file `> file` sent stdout to
])
def test_hil_run_refuses_its_standard_output_as_the_log(tmp_path, log, shell):
    """A hil log is JSON lines that `reliability replay` reads: among the iteration table and
    the --json line it is not one. Refused before anything runs (exit 2), the output empty."""
    import shlex

    out = tmp_path / "out.txt"
    log = log.format(out=out)
    command = (f"{shlex.quote(sys.executable)} -m twin.cli hil run --sensor-device /dev/null "
               f"--log {shlex.quote(log)} --json {shell.format(out=shlex.quote(str(out)))}")
    r = subprocess.run(["bash", "-o", "pipefail", "-c", command], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"error: --log / hardware.log_file {log}: is this command's standard output: a " \
           "hil log is JSON lines that `reliability replay` reads" in r.stderr, r.stderr
    assert out.read_text() == ""


def test_hil_run_refuses_standard_error_as_the_scenarios_log(tmp_path, capsys):
    scenario = tmp_path / "s.yaml"
    scenario.write_text("Default:\n  hardware: {log_file: /dev/stderr}\n")
    assert main(["hil", "run", "--scenario", str(scenario), "--sensor-device", "/dev/null"]) == 2
    err = capsys.readouterr().err
    assert "--log / hardware.log_file /dev/stderr: is this command's standard error" in err, err


def test_view_refuses_a_non_loopback_host_without_allow_remote(capsys):
    assert main(["view", "--station-only", "--host", "0.0.0.0", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "--host: refusing to listen on '0.0.0.0': not a loopback address" in err
    assert "--allow-remote" in err


def test_the_emulator_removes_its_ready_file_on_exit(tmp_path, published_data):
    from twin.hil_emulator import EmulatorProcess

    with EmulatorProcess(["--data", published_data / "offset_sweep", "--port", "0",
                          "--serial-link", ""], tmp_path) as emu:
        assert emu.ready_file.exists()
    deadline = time.monotonic() + 10
    while emu.ready_file.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not emu.ready_file.exists()


def test_an_interrupted_hil_run_still_ends_with_its_json_record(tmp_path, capsys, monkeypatch):
    """`--json` promises the record on the last stdout line; Ctrl-C once left the table's
    outcome line there instead."""
    from twin import episode

    record = episode.EpisodeRecord(variant="with_memory", initial_offset_mm=float("nan"), seed=0,
                                   outcome="fault", insertions=0, iterations=[],
                                   fault="interrupted by the user; tool lifted")

    def interrupted(scenario, variant, **_):
        raise episode.EpisodeInterrupted(record)

    monkeypatch.setattr(episode, "run_hardware_episode", interrupted)
    rc = main(["hil", "run", "--sensor-device", "/dev/null", "--log", str(tmp_path / "log.jsonl"),
               "--json"])
    assert rc == 130
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["outcome"] == "fault" and last["fault"].startswith("interrupted by the user")
    assert last["perception_model"] and last["counts_file"]


def test_hil_run_json_records_the_scenario_as_training_and_simulate_do(tmp_path, monkeypatch,
                                                                        capsys):
    """One scenario record for training.json, simulate --json and hil run --json
    (twin.provenance.scenario_record): {file (absolute), name, sha256 of the file's bytes}.
    hil run's had {file, scenario_name} and no sha256, and training.json's the path as given;
    the file is read before the run, so one edited meanwhile is not taken for the one loaded."""
    from twin import episode

    scenario = tmp_path / "s.yaml"
    scenario.write_text("Rig:\n  hardware: {min_sample_fraction: 0.0}\n")
    loaded = hashlib.sha256(scenario.read_bytes()).hexdigest()

    def fake_episode(scenario_, variant, **_):
        scenario.write_text("Rig:\n  hardware: {min_sample_fraction: 0.5}\n")  # edited mid-run
        return episode.EpisodeRecord(variant=variant, initial_offset_mm=float("nan"), seed=0,
                                     outcome="fault", insertions=0, fault="no arm here")

    monkeypatch.setattr(episode, "run_hardware_episode", fake_episode)
    monkeypatch.chdir(tmp_path)
    assert main(["hil", "run", "--sensor-device", "/dev/null", "--scenario", "s.yaml",
                 "--scenario-name", "Rig", "--json"]) == 1
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert record["scenario"] == {"file": str(scenario.resolve()), "name": "Rig",
                                  "sha256": loaded}


def test_hil_run_refuses_port_0_and_names_the_field_the_file_sets(tmp_path, capsys):
    # arm_port 0 ("any free port", the emulator's) passed and failed 7 s later, after the model
    # loaded, as "cannot connect to 127.0.0.1:0".
    scenario = tmp_path / "s.yaml"
    scenario.write_text("Default:\n  hardware:\n    arm_port: 0\n")
    assert main(["hil", "run", "--scenario", str(scenario)]) == 2
    err = capsys.readouterr().err
    assert f"{scenario}:3 (scenario `Default`): hardware.arm_port = 0 (any free port) is for " \
           "`hil emulator`" in err, err
    # a problem naming two fields points at the line of the one the file sets
    scenario.write_text("Default:\n  hardware:\n    update_period: 1000.0\n")
    assert main(["hil", "run", "--scenario", str(scenario)]) == 2
    err = capsys.readouterr().err
    assert f"{scenario}:3 (scenario `Default`): " in err and "hardware.update_period" in err, err


def test_hil_run_json_names_the_weights_the_episode_started_with(monkeypatch, capsys):
    """hil run --json read the model folder's fingerprint again after the episode, while the
    log's start line holds the one the episode loaded: a folder retrained during a run would
    give the two records different weights. The record's own (HardwareEpisodeRecord) is taken."""
    from twin import episode

    def fake_episode(scenario_, variant, **_):
        return episode.HardwareEpisodeRecord(
            variant=variant, initial_offset_mm=float("nan"), seed=0, outcome="fault",
            insertions=0, fault="no arm here", model_sha256="0" * 64)

    monkeypatch.setattr(episode, "run_hardware_episode", fake_episode)
    assert main(["hil", "run", "--sensor-device", "/dev/null", "--json"]) == 1
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert record["model_sha256"] == "0" * 64
