"""`ffc-twin reliability analyze|replay`: JSON output, files, and clear errors (exit 2)."""

import csv
import json

import numpy as np
import pytest

from twin.cli import main


def _last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_analyze_json(capsys):
    assert main(["reliability", "analyze", "--max-iter", "8", "--json"]) == 0
    d = _last_json(capsys)
    assert [r["s0"] for r in d["per_status"]] == list(range(-3, 4))
    assert set(d["per_status"][0]) >= {"s0", "p_correct", "p_false_stop", "p_no_stop",
                                       "e_insertions"}
    assert 0 < d["mean"]["p_false_stop"] < 1e-3
    assert d["settings"]["gamma"] == 0.999


def test_a_gamma_target_close_to_one_is_printed_as_given(capsys):
    """`:g` printed γ = 0.99999999 as 'γ = 1', a target no belief reaches."""
    assert main(["reliability", "analyze", "--max-iter", "4", "--gamma", "0.99999999"]) == 0
    assert "γ = 0.99999999," in capsys.readouterr().out


def test_analyze_says_when_the_perceptions_drawn_are_the_counts_at_another_alpha(capsys):
    # --truth-alpha alone changed the figures (1.8e-3 against 3.2e-4) with no word of it in
    # the header or the JSON settings
    assert main(["reliability", "analyze", "--max-iter", "8", "--json"]) == 0
    plain = capsys.readouterr().out
    assert "truth" not in plain.splitlines()[0]
    assert "truth_alpha" not in json.loads(plain.strip().splitlines()[-1])["settings"]
    assert main(["reliability", "analyze", "--max-iter", "8", "--truth-alpha", "0.5",
                 "--json"]) == 0
    out = capsys.readouterr().out
    assert "; truth: the counts at α 0.5; prune 1e-15" in out.splitlines()[0]
    assert json.loads(out.strip().splitlines()[-1])["settings"]["truth_alpha"] == 0.5
    # the initial weights and the prune threshold change the figures too: both said
    assert main(["reliability", "analyze", "--max-iter", "8", "--initial", "1", "0", "0", "0",
                 "0", "0", "3", "--prune", "1e-12", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].endswith("; initial 0.25 0 0 0 0 0 0.75; prune 1e-12")
    settings = json.loads(out.strip().splitlines()[-1])["settings"]
    assert settings["initial"] == [0.25, 0, 0, 0, 0, 0, 0.75] and settings["prune"] == 1e-12
    assert json.loads(plain.strip().splitlines()[-1])["settings"]["initial"] == "uniform"


def test_analyze_frontier(tmp_path, capsys):
    prefix = tmp_path / "fr"
    assert main(["reliability", "analyze", "--max-iter", "4", "--frontier", str(prefix),
                 "--frontier-gammas", "0.99", "0.999", "--frontier-alphas", "0", "--json",
                 "--quiet"]) == 0
    d = _last_json(capsys)
    assert (tmp_path / "fr.csv").is_file() and (tmp_path / "fr.png").is_file()
    assert {r["policy"] for r in d["frontier"]["rows"]} == {"with_memory", "bayes_stop",
                                                            "without_memory"}
    # PREFIX.csv with a dot in PREFIX (not `pre.csv`); one of the two files names both.
    for given, base in (("run.v2", "run.v2"), ("run.v3.csv", "run.v3")):
        assert main(["reliability", "analyze", "--max-iter", "2", "--frontier",
                     str(tmp_path / given), "--frontier-gammas", "0.99", "--frontier-alphas",
                     "0", "--quiet"]) == 0
        assert (tmp_path / f"{base}.csv").is_file() and (tmp_path / f"{base}.png").is_file()
    assert not (tmp_path / "run.csv").exists()


def test_one_name_per_insertions_figure_in_the_table_and_the_frontier(tmp_path, capsys):
    """The same policy/γ/K/α in `mean` and in its frontier row: each name shared by the two
    holds the same figure there, in the CSV too (`e_insertions` was E[ins | stop] in `mean`
    and the all-episodes mean in the frontier: 2.1085 against 2.8521)."""
    prefix = tmp_path / "f"
    assert main(["reliability", "analyze", "--gamma", "0.9999999", "--max-iter", "3",
                 "--alpha", "0", "--frontier", str(prefix), "--frontier-gammas", "0.9999999",
                 "--frontier-alphas", "0", "--json", "--quiet"]) == 0
    d = _last_json(capsys)
    m = d["mean"]
    row = next(r for r in d["frontier"]["rows"] if r["policy"] == "with_memory")
    assert m["p_no_stop"] > 0.1  # (the two means differ: a name mix-up would show)
    assert m["e_insertions_all"] != pytest.approx(m["e_insertions_given_stop"], rel=1e-3)
    assert m["e_insertions"] == m["e_insertions_given_stop"]  # one quantity, two names
    for r in d["per_status"]:
        assert r["e_insertions"] == r["e_insertions_given_stop"] or (
            np.isnan(r["e_insertions"]) and np.isnan(r["e_insertions_given_stop"]))
    shared = set(m) & set(row)
    assert {"e_insertions_all", "e_insertions_given_stop"} <= shared
    for key in shared:
        assert row[key] == pytest.approx(m[key], rel=1e-12), key
    with open(f"{prefix}.csv") as f:
        got = next(r for r in csv.DictReader(f) if r["policy"] == "with_memory")
    assert "e_insertions" not in got  # the old column's readers fail, not misread
    for key in ("e_insertions_all", "e_insertions_given_stop"):
        assert float(got[key]) == pytest.approx(m[key], rel=1e-9), key


@pytest.mark.parametrize("argv, message", [
    (["--gamma", "1.5"], "--gamma 1.5"),
    (["--gamma", "0"], "--gamma 0"),
    (["--max-iter", "0"], "--max-iter 0"),
    (["--alpha", "-1"], "--alpha -1"),
    (["--frontier-gammas", "0.9"], "--frontier-gammas set the sweep of --frontier"),
    (["--initial", "inf", "1", "1", "1", "1", "1", "1"], "--initial [inf, 1.0, "),
])
def test_analyze_bad_options(argv, message, capsys):
    assert main(["reliability", "analyze", *argv]) == 2
    assert message in capsys.readouterr().err


def test_analyze_bad_counts_file(tmp_path, capsys):
    f = tmp_path / "c.csv"
    f.write_text("1,0,0\n0,1,0\n0,0,1\n")
    assert main(["reliability", "analyze", "--counts", str(f)]) == 2
    assert "c.csv: line 1: 3 values, expected 7" in capsys.readouterr().err
    assert main(["reliability", "analyze", "--counts", str(tmp_path / "none.csv")]) == 2
    assert "not found" in capsys.readouterr().err
    # a bad cell by its statuses and its row/column (was 0-based [2][3], i.e. CSV line 3)
    rows = [["1"] * 7 for _ in range(7)]
    rows[2][3] = "-4"
    f.write_text("\n".join(",".join(r) for r in rows) + "\n")
    assert main(["reliability", "analyze", "--counts", str(f)]) == 2
    assert "confusion count of true status -1, perceived +0 (row 3, column 4) = -4 is " \
           "negative" in capsys.readouterr().err


def test_a_bad_frontier_sweep_is_refused_before_the_analysis(tmp_path, capsys):
    assert main(["reliability", "analyze", "--frontier", str(tmp_path / "fr"),
                 "--frontier-gammas", "nan"]) == 2
    out, err = capsys.readouterr()
    assert "--frontier-gammas: γ = nan must lie in (0, 1)" in err and "exact analysis" not in out
    # Probabilities only: nothing to smooth, said before the table rather than after it.
    f = tmp_path / "p.json"
    eye = [[0.94 if i == j else 0.01 for j in range(7)] for i in range(7)]
    f.write_text(json.dumps({"probabilities": eye}))
    assert main(["reliability", "analyze", "--counts", str(f), "--alpha", "0", "--frontier",
                 str(tmp_path / "fr")]) == 2
    out, err = capsys.readouterr()
    assert "--frontier needs counts" in err and "exact analysis" not in out


@pytest.mark.parametrize("counts, message", [
    ([[str(10 if i == j else 1) for j in range(7)] for i in range(7)],
     "counts must be numbers, got the string '10'"),
    ([[10 ** 400 if i == j else 0 for j in range(7)] for i in range(7)],
     "a number too large for a counts matrix"),
    ([[1e308] * 7] * 7, "a count of 1e+308: counts are series read, at most 1e+15"),
    # the count that is too large named, not an inf beside it
    ([[1e16, float("inf"), *[0] * 5], *[[0] * 7] * 6],
     "a count of 1e+16: counts are series read, at most 1e+15"),
])
def test_counts_that_are_no_counts_are_named(tmp_path, capsys, counts, message):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"counts": counts}))
    assert main(["reliability", "analyze", "--counts", str(f)]) == 2
    assert f"c.json: 'counts': {message}" in capsys.readouterr().err


