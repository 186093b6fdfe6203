"""The distribution ships what a non-editable `pip install .` needs, and CI runs the README."""

import os
import re
import shutil
import subprocess
import sys
import zipfile

import pytest
from conftest import source_files
from readme_example import flipped_to_rig, readme_python_block, run_script


def test_ci_runs_exactly_the_readme_test_command(repo_root):
    readme = (repo_root / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, flags=re.S)
    assert len(blocks) >= 2, "README must start with two command blocks"
    test_cmd = blocks[1].strip()
    assert "pytest" in test_cmd and "pip install torch==2.13.0" in test_cmd
    assert test_cmd in (repo_root / ".ci/run").read_text().splitlines()
    assert "ffc-twin" in blocks[0] and "pip install torch==2.13.0" in blocks[0]


def _source_tree_copy(repo_root, dest):
    """`source_files`, copied: the files a fresh clone has (tracked, plus untracked ones git does
    not ignore); in an unpacked sdist (no git), everything but build and test-run leftovers.

    Building in the checkout itself would write `build/` and `*.egg-info/` there, and setuptools
    re-ships whatever an old `SOURCES.txt` lists, whatever `package-data` now says: the wheel test
    would pass with a model file dropped from the package data."""
    for f in source_files(repo_root):
        src = repo_root / f
        if src.is_file():
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / f)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory, repo_root):
    out = tmp_path_factory.mktemp("wheel")
    src = _source_tree_copy(repo_root, tmp_path_factory.mktemp("src"))
    assert not list(src.glob("*.egg-info")) and not (src / "build").exists()
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(out), str(src)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = out.glob("ffc_twin-*.whl")
    return zipfile.ZipFile(whl)


def test_wheel_has_models_scenarios_and_default_model(wheel):
    names = set(wheel.namelist())
    assert "urdf/package.xml" in names
    assert any(n.startswith("urdf/") and n.endswith((".urdf", ".sdf")) for n in names), names
    assert "studies/scenarios/default.yaml" in names
    assert "studies/scenarios/test_scenarios.yaml" in names
    for model in ("default_model", "twin_model"):
        for f in ("model.safetensors", "config.json", "perception_matrix.json", "MODEL_CARD.md"):
            assert f"perception/{model}/{f}" in names, (model, f)
    assert any(n.endswith("entry_points.txt") for n in names)


@pytest.fixture(scope="module")
def sdist(tmp_path_factory, repo_root):
    """The sdist of `_source_tree_copy`, as setuptools builds it."""
    src = _source_tree_copy(repo_root, tmp_path_factory.mktemp("src"))
    dist = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, "-c", "import setuptools.build_meta as b, sys; "
                        "print(b.build_sdist(sys.argv[1]))", str(dist)],
                       cwd=src, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return dist / r.stdout.split()[-1]


def test_the_sdist_holds_what_its_tests_need(sdist, repo_root):
    """setuptools leaves tests/conftest.py and tests/cli_run.py out of an sdist by itself: its
    tests stopped at `fixture 'repo_root' not found`."""
    import tarfile

    with tarfile.open(sdist) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    # Against the tracked files (a developer's untracked scratch file need not ship) or, in an
    # unpacked sdist where `git ls-files` fails, the tree's: an empty list here once let an
    # sdist without tests/conftest.py pass.
    source = source_files(repo_root, untracked=False)
    assert "tests/conftest.py" in source and "tests/cli_run.py" in source
    missing = [f for f in source if f not in names and f != ".gitignore"]
    assert not missing, missing
    assert "LICENSE" in names and "PKG-INFO" in names


def test_the_tests_collect_in_an_unpacked_sdist(sdist, tmp_path):
    """MANIFEST.in: the sdist is a source tree the tests run from. There is no git in it, and
    test_cli's `git ls-files` (check=True, at import) stopped the whole suite's collection."""
    import tarfile

    with tarfile.open(sdist) as tar:
        tar.extractall(tmp_path, filter="data")
    (top,) = tmp_path.iterdir()
    assert not (top / ".git").exists()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "--collect-only", "tests"], cwd=top, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(top)}, timeout=300)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "test_documented_commands_parse" in r.stdout


def test_the_version_has_one_source(repo_root):
    """`ffc-twin --version` and the distribution's metadata read the same string."""
    import importlib.metadata

    import twin

    assert 'dynamic = ["version"]' in (repo_root / "pyproject.toml").read_text()
    assert importlib.metadata.version("ffc-twin") == twin.__version__


