"""The README's "From Python" block, for the tests that run it as a user would paste it."""

import re
import subprocess
import sys


def readme_python_block(repo_root) -> str:
    """The README's one ```python block."""
    readme = (repo_root / "README.md").read_text()
    (block,) = re.findall(r"```python\n(.*?)\n```", readme, flags=re.S)
    return block


def run_script(text, tmp_path, name):
    """`text` run as a script of its own, in `tmp_path`: (stdout lines, stderr)."""
    script = tmp_path / name
    script.write_text(text + "\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip().splitlines(), r.stderr


def flipped_to_rig(block: str, emulator_info: dict, tmp_path, extra: str = "") -> str:
    """The README block with `hardware = True`, loading a scenario (written in `tmp_path`) that
    names the emulator's sensor link and arm port; `extra`: more `hardware` lines."""
    scenario = tmp_path / "rig.yaml"
    scenario.write_text(
        "Default:\n  hardware:\n"
        f"    sensor_device: {emulator_info['serial']}\n"
        f"    arm_port: {int(emulator_info['arm_port'])}\n"
        f"    log_file: {tmp_path / 'hil.jsonl'}\n{extra}")
    return block.replace("\nhardware = False\n", "\nhardware = True\n").replace(
        "scenario = LoadScenario()", f"scenario = LoadScenario(filename={str(scenario)!r})")
