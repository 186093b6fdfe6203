"""`ffc-twin reliability replay --log FILE --out FILE`: the memory filter along a recorded log.

Input CSV, one row per iteration: `test,iteration,action,perception[,actual]` (a header line
naming the columns, in any order and letter case; the rows of a test together, iteration 0, 1,
2, ... without gaps; action = the move in δ made before that row's stroke, so iteration 0's is
0; perception = z and actual = the true status, integers -n..n, actual -99 or empty = unknown;
`true_status` is read as `actual`). A log that also keeps its run's own decisions, columns
`estimate`, `reliability`, `stop`, `zero_mass` (any of them), has them compared with the
replay's, reliability within `PLAIN_RELIABILITY_TOL` (a log rounded to 4 decimals); another
column is copied to the output as it is, and a note names it. For each test the filter restarts
from the uniform prior, shifts by the recorded action and updates with the recorded perception.
The output CSV has the input columns plus `estimate,reliability,stop,zero_mass` (prefixed
`replay_` where the input already has a column of that name, as a study's `iterations.csv`
does; an existing --out is replaced only with --force); the summary counts where the
recorded run and this implementation disagree (the recorded next action vs -ŝ, the recorded
end of a test vs the stop rule, the recorded decisions) and,
with `actual`, the accuracy of perception and estimate. Rows past the iteration cap K are
replayed too (the log has them) and their tests counted (`tests_past_cap`, `stops_past_cap`).

The project's own logs are read as they are: a study's `iterations.csv` (one test per variant
and trial) and a `hil run --log` JSON-lines file (one test per episode). Both keep the run's
own decisions (estimate, reliability, stop, zero mass) at full precision, and the summary
counts the rows where the replay decides otherwise (reliability within 1e-9). A study's log is
replayed with the memory settings the study ran with —
p(z|s), α, γ, the iteration cap — read from the scenario stored in its `study.sqlite` beside
the log (its p(z|s) from the store, even if the file has changed since); a hil log's episode
with the scenario and p(z|s) text its `start` event stores. `--scenario` replaces the stored
scenarios, the options override single settings, and each variant (episode) is replayed with
its own policy unless `--policy` names one. A hil log's last line cut off mid-write is left
out with a note, also where it runs into NUL bytes to the end of the file (a power loss: the
file system fills the block never written with zeros; `MAX_NUL_TAIL_BYTES`).
"""

import csv
import math
import sys

from reliability.cmd_analyze import (
    Settings,
    add_policy_arguments,
    refuse_output_onto_inputs,
)
from reliability.filter import short_repr
from reliability.records import UNKNOWN_STATUS
from twin.cli_common import (
    CliError,
    add_json_argument,
    atomic_output,
    emit_json,
    existing_output_file,
    out_file_type,
    same_file,
)

IN_COLUMNS = ("test", "iteration", "action", "perception")
OUT_EXTRA = ("estimate", "reliability", "stop", "zero_mass")
# A recorded reliability of a plain CSV agrees with the replay's within this (a log rounded to
# 4 decimals); the project's own logs (study, hil) keep full precision.
PLAIN_RELIABILITY_TOL = 5e-5
STORED_RELIABILITY_TOL = 1e-9

HELP_EPILOG = f"""\
plain CSV log: a header line naming the columns (any order, any letter case), then one row
per stroke:
  test         the test's name; its rows together
  iteration    0, 1, 2, ... within each test, one per row, no gaps
  action       the move in units of δ made BEFORE this row's stroke (iteration 0: 0), an
               integer within ±2n
  perception   the perceived status z, an integer -n..n (-3..3 for 7 regions, L3..R3)
  actual       optional: the true status -n..n; {UNKNOWN_STATUS} or empty = unknown
               (a column `true_status` is read as `actual`)
  estimate, reliability, stop, zero_mass
               optional: the recorded run's own decisions (stop, zero_mass 0/1), compared
               with the replay's, reliability within {PLAIN_RELIABILITY_TOL:g}
Any other column is copied to the output as it is (a note names it). Example:
  test,iteration,action,perception,actual
  1,0,0,2,2
  1,1,-2,0,0
A study's iterations.csv and a `hil run --log` file are read as they are.
--max-iter K (default: the scenario's memory.max_iterations): every row of the log is
replayed, also a test's rows past iteration K-1, which a run with this cap never makes; the
summary counts those tests (tests_past_cap) and those whose first stop lies past the cap
(stops_past_cap: a run with this K ends them at K without stop). bayes_stop also decides
its stops with K strokes in view.
"""


def add_arguments(parser):
    import argparse

    parser.epilog = HELP_EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter  # keeps the epilog's table
    parser.add_argument("--log", required=True, metavar="FILE",
                        help="recorded log: CSV test,iteration,action,perception[,actual] (columns "
                             "below), a study's iterations.csv, or a `hil run --log` "
                             "JSON-lines file")
    parser.add_argument("--out", required=True, metavar="FILE", type=out_file_type,
                        help="output CSV: a new file, an existing one only with --force "
                             "(never a file the replay reads: the log, the study.sqlite "
                             "beside a study's log, --counts, --scenario); /dev/stdout "
                             "writes the CSV among the summary lines, a --json line still "
                             "last")
    parser.add_argument("--force", action="store_true",
                        help="overwrite --out if it exists")
    add_policy_arguments(parser)
    add_json_argument(parser)


