"""`ffc-twin reliability replay --log FILE --out FILE`: the memory filter along a recorded log.

Input CSV, one row per iteration: `test,iteration,action,perception[,actual]` (a header line; the
rows of a test together, iteration 0, 1, 2, ...; action = the move in δ made before that stroke,
perception = z, actual = the true status where known). For each test the filter restarts from the
uniform prior, shifts by the recorded action and updates with the recorded perception. The output
CSV has the input columns plus `estimate,reliability,stop,zero_mass` (prefixed `replay_` where the
input already has a column of that name, as a study's `iterations.csv` does); the summary counts
where the recorded run and this implementation disagree (the recorded next action vs -ŝ, the
recorded end of a test vs the stop rule) and, with `actual`, the accuracy of perception and
estimate.

The project's own logs are read as they are: a study's `iterations.csv` (one test per variant
and trial; a `without_memory` test disagrees with the memory's actions by design) and a
`hil run --log` JSON-lines file (one test per episode). A study's log is replayed with the
memory settings the study ran with — p(z|s), α, γ, the iteration cap — read from the scenario
stored in its `study.sqlite` beside the log (its p(z|s) from the store, even if the file has
changed since), unless `--scenario` is given; the options still override single settings, and
each variant is replayed with its own policy unless `--policy` names one.
"""

import csv
import math
import sys

from reliability.cmd_analyze import Settings, add_policy_arguments
from reliability.records import UNKNOWN_STATUS
from twin.cli_common import CliError, add_json_argument, emit_json, out_file_type

IN_COLUMNS = ("test", "iteration", "action", "perception")
OUT_EXTRA = ("estimate", "reliability", "stop", "zero_mass")


def add_arguments(parser):
    parser.add_argument("--log", required=True, metavar="FILE",
                        help="recorded log: CSV test,iteration,action,perception[,actual], a "
                             "study's iterations.csv, or a `hil run --log` JSON-lines file")
    parser.add_argument("--out", required=True, metavar="FILE", type=out_file_type,
                        help="output CSV")
    add_policy_arguments(parser)
    add_json_argument(parser)


def _int(value, path, lineno, column):
    if isinstance(value, bool):  # JSON true/false is not a number here
        raise CliError(f"{path}: line {lineno}: {column} = {value!r} is not an integer")
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise CliError(f"{path}: line {lineno}: {column} = {value!r} is not a number") from None
    if not (math.isfinite(f) and f == round(f)):
        raise CliError(f"{path}: line {lineno}: {column} = {value!r} is not an integer")
    return int(round(f))


def read_log(path, n: int):
    """Tests as {name: [row dicts]} in file order; errors name the file, line and column.

    Three formats, told apart by their first line: the CSV above; the study's own
    `iterations.csv` (`variant,trial,iteration,action,true_status,...,perception,...`: one test
    per variant and trial, named `variant/trial`, actual = true_status); and a `hil run` log
    (JSON lines: one test per `start` event, its `iteration` events, actual = true_status where
    the hardware reported it)."""
    try:
        f = open(path, newline="", encoding="utf-8-sig")
    except FileNotFoundError:
        raise FileNotFoundError(f"log file not found: {path}") from None
    except IsADirectoryError:
        raise CliError(f"--log {path} is a folder, not a log file") from None
    with f:
        text = f.read()
    first = text.lstrip()[:1]
    header, records = (_jsonl_records(text, path) if first == "{" else
                       _csv_records(text, path))
    tests, order, done = {}, [], set()
    last = None
    for lineno, cells, test, it, u, z, actual in records:
        it = _int(it, path, lineno, "iteration")
        u = _int(u, path, lineno, "action")
        z = _int(z, path, lineno, "perception")
        if abs(z) > n:
            raise CliError(f"{path}: line {lineno}: perception = {z} is outside the "
                           f"statuses -{n}..{n}")
        if abs(u) > 2 * n:
            raise CliError(f"{path}: line {lineno}: action = {u} is beyond ±2n = ±{2 * n}")
        if actual is not None and str(actual).strip() not in ("", "nan", "NaN"):
            actual = _int(actual, path, lineno, "actual")
            if abs(actual) > n and actual != UNKNOWN_STATUS:
                raise CliError(f"{path}: line {lineno}: actual = {actual} is outside the "
                               f"statuses -{n}..{n}")
            if actual == UNKNOWN_STATUS:
                actual = None
        else:
            actual = None
        if test != last:
            if test in done:
                raise CliError(f"{path}: line {lineno}: rows of test {test!r} are not "
                               "together")
            if last is not None:
                done.add(last)
            tests[test] = []
            order.append(test)
            last = test
        expected = len(tests[test])
        if it != expected:
            raise CliError(f"{path}: line {lineno}: test {test!r} iteration = {it}, "
                           f"expected {expected} (iterations start at 0, one per row)")
        tests[test].append({"line": lineno, "cells": cells, "test": test, "iteration": it,
                            "action": u, "perception": z, "actual": actual})
    if not tests:
        raise CliError(f"{path}: no rows after the header")
    return header, tests, order