LOG = """test,iteration,action,perception,actual
a,0,0,2,2
a,1,-2,0,0
b,0,0,1,2
b,1,-1,1,1
b,2,-1,0,0
b,3,0,0,0
c,0,0,-3,-3
c,1,2,0,-1
"""


def test_replay_never_writes_over_its_log(tmp_path, capsys):
    log = tmp_path / "log.csv"
    log.write_text(LOG)
    assert main(["reliability", "replay", "--log", str(log), "--out",
                 str(tmp_path / "." / "log.csv")]) == 2
    assert "is the --log being replayed" in capsys.readouterr().err
    assert log.read_text() == LOG


def test_replay(tmp_path, capsys):
    log, out = tmp_path / "log.csv", tmp_path / "out.csv"
    log.write_text(LOG)
    # The study's worked check holds for its unsmoothed counts (α = 0, not the default 0.5).
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--alpha", "0",
                 "--json"]) == 0
    d = _last_json(capsys)
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["test", "iteration", "action", "perception", "actual", "estimate",
                             "reliability", "stop", "zero_mass"]
    assert rows[0]["estimate"] == "2" and float(rows[0]["reliability"]) == pytest.approx(0.964262,
                                                                                        abs=1e-6)
    assert rows[1]["stop"] == "1" and float(rows[1]["reliability"]) == pytest.approx(0.99965,
                                                                                     abs=1e-5)
    # Test c: the recorded action 2 after ŝ = -3 disagrees with the implementation's 3.
    assert d["action_mismatches"] == 1 and d["mismatch_details"][0]["test"] == "c"
    # Test b: the stop rule is met at iteration 2 but the log goes on to iteration 3.
    assert d["stops_before_log_end"] == 1
    assert d["tests"] == 3 and d["rows"] == 8 and d["rows_with_actual"] == 8