def test_package_xml_names_the_model_package(repo_root):
    from twin.models import PACKAGE_NAME, model_package_dir

    assert f"<name>{PACKAGE_NAME}</name>" in (model_package_dir() / "package.xml").read_text()


def test_readme_python_example_runs_an_episode(repo_root, tmp_path):
    """The README's "From Python" block, run as a user would paste it."""
    lines, _ = run_script(readme_python_block(repo_root), tmp_path, "example.py")
    assert lines[-1].startswith("stopped") and len(lines) >= 2  # offset 0.9 mm: R1, then M


def test_readme_python_example_with_the_switch_flipped_drives_the_emulator(repo_root, tmp_path,
                                                                           published_data):
    """`hardware = True` in the README's block, as its comment says: the same code drives the
    rig named in the scenario (here the replay emulator, started as a user would)."""
    from twin.hil_emulator import EmulatorProcess

    block = readme_python_block(repo_root)
    assert "\nhardware = False\n" in block and "scenario = LoadScenario()" in block
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "0.6",
                          "--rate", "300", "--speed", "5", "--port", "0", "--serial-link", ""],
                         tmp_path) as emu:
        # The emulator's own link and port; it streams at 300 Hz, not sensor.sample_rate's
        # 45, so the rate check is off (tested on scripted strokes in test_hil_station.py).
        flipped = flipped_to_rig(block, emu.info, tmp_path, "    min_sample_fraction: 0.0\n")
        lines, _ = run_script(flipped, tmp_path, "example_rig.py")
    assert lines[-1] == "stopped" and len(lines) >= 2, lines  # (0.6 mm: R1, then M)


# Runs the README's hardware block twice in one process, as a notebook re-runs a cell: the
# first run gets a real SIGINT (Ctrl-C) once the first stroke is under way.
_CELL_TWICE = """
import os, signal
from pydrake.systems.framework import EventStatus

block = compile(open("block.py").read(), "block.py", "exec")
runs = []


def advance(simulator, t):
    runs.append(t)
    if len(runs) == 1:
        def monitor(root):
            station = simulator.get_system().GetSubsystemByName("station")
            active = station.GetOutputPort("stroke.active").Eval(
                station.GetMyContextFromRoot(root))[0]
            if active > 0.5:
                os.kill(os.getpid(), signal.SIGINT)
            return EventStatus.DidNothing()

        simulator.set_monitor(monitor)
    simulator.AdvanceTo(t)


try:
    exec(block, {"advance": advance})
except KeyboardInterrupt:
    print("interrupted")
exec(block, {"advance": advance})
"""


def test_the_readme_hardware_example_run_again_after_ctrl_c_drives_the_rig(repo_root, tmp_path,
                                                                          published_data):
    """Ctrl-C during the README's hardware block left the tool in the slot and the sensor and
    arm links open for the rest of the process: run again (a notebook cell), it failed "tactile
    sensor: ... is in use: another process holds it" though the holder was its own process.
    The block now lifts the tool and closes the links however it ends (try/finally)."""
    from twin.hil_emulator import EmulatorProcess

    block = readme_python_block(repo_root)
    assert block.count("simulator.AdvanceTo(") == 1
    with EmulatorProcess(["--data", published_data / "offset_sweep", "--offset", "0.6",
                          "--rate", "300", "--speed", "5", "--port", "0", "--serial-link", ""],
                         tmp_path) as emu:
        flipped = flipped_to_rig(block, emu.info, tmp_path, "    min_sample_fraction: 0.0\n")
        (tmp_path / "block.py").write_text(
            flipped.replace("simulator.AdvanceTo(", "advance(simulator, "))
        lines, _ = run_script(_CELL_TWICE, tmp_path, "cell_twice.py")
        commands = [e["cmd"] for e in emu.events("cmd")]
        sessions = [e["session"] for e in emu.events("session")]
    first = lines.index("interrupted")
    assert lines[first - 1] == "tool lifted", lines  # (mid-stroke: stopped, then lifted)
    assert lines[-1] == "stopped", lines  # the second run: the rig's, to the end
    assert sessions == [0, 1] and commands.count("hello") == 2
    assert commands[commands.index("hello", 1) - 2:][:2] == ["stop", "move_to"], commands
