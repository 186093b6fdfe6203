"""Results that must not depend on the machine's thread count (OpenBLAS / OpenMP)."""

import json
import os
import subprocess
import sys

from perception.data import write_folder
from twin import dataset as D
from twin.scenario import LoadScenario


def _fit_in_a_process(data, out, threads: int):
    """`calibrate fit` in a fresh interpreter whose BLAS pools start with `threads` threads
    (the environment is read when OpenBLAS loads: it cannot be changed in this process)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads),
               MKL_NUM_THREADS=str(threads))
    code = ("import sys; from twin.cli import main; sys.exit(main(sys.argv[1:]))")
    r = subprocess.run(
        [sys.executable, "-c", code, "calibrate", "fit", "--data", str(data), "--out", str(out),
         "--starts", "1", "--max-nfev", "300", "--tol", "1e-3", "--offsets-per-region", "2",
         "--no-plots", "--seed", "3", "--quiet"],
        env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return (out / "scenario.yaml").read_bytes()


def test_calibrate_fit_writes_the_same_scenario_on_one_and_two_blas_threads(tmp_path):
    """least_squares' trust-region steps take a dense SVD through OpenBLAS, whose last digits
    depend on the thread count; unpinned, every fitted value differed between
    OPENBLAS_NUM_THREADS=1 and 2 (the 7th digit and on), so another machine (another core
    count) did not reproduce a fit. The fit now runs on one BLAS thread and says so."""
    data = tmp_path / "rec"
    results = D.generate(LoadScenario(), 2, 5)
    write_folder(data, [r[3] for r in results], [r[1] for r in results],
                 [f"rec-{i:04d}.txt" for i in range(len(results))])
    one = _fit_in_a_process(data, tmp_path / "one", 1)
    two = _fit_in_a_process(data, tmp_path / "two", 2)
    assert one == two
    report = json.loads((tmp_path / "two" / "report.json").read_text())
    assert report["options"]["blas_threads"] == 1