@pytest.mark.parametrize("body, message", [
    ("test,iteration,action\n", "lacks ['perception']"),
    ("test,test,iteration,action,perception\na,b,0,0,0\n",
     "line 1: column(s) ['test'] appear more than once"),
    ("test,iteration,action,perception\na,0,0,4\n", "line 2: perception = 4"),
    ("test,iteration,action,perception\na,0,0,-4\n", "line 2: perception = -4"),
    ("test,iteration,action,perception\na,0,7,0\n", "line 2: action = 7"),
    ("test,iteration,action,perception\na,0,-7,0\n", "line 2: action = -7"),
    ("test,iteration,action,perception\na,1,0,0\n", "iteration = 1, expected 0"),
    ("test,iteration,action,perception\na,0,0,x\n", "perception = 'x' is not a number"),
    ("test,iteration,action,perception\na,0,0,0\nb,0,0,0\na,1,0,0\n", "not together"),
    ("variant,trial,iteration,action,perception\nw,0,0,0,0\n", "lacks ['true_status']"),
    ('{"event": "start"}\n{"event": "iteration", "iteration": 0}\n',
     "line 2: iteration event lacks ['action', 'perception']"),
    ('{"event": "start"}\n{oops\n', "line 2: not JSON"),
    ('{"event": "start"}\n{"event": "iteration", "iteration": 1, "action": 0, '
     '"perception": 0}\n', "iteration = 1, expected 0"),
    ("test,iteration,action,perception,actual\na,0,0,1,9\n", "actual = 9 is outside"),
    ("test,iteration,action,perception,actual\na,0,0,1,-9\n", "actual = -9 is outside"),
    ('{"event": "start"}\n{"event": "iteration", "iteration": 0, "action": true, '
     '"perception": 0}\n', "action = True is not an integer"),
    (b"\x1f\x8b\x08\x00broken", "a damaged gzip file"),
    (b"test,iteration\n\xff\xfe", "line 2: not UTF-8"),
    # a NUL before other bytes (a tail of NULs to the end of the file is a power loss's)
    (b"test,iteration\n1,0\n\x00\x00,1\n", "line 3: a NUL byte: not a text log"),
    # A file without its header: its first row is not taken for column names ('0' twice).
    ("1,0,0,0\n1,1,0,0\n", "line 1: no header line: the first line must name the columns "
                          "test,iteration,action,perception"),
    ("test,iteration,action,perception\na,0,0.5,0\n", "line 2: action = '0.5' is not an integer"),
    ("test,iteration,action,perception,actual,true_status\na,0,0,0,0,0\n",
     "both `actual` and `true_status` columns"),
    ("test,iteration,action,perception,stop\na,0,0,0,maybe\n",
     "line 2: stop = 'maybe' is not a number"),
    # a flag of 2 or -1 read as True
    ("test,iteration,action,perception,stop,zero_mass\na,0,0,0,0,-1\n",
     "line 2: zero_mass = '-1' must be 0 or 1 (or true/false)"),
    ("test,iteration,action,perception,stop\na,0,0,0,2\n", "line 2: stop = '2' must be 0 or 1"),
])
def test_replay_bad_logs(tmp_path, capsys, body, message):
    log = tmp_path / "bad.csv"
    log.write_bytes(body if isinstance(body, bytes) else body.encode())
    assert main(["reliability", "replay", "--log", str(log), "--out",
                 str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and message in err


def test_replay_refuses_a_gzip_bomb_and_a_sparse_file_before_reading_them_whole(tmp_path,
                                                                                  capsys):
    """A 600 kB gzip of newlines took 105 s and 3.2 GB before 'no rows after the header', and
    /dev/zero or a sparse file's hole was read to the end (/dev/zero: out of memory): the
    bomb is refused past MAX_GZIP_RATIO, the NULs past MAX_NUL_TAIL_BYTES (1 MiB)."""
    import gzip

    from reliability import cmd_replay

    bomb = tmp_path / "bomb.csv.gz"
    with gzip.open(bomb, "wb") as g:  # 32 MiB of newlines in ~32 kB, 2x GZIP_FREE_BYTES
        g.write(b"test,iteration,action,perception\n")
        for _ in range(2 * cmd_replay.GZIP_FREE_BYTES // 2**20):
            g.write(b"\n" * 2**20)
    assert main(["reliability", "replay", "--log", str(bomb), "--out",
                 str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "bomb.csv.gz: unpacks to over" in err and "(MAX_GZIP_RATIO)" in err
    assert "gunzip it" in err
    sparse = tmp_path / "sparse.csv"
    sparse.write_text("test,iteration,action,perception\n")
    with open(sparse, "r+b") as f:
        f.truncate(2**30)  # a 1 GiB hole, no disk
    assert main(["reliability", "replay", "--log", str(sparse), "--out",
                 str(tmp_path / "o.csv")]) == 2
    assert "sparse.csv: line 2: over 1048576 NUL bytes (MAX_NUL_TAIL_BYTES)" in \
        capsys.readouterr().err
    assert not (tmp_path / "o.csv").exists()


def test_replay_of_a_gzip_log_past_the_free_bytes_within_the_ratio(tmp_path, capsys,
                                                                   monkeypatch):
    """The cap scales with the compressed size: a log that compresses as a log does (here
    ~5:1, checked at every 4 kB chunk past 0 free bytes) replays as its plain text does, also
    read from a pipe (no seek, no tell)."""
    import gzip
    import subprocess

    from reliability import cmd_replay

    monkeypatch.setattr(cmd_replay, "GZIP_FREE_BYTES", 0)
    monkeypatch.setattr(cmd_replay, "GZIP_CHUNK_BYTES", 4096)
    lines = ["test,iteration,action,perception"] + [
        f"{t},{i},{0 if i == 0 else (t + i) % 3 - 1},{(t * 7 + i) % 7 - 3}"
        for t in range(2000) for i in range(3)]
    text = "\n".join(lines) + "\n"
    plain, packed = tmp_path / "log.csv", tmp_path / "log.csv.gz"
    plain.write_text(text)
    packed.write_bytes(gzip.compress(text.encode()))
    assert cmd_replay.read_log_text(packed) == text
    with subprocess.Popen(["cat", str(packed)], stdout=subprocess.PIPE) as cat:
        assert cmd_replay.read_log_text(f"/dev/fd/{cat.stdout.fileno()}") == text
    # the same cap refuses a bomb at its first chunks
    bomb = tmp_path / "bomb.csv.gz"
    bomb.write_bytes(gzip.compress(lines[0].encode() + b"\n" * 2**20))
    with pytest.raises(cmd_replay.CliError, match=r"unpacks to over \d+ bytes from \d+ "):
        cmd_replay.read_log_text(bomb)


def test_replay_compares_a_plain_logs_recorded_decisions(tmp_path, capsys):
    """A per-test log that keeps its run's estimate / reliability / stop has them compared, as
    a study log's are: here every recorded value disagrees with the replay (ŝ = 2, γ = 0.964,
    no stop; then ŝ = 0, γ = 0.99965, stop)."""
    log, out = tmp_path / "extra.csv", tmp_path / "o.csv"
    log.write_text("test,iteration,action,perception,actual,estimate,reliability,stop\n"
                   "1,0,0,2,2,1,0.5,1\n1,1,-2,0,0,0,0.1,0\n")
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--alpha", "0",
                 "--json"]) == 0
    cap = capsys.readouterr()
    d = json.loads(cap.out.strip().splitlines()[-1])
    assert d["rows_with_recorded_decisions"] == 2 and d["reliability_tolerance"] == 5e-5
    assert (d["estimate_mismatches"], d["reliability_mismatches"], d["stop_mismatches"],
            d["zero_mass_mismatches"]) == (1, 2, 2, 0)
    assert {(m["iteration"], m["field"]) for m in d["decision_mismatch_details"]} == {
        (0, "estimate"), (0, "reliability"), (1, "reliability"), (0, "stop"), (1, "stop")}
    assert "recorded decisions != the implementation's (2 rows): estimate 1, reliability 2 " \
           "(beyond 5e-05), stop 2, zero mass 0" in cap.out
    # The replay's own columns do not overwrite the recorded ones: each name once.
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["test", "iteration", "action", "perception", "actual", "estimate",
                             "reliability", "stop", "replay_estimate", "replay_reliability",
                             "replay_stop", "zero_mass"]
    assert (rows[0]["estimate"], rows[0]["replay_estimate"]) == ("1", "2")
    assert (rows[1]["stop"], rows[1]["replay_stop"]) == ("0", "1")


def test_replay_of_a_plain_log_rounded_to_4_decimals_agrees(tmp_path, capsys):
    """Headers read in any letter case, `true_status` read as `actual`, stop/zero_mass as 0/1
    or true/false, reliability within 5e-5; another column is named in a note and copied."""
    log, out = tmp_path / "log.csv", tmp_path / "o.csv"
    log.write_text("Test,Iteration,ACTION,Perception,true_status,Estimate,Reliability,Stop,"
                   "zero_mass,operator\n"
                   "1,0,0,2,2,2,0.9643,0,0,ann\n1,1,-2,0,0,0,0.9997,True,false,ann\n")
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--alpha", "0",
                 "--json"]) == 0
    cap = capsys.readouterr()
    d = json.loads(cap.out.strip().splitlines()[-1])
    assert d["rows_with_recorded_decisions"] == 2
    assert (d["estimate_mismatches"], d["reliability_mismatches"], d["stop_mismatches"],
            d["zero_mass_mismatches"]) == (0, 0, 0, 0)
    assert d["rows_with_actual"] == 2 and d["correct_stops"] == 1
    assert "column(s) ['operator'] are not read by the replay" in cap.err
    header = out.read_text().splitlines()[0].split(",")
    assert header[:10] == ["Test", "Iteration", "ACTION", "Perception", "true_status",
                           "Estimate", "Reliability", "Stop", "zero_mass", "operator"]
    assert header[10:] == ["replay_estimate", "replay_reliability", "replay_stop",
                           "replay_zero_mass"]
    # Its output replayed in turn: the replay's columns again get names of their own.
    out2 = tmp_path / "o2.csv"
    assert main(["reliability", "replay", "--log", str(out), "--out", str(out2), "--alpha",
                 "0"]) == 0
    header2 = out2.read_text().splitlines()[0].split(",")
    assert len(set(header2)) == len(header2) == 18
    assert header2[14:] == ["replay_replay_estimate", "replay_replay_reliability",
                            "replay_replay_stop", "replay_replay_zero_mass"]


def test_replay_notes_a_plain_log_with_a_move_before_its_first_stroke(tmp_path, capsys):
    """The move made *after* each stroke logged as `action` (one row off) shows at iteration 0."""
    log = tmp_path / "after.csv"
    log.write_text("test,iteration,action,perception\n1,0,-2,2\n1,1,0,0\n2,0,0,0\n")
    assert main(["reliability", "replay", "--log", str(log), "--out",
                 str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "1 test(s) ('1') have an action at iteration 0" in err


def test_replay_help_defines_the_columns(capsys):
    with pytest.raises(SystemExit) as e:
        main(["reliability", "replay", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for text in ("made BEFORE this row's stroke (iteration 0: 0)", "0, 1, 2, ... within each test",
                 "an integer -n..n", "-99 or empty = unknown", "`true_status` is read as `actual`",
                 "reliability within 5e-05", "1,1,-2,0,0"):
        assert text in out, text


def test_replay_of_a_hil_log_without_ground_truth_scores_nothing(tmp_path, capsys):
    """A real rig reports no truth (true_status -99): those rows are not scored as truth."""
    log = tmp_path / "hil.jsonl"
    log.write_text('{"event": "start"}\n{"event": "iteration", "iteration": 0, "action": 0, '
                   '"perception": 1, "true_status": -99}\n')
    assert main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "o.csv"),
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "rows_with_actual" not in rep and rep["rows"] == 1


def _hil_log(tmp_path, variant, rows, counts_text=None, cut="", alpha=0.0):
    """A hil log as `hil run` writes it: a start event keeping the scenario (memory settings)
    and the p(z|s) text, then iteration events with the run's own decisions."""
    from twin.episode import HIL_SCENARIO_NAME
    from twin.scenario import DumpScenario, LoadScenario

    scenario = LoadScenario(data=f"memory: {{alpha: {alpha}, gamma_target: 0.999}}")
    if counts_text is not None:
        (tmp_path / "counts.json").write_text(counts_text)
        scenario.memory.counts_file = str(tmp_path / "counts.json")
    lines = [{"event": "start", "variant": variant,
              "memory_counts_file": scenario.memory.counts_file,
              "memory_counts_text": counts_text,
              "scenario_yaml": DumpScenario(scenario, HIL_SCENARIO_NAME)}]
    for i, (u, z, est, rel, stop) in enumerate(rows):
        lines.append({"event": "iteration", "iteration": i, "action": u, "perception": z,
                      "estimate": est, "reliability": rel, "stop": stop, "true_status": -99})
    log = tmp_path / "hil.jsonl"
    log.write_text("".join(json.dumps(x) + "\n" for x in lines) + cut)
    return log


def test_replay_of_a_hil_log_uses_its_stored_variant_and_settings(tmp_path, capsys):
    """A without-memory episode (estimate = z, stop at z = 0) is replayed without memory, with
    the stored α = 0.5 (the default scenario's α is 0), and its recorded stop compared."""
    log = _hil_log(tmp_path, "without_memory",
                   [(0, 1, 1, None, False), (-1, 2, 2, None, False), (-2, 0, 0, None, True)],
                   alpha=0.5)
    assert main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "o.csv"),
                 "--json"]) == 0
    rep = _last_json(capsys)
    assert rep["stopped_tests"] == 1 and rep["settings"]["alpha"] == 0.5
    assert rep["action_mismatches"] == rep["stop_mismatches"] == rep["estimate_mismatches"] == 0
    # The same log replayed with memory (--policy) disagrees where it should: readings 1, 2, 0
    # after the moves -1, -2 contradict each other, and the memory does not stop.
    assert main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "o.csv"),
                 "--policy", "with_memory", "--json", "--force"]) == 0
    rep = _last_json(capsys)
    assert rep["stop_mismatches"] == 1 and rep["tests_without_stop"] == 1


