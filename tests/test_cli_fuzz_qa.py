"""CLI values the QA fuzzing found accepted in silence: a --smoothing that wrote a p(z|s) the
memory refuses, counts without an upper bound that ran without end, a listening host never
resolved with --allow-remote (Meshcat then retried it for minutes), options of another mode
ignored, "" taken for the option's default, and path errors naming the wrong thing."""

import socket

import numpy as np
import pytest
from cli_run import refused as _refused

from twin.cli import main

MISSING = "/nonexistent/ffc_qa_folder"  # (a run that got past the option fails on this)


# --- 1. perception export --smoothing: bounded as the memory reads it -----------------------

@pytest.mark.parametrize("value", ["1e308", "1e16", "-1", "nan", "inf"])
def test_export_smoothing_beyond_what_the_memory_reads_is_refused(tmp_path, capsys, value):
    from reliability.memory import MAX_COUNT

    out = tmp_path / "p.json"
    err = _refused(capsys, ["perception", "export", "--from-cv", "--smoothing", value,
                            "--out", str(out)])
    assert f"argument --smoothing: must be a number in [0, {MAX_COUNT:g}]" in err
    assert not out.exists()


@pytest.mark.parametrize("smoothing", [1e308, 1e16, float("nan"), 10 ** 400])
def test_perception_matrix_refuses_smoothing_beyond_max_count(smoothing):
    from perception.export import MatrixError, perception_matrix

    with pytest.raises(MatrixError, match="smoothing must be a number in"):
        perception_matrix(np.eye(7, dtype=int), smoothing=smoothing)


def test_export_at_the_smoothing_bound_is_read_back_by_the_memory(tmp_path, capsys):
    from reliability.memory import MAX_COUNT, matrix_from_file

    out = tmp_path / "p.json"
    assert main(["perception", "export", "--from-cv", "--smoothing", f"{MAX_COUNT:g}",
                 "--out", str(out)]) == 0
    matrix = matrix_from_file(out)
    # (as many pseudo-counts as that: every row all but uniform, and read back)
    assert np.allclose(matrix, 1 / 7, atol=1e-9) and np.allclose(matrix.sum(axis=1), 1)


# --- 2. a listening host is resolved with --allow-remote too --------------------------------

def _unresolvable(monkeypatch):
    """getaddrinfo as a resolver without the name answers (no DNS needed for the test)."""
    real = socket.getaddrinfo

    def fake(host, *a, **k):
        if host == "999.1.1.1" or str(host).endswith(".invalid"):
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return real(host, *a, **k)

    monkeypatch.setattr(socket, "getaddrinfo", fake)


@pytest.mark.parametrize("host", ["999.1.1.1", "no-such-host.invalid", "x..y", ""])
def test_check_bind_address_resolves_the_host_with_allow_remote(monkeypatch, host):
    from twin.hil_emulator import EmulatorError, check_bind_address

    _unresolvable(monkeypatch)
    with pytest.raises(EmulatorError, match=f"cannot listen on {host!r}: "):
        check_bind_address(host, True)
    check_bind_address("0.0.0.0", True)  # resolves: allowed


def test_view_with_an_unresolvable_host_is_refused_before_meshcat(monkeypatch, capsys):
    import twin.meshcat_viz as mv

    _unresolvable(monkeypatch)

    def no_meshcat(*a, **k):
        raise AssertionError("meshcat started on an unresolvable host")

    monkeypatch.setattr(mv, "StartMeshcat", no_meshcat)
    err = _refused(capsys, ["view", "--station-only", "--host", "999.1.1.1", "--allow-remote",
                            "--duration", "1"])
    assert "--host: cannot listen on '999.1.1.1': the name does not resolve" in err