STUDY_COLUMNS = ("variant", "trial", "iteration", "action", "true_status", "perception")


def is_study_header(header) -> bool:
    """The header of a study's `iterations.csv` (tests named `variant/trial`)."""
    return "test" not in header and "variant" in header and "trial" in header


def _csv_records(text, path):
    """(header, records) of a CSV log: the replay format or the study's iterations.csv."""
    import io

    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        raise CliError(f"{path}: empty file (expected a header {','.join(IN_COLUMNS)})")
    header = [h.strip() for h in header]
    study = is_study_header(header)
    need = STUDY_COLUMNS if study else IN_COLUMNS
    missing = [c for c in need if c not in header]
    if missing:
        raise CliError(f"{path}: line 1: header {header} lacks {missing} "
                       f"(expected {','.join(IN_COLUMNS)}[,actual], or the study's "
                       "iterations.csv, or a `hil run` JSON-lines log)")
    col = {c: header.index(c) for c in header}
    actual_col = "true_status" if study else ("actual" if "actual" in header else None)

    def records():
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise CliError(f"{path}: line {lineno}: {len(row)} fields, header has "
                               f"{len(header)}")
            cells = [c.strip() for c in row]
            test = (f"{cells[col['variant']]}/{cells[col['trial']]}" if study
                    else cells[col["test"]])
            yield (lineno, cells, test, cells[col["iteration"]], cells[col["action"]],
                   cells[col["perception"]],
                   cells[col[actual_col]] if actual_col else None)

    return header, records()


def _jsonl_records(text, path):
    """(header, records) of a `hil run` log: JSON lines with `event` start/iteration/end."""
    import json

    header = ["test", "iteration", "action", "perception", "actual"]
    rows, episode = [], 0
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise CliError(f"{path}: line {lineno}: not JSON ({e.msg})") from None
        if not isinstance(obj, dict) or "event" not in obj:
            raise CliError(f"{path}: line {lineno}: expected a JSON object with an `event`")
        if obj["event"] == "start":
            episode += 1
        elif obj["event"] == "iteration":
            missing = [k for k in ("iteration", "action", "perception") if k not in obj]
            if missing:
                raise CliError(f"{path}: line {lineno}: iteration event lacks {missing}")
            test = f"episode {max(episode, 1)}"
            actual = obj.get("true_status")
            cells = [test, str(obj["iteration"]), str(obj["action"]), str(obj["perception"]),
                     "" if actual is None else str(actual)]
            rows.append((lineno, cells, test, obj["iteration"], obj["action"],
                         obj["perception"], actual))
    return header, rows


def replay(tests, order, policy, policy_for=None):
    """Run the policy along each test; adds estimate/reliability/stop/zero_mass to the rows.
    `policy_for(test name)`, where given, picks each test's policy instead."""
    for name in order:
        policy_of = policy_for(name) if policy_for else policy
        belief = policy_of.initial_belief()
        for row in tests[name]:
            belief, s_hat, gamma, zero = policy_of.step(belief, row["action"], row["perception"])
            row["estimate"] = int(s_hat)
            row["reliability"] = float(gamma)
            row["stop"] = bool(policy_of.should_stop(s_hat, gamma, belief=belief,
                                                     iteration=row["iteration"]))
            row["zero_mass"] = bool(zero)
            row["next_action"] = int(policy_of.next_action(s_hat, belief=belief))
    return tests


def summarize(tests, order) -> dict:
    rows = [r for name in order for r in tests[name]]
    action_mismatch, stop_early, not_stopped = [], [], []
    stops = correct = false = 0
    for name in order:
        t = tests[name]
        for a, b in zip(t, t[1:], strict=False):
            if b["action"] != a["next_action"]:
                action_mismatch.append({"test": name, "iteration": b["iteration"],
                                        "recorded": b["action"], "implementation":
                                        a["next_action"]})
        first_stop = next((r["iteration"] for r in t if r["stop"]), None)
        if first_stop is not None and first_stop < len(t) - 1:
            stop_early.append({"test": name, "stop_iteration": first_stop,
                               "recorded_iterations": len(t)})
        if first_stop is None:
            not_stopped.append(name)
        else:
            stops += 1
            act = t[first_stop]["actual"]
            if act is not None:
                correct += act == 0
                false += act != 0
    known = [r for r in rows if r["actual"] is not None]
    out = {"tests": len(order), "rows": len(rows),
           "zero_mass_events": sum(r["zero_mass"] for r in rows),
           "stopped_tests": stops, "tests_without_stop": len(not_stopped),
           "action_mismatches": len(action_mismatch), "stops_before_log_end": len(stop_early),
           "mismatch_details": action_mismatch[:20], "early_stop_details": stop_early[:20]}
    if known:
        out["rows_with_actual"] = len(known)
        out["perception_accuracy"] = sum(r["perception"] == r["actual"] for r in known) / len(known)
        out["estimate_accuracy"] = sum(r["estimate"] == r["actual"] for r in known) / len(known)
        out["correct_stops"] = int(correct)
        out["false_stops"] = int(false)
    return out