def test_replay_of_a_hil_log_uses_the_stored_counts_and_names_a_changed_file(tmp_path, capsys):
    """The episode's p(z|s) is the text stored in its start event, even if the file changed;
    the recorded reliability is compared to 1e-9."""
    from reliability import filter as bf

    text = json.dumps({"counts": np.asarray(bf.STUDY_COUNTS).tolist()})
    # The study's counts (α = 0): z = 2 from the uniform prior gives γ = 0.964262.
    m = bf.matrix_from_counts(bf.STUDY_COUNTS, 0.0)
    g0 = float(bf.update(bf.uniform_belief(3), 2, m)[0].max())
    log = _hil_log(tmp_path, "with_memory", [(0, 2, 2, g0, False), (-2, 0, 0, 0.5, False)],
                   counts_text=text)
    (tmp_path / "counts.json").write_text(json.dumps({"counts": np.eye(7).tolist()}))
    assert main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "o.csv"),
                 "--json"]) == 0
    cap = capsys.readouterr()
    rep = json.loads(cap.out.strip().splitlines()[-1])
    assert "changed since the episode ran" in cap.err
    assert rep["settings"]["counts"] == str(tmp_path / "counts.json")  # not the temp copy
    assert rep["reliability_mismatches"] == 1  # the second row's 0.5 is not what the filter gives
    assert rep["decision_mismatch_details"][0]["iteration"] == 1