def _int(value, path, lineno, column):
    if isinstance(value, bool):  # JSON true/false is not a number here
        raise CliError(f"{path}: line {lineno}: {column} = {value!r} is not an integer")
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise CliError(f"{path}: line {lineno}: {column} = {short_repr(value)} is not a "
                       "number") from None
    except OverflowError:  # a JSON integer beyond float64 (10**400)
        raise CliError(f"{path}: line {lineno}: {column} = {short_repr(value)} is out of "
                       "range") from None
    if not (math.isfinite(f) and f == round(f)):
        raise CliError(f"{path}: line {lineno}: {column} = {value!r} is not an integer")
    return int(round(f))


# A gzip log is decompressed in chunks of this many bytes, and refused once its text passes
# both GZIP_FREE_BYTES and MAX_GZIP_RATIO times the compressed bytes read so far: a 600 kB
# gzip of newlines (deflate packs ~1000:1) once took 105 s and 3.2 GB before "no rows". The
# logs the project writes compress far less: a study's iterations.csv and a plain CSV log
# 4-6:1, a `hil run` log up to ~130:1 (one-stroke episodes, each start event repeating its
# ~8 kB scenario and p(z|s) text). A text that is a log past the cap replays unpacked
# (gunzip it): a plain file is read as large as it is (the replay holds ~5x its size).
GZIP_CHUNK_BYTES = 2**20
GZIP_FREE_BYTES = 16 * 2**20
MAX_GZIP_RATIO = 400
# A log whose last, unterminated line runs into NUL bytes to the end of the file is a write cut
# off by a power loss (the file system had grown the file, and fills the block the data never
# reached with zeros: one block, 4 kB, or a few): its text is read up to the first NUL, and
# `_jsonl_records` leaves the incomplete line out with a note; a NUL run a line end follows
# (such a log appended to by a later `hil run`, which ends the cut line first) is dropped. A
# NUL followed by any other byte (a binary file, a sparse file's hole mid-file) is refused, and so is a NUL run longer
# than this without the file's end: /dev/zero never ends, a sparse file's hole is refused at
# it, not read through.
MAX_NUL_TAIL_BYTES = 2**20
# Runs of NULs one log may hold: a power loss leaves one, each later append after another; more
# is no log (NUL runs between line ends once passed the gzip guard by the million).
MAX_NUL_RUNS = 8


def read_log_text(path) -> str:
    """The log's text, gzip-compressed or not (a large study writes `iterations.csv.gz`); a
    missing file, a folder, a file that is not text (a NUL byte before another byte: no log
    holds one; a NUL run past `MAX_NUL_TAIL_BYTES`, as /dev/zero or a sparse file's hole, is
    refused there, not read to the end) and a gzip file that unpacks beyond `MAX_GZIP_RATIO`
    are named. NUL bytes from the last line to the end of the file (a power loss's
    zero-filled block) end the text, and a run of them a line end follows (such a log appended
    to later) is dropped, with a note: the text of the line they cut off goes with them (a
    JSON line cut mid-object would be left out anyway, a CSV row cut after a comma would
    parse). At most `MAX_NUL_RUNS` such runs."""
    import gzip
    import zlib

    chunks, size, line = [], 0, 1
    cr_end = False  # the text read so far ends in \r (a \n next is the same line end)
    nul = None  # [line, bytes, cut]: the NUL run being read (cut: the bytes of its line before it)
    runs = []  # every NUL run, in order; each but a last one to the file's end met a line end

    def count_ends(b: bytes) -> int:
        """The line ends in `b` after the text before it: \r\n, \r or \n, as the readers
        split lines (a CR-only log numbered by \n alone named line 1 for line 3)."""
        nonlocal cr_end
        n = b.count(b"\n") + b.count(b"\r") - b.count(b"\r\n")
        if cr_end and b[:1] == b"\n":
            n -= 1
        if b:
            cr_end = b[-1:] == b"\r"
        return n

    def cut_line() -> int:
        """Drop the text after the last line end (the line a NUL run proves cut off mid-write:
        a CSV row cut after a comma still parses); its bytes."""
        cut = 0
        while chunks:
            c = chunks[-1]
            i = max(c.rfind(b"\n"), c.rfind(b"\r"))
            if i >= 0:
                chunks[-1] = c[:i + 1]
                return cut + len(c) - i - 1
            cut += len(c)
            chunks.pop()
        return cut

    def take(chunk):
        nonlocal size, line, nul, cr_end
        size += len(chunk)  # every byte unpacked, NULs too (MAX_GZIP_RATIO)
        while chunk:
            if nul is None:
                at = chunk.find(b"\x00")
                if at < 0:
                    line += count_ends(chunk)
                    chunks.append(chunk)
                    return
                line += count_ends(chunk[:at])
                chunks.append(chunk[:at])
                if len(runs) == MAX_NUL_RUNS:
                    raise CliError(f"{path}: line {line}: more than {MAX_NUL_RUNS} runs of NUL "
                                   "bytes (MAX_NUL_RUNS; a power loss leaves one): not a text "
                                   "log")
                nul = [line, 0, cut_line()]
                runs.append(nul)
                cr_end = False  # (a line end after the NULs is one of its own)
                chunk = chunk[at:]
            # (a cut-off tail's NULs may run on over chunks)
            rest = chunk.lstrip(b"\x00")
            nul[1] += len(chunk) - len(rest)
            if nul[1] > MAX_NUL_TAIL_BYTES:
                raise CliError(f"{path}: line {nul[0]}: over {MAX_NUL_TAIL_BYTES} NUL bytes "
                               "(MAX_NUL_TAIL_BYTES) without the file's end: not a text log "
                               "(/dev/zero, a device or a sparse file's hole?)")
            if not rest:
                return
            if rest[:1] not in (b"\n", b"\r"):
                raise CliError(f"{path}: line {nul[0]}: a NUL byte: not a text log (a binary "
                               "file, a device or a sparse file?)")
            # A power loss's zero-filled block, then a later `hil run`'s lines (it ends a
            # cut-off line before it appends): the NULs and the cut line's text are dropped
            # (the line stays, blank: the numbers after it hold), the appended lines read.
            nul, chunk = None, rest

    class Counted:  # the compressed bytes read so far (f.tell() fails on a pipe)
        def __init__(self, f):
            self.f, self.n = f, 0

        def read(self, size=-1):
            b = self.f.read(size)
            self.n += len(b)
            return b

    try:
        with open(path, "rb") as f:
            if f.peek(2)[:2] == b"\x1f\x8b":  # (peek: a pipe is read once)
                packed = Counted(f)
                try:
                    with gzip.GzipFile(fileobj=packed, mode="rb") as z:
                        while chunk := z.read(GZIP_CHUNK_BYTES):
                            take(chunk)
                            # (GzipFile reads ahead: `packed.n` is at most a buffer more
                            # than it has unpacked)
                            if size > max(GZIP_FREE_BYTES, MAX_GZIP_RATIO * packed.n):
                                raise CliError(
                                    f"{path}: unpacks to over {size} bytes from {packed.n} "
                                    f"compressed, beyond the {MAX_GZIP_RATIO}:1 a log "
                                    "compresses to (MAX_GZIP_RATIO): not a log (a gzip "
                                    "bomb?); a log: gunzip it and replay the plain file")
                except (OSError, EOFError, zlib.error) as e:
                    raise CliError(f"{path}: a damaged gzip file ({e})") from None
            else:
                while chunk := f.read(GZIP_CHUNK_BYTES):
                    take(chunk)
    except FileNotFoundError:
        from perception.data import path_note

        raise FileNotFoundError(f"log file not found: {path}{path_note(path)}") from None
    except IsADirectoryError:
        raise CliError(f"--log {path} is a folder, not a log file") from None
    mid = runs[:-1] if nul is not None else runs
    if mid:
        from perception.data import _line_list

        cut = [r[0] for r in mid if r[2]]
        print(f"ffc-twin: note: {path}: line{'s' if len(mid) > 1 else ''} "
              f"{_line_list([r[0] for r in mid])} run{'' if len(mid) > 1 else 's'} into "
              f"{sum(r[1] for r in mid)} NUL bytes, then a line end (a write cut off by a power "
              "loss, then appended to): the NULs are dropped"
              + (f", and the text they cut off (line {_line_list(cut)}) is left out" if cut
                 else ""), file=sys.stderr)
    if nul is not None:
        at, count, cut = nul
        print(f"ffc-twin: note: {path}: line {at} runs into {count} NUL bytes to the end of the "
              "file (a write cut off by a power loss: the file system fills the block it never "
              "wrote with zeros); " + (f"line {at} is incomplete (the log was cut off "
                                       "mid-write): left out, replaying the complete lines "
                                       "before it" if cut else "reading the lines before them"),
              file=sys.stderr)
    raw = b"".join(chunks)
    chunks.clear()  # (the text's bytes held once, not twice, while they are decoded)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        from perception.data import undecodable_line

        raise CliError(f"{path}: line {undecodable_line(e)}: not UTF-8 text (not a log?)") \
            from None


