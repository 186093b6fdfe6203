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