def test_replay_of_a_hil_log_cut_off_mid_line_keeps_the_complete_rows(tmp_path, capsys):
    log = _hil_log(tmp_path, "without_memory", [(0, 1, 1, None, False)],
                   cut='{"event": "iteration", "iter')
    assert main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "o.csv"),
                 "--json"]) == 0
    cap = capsys.readouterr()
    assert "line 3 is incomplete" in cap.err
    assert json.loads(cap.out.strip().splitlines()[-1])["rows"] == 1


def test_replay_of_a_hil_log_cut_off_by_a_power_loss_reads_up_to_its_nul_tail(tmp_path, capsys,
                                                                             monkeypatch):
    """A power loss leaves the cut-off last line followed by NULs to the end of the file (the
    file system fills the block never written with zeros): replayed up to the first NUL, the
    incomplete line left out with a note, as 0489b72 did (today's NUL refusal refused it), also
    where the run spans chunks. A NUL before any other byte is still refused, and a NUL run
    past MAX_NUL_TAIL_BYTES without an end (/dev/zero) at once, not read forever."""
    import time

    from reliability import cmd_replay

    monkeypatch.setattr(cmd_replay, "GZIP_CHUNK_BYTES", 4096)
    out = str(tmp_path / "o.csv")
    tail = "\0" * (3 * 4096 + 100)  # from the middle of the first chunk over three more
    log = _hil_log(tmp_path, "without_memory", [(0, 1, 1, None, False)],
                   cut='{"event": "iteration", "iter' + tail)
    assert main(["reliability", "replay", "--log", str(log), "--out", out, "--json"]) == 0
    cap = capsys.readouterr()
    assert f"line 3 runs into {len(tail)} NUL bytes to the end of the file" in cap.err
    assert "line 3 is incomplete (the log was cut off mid-write)" in cap.err
    assert json.loads(cap.out.strip().splitlines()[-1])["rows"] == 1
    # the cut at a line's start: every line before it is whole
    log = _hil_log(tmp_path, "without_memory", [(0, 1, 1, None, False)], cut=tail)
    assert main(["reliability", "replay", "--log", str(log), "--out", out, "--force",
                 "--json"]) == 0
    cap = capsys.readouterr()
    assert "line 3 runs into" in cap.err and "incomplete" not in cap.err
    assert json.loads(cap.out.strip().splitlines()[-1])["rows"] == 1
    # NULs, then other bytes, in a later chunk: mid-file, refused (a binary file)
    log = _hil_log(tmp_path, "without_memory", [(0, 1, 1, None, False)], cut=tail + "x")
    with pytest.raises(cmd_replay.CliError, match="line 3: a NUL byte: not a text log"):
        cmd_replay.read_log_text(log)
    # a power-loss log appended to by a later run (`hil run` ends the cut line first): the
    # NULs are dropped, the cut line left out, both episodes' whole rows replayed (it was
    # refused, where 0489b72 replayed it)
    second = _hil_log(tmp_path, "without_memory", [(0, 1, 1, None, False)]).read_text()
    log = _hil_log(tmp_path, "without_memory", [(0, 1, 1, None, False)],
                   cut='{"event": "iter' + tail + "\n" + second)
    assert main(["reliability", "replay", "--log", str(log), "--out", out, "--force",
                 "--json"]) == 0
    cap = capsys.readouterr()
    assert f"line 3 runs into {len(tail)} NUL bytes, then a line end" in cap.err, cap.err
    rep = json.loads(cap.out.strip().splitlines()[-1])
    assert rep["rows"] == 2 and rep["tests"] == 2, rep
    # up to MAX_NUL_RUNS such runs, one note; more is no log: NUL runs between line ends
    # passed the gzip guard (a 4 kB gzip of b"\0\0\0\n" * 2**20 took 49 s and 270 MB)
    text = cmd_replay.read_log_text(_hil_log(tmp_path, "without_memory", [], cut="\0\n" * 8))
    assert "\0" not in text and text.endswith("\n" * 8)
    err = capsys.readouterr().err
    assert err.count("note:") == 1 and "lines 2, 3, 4, 5, 6, 7, 8, 9 run into 8 NUL bytes" in err
    with pytest.raises(cmd_replay.CliError, match=r"line 10: more than 8 runs of NUL bytes"):
        cmd_replay.read_log_text(_hil_log(tmp_path, "without_memory", [], cut="\0\n" * 9))
    import gzip

    bomb = tmp_path / "b.gz"
    bomb.write_bytes(gzip.compress(b"\0\0\0\n" * 2**20, 9))
    t0 = time.monotonic()
    with pytest.raises(cmd_replay.CliError, match="more than 8 runs of NUL bytes"):
        cmd_replay.read_log_text(bomb)
    assert time.monotonic() - t0 < 10
    # NULs count toward the gzip ratio: a gzip of 100 NUL blocks past 16 MiB at over 400:1
    bomb.write_bytes(gzip.compress((b"\0" * 2**20 + b"\n") * 7 + b"x" * 2**24, 9))
    with pytest.raises(cmd_replay.CliError, match="beyond the 400:1"):
        cmd_replay.read_log_text(bomb)
    capsys.readouterr()
    monkeypatch.undo()  # /dev/zero in the real chunks: refused past 1 MiB, in well under a second
    t0 = time.monotonic()
    with pytest.raises(cmd_replay.CliError, match=r"/dev/zero: line 1: over 1048576 NUL bytes "
                                                  r"\(MAX_NUL_TAIL_BYTES\) without the file's end"):
        cmd_replay.read_log_text("/dev/zero")
    assert time.monotonic() - t0 < 10