def is_jsonl(text: str) -> bool:
    return text.lstrip()[:1] == "{"


def _tests_of(records, path, n: int):
    """(tests as {name: [row dicts]} in file order, order) from the records of one of three
    formats, told apart by their first line (`is_jsonl`, `is_study_header`): the CSV above;
    the study's own `iterations.csv` (`variant,trial,iteration,action,true_status,...,
    perception,...`: one test per variant and trial, named `variant/trial`, actual =
    true_status); and a `hil run` log (JSON lines: one test per `start` event, its `iteration`
    events, actual = true_status where the hardware reported it). Errors name the file, line
    and column."""
    tests, order, done = {}, [], set()
    last = None
    for lineno, cells, test, it, u, z, actual, recorded in records:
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
                            "action": u, "perception": z, "actual": actual,
                            "recorded": _recorded(recorded, path, lineno)})
    if not tests:
        raise CliError(f"{path}: no rows after the header")
    return tests, order


def _recorded(values: dict, path, lineno) -> dict:
    """The recorded run's own estimate / reliability / stop / zero mass where the log has them
    (a study's iterations.csv, a hil log, a plain CSV with those columns), to compare with the
    replay; absent fields are left out."""
    out = {}
    for key, value in values.items():
        if value is None or str(value).strip() == "":
            continue
        if key == "reliability":
            try:
                out[key] = float(value)
            except (TypeError, ValueError, OverflowError):  # Overflow: a JSON int of 400 digits
                raise CliError(f"{path}: line {lineno}: reliability = {short_repr(value)} is "
                               "not a number in range") from None
            # γ = max of a belief: 0..1 (plus rounding), NaN where the run kept no memory.
            if not (math.isnan(out[key]) or 0.0 <= out[key] <= 1.0 + 1e-9):
                raise CliError(f"{path}: line {lineno}: reliability = {short_repr(value)} is "
                               "not a probability (0..1, or nan without memory)")
        elif key in ("stop", "zero_mass") and isinstance(value, bool):
            out[key] = value
        elif key in ("stop", "zero_mass") and str(value).strip().lower() in ("true", "false"):
            out[key] = str(value).strip().lower() == "true"  # a CSV written from booleans
        else:
            v = _int(value, path, lineno, key)
            if key in ("stop", "zero_mass"):
                if v not in (0, 1):  # (2 or -1 read as True before: a flag, or a typo?)
                    raise CliError(f"{path}: line {lineno}: {key} = {short_repr(value)} must be "
                                   "0 or 1 (or true/false)")
                v = bool(v)
            out[key] = v
    return out


