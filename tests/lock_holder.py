"""A second process holding a command's output lock (twin.cli_common.output_lock) on a folder,
for the tests that a second run into a folder another one is writing is refused, naming it."""

import contextlib
import subprocess
import sys


@contextlib.contextmanager
def held_lock(out, lock: str):
    """Yield the pid of a process that holds `lock` (Python: the `output_lock(...)` call, as
    the command under test takes it) on the folder `out` until the block ends."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys\nfrom twin.cli_common import output_lock\n"
         "from twin.dataset import output_lock as dataset_lock\n"
         f"out = {str(out)!r}\nwith {lock}:\n    print('locked', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "locked\n"
        yield holder.pid
    finally:
        holder.communicate("")
