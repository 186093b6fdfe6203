"""`reliability replay` logs and `reliability analyze --counts` files the QA fuzzing found
mishandled: each is read, or refused with one error naming the file, line and field (exit 2)."""

import json
import warnings

import numpy as np
import pytest

from reliability import filter as bf
from reliability.memory import MAX_COUNT, load_counts_file, matrix_from_file
from twin.cli import main

ROWS = [("a", 0, 0, 2, 2), ("a", 1, -2, 0, 0), ("b", 0, 0, -1, -1), ("b", 1, 1, 0, 0)]


def _csv(end):
    lines = ["test,iteration,action,perception,actual"] + [",".join(map(str, r)) for r in ROWS]
    return end.join(lines) + end


def _replay(tmp_path, capsys, text, name="log"):
    log = tmp_path / name
    log.write_bytes(text.encode() if isinstance(text, str) else text)
    out = tmp_path / "out.csv"
    rc = main(["reliability", "replay", "--log", str(log), "--out", str(out), "--json"])
    captured = capsys.readouterr()
    return rc, captured, log, out


@pytest.mark.parametrize("end", ["\r", "\r\n", "\n"])
def test_replay_reads_csv_whatever_its_line_ends(tmp_path, capsys, end):
    rc, cap, log, out = _replay(tmp_path, capsys, _csv(end), "log.csv")
    assert rc == 0, cap.err
    s = json.loads(cap.out.strip().splitlines()[-1])
    assert (s["tests"], s["rows"], s["perception_accuracy"]) == (2, 4, 1.0)
    assert out.read_text().splitlines()[1].startswith("a,0,0,2,2,")


def test_replay_a_line_csv_refuses_is_named(tmp_path, capsys):
    import csv

    text = _csv("\n") + "c,0,0," + "1" * (csv.field_size_limit() + 1) + ",0\n"
    rc, cap, log, _ = _replay(tmp_path, capsys, text, "big.csv")
    assert rc == 2
    assert f"{log}: line 6: not a CSV row (field larger than field limit" in cap.err


def _jsonl(start=None, iteration=None):
    start = {"event": "start", "variant": "with_memory"} | (start or {})
    it = {"event": "iteration", "iteration": 0, "action": 0, "perception": 2,
          "true_status": 2} | (iteration or {})
    return "\n".join([json.dumps(start), json.dumps(it),
                      json.dumps({"event": "end", "outcome": "success"})]) + "\n"


@pytest.mark.parametrize("field", ["perception", "action", "iteration", "true_status"])
def test_replay_an_integer_beyond_float64_names_line_and_field(tmp_path, capsys, field):
    rc, cap, log, _ = _replay(tmp_path, capsys, _jsonl(iteration={field: 10 ** 400}))
    assert rc == 2, cap.err
    column = "actual" if field == "true_status" else field
    assert f"{log}: line 2: {column} = 10000000000000000000... (401 characters) is out of " \
           "range" in cap.err


def test_replay_a_recorded_reliability_beyond_float64(tmp_path, capsys):
    rc, cap, log, _ = _replay(tmp_path, capsys, _jsonl(iteration={"reliability": 10 ** 400}))
    assert rc == 2
    assert f"{log}: line 2: reliability = 1000" in cap.err and "not a number in range" in cap.err


@pytest.mark.parametrize("field, value, message", [
    ("reliability", "1e400", "reliability = '1e400' is not a probability"),
    ("reliability", "-inf", "reliability = '-inf' is not a probability"),
    ("reliability", "1.5", "reliability = '1.5' is not a probability"),
    ("estimate", "1e400", "estimate = '1e400' is not an integer"),
    ("stop", "yes", "stop = 'yes' is not a number"),
    ("zero_mass", "0.5", "zero_mass = '0.5' is not an integer"),
])
def test_replay_a_plain_logs_bad_recorded_decision_is_named(tmp_path, capsys, field, value,
                                                            message):
    text = _csv("\n").replace("actual\n", f"actual,{field}\n", 1)
    lines = text.splitlines()
    text = "\n".join([lines[0]] + [line + "," for line in lines[1:]]) + "\n"
    text = text.replace("a,1,-2,0,0,", f"a,1,-2,0,0,{value}")  # line 3; the rest left empty
    rc, cap, log, _ = _replay(tmp_path, capsys, text, "log.csv")
    assert rc == 2, cap.err
    assert f"{log}: line 3: {message}" in cap.err


def test_replay_a_plain_logs_nan_reliability_is_a_mismatch_not_an_error(tmp_path, capsys):
    """nan is what a no-memory run records: against the with-memory replay, a mismatch."""
    text = _csv("\n").replace("actual\n", "actual,reliability\n", 1)
    text = text.replace("a,0,0,2,2\n", "a,0,0,2,2,nan\n").replace("a,1,-2,0,0\n",
                                                                 "a,1,-2,0,0,\n")
    text = text.replace("b,0,0,-1,-1\n", "b,0,0,-1,-1,\n").replace("b,1,1,0,0\n",
                                                                   "b,1,1,0,0,\n")
    rc, cap, log, _ = _replay(tmp_path, capsys, text, "log.csv")
    assert rc == 0, cap.err
    s = json.loads(cap.out.strip().splitlines()[-1])
    assert (s["rows_with_recorded_decisions"], s["reliability_mismatches"]) == (1, 1)