def test_hil_emulator_with_an_unresolvable_host_is_refused_before_the_backend(monkeypatch,
                                                                              capsys):
    import twin.hil_emulator as emu

    _unresolvable(monkeypatch)

    def no_backend(*a, **k):
        raise AssertionError("backend built for an unresolvable host")

    monkeypatch.setattr(emu, "make_backend", no_backend)
    err = _refused(capsys, ["hil", "emulator", "--host", "no-such-host.invalid",
                            "--allow-remote", "--max-seconds", "1"])
    assert "hil emulator: cannot listen on 'no-such-host.invalid': the name does not resolve" \
        in err


# --- 3, 4. counts with an upper bound, named in the help --------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["perception", "train", "--ensemble", "99999999999999999999"],
     "argument --ensemble: must be a member count 1..100"),
    (["perception", "train", "--ensemble", "0"], "argument --ensemble: must be a member count"),
    (["perception", "train", "--cv", "2", "--cv-repeats", "99999999999999999999"],
     "argument --cv-repeats: must be a repeat count 1..1000"),
    (["perception", "train", "--cv", "2", "--cv-repeats", "0"],
     "argument --cv-repeats: must be a repeat count"),
])
def test_train_counts_are_bounded(tmp_path, capsys, argv, message):
    err = _refused(capsys, argv + ["--data", MISSING, "--out", str(tmp_path / "m")])
    assert message in err


def test_calibrate_starts_is_bounded(tmp_path, capsys):
    err = _refused(capsys, ["calibrate", "fit", "--starts", "99999999999999999999", "--data",
                            MISSING, "--out", str(tmp_path / "c")])
    assert "argument --starts: must be a number of starts 1..100" in err


def test_the_bounds_are_in_the_help():
    import argparse

    from perception import cmd_train
    from twin import calibrate_sensor

    for module, words in ((cmd_train, ["--ensemble", "1 to 100", "--cv-repeats", "1 to 1000"]),
                          (calibrate_sensor, ["--starts", "1 to 100"])):
        parser = argparse.ArgumentParser()
        module.add_arguments(parser)
        text = " ".join(parser.format_help().split())
        assert all(w in text for w in words), text


# --- 5. options of another mode refused, not ignored ------------------------------------------

def test_study_ray_address_without_the_ray_backend_is_refused(tmp_path, capsys):
    out = tmp_path / "s"
    err = _refused(capsys, ["study", "--perception", "matrix", "--trials", "1",
                            "--backend", "process", "--ray-address", "1.2.3.4:5",
                            "--out", str(out)])
    assert "--ray-address 1.2.3.4:5 is for --backend ray" in err and "--backend process" in err
    assert not out.exists()


def test_emulator_fault_stroke_without_a_fault_is_refused(monkeypatch, capsys):
    import twin.hil_emulator as emu

    def no_backend(*a, **k):
        raise AssertionError("backend built")

    monkeypatch.setattr(emu, "make_backend", no_backend)
    err = _refused(capsys, ["hil", "emulator", "--fault-stroke", "3", "--max-seconds", "1"])
    assert "--fault-stroke 3 needs --fault NAME (or hardware.fault)" in err


def test_emulator_fault_stroke_with_the_scenarios_fault_is_taken(tmp_path, monkeypatch, capsys):
    import twin.hil_emulator as emu

    seen = {}

    def backend(*a, **k):
        seen["built"] = True
        raise emu.EmulatorError("stopped here by the test")

    monkeypatch.setattr(emu, "make_backend", backend)
    scenario = tmp_path / "s.yaml"
    scenario.write_text("Default:\n  hardware: {fault: nan}\n")
    err = _refused(capsys, ["hil", "emulator", "--scenario", str(scenario), "--fault-stroke",
                            "3", "--max-seconds", "1"])
    assert seen and "stopped here by the test" in err


@pytest.mark.parametrize("argv, message", [
    (["--station-only", "--variant", "nope"], "--variant: variant 'nope': must be one of"),
    (["--variant", "nope"], "--variant: variant 'nope': must be one of"),
    (["--station-only", "--variant", "without_memory"],
     "--variant without_memory: --station-only serves the idle station"),
])
def test_view_variant_is_checked_and_refused_with_station_only(monkeypatch, capsys, argv,
                                                               message):
    import twin.meshcat_viz as mv

    def no_meshcat(*a, **k):
        raise AssertionError("meshcat started")

    monkeypatch.setattr(mv, "StartMeshcat", no_meshcat)
    assert message in _refused(capsys, ["view", "--duration", "1"] + argv)