STUDY_COLUMNS = ("variant", "trial", "iteration", "action", "true_status", "perception")
# What the recorded run itself decided, where its log keeps it (study and hil logs, a plain CSV
# with these columns).
RECORDED = ("estimate", "reliability", "stop", "zero_mass")
# Columns a study's iterations.csv has that the replay does not read (copied to the output).
STUDY_UNREAD = ("true_offset_mm", "inserted")
# Any name of these on the first line makes it a header; without one it is taken for data.
KNOWN_COLUMNS = frozenset(IN_COLUMNS + STUDY_COLUMNS + RECORDED + STUDY_UNREAD + ("actual",))


def is_study_header(header) -> bool:
    """The header of a study's `iterations.csv` (tests named `variant/trial`)."""
    return "test" not in header and "variant" in header and "trial" in header


def _csv_rows(reader, path):
    """The rows of `reader`; a line the csv module refuses is an error naming it."""
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as e:  # a field over csv's size limit, a stray quote under strict
            raise CliError(f"{path}: line {reader.line_num}: not a CSV row ({e})") from None
        yield row


def _csv_records(text, path):
    """(header, records, names) of a CSV log: the replay format or the study's iterations.csv.
    `header`: the column names as matched (stripped, lower case), `names`: as the file spells
    them (the output keeps them)."""
    import io

    # Lines end at \r\n, \r or \n (perception.data reads its files so): csv.reader takes a
    # CR-only file's lone \r for a new line inside an unquoted field and refuses it.
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    reader = csv.reader(io.StringIO(text))
    rows = _csv_rows(reader, path)
    first = next(rows, None)
    if first is None:
        raise CliError(f"{path}: empty file (expected a header {','.join(IN_COLUMNS)})")
    names = [h.strip() for h in first]
    header = [h.lower() for h in names]
    if not KNOWN_COLUMNS.intersection(header):
        # A file without its header: its first data row would be read as column names.
        raise CliError(f"{path}: line 1: no header line: the first line must name the columns "
                       f"{','.join(IN_COLUMNS)}[,actual] (it reads "
                       f"{short_repr(','.join(names))})")
    twice = sorted({h for h in header if header.count(h) > 1})
    if twice:
        raise CliError(f"{path}: line 1: column(s) {twice} appear more than once in the header "
                       "(which one holds the values?)")
    study = is_study_header(header)
    need = STUDY_COLUMNS if study else IN_COLUMNS
    missing = [c for c in need if c not in header]
    if missing:
        raise CliError(f"{path}: line 1: header {names} lacks {missing} "
                       f"(expected {','.join(IN_COLUMNS)}[,actual], or the study's "
                       "iterations.csv, or a `hil run` JSON-lines log)")
    col = {c: header.index(c) for c in header}
    if study:
        actual_col = "true_status"
        read = set(STUDY_COLUMNS + RECORDED + STUDY_UNREAD)
    else:
        if "actual" in header and "true_status" in header:
            raise CliError(f"{path}: line 1: both `actual` and `true_status` columns: the true "
                           "status is read from `actual` (`true_status` is its other name); "
                           "keep one")
        actual_col = next((c for c in ("actual", "true_status") if c in header), None)
        read = set(IN_COLUMNS + RECORDED + ("actual", "true_status"))
    unread = [names[i] for i, h in enumerate(header) if h not in read]
    if unread and not study:
        print(f"ffc-twin: note: {path}: column(s) {unread} are not read by the replay (copied "
              f"to the output as they are; it reads {','.join(IN_COLUMNS)}, actual and the "
              f"recorded {','.join(RECORDED)})", file=sys.stderr)
    elif unread:
        print(f"ffc-twin: note: {path}: column(s) {unread} are not a study log's; copied to "
              "the output as they are", file=sys.stderr)
    recorded = [k for k in RECORDED if k in col]

    def records():
        for lineno, row in enumerate(rows, start=2):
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
                   cells[col[actual_col]] if actual_col else None,
                   {k: cells[col[k]] for k in recorded})

    return header, records(), names


def _jsonl_records(text, path):
    """(header, records, starts) of a `hil run` log: JSON lines with `event`
    start/iteration/end; `starts[i]` is episode i+1's start event ({} where none). A last line
    cut off mid-write (no newline: the rig lost power, the process was killed) is left out with
    a note; a broken line anywhere else is an error."""
    import json

    header = ["test", "iteration", "action", "perception", "actual"]
    rows, starts = [], []
    lines = text.splitlines()
    last_line = max((i for i, line in enumerate(lines, start=1) if line.strip()), default=0)

    def starts_next(lineno):
        """True when the next non-blank line after `lineno` is a start event."""
        for line in lines[lineno:]:
            if line.strip():
                try:
                    obj = json.loads(line)
                except ValueError:  # JSONDecodeError, or an integer beyond Python's digit limit
                    return False
                return isinstance(obj, dict) and obj.get("event") == "start"
        return False

    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            if lineno == last_line and not text.endswith(("\n", "\r")):
                print(f"ffc-twin: note: {path}: line {lineno} is incomplete (the log was cut off "
                      "mid-write); replaying the complete lines before it", file=sys.stderr)
                break
            if starts_next(lineno):
                # An episode cut off mid-write, then another appended (`hil run` ends the
                # fragment's line before it appends): the fragment is the cut-off episode's.
                print(f"ffc-twin: note: {path}: line {lineno} is incomplete (its episode was "
                      "cut off mid-write before the next one started); left out",
                      file=sys.stderr)
                continue
            raise CliError(f"{path}: line {lineno}: not JSON ({e.msg})") from None
        except ValueError:
            # json parses an integer through int(), which refuses more than
            # sys.get_int_max_str_digits() (4300) digits: no log value is one.
            raise CliError(f"{path}: line {lineno}: {_long_number(line)} has more digits "
                           f"than Python reads ({sys.get_int_max_str_digits()}): not a log "
                           "value") from None
        if not isinstance(obj, dict) or "event" not in obj:
            raise CliError(f"{path}: line {lineno}: expected a JSON object with an `event`")
        if obj["event"] == "end" and starts:
            starts[-1]["_end"] = obj  # how the episode ended (replay's summary says)
        if obj["event"] == "start":
            _check_start(obj, path, lineno)
            starts.append(obj)
        elif obj["event"] == "iteration":
            missing = [k for k in ("iteration", "action", "perception") if k not in obj]
            if missing:
                raise CliError(f"{path}: line {lineno}: iteration event lacks {missing}")
            if not starts:
                starts.append({})  # iterations before any start event: one episode
            test = f"episode {len(starts)}"
            actual = obj.get("true_status")
            cells = [test, str(obj["iteration"]), str(obj["action"]), str(obj["perception"]),
                     "" if actual is None else str(actual)]
            rows.append((lineno, cells, test, obj["iteration"], obj["action"],
                         obj["perception"], actual, {k: obj.get(k) for k in RECORDED}))
    return header, rows, starts


