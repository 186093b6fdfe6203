"""Benchmarks (`ffc-twin bench NAME`): each module prints figures, never asserts timings.

Each module's `main(argv, prog=None) -> dict` parses its options with `bench_parser` and is
also runnable as `python -m studies.bench.NAME [--json]` (`run_as_script`).
"""

import argparse

JSON_HELP = "print the figures as one JSON object on the last stdout line"


def bench_parser(name: str, prog: str | None = None, description: str | None = None):
    """The options parser of benchmark `name`, `--json` included. Its usage line names the
    command that runs it: `ffc-twin bench NAME` (through `ffc-twin`, which takes `--json`
    itself), or `prog` (`run_as_script` gives `python -m studies.bench.NAME`)."""
    p = argparse.ArgumentParser(prog=prog or f"ffc-twin bench {name}", description=description)
    p.add_argument("--json", action="store_true", help=JSON_HELP)
    return p


def run_as_script(name: str, main) -> None:
    """`python -m studies.bench.NAME ARGS`: run `main`, then print its figures as JSON when
    `--json` is among ARGS. A bad input is the one error line and exit status `ffc-twin bench
    NAME` gives (twin.cli's error handling, not a traceback)."""
    import argparse
    import sys

    from twin.cli import _run
    from twin.cli_common import emit_json

    argv = sys.argv[1:]
    figures = {}

    def run(_args):
        figures.update(main(argv, prog=f"python -m studies.bench.{name}"))

    rc = _run(argparse.Namespace(func=run))
    if rc:
        raise SystemExit(rc)
    if "--json" in argv:
        emit_json(figures)
