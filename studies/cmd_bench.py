"""`ffc-twin bench NAME`: run a benchmark module `studies.bench.NAME` and print its figures.

Each benchmark module defines `main(argv, prog=None) -> dict`, its options parsed by
`studies.bench.bench_parser` (usage `ffc-twin bench NAME`, or `python -m studies.bench.NAME`
when run as a script): it prints human-readable lines while it measures and returns its
figures; `--json` prints that dict as the last stdout line. Benchmarks never assert timings
(tests assert behaviour).
"""

import argparse
import importlib
import pkgutil

from twin.cli_common import CliError, emit_json

BENCHES = ("perception", "reliability", "station", "study")


def add_arguments(parser):
    parser.add_argument("name", choices=BENCHES + ("all",), help="which benchmark to run")
    parser.add_argument("--json", action="store_true",
                        help="print the figures as one JSON object on the last stdout line")
    parser.add_argument("bench_args", nargs=argparse.REMAINDER, metavar="ARG",
                        help="arguments passed to the benchmark, e.g. `-- --beliefs 100000`")


def _run_one(name, argv):
    import studies.bench as pkg

    available = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
    if name not in available:
        raise CliError(f"unknown benchmark `{name}` (known: {', '.join(sorted(available))})")
    module = importlib.import_module(f"studies.bench.{name}")
    return module.main(list(argv))


def run(args) -> int:
    # REMAINDER swallows our own --json when it follows NAME; everything after `--` is the
    # benchmark's, except --json (below).
    rest = list(args.bench_args)
    head, tail = (rest[:rest.index("--")], rest[rest.index("--") + 1:]) if "--" in rest \
        else (rest, [])
    # --json is always ffc-twin's (the last stdout line), after `--` too: the modules' own
    # --json is for `python -m studies.bench.NAME`.
    if "--json" in head + tail:
        args.json = True
        head, tail = [a for a in head if a != "--json"], [a for a in tail if a != "--json"]
    args.bench_args = head + tail
    names = BENCHES if args.name == "all" else (args.name,)
    if args.name == "all" and args.bench_args in (["--help"], ["-h"]):
        print(f"ffc-twin bench all: runs {', '.join(BENCHES)} with their default options, "
              "one after the other; each one's options: ffc-twin bench NAME --help")
        return 0
    if args.name == "all" and args.bench_args:
        # Each benchmark has its own options: one list for all of them fails in the first
        # that lacks one (after the others ran).
        raise CliError(f"bench all takes no benchmark options (got {' '.join(args.bench_args)}"
                       "): run `ffc-twin bench NAME -- OPTIONS` for each")
    figures = {}
    for name in names:
        result = _run_one(name, args.bench_args)
        figures.update(result if args.name != "all" else {f"{name}.{k}": v
                                                            for k, v in result.items()})
    if args.json:
        emit_json(figures)
    return 0