def _long_number(line: str) -> str:
    """Which field of a JSON line holds an integer too long to read, as `field 'x'`."""
    import re

    digits = sys.get_int_max_str_digits() + 1
    found = re.search(r'"((?:[^"\\]|\\.)*)"\s*:\s*-?[0-9]{' + str(digits) + "}", line)
    return f"field {found.group(1)!r}" if found else "a number"


# A start event's fields the replay reads, and what each must hold (None: absent, or a log from
# before it was kept): the text of the scenario and p(z|s) the episode ran with, its policy.
START_TEXT_FIELDS = ("variant", "scenario_yaml", "memory_counts_text")


def _check_start(obj, path, lineno):
    for key in START_TEXT_FIELDS:
        value = obj.get(key)
        if value is not None and not isinstance(value, str):
            raise CliError(f"{path}: line {lineno}: start event's {key} = "
                           f"{short_repr(value)} is not a string")


def _say_episode_ends(summary, starts, order):
    """How a hil log's episodes ended, from their end events: a fault or a cut-off episode is
    replayed up to where it stopped and counts under "without stop", so say which they were;
    an episode with no iteration has nothing to replay (its number is kept in the CSV)."""
    ends = [start.get("_end") for start in starts]
    groups = {
        "episodes_ended_by_fault": [i for i, e in enumerate(ends, 1)
                                    if e and e.get("outcome") == "fault"],
        "episodes_without_end": [i for i, (st, e) in enumerate(zip(starts, ends, strict=True), 1)
                                 if st and not e],
        "episodes_without_iterations": [i for i in range(1, len(starts) + 1)
                                        if f"episode {i}" not in order],
    }
    words = {"episodes_ended_by_fault": "ended by a fault (replayed up to it)",
             "episodes_without_end": "have no end event (cut off: replayed up to the cut)",
             "episodes_without_iterations": "have no iteration (not replayed)"}
    for key, found in groups.items():
        summary[key] = found
        if found:
            print(f"  episode(s) {', '.join(map(str, found))} {words[key]}")


def _note_first_actions(tests, order, path):
    """A plain log whose iteration 0 has a move: `action` is the move made before the row's
    stroke (u_0 = 0), so a log keeping the move made after it is one row off; replayed as
    written, with a note."""
    moved = [name for name in order if tests[name][0]["action"] != 0]
    if moved:
        shown = ", ".join(repr(name) for name in moved[:5]) + (", ..." if len(moved) > 5 else "")
        print(f"ffc-twin: note: {path}: {len(moved)} test(s) ({shown}) have an action at "
              "iteration 0: `action` is the move made before the row's stroke (0 before the "
              "first); a log of the move made after each stroke is one row off", file=sys.stderr)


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
            # The test's cap K: rows from iteration K on, which a run with this cap never
            # makes, are replayed all the same (the log has them) and flagged in the summary.
            row["cap"] = policy_of.max_iterations
    return tests