def write_out(path, header, tests, order):
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(header) + [f"replay_{c}" if c in header else c for c in OUT_EXTRA])
        for name in order:
            for r in tests[name]:
                g = r["reliability"]
                w.writerow(r["cells"] + [r["estimate"], "nan" if math.isnan(g) else f"{g:.9g}",
                                         int(r["stop"]), int(r["zero_mass"])])


def study_scenario(log_path, args):
    """The scenario a study's `iterations.csv` was run with, from the `study.sqlite` beside it;
    None for another log, or when `--scenario` names one. A study log without its store is
    replayed with the default scenario, and a note says so."""
    import sqlite3
    from pathlib import Path

    from studies.store import STORE_NAME

    if getattr(args, "scenario", None):
        return None
    try:
        with open(log_path, encoding="utf-8-sig") as f:
            header = [h.strip() for h in next(csv.reader([f.readline()]), [])]
    except OSError:
        return None  # read_log reports it
    if not is_study_header(header):
        return None
    store = Path(log_path).parent / STORE_NAME
    if not store.is_file():
        print(f"ffc-twin: note: {log_path} is a study's log but no {STORE_NAME} is beside it: "
              "replaying with the default scenario's memory settings (give --scenario or "
              "--counts/--alpha/--gamma to match the study)", file=sys.stderr)
        return None
    try:
        conn = sqlite3.connect(f"{store.resolve().as_uri()}?mode=ro", uri=True)
        try:
            meta = dict(conn.execute("SELECT key, value FROM meta"))
        finally:
            conn.close()
    except sqlite3.Error as e:
        raise CliError(f"{store}: cannot read the study's stored scenario ({e})") from None
    if "scenario_yaml" not in meta:
        raise CliError(f"{store}: no stored scenario (not a study store?)")
    from studies.cmd_study import STUDY_SCENARIO_NAME
    from twin.scenario import LoadScenario

    print(f"replaying with the memory settings of the study's stored scenario ({store})")
    scenario = LoadScenario(data=meta["scenario_yaml"], scenario_name=STUDY_SCENARIO_NAME)
    text = meta.get("memory_counts_text")
    if text is not None:
        # The counts the study ran with, even if the file has changed or gone since.
        import atexit
        import os
        import tempfile

        path = Path(scenario.memory.counts_file)
        if not path.is_file() or path.read_text() != text:
            print(f"ffc-twin: note: {path} is {'gone' if not path.is_file() else 'changed'} "
                  "since the study ran; replaying with the p(z|s) stored in the study",
                  file=sys.stderr)
        fd, copy = tempfile.mkstemp(suffix=path.suffix or ".json", prefix="ffc-twin-counts-")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        atexit.register(os.remove, copy)
        scenario.memory.counts_file = copy
    return scenario


def run(args) -> int:
    st = Settings(args, scenario=study_scenario(args.log, args))
    header, tests, order = read_log(args.log, st.n)
    policy = st.policy()
    policy_for = None
    variants = sorted({name.split("/", 1)[0] for name in order}) if is_study_header(header) else []
    if variants and args.policy is None:
        # A study's log: each variant is replayed with its own policy (variant = policy name).
        from reliability.memory import POLICIES

        unknown = [v for v in variants if v not in POLICIES]
        if unknown:
            raise CliError(f"{args.log}: variant(s) {unknown} are not policies "
                           f"({sorted(POLICIES)}); give --policy")
        policies = {v: st.policy(v) for v in variants}
        policy_for = lambda name: policies[name.split("/", 1)[0]]  # noqa: E731
        print(f"each variant replayed with its own policy: {', '.join(variants)}")
    replay(tests, order, policy, policy_for)
    write_out(args.out, header, tests, order)
    s = summarize(tests, order)
    who = "each variant's own policy" if policy_for else policy.name
    print(f"replayed {s['tests']} tests, {s['rows']} rows with {who} "
          f"(γ = {st.gamma:g}, α = {st.alpha:g}) -> {args.out}")
    print(f"  stopped tests {s['stopped_tests']}, without stop {s['tests_without_stop']}, "
          f"zero-mass events {s['zero_mass_events']}")
    print(f"  recorded action != -ŝ of the implementation: {s['action_mismatches']}; "
          f"stop rule met before the log ends: {s['stops_before_log_end']}")
    if "rows_with_actual" in s:
        print(f"  accuracy vs actual ({s['rows_with_actual']} rows): perception "
              f"{s['perception_accuracy']:.4f}, estimate {s['estimate_accuracy']:.4f}; stops "
              f"correct {s['correct_stops']}, false {s['false_stops']}")
    if args.json:
        s["settings"] = st.describe()
        s["out"] = str(args.out)
        emit_json(s)
    return 0