def test_calibrate_starts_with_the_physics_engine_is_refused(tmp_path, capsys):
    out = str(tmp_path / "c")
    err = _refused(capsys, ["calibrate", "fit", "--engine", "physics", "--starts", "5",
                            "--data", MISSING, "--out", out])
    assert "--starts 5 is for --engine surrogate" in err
    # without --starts (or with the surrogate engine) it goes on, to the missing folder
    for argv in (["--engine", "physics"], ["--starts", "5"]):
        err = _refused(capsys, ["calibrate", "fit", *argv, "--data", MISSING, "--out", out])
        assert "--starts" not in err and "data folder not found" in err


# --- 6. an empty value is refused, never taken for the default ---------------------------------

@pytest.mark.parametrize("argv, option", [
    (["perception", "evaluate", "--model", "", "--data", MISSING], "--model"),
    (["perception", "evaluate", "--data", ""], "--data"),
    (["perception", "export", "--model", "", "--from-cv", "--out", "OUT"], "--model"),
    (["perception", "train", "--data", "", "--out", "OUT"], "--data"),
    (["perception", "train", "--synthetic", "", "--out", "OUT"], "--synthetic"),
    (["perception", "train", "--data", MISSING, "--unlabeled", "", "--out", "OUT"],
     "--unlabeled"),
    (["calibrate", "fit", "--data", "", "--out", "OUT"], "--data"),
    (["calibrate", "fit", "--data", MISSING, "--also", "", "--out", "OUT"], "--also"),
    (["hil", "emulator", "--data", ""], "--data"),
    (["hil", "emulator", "--host", ""], "--host"),
    (["hil", "run", "--emulator-info", ""], "--emulator-info"),
    (["hil", "run", "--sensor-device", ""], "--sensor-device"),
    (["view", "--host", "", "--station-only"], "--host"),
    (["study", "--model", "", "--out", "OUT"], "--model"),
    (["study", "--counts", "", "--out", "OUT"], "--counts"),
    (["study", "--backend", "ray", "--ray-address", "", "--out", "OUT"], "--ray-address"),
])
def test_an_empty_value_is_refused(tmp_path, capsys, argv, option):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    err = _refused(capsys, argv)
    assert f"argument {option}: an empty " in err
    assert not (tmp_path / "out").exists()


# --- 7. a path error says what the path is and names the option typed --------------------------

def test_study_counts_folder_is_said_to_be_a_folder(tmp_path, capsys):
    folder = tmp_path / "adir"
    folder.mkdir()
    err = _refused(capsys, ["study", "--perception", "matrix", "--trials", "1", "--counts",
                            str(folder), "--out", str(tmp_path / "s")])
    assert f"--counts {folder}: a folder, not a file" in err and "not found" not in err


@pytest.mark.parametrize("text", [b"a: [\n", b"\xff\xfe\x00"])
def test_study_counts_unusable_file_is_named_as_counts(tmp_path, capsys, text):
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(text)
    err = _refused(capsys, ["study", "--perception", "matrix", "--trials", "1", "--counts",
                            str(bad), "--out", str(tmp_path / "s")])
    assert f"--counts {bad}: " in err and "memory.counts_file" not in err, err
    assert not (tmp_path / "s").exists()


def test_study_scenario_counts_folder_is_said_to_be_a_folder(tmp_path, capsys):
    folder = tmp_path / "adir"
    folder.mkdir()
    scenario = tmp_path / "s.yaml"
    scenario.write_text(f"Default:\n  memory: {{counts_file: {folder}}}\n")
    err = _refused(capsys, ["study", "--scenario", str(scenario), "--perception", "matrix",
                            "--trials", "1", "--out", str(tmp_path / "s")])
    assert f"memory.counts_file {folder}: a folder, not a file" in err