def summarize(tests, order, reliability_tol: float = STORED_RELIABILITY_TOL) -> dict:
    """The summary of a replayed log; a recorded reliability agrees within `reliability_tol`."""
    rows = [r for name in order for r in tests[name]]
    action_mismatch, stop_early, not_stopped, past_cap = [], [], [], []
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
        cap = t[0].get("cap")
        if cap is not None and len(t) > cap:
            past_cap.append({"test": name, "recorded_iterations": len(t), "cap": cap,
                             "stop_iteration": first_stop})
        if first_stop is None:
            not_stopped.append(name)
        else:
            stops += 1
            act = t[first_stop]["actual"]
            if act is not None:
                correct += act == 0
                false += act != 0
    # Where the log keeps the run's own decisions: do they come out again?
    decided = {"estimate": [], "reliability": [], "stop": [], "zero_mass": []}
    for r in rows:
        rec = r["recorded"]
        if "estimate" in rec and rec["estimate"] != r["estimate"]:
            decided["estimate"].append((r, rec["estimate"], r["estimate"]))
        if "reliability" in rec and not _same_reliability(rec["reliability"], r["reliability"],
                                                          reliability_tol):
            decided["reliability"].append((r, rec["reliability"], r["reliability"]))
        for k in ("stop", "zero_mass"):
            if k in rec and rec[k] != r[k]:
                decided[k].append((r, rec[k], r[k]))
    known = [r for r in rows if r["actual"] is not None]
    out = {"tests": len(order), "rows": len(rows),
           "zero_mass_events": sum(r["zero_mass"] for r in rows),
           "stopped_tests": stops, "tests_without_stop": len(not_stopped),
           "action_mismatches": len(action_mismatch), "stops_before_log_end": len(stop_early),
           "rows_with_recorded_decisions": sum(bool(r["recorded"]) for r in rows),
           "reliability_tolerance": reliability_tol,
           **{f"{k}_mismatches": len(v) for k, v in decided.items()},
           # tests logged past the cap K, and those whose first stop lies past it (a run
           # with this K ends them at K without stop)
           "tests_past_cap": len(past_cap),
           "stops_past_cap": sum(d["stop_iteration"] is not None
                                 and d["stop_iteration"] >= d["cap"] for d in past_cap),
           "mismatch_details": action_mismatch[:20], "early_stop_details": stop_early[:20],
           "past_cap_details": past_cap[:20],
           "decision_mismatch_details": [
               {"test": r["test"], "iteration": r["iteration"], "field": k, "recorded": a,
                "implementation": b} for k, v in decided.items() for r, a, b in v][:20]}
    if known:
        out["rows_with_actual"] = len(known)
        out["perception_accuracy"] = sum(r["perception"] == r["actual"] for r in known) / len(known)
        out["estimate_accuracy"] = sum(r["estimate"] == r["actual"] for r in known) / len(known)
        out["correct_stops"] = int(correct)
        out["false_stops"] = int(false)
    return out


def _same_reliability(recorded: float, replayed: float, tol: float) -> bool:
    """Equal within `tol`, the precision the log keeps; NaN (no memory) matches NaN."""
    if math.isnan(recorded) or math.isnan(replayed):
        return math.isnan(recorded) and math.isnan(replayed)
    return abs(recorded - replayed) <= tol


def out_columns(header) -> list:
    """The names of the replay's own columns: `replay_` before each one the input already has
    (a study's iterations.csv, a plain log's recorded decisions), again until it is new (the
    output of a replay replayed again); compared in lower case, as the header is read."""
    taken = {h.lower() for h in header}
    out = []
    for c in OUT_EXTRA:
        while c in taken:
            c = f"replay_{c}"
        taken.add(c)
        out.append(c)
    return out


def write_out(path, header, tests, order):
    """The input's columns (`header`: as the file names them) and the replay's."""
    # Whole or as it was: an interrupt or a full disk once left a cut table over the old one.
    with atomic_output(path, newline="") as f:
        w = csv.writer(f)
        w.writerow(list(header) + out_columns(header))
        for name in order:
            for r in tests[name]:
                g = r["reliability"]
                w.writerow(r["cells"] + [r["estimate"], "nan" if math.isnan(g) else f"{g:.9g}",
                                         int(r["stop"]), int(r["zero_mass"])])


def study_scenario(log_path, header, args):
    """(scenario, rows, counts name) of the study a study's `iterations.csv` was run with, from
    the `study.sqlite` beside it (`rows`: (trials, iterations) the store holds, to check the log
    is its own; counts name: its p(z|s) file, see `_stored_scenario`); (None, None, None) for
    another log, or when `--scenario` names one. A study log without
    its store is replayed with the default scenario, and a note says so."""
    import sqlite3
    from pathlib import Path

    from studies.store import STORE_NAME

    if getattr(args, "scenario", None) or not is_study_header(header):
        return None, None, None
    store = Path(log_path).parent / STORE_NAME
    if not store.is_file():
        print(f"ffc-twin: note: {log_path} is a study's log but no {STORE_NAME} is beside it: "
              "replaying with the default scenario's memory settings (give --scenario or "
              "--counts/--alpha/--gamma to match the study)", file=sys.stderr)
        return None, None, None
    try:
        conn = sqlite3.connect(f"{store.resolve().as_uri()}?mode=ro", uri=True)
        try:
            meta = dict(conn.execute("SELECT key, value FROM meta"))
            # Tests are the (variant, trial) pairs with iterations: a trial that faulted before
            # its first stroke is in `trials` but not in the log.
            rows = tuple(conn.execute(q).fetchone()[0] for q in (
                "SELECT COUNT(*) FROM (SELECT DISTINCT variant, trial FROM iterations)",
                "SELECT COUNT(*) FROM iterations"))
        finally:
            conn.close()
    except sqlite3.Error as e:
        hint = ""
        if Path(f"{store}-wal").exists() or "readonly" in str(e):
            # A store a run still has open, or one whose run was killed: its WAL needs a
            # -shm file beside it, which a reader must be able to create.
            hint = ("; the store still has its write-ahead log (a study running or killed "
                    "before it closed the store): finish it with --resume, or replay from a "
                    "copy of the folder you can write")
        raise CliError(f"{store}: cannot read the study's stored scenario ({e}){hint}") from None
    if "scenario_yaml" not in meta:
        raise CliError(f"{store}: no stored scenario (not a study store?)")
    from studies.cmd_study import STUDY_SCENARIO_NAME

    print(f"replaying with the memory settings of the study's stored scenario ({store})")
    scenario, counts_name = _stored_scenario(meta["scenario_yaml"], STUDY_SCENARIO_NAME,
                                             meta.get("memory_counts_text"), "the study",
                                             str(store))
    return scenario, rows, counts_name