def test_replay_leaves_out_the_csv_row_a_nul_run_cut_and_numbers_cr_lines(tmp_path, capsys):
    """A CSV row cut after a comma by a power loss (NULs to the end) was replayed as a whole
    row, its `actual` empty; a CR-only log's NUL was named on line 1 (lines counted by \n)."""
    from reliability import cmd_replay

    log = tmp_path / "cut.csv"
    log.write_bytes(b"test,iteration,action,perception,actual\na,0,0,1,-1\na,1,-1,0,\0\0\0\0")
    out = tmp_path / "o.csv"
    assert main(["reliability", "replay", "--log", str(log), "--out", str(out), "--json"]) == 0
    cap = capsys.readouterr()
    assert "line 3 is incomplete (the log was cut off mid-write): left out" in cap.err, cap.err
    assert json.loads(cap.out.strip().splitlines()[-1])["rows"] == 1
    log.write_bytes(b"test,iteration,action,perception\ra,0,0,1\ra,1,-1,\0\0x\r")
    with pytest.raises(cmd_replay.CliError, match="line 3: a NUL byte"):
        cmd_replay.read_log_text(log)
    log.write_bytes(b"a\r\nb\rc\r\n\0\0\r\nd\r\0")  # \r\n across the counts, CR-only
    assert cmd_replay.read_log_text(log) == "a\r\nb\rc\r\n\r\nd\r"
    err = capsys.readouterr().err
    assert "line 4 runs into 2 NUL bytes, then a line end" in err, err
    assert "line 6 runs into 1 NUL bytes to the end of the file" in err, err


def test_bench_reliability_returns_figures(capsys):
    from studies.bench.reliability import main as bench

    fig = bench(["--beliefs", "2000", "--episodes", "2000", "--repeats", "1"])
    for key in ("shift_s", "update_s", "step_s", "exact_with_memory_s", "exact_bayes_stop_s",
                "matrix_episodes_per_s", "system_stroke_s"):
        assert fig[key] > 0, key
    assert fig["exact_with_memory_p_false_stop"] == pytest.approx(2.929e-4, rel=1e-3)
    assert "episodes/s" in capsys.readouterr().out