def test_replay_an_integer_beyond_pythons_digit_limit(tmp_path, capsys):
    text = _jsonl().replace('"perception": 2', '"perception": ' + "9" * 5000)
    rc, cap, log, _ = _replay(tmp_path, capsys, text)
    assert rc == 2
    assert f"{log}: line 2: field 'perception' has more digits than Python reads" in cap.err
    # A broken line just before such a line: the look-ahead for a start event after it
    # (a cut-off episode's fragment) reads the long line too.
    lines = text.splitlines()
    text = "\n".join([lines[0], '{"event": "iter', lines[1]]) + "\n"
    rc, cap, log, _ = _replay(tmp_path, capsys, text)
    assert rc == 2 and f"{log}: line 2: not JSON" in cap.err


@pytest.mark.parametrize("field, value", [("scenario_yaml", 5), ("variant", ["x"]),
                                          ("memory_counts_text", 5), ("variant", {"a": 1})])
def test_replay_a_start_event_field_of_the_wrong_type(tmp_path, capsys, field, value):
    rc, cap, log, _ = _replay(tmp_path, capsys, _jsonl(start={field: value}))
    assert rc == 2, cap.err
    assert f"{log}: line 1: start event's {field} = {value!r} is not a string" in cap.err


def test_replay_a_stored_scenario_nested_too_deeply(tmp_path, capsys):
    deep = "a: " + "[" * 5000 + "]" * 5000 + "\n"
    rc, cap, log, _ = _replay(tmp_path, capsys, _jsonl(start={"scenario_yaml": deep}))
    assert rc == 2
    assert f"{log} (episode 1): the stored scenario does not load: <scenario text>: nested too " \
           "deeply" in cap.err


def _counts_json(tmp_path, name="c.json", **extra):
    p = tmp_path / name
    p.write_text(json.dumps({"counts": bf.STUDY_COUNTS.tolist()} | extra))
    return p


def test_counts_integer_beyond_pythons_digit_limit_names_the_file(tmp_path, capsys):
    p = tmp_path / "huge.json"
    p.write_text(json.dumps({"counts": bf.STUDY_COUNTS.tolist()}).replace("55", "9" * 5000, 1))
    with pytest.raises(bf.FilterError, match=r"huge\.json: a number of more than 4300 digits"):
        load_counts_file(p)
    assert main(["reliability", "analyze", "--counts", str(p)]) == 2
    assert f"ffc-twin: error: {p}: a number of more than" in capsys.readouterr().err


@pytest.mark.parametrize("smoothing", [1e308, MAX_COUNT * 2, 10 ** 400, -1, float("nan"),
                                       float("inf")],
                         ids=["1e308", "2e15", "int400", "neg", "nan", "inf"])
def test_counts_smoothing_is_bounded_like_the_counts(tmp_path, capsys, smoothing):
    p = _counts_json(tmp_path, smoothing=smoothing)
    with pytest.raises(bf.FilterError, match=r"c\.json: 'smoothing' = .* must be a number in "
                                             r"\[0, 1e\+15\]"):
        load_counts_file(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["reliability", "analyze", "--counts", str(p)]) == 2
    assert f"{p}: 'smoothing'" in capsys.readouterr().err


def test_counts_smoothing_at_its_bound_reads(tmp_path):
    kind, counts = load_counts_file(_counts_json(tmp_path, smoothing=MAX_COUNT))
    assert kind == "counts" and np.allclose(counts, bf.STUDY_COUNTS + MAX_COUNT)
    assert np.allclose(matrix_from_file(_counts_json(tmp_path, smoothing=MAX_COUNT)), 1 / 7)


def test_matrix_from_counts_whose_row_sums_overflow_without_alpha():
    # Before, the overflow branch divided through by alpha = 0 (RuntimeWarning, NaN matrix).
    c = np.full((7, 7), 1e308)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = bf.matrix_from_counts(c, 0.0)
        assert np.allclose(bf.validate_matrix(m), 1 / 7)
        c[0] = [1e308, 1e308, 0, 0, 0, 0, 0]
        assert np.allclose(bf.matrix_from_counts(c, 0.0)[0], [0.5, 0.5, 0, 0, 0, 0, 0])
        # alpha > 0 with a row sum beyond float64 (dividing by alpha alone left it inf)
        assert np.allclose(bf.matrix_from_counts(c, 1e300)[1], 1 / 7)


@pytest.mark.parametrize("cell", ["7_2", "\uff17\uff12", "1_000"])
@pytest.mark.parametrize("line", [0, 3])
def test_counts_csv_cells_use_the_series_loaders_number_syntax(tmp_path, cell, line):
    rows = [list(map(str, r)) for r in bf.STUDY_COUNTS]
    rows[line][0] = cell
    p = tmp_path / "c.csv"
    p.write_text("".join(",".join(r) + "\n" for r in rows), encoding="utf-8")
    # On line 1 too: a garbled number is not a header word.
    with pytest.raises(bf.FilterError, match=rf"c\.csv: line {line + 1}: not a row of "
                                             "comma-separated numbers"):
        load_counts_file(p)
    rows[line][0] = "72"
    p.write_text("L3,L2,L1,M,R1,R2,R3\n" + "".join(",".join(r) + "\n" for r in rows))
    assert load_counts_file(p)[1][line][0] == 72