def _stored_scenario(yaml_text, name, counts_text, who, where):
    """(scenario, counts name): a scenario stored with a run, its memory reading the p(z|s)
    text stored with it (even if the file has changed or gone since; None = the file as it
    is) through a temporary copy, and the file name the run used, to report."""
    from pathlib import Path

    from twin.scenario import LoadScenario, ScenarioError

    try:
        scenario = LoadScenario(data=yaml_text, scenario_name=name)
    except ScenarioError as e:
        raise CliError(f"{where}: the stored scenario does not load: {e}") from None
    if counts_text is not None:
        import atexit
        import os
        import tempfile

        path = Path(scenario.memory.counts_file)
        if not path.is_file() or path.read_text() != counts_text:
            print(f"ffc-twin: note: {path} is {'gone' if not path.is_file() else 'changed'} "
                  f"since {who} ran; replaying with the p(z|s) stored in {where}",
                  file=sys.stderr)
        fd, copy = tempfile.mkstemp(suffix=path.suffix or ".json", prefix="ffc-twin-counts-")
        with os.fdopen(fd, "w") as f:
            f.write(counts_text)
        atexit.register(os.remove, copy)
        scenario.memory.counts_file = copy
        return scenario, str(path)
    return scenario, None


def _stored_settings(args, scenario, counts_name, where):
    """Settings of a stored scenario (`_stored_scenario`'s; None: the default one). A stored
    p(z|s) text that does not load is named where it is stored (`where`, its field
    memory_counts_text), not by the temporary copy it is read through (gone on exit)."""
    try:
        return Settings(args, scenario=scenario, counts_name=counts_name)
    except CliError as e:
        copy = scenario.memory.counts_file if scenario is not None and counts_name else None
        if copy and copy in str(e):
            raise CliError(str(e).replace(copy, f"{where}: memory_counts_text (the p(z|s) "
                                                f"stored for {counts_name})")) from None
        raise


def hil_settings(starts, args, path):
    """Per episode (`starts[i]`, its start event): (Settings, policy name) — the scenario and
    p(z|s) stored in the event and its variant, unless `--scenario` / `--policy` say otherwise.
    A log from before the start event kept them uses the default scenario (a note says so)."""
    from twin.episode import HIL_SCENARIO_NAME

    given = getattr(args, "scenario", None)
    cache, out, old = {}, [], 0
    for i, start in enumerate(starts, start=1):
        variant = args.policy or start.get("variant") or "with_memory"
        key = (None, None) if given else (start.get("scenario_yaml"),
                                          start.get("memory_counts_text"))
        old += key[0] is None and not given
        if key not in cache:
            scenario, counts_name = (None, None) if key[0] is None else _stored_scenario(
                key[0], HIL_SCENARIO_NAME, key[1], "the episode", f"{path} (episode {i})")
            cache[key] = _stored_settings(args, scenario, counts_name, f"{path} (episode {i})")
        out.append((cache[key], variant))
    if old:
        print(f"ffc-twin: note: {path}: {old} episode(s) keep no scenario in their start event "
              "(logged before ffc-twin stored it): replayed with the default scenario's memory "
              "settings (give --scenario or --counts/--alpha/--gamma to match the run)",
              file=sys.stderr)
    elif starts and not given:
        print(f"replaying each episode with the memory settings and p(z|s) stored in its start "
              f"event ({path})")
    return out


def _refuse_out_onto_inputs(args, header=None, settings=()) -> None:
    """--out is none of the files the replay reads: the log (a hil log: its run's only copy),
    the study store beside a study's log (`header`: the log's columns, once read), --counts,
    --scenario and the counts file of each memory setting used (`settings`)."""
    from pathlib import Path

    from studies.store import STORE_NAME

    if same_file(args.out, args.log):
        # The replay's CSV would replace the record it replays (a hil log: its only copy).
        raise CliError(f"--out {args.out} is the --log being replayed: give another file")
    inputs = [("--counts", args.counts), ("--scenario", getattr(args, "scenario", None))]
    if header is not None and is_study_header(header):
        # (refused with --scenario too, when the store is not read: it is the log's study)
        inputs.append((f"the {STORE_NAME} beside --log",
                       str(Path(args.log).parent / STORE_NAME)))
    inputs += [("memory.counts_file", e.counts_file) for e in settings
               if e.counts_name is None and e.counts_file]  # (not a stored text's temp copy)
    refuse_output_onto_inputs("--out", args.out, inputs)


def _warn_training_overlap(args, settings) -> None:
    """A `CountsTrainingOverlapWarning` for each counts file the replay's memory reads that
    counted series its model trained on (`perception.selection.training_overlap_note`), as
    `reliability analyze` and a study warn of it: once per file, none for a p(z|s) text stored
    with the run (`Settings.training_overlap_note`) or where `--policy without_memory` reads
    none."""
    import warnings

    from perception.selection import CountsTrainingOverlapWarning, reads_counts

    if args.policy is not None and not reads_counts(args.policy):
        return
    said = set()
    for e in settings:
        if e.counts_file in said:
            continue
        said.add(e.counts_file)
        note = e.training_overlap_note()
        if note:
            warnings.warn(note, CountsTrainingOverlapWarning, stacklevel=2)


