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
    `--json` is among ARGS."""
    import sys

    from twin.cli_common import CliError, emit_json

    argv = sys.argv[1:]
    prog = f"python -m studies.bench.{name}"
    try:
        figures = main(argv, prog=prog)
    except CliError as e:  # (one error line and exit 2, as `ffc-twin bench NAME` says it)
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    if "--json" in argv:
        emit_json(figures)