def test_analyze_truth_counts_differ_from_the_filters(tmp_path, capsys):
    from reliability import filter as bf

    # The filter keeps the study's matrix; a truth file with the same counts changes nothing,
    # one where an M stroke reads R1 half the time (a shifted session) costs insertions.
    own_file = tmp_path / "own.csv"
    own_file.write_text("\n".join(",".join(map(str, r)) for r in bf.STUDY_COUNTS) + "\n")
    shifted = [[50 if i == j else 0 for j in range(7)] for i in range(7)]
    shifted[3][3], shifted[3][4] = 25, 25
    f = tmp_path / "truth.csv"
    f.write_text("\n".join(",".join(map(str, r)) for r in shifted) + "\n")
    base = ["reliability", "analyze", "--max-iter", "6", "--json"]
    assert main(base) == 0
    own = _last_json(capsys)
    assert main(base + ["--truth-counts", str(own_file)]) == 0
    same = _last_json(capsys)
    assert same["mean"] == pytest.approx(own["mean"], rel=1e-12)
    assert main(base + ["--truth-counts", str(f)]) == 0
    got = _last_json(capsys)
    assert got["settings"]["truth_counts"] == str(f)
    assert got["mean"]["e_insertions"] > own["mean"]["e_insertions"]
    m0 = next(r for r in got["per_status"] if r["s0"] == 0)
    assert m0["p_correct"] < 1.0  # an M start can now be moved away and lost
    # The frontier sweeps against the same truth: its row at the table's γ and α is the table.
    assert main(base + ["--truth-counts", str(f), "--frontier", str(tmp_path / "fr"),
                        "--frontier-gammas", "0.999", "--frontier-alphas", "0"]) == 0
    fr = _last_json(capsys)
    row = next(r for r in fr["frontier"]["rows"] if r["policy"] == "with_memory")
    assert row["p_false_stop"] == pytest.approx(got["mean"]["p_false_stop"], rel=1e-9)
    assert row["e_insertions_all"] == pytest.approx(got["mean"]["e_insertions_all"], rel=1e-9)
    assert main(["reliability", "analyze", "--truth-counts", str(tmp_path / "no.csv")]) == 2
    assert "--truth-counts" in capsys.readouterr().err


def test_replay_of_episodes_with_different_settings_shows_each(tmp_path, capsys):
    """Two episodes of one log run with other α: the summary lists each, not the first's."""
    a = _hil_log(tmp_path, "without_memory", [(0, 0, 0, None, True)], alpha=0.5).read_text()
    b = _hil_log(tmp_path, "without_memory", [(0, 0, 0, None, True)], alpha=0.0).read_text()
    log = tmp_path / "two.jsonl"
    log.write_text(a + b)
    assert main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "o.csv"),
                 "--json"]) == 0
    cap = capsys.readouterr()
    assert "episode 1: without_memory, γ = 0.999, α = 0.5" in cap.out
    assert "episode 2: without_memory, γ = 0.999, α = 0," in cap.out
    rep = json.loads(cap.out.strip().splitlines()[-1])
    assert [e["alpha"] for e in rep["episode_settings"]] == [0.5, 0.0]


def test_an_episode_appended_after_a_cut_off_one_replays_both(tmp_path, capsys):
    """`hil run` ends a cut-off last line before it appends (the new episode was unreplayable:
    "line N: not JSON"); replay leaves the fragment out, says which episodes ended how."""
    from twin.episode import _LogWriter

    log = _hil_log(tmp_path, "without_memory", [(0, 1, 1, None, False)],
                   cut='{"event": "iteration", "iter')
    first = log.read_text().splitlines()[0]
    writer = _LogWriter(str(log))
    writer.write(json.loads(first))
    writer.write({"event": "iteration", "iteration": 0, "action": 0, "perception": 0,
                  "estimate": 0, "reliability": None, "stop": True, "true_status": -99})
    writer.write({"event": "end", "outcome": "unverified_stop", "insertions": 1, "fault": ""})
    writer.write(json.loads(first))  # a third episode that faulted before its first stroke
    writer.write({"event": "end", "outcome": "fault", "insertions": 0, "fault": "arm link"})
    writer.close()
    assert main(["reliability", "replay", "--log", str(log), "--out", str(tmp_path / "o.csv"),
                 "--json"]) == 0
    cap = capsys.readouterr()
    rep = json.loads(cap.out.strip().splitlines()[-1])
    assert "line 3 is incomplete (its episode was cut off mid-write" in cap.err
    assert rep["tests"] == 2 and rep["stopped_tests"] == 1
    assert rep["episodes_without_end"] == [1] and rep["episodes_ended_by_fault"] == [3]
    assert rep["episodes_without_iterations"] == [3]
    assert "episode(s) 3 have no iteration (not replayed)" in cap.out