def run(args) -> int:
    _refuse_out_onto_inputs(args)
    text = read_log_text(args.log)
    store_rows = per_episode = None
    plain = False  # a plain CSV log (not a study's iterations.csv, not a hil log)
    if is_jsonl(text):
        header, records, starts = _jsonl_records(text, args.log)
        names = header
        per_episode = hil_settings(starts, args, args.log)
        st = per_episode[0][0] if per_episode else Settings(args)
    else:
        header, records, names = _csv_records(text, args.log)
        _refuse_out_onto_inputs(args, header)
        plain = not is_study_header(header)
        stored, store_rows, counts_name = study_scenario(args.log, header, args)
        from pathlib import Path

        from studies.store import STORE_NAME

        st = _stored_settings(args, stored, counts_name,
                              str(Path(args.log).parent / STORE_NAME))
    every = [st] + [e for e, _ in per_episode or []]  # (the study's and each episode's)
    _refuse_out_onto_inputs(args, settings=every)
    _warn_training_overlap(args, every)
    # After the inputs (one of those is refused even with --force), before the replay: a
    # study's own trials.csv was replaced unasked. A device or stdout is no existing file.
    if existing_output_file(args.out) and not args.force:
        raise CliError(f"--out {args.out} exists; pass --force to overwrite it")
    tests, order = _tests_of(records, args.log, st.n)
    tol = PLAIN_RELIABILITY_TOL if plain else STORED_RELIABILITY_TOL
    if plain:
        _note_first_actions(tests, order, args.log)
    if store_rows is not None:
        logged = (len(order), sum(len(tests[name]) for name in order))
        if logged != store_rows:
            from studies.store import STORE_NAME

            raise CliError(f"{args.log}: the {STORE_NAME} beside it holds {store_rows[0]} "
                           f"tests and {store_rows[1]} iterations, the log {logged[0]} tests "
                           f"and {logged[1]} rows: not this log's study (move the log next to "
                           "its own store, or give --scenario to replay with other settings)")
    policy = st.policy()
    # Each test's (settings, policy name): a study's variant is its policy, a hil episode has
    # its start event's variant and memory settings; --policy names one for all.
    if per_episode:
        sizes = sorted({e.n for e, _ in per_episode})
        if len(sizes) > 1:
            raise CliError(f"{args.log}: its episodes were run with different regions.n "
                           f"({sizes}); replay them one log at a time")
        of_test = {name: per_episode[int(name.split()[1]) - 1] for name in order}
        kind = "episode"
    elif is_study_header(header) and args.policy is None:
        of_test = {name: (st, name.split("/", 1)[0]) for name in order}
        kind = "variant"
    else:
        of_test = None
    policy_for = None
    if of_test is not None:
        from reliability.memory import POLICIES

        unknown = sorted({v for _, v in of_test.values()} - set(POLICIES))
        if unknown:
            where = "" if kind == "variant" else " (episode(s) " + ", ".join(
                name.split()[1] for name in order if of_test[name][1] in unknown) + ")"
            raise CliError(f"{args.log}: variant(s) {unknown}{where} are not policies "
                           f"({sorted(POLICIES)}); give --policy")
        built = {}
        for settings, variant in of_test.values():
            if (id(settings), variant) not in built:
                built[id(settings), variant] = settings.policy(variant)
        policy_for = lambda name: built[id(of_test[name][0]), of_test[name][1]]  # noqa: E731
        print(f"each {kind} replayed with its own policy: "
              f"{', '.join(sorted({v for _, v in of_test.values()}))}")
    replay(tests, order, policy, policy_for)
    write_out(args.out, names, tests, order)
    s = summarize(tests, order, tol)
    who = f"each {kind}'s own policy" if policy_for else policy.name
    distinct = list({id(e): e for e, _ in per_episode or []}.values())
    shown = ("settings per episode, below" if len(distinct) > 1
             else f"γ = {st.gamma:.12g}, α = {st.alpha:g}")  # (:g shows 0.99999999 as 1)
    print(f"replayed {s['tests']} tests, {s['rows']} rows with {who} ({shown}) -> {args.out}")
    if per_episode is not None:
        _say_episode_ends(s, starts, order)
    if len(distinct) > 1:
        for i, (e, variant) in enumerate(per_episode, start=1):
            counts = e.describe()["counts"]
            counts = "the study's counts" if counts == "study" else counts
            print(f"  episode {i}: {variant}, γ = {e.gamma:.12g}, α = {e.alpha:g}, "
                  f"p(z|s) {counts}")
        s["episode_settings"] = [dict(e.describe(), policy=v) for e, v in per_episode]
    print(f"  stopped tests {s['stopped_tests']}, without stop {s['tests_without_stop']}, "
          f"zero-mass events {s['zero_mass_events']}")
    if s["tests_past_cap"]:
        caps = sorted({d["cap"] for d in s["past_cap_details"]})
        cap = f"K = {caps[0]}" if len(caps) == 1 else "their cap K"
        print(f"  note: {s['tests_past_cap']} test(s) logged past {cap} (--max-iter, scenario "
              f"memory.max_iterations), their rows kept and replayed; {s['stops_past_cap']} of "
              f"them first meet the stop rule past it, where a run with this K ends without "
              f"stop: {', '.join(repr(d['test']) for d in s['past_cap_details'][:5])}"
              + (", ..." if s["tests_past_cap"] > 5 else ""))
    print(f"  recorded action != -ŝ of the implementation: {s['action_mismatches']}; "
          f"stop rule met before the log ends: {s['stops_before_log_end']}")
    if s["rows_with_recorded_decisions"]:
        print(f"  recorded decisions != the implementation's ({s['rows_with_recorded_decisions']}"
              f" rows): estimate {s['estimate_mismatches']}, reliability "
              f"{s['reliability_mismatches']} (beyond {tol:g}), stop {s['stop_mismatches']}, zero mass "
              f"{s['zero_mass_mismatches']}")
    if "rows_with_actual" in s:
        print(f"  accuracy vs actual ({s['rows_with_actual']} rows): perception "
              f"{s['perception_accuracy']:.4f}, estimate {s['estimate_accuracy']:.4f}; stops "
              f"correct {s['correct_stops']}, false {s['false_stops']}")
    if args.json:
        s["settings"] = st.describe()
        if policy_for:  # (st names one policy; each variant/episode had its own)
            s["settings"]["policy"] = sorted({v for _, v in of_test.values()})
        s["out"] = str(args.out)
        emit_json(s)
    return 0