@pytest.mark.parametrize("signame, rc", [("SIGINT", 130), ("SIGTERM", 143)])
def test_an_interrupted_frontier_keeps_the_points_it_finished(tmp_path, capsys, monkeypatch,
                                                              signame, rc):
    """Every point was computed before anything was written: a Ctrl-C or SIGTERM mid-sweep
    (exit 130 / 143) threw away every finished one. They go to PREFIX.partial.csv, marked as
    a part, and PREFIX.csv / PREFIX.png stay a whole sweep's."""
    import os
    import signal

    from reliability import analysis

    prefix = tmp_path / "fr"
    sweep = ["reliability", "analyze", "--max-iter", "4", "--quiet", "--frontier", str(prefix),
             "--frontier-gammas", "0.9", "0.99", "--frontier-alphas", "0", "1"]
    assert main([*sweep[:-1], "0"]) == 0  # an earlier whole sweep (α 0 alone)
    earlier = {p: (tmp_path / p).read_bytes() for p in ("fr.csv", "fr.png")}
    full = main(sweep) == 0 and list(csv.DictReader(open(tmp_path / "fr.csv")))
    for p, data in earlier.items():
        (tmp_path / p).write_bytes(data)
    capsys.readouterr()
    real, calls = analysis.analyze, []

    def analyze(*a, **k):
        calls.append(1)
        if len(calls) == 5:  # the table's, then the sweep's 4th point: 3 finished
            os.kill(os.getpid(), getattr(signal, signame))
        return real(*a, **k)

    monkeypatch.setattr(analysis, "analyze", analyze)
    assert main(sweep) == rc
    err = capsys.readouterr().err
    assert {p: (tmp_path / p).read_bytes() for p in ("fr.csv", "fr.png")} == earlier
    partial = tmp_path / "fr.partial.csv"
    assert sorted(os.listdir(tmp_path)) == ["fr.csv", "fr.partial.csv", "fr.png"]
    rows = list(csv.DictReader(open(partial)))
    assert rows == full[:3]  # the first points of the sweep, as the whole sweep has them
    assert f"3 of 10 points finished, written to {partial} (a partial sweep: no figure" in err
    assert "not computed: bayes_stop drop α=0 γ=0.99; without_memory α=0; with_memory drop " \
           "α=1 γ=0.9, 0.99; bayes_stop drop α=1 γ=0.9, 0.99; without_memory α=1" in err
    # a whole sweep supersedes the part
    monkeypatch.setattr(analysis, "analyze", real)
    assert main(sweep) == 0
    assert sorted(os.listdir(tmp_path)) == ["fr.csv", "fr.png"]
    # interrupted before any point finished: nothing written
    calls.clear()
    monkeypatch.setattr(analysis, "analyze", analyze)
    real_frontier = analysis.frontier

    def frontier(*a, **k):
        os.kill(os.getpid(), getattr(signal, signame))
        return real_frontier(*a, **k)

    monkeypatch.setattr(analysis, "frontier", frontier)
    assert main(sweep) == rc
    assert "interrupted before its first of 10 points finished: nothing written" in \
        capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["fr.csv", "fr.png"]


def test_a_corrupt_pz_s_stored_in_a_hil_log_is_named_where_it_is_stored(tmp_path, capsys):
    """A start event's memory_counts_text that does not load was named by the temporary copy
    it is read through (/tmp/ffc-twin-counts-….json, gone on exit), not the log."""
    log = _hil_log(tmp_path, "with_memory", [(0, 0, 0, 0.9, False)],
                   counts_text='{"counts": [[1, 2]]}')
    assert main(["reliability", "replay", "--log", str(log), "--out",
                 str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert f"ffc-twin: error: {log} (episode 1): memory_counts_text (the p(z|s) stored for " \
        f"{tmp_path / 'counts.json'}): 'counts': must be a square matrix" in err, err
    assert "ffc-twin-counts-" not in err


def test_a_p_z_s_counted_on_training_series_is_warned_of_where_it_is_taken(tmp_path, capsys):
    """`analyze --counts F` / `--truth-counts F` (and `replay --counts F`) took a p(z|s) that
    counted series its model trained on (`in_training_split` > 0) in silence, while a matrix
    study of the same file warns: said on stderr, as that study's warning; a count of 0 (or
    none recorded: an old export, the study's counts) is taken in silence."""
    from reliability import filter as bf

    def export(name, seen):
        f = tmp_path / name
        f.write_text(json.dumps({"counts": bf.STUDY_COUNTS.tolist(), "n_series": 1010,
                                 "in_training_split": seen}))
        return str(f)

    seen, clean, unknown = export("seen.json", 800), export("clean.json", 0), \
        export("unknown.json", None)
    analyze = ["reliability", "analyze", "--max-iter", "3", "--quiet", "--json"]
    assert main([*analyze, "--counts", seen]) == 0
    err = capsys.readouterr().err
    assert f"ffc-twin: warning: {seen}: the p(z|s) counted 800 of its 1010 series the " \
           "exporting model trained on" in err
    assert "the figures computed with the perceptions drawn from it are optimistic" in err
    assert main([*analyze, "--counts", clean, "--truth-counts", seen]) == 0
    err = capsys.readouterr().err
    assert f"ffc-twin: warning: --truth-counts {seen}: the p(z|s) counted 800" in err
    assert clean not in err
    # The filter's own, with another truth: only the memory's belief is optimistic.
    assert main([*analyze, "--counts", seen, "--truth-counts", clean]) == 0
    err = capsys.readouterr().err
    assert err.count("ffc-twin: warning:") == 1 and \
        "the memory trusts its perceptions more than they deserve" in err
    assert main([*analyze, "--counts", unknown]) == 0
    assert "`in_training_split` null" in capsys.readouterr().err
    assert main([*analyze, "--counts", clean]) == 0
    assert main([*analyze]) == 0
    assert "warning" not in capsys.readouterr().err
    log, out = tmp_path / "log.csv", tmp_path / "out.csv"
    log.write_text(LOG)
    replay = ["reliability", "replay", "--log", str(log), "--out", str(out), "--force"]
    assert main([*replay, "--counts", seen]) == 0
    assert f"ffc-twin: warning: {seen}: the p(z|s) counted 800" in capsys.readouterr().err
    for quiet in (["--counts", clean], ["--counts", seen, "--policy", "without_memory"]):
        assert main([*replay, *quiet]) == 0
        assert "warning" not in capsys.readouterr().err, quiet
