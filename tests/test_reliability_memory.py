"""Policies (study, baseline, Bayes stop), scenario settings, counts files, the matrix tier."""

import json
import math

import numpy as np
import pytest

from reliability import filter as bf
from reliability.algorithm1 import run_matrix_episode, run_matrix_episodes, summarize
from reliability.memory import (
    POLICIES,
    BayesStopPolicy,
    MemoryModule,
    NoMemoryPolicy,
    Policy,
    load_counts_file,
    make_policy,
    matrix_from_file,
    policy_from_scenario,
)

M = bf.matrix_from_counts(bf.STUDY_COUNTS)


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_every_policy_follows_the_protocol(name):
    p = make_policy(name, M)
    assert isinstance(p, Policy) and p.name == name
    b = p.initial_belief()
    b, s, g, zero = p.step(b, 0, 2)
    assert s == 2 and b.shape == (7,) and zero is False
    assert p.next_action(s, belief=b) == -2
    assert p.should_stop(s, g, belief=b, iteration=0) is False
    bb, ss, gg, zz = p.step(p.initial_belief(3), np.zeros(3, int), np.array([2, 0, -1]))
    assert list(ss) == [2, 0, -1] and bb.shape == (3, 7) and zz.shape == (3,)


def test_memory_module_worked_check_and_stop():
    p = MemoryModule(M)
    b, s, g, _ = p.step(p.initial_belief(), 0, 2)
    assert (s, round(g, 6)) == (2, 0.964262) and not p.should_stop(s, g)
    u = p.next_action(s)
    b, s, g, _ = p.step(b, u, 0)
    assert (u, s, round(g, 5)) == (-2, 0, 0.99965) and p.should_stop(s, g)
    assert not MemoryModule(M, gamma_target=0.9999).should_stop(s, g)


def test_no_memory_baseline():
    p = NoMemoryPolicy(M)
    b, s, g, zero = p.step(p.initial_belief(), 0, 1)
    assert s == 1 and math.isnan(g) and b[4] == 1 and not zero
    assert p.next_action(s) == -1 and not p.should_stop(s, g)
    assert p.should_stop(0, math.nan)


def test_bayes_stop_matches_the_threshold_rule_on_a_last_stroke():
    # With λ = 1/(1-γ) and μ = 1, at the cap it stops exactly when P(M) > γ.
    p = BayesStopPolicy(M, gamma_target=0.999, max_iterations=2)
    b = np.zeros(7)
    b[3] = 0.9995
    b[4] = 0.0005
    assert p.should_stop(0, 0.9995, belief=b, iteration=1)
    b[3], b[4] = 0.998, 0.002
    assert not p.should_stop(0, 0.998, belief=b, iteration=1)
    with pytest.raises(bf.FilterError, match="belief"):
        p.should_stop(0, 0.9)


def test_bayes_stop_continues_when_cheap_and_stops_early_when_hopeless():
    # At b(M) = 0.998 with strokes left, one more stroke (cost 1) beats a false-stop risk of 2.
    p = BayesStopPolicy(M, gamma_target=0.999, max_iterations=5)
    b = np.zeros(7)
    b[3], b[4] = 0.998, 0.002
    assert not p.should_stop(0, 0.998, belief=b, iteration=0)
    # A cheap false stop (λ = 2) makes stopping at b(M) = 0.6 worth it even with strokes left.
    q = BayesStopPolicy(M, gamma_target=0.999, max_iterations=5, false_stop_cost=2.0)
    b[3], b[4] = 0.6, 0.4
    assert q.should_stop(0, 0.6, belief=b, iteration=0)


def test_policy_errors():
    with pytest.raises(bf.FilterError, match="gamma_target = 1.5"):
        MemoryModule(M, gamma_target=1.5)
    with pytest.raises(bf.FilterError, match="gamma_target = 0"):
        MemoryModule(M, gamma_target=0)
    # 1 is outside too: float rounding lets a belief reach exactly 1.0 (a stop after ~9 equal
    # perceptions, not "never"), and bayes_stop's cost divides by 1 - gamma_target
    for cls in POLICIES.values():
        with pytest.raises(bf.FilterError, match="gamma_target = 1.0 must lie in"):
            cls(M, gamma_target=1.0)
    with pytest.raises(bf.FilterError, match="n = 2"):
        MemoryModule(M, n=2)
    with pytest.raises(bf.FilterError, match="unknown policy 'x'"):
        make_policy("x", M)
    with pytest.raises(bf.FilterError, match="boundary"):
        MemoryModule(M, boundary="wrap")


def test_from_scenario_reads_the_memory_section(tmp_path):
    from twin.scenario import LoadScenario

    counts = tmp_path / "export.json"
    c = np.eye(7, dtype=int) * 40 + 1
    counts.write_text(json.dumps({"statuses": list(range(-3, 4)), "counts": c.tolist(),
                                  "probabilities": None, "n_series": 315, "model": "t"}))
    s = LoadScenario(data=f"""
memory:
  gamma_target: 0.99
  max_iterations: 4
  alpha: 0.5
  counts_file: {counts}
  actuation_sigma_mm: 0.1
  boundary: clip
""")
    p = MemoryModule.from_scenario(s)
    assert (p.gamma_target, p.max_iterations, p.n, p.boundary) == (0.99, 4, 3, "clip")
    assert np.allclose(p.matrix, (c + 0.5) / (c.sum(axis=1, keepdims=True) + 3.5))
    assert p.kernel is not None and np.allclose(p.kernel.sum(axis=2), 1)  # clipped kernel
    q = policy_from_scenario("bayes_stop", s)
    assert isinstance(q, BayesStopPolicy) and q.max_iterations == 4
    d = MemoryModule.from_scenario(LoadScenario(data="{}"))
    assert np.array_equal(d.matrix, M) and d.kernel is None and d.boundary == "drop"


def test_a_counts_files_in_training_split_is_a_count(tmp_path):
    """`perception export` records how many counted series the model trained on; the memory
    reads past it, but a value that is no count (which would hide the warning of an optimistic
    p(z|s), perception.selection) is refused, naming the field."""
    f = tmp_path / "pm.json"
    for seen in (0, 111):
        f.write_text(json.dumps({"counts": bf.STUDY_COUNTS.tolist(), "in_training_split": seen}))
        assert load_counts_file(f)[0] == "counts"
    for bad in (-1, 1.5, True, "111", [1]):
        f.write_text(json.dumps({"counts": bf.STUDY_COUNTS.tolist(), "in_training_split": bad}))
        with pytest.raises(bf.FilterError, match="pm.json: 'in_training_split' = .* must be a "
                                                 "whole number >= 0"):
            load_counts_file(f)


def test_counts_files(tmp_path):
    csv = tmp_path / "c.csv"
    csv.write_text("L3,L2,L1,M,R1,R2,R3\n" + "\n".join(",".join(map(str, r))
                                                       for r in bf.STUDY_COUNTS) + "\n")
    assert np.array_equal(matrix_from_file(csv), M)
    js = tmp_path / "p.json"
    js.write_text(json.dumps({"probabilities": M.tolist()}))
    assert load_counts_file(js)[0] == "probabilities"
    assert np.allclose(matrix_from_file(js), M)
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2,3\n")
    with pytest.raises(bf.FilterError, match="bad.csv: line 1: 3 values"):
        matrix_from_file(bad)
    neg = tmp_path / "neg.csv"
    rows = bf.STUDY_COUNTS.copy()
    rows[2, 2] = -4
    neg.write_text("\n".join(",".join(map(str, r)) for r in rows))
    with pytest.raises(bf.FilterError, match="neg.csv.*-4.*negative"):
        matrix_from_file(neg)
    zr = tmp_path / "zero.json"
    rows = bf.STUDY_COUNTS.copy()
    rows[4] = 0
    zr.write_text(json.dumps({"counts": rows.tolist()}))
    with pytest.raises(bf.FilterError, match="row 5 .*true status \\+1.*all zero"):
        matrix_from_file(zr)
    with pytest.raises(bf.FilterError, match="statuses"):
        js.write_text(json.dumps({"statuses": [0, 1], "counts": M.tolist()}))
        matrix_from_file(js)


def test_single_episode_records_follow_the_filter():
    p = MemoryModule(M, max_iterations=10)
    rng = np.random.default_rng(5)
    for s0 in range(-3, 4):
        ep = run_matrix_episode(p, s0, rng, seed=5)
        b = p.initial_belief()
        for it in ep.iterations:
            b, s, g, _ = p.step(b, it.action, it.perception)
            assert (it.estimate, it.reliability) == (s, g)
        assert ep.iterations[0].action == 0 and ep.insertions == len(ep.iterations)
        assert ep.outcome in ("correct_stop", "false_stop", "no_stop")
        if ep.outcome == "correct_stop":
            assert ep.iterations[-1].stop and ep.iterations[-1].true_status == 0


def test_batch_is_seeded_and_consistent_with_records():
    p = MemoryModule(M, max_iterations=6)
    s0 = np.random.default_rng(0).integers(-3, 4, 2000)
    a = run_matrix_episodes(p, s0, np.random.default_rng(9), record_iterations=True)
    b = run_matrix_episodes(p, s0, np.random.default_rng(9))
    assert np.array_equal(a["outcome"], b["outcome"])
    # Replaying the recorded actions/perceptions through the filter gives the recorded estimates.
    for i in range(50):
        bel = p.initial_belief()
        for k in range(a["insertions"][i]):
            bel, s, g, _ = p.step(bel, a["action"][i, k], a["perception"][i, k])
            assert s == a["estimate"][i, k] and g == a["reliability"][i, k]
        last = a["insertions"][i] - 1
        assert (a["stop_iteration"][i] == last) == (a["outcome"][i] != 2)
    s = summarize(a)
    assert s["episodes"] == 2000
    assert s["p_correct_stop"] + s["p_false_stop"] + s["p_no_stop"] == pytest.approx(1)


def test_batch_rejects_bad_initial_status():
    with pytest.raises(bf.FilterError, match="initial status 4"):
        run_matrix_episodes(MemoryModule(M), np.array([0, 4]), np.random.default_rng(0))


def test_an_exports_own_smoothing_is_the_matrix_the_memory_reads(tmp_path):
    """`perception export --smoothing 1` states probabilities from counts + 1; the memory used
    the bare counts (and refused an export whose empty row the smoothing had filled)."""
    from perception.export import perception_matrix, write_matrix

    f = write_matrix(perception_matrix(bf.STUDY_COUNTS, smoothing=1.0), tmp_path / "s1.json")
    doc = json.loads(f.read_text())
    np.testing.assert_allclose(matrix_from_file(f), doc["probabilities"], atol=1e-12)
    np.testing.assert_allclose(matrix_from_file(f, alpha=0.5),
                               bf.matrix_from_counts(np.asarray(bf.STUDY_COUNTS) + 1.0, 0.5))
    rows = np.asarray(bf.STUDY_COUNTS).copy()
    rows[3] = 0
    g = write_matrix(perception_matrix(rows, smoothing=0.5), tmp_path / "empty_row.json")
    np.testing.assert_allclose(matrix_from_file(g)[3], np.full(7, 1 / 7))


@pytest.mark.parametrize("doc, message", [
    ({"counts": bf.STUDY_COUNTS.tolist(), "probabilities": np.full((7, 7), 1 / 7).tolist()},
     "its 'counts' and 'probabilities' disagree"),
    ({"counts": bf.STUDY_COUNTS.tolist(), "alpah": 0.5}, r"unknown key\(s\) \['alpah'\]"),
    ({"counts": M.tolist()}, "'counts': counts must be whole numbers"),
    ({"counts": [[True] * 7] * 7}, "counts must be numbers, got true/false"),
    ({"counts": bf.STUDY_COUNTS.tolist(), "statuses": 5}, "'statuses' = 5 must be"),
    ({"counts": bf.STUDY_COUNTS.tolist(), "smoothing": -1}, "'smoothing' = -1 must be"),
])
def test_counts_files_that_would_change_every_figure_are_refused(tmp_path, doc, message):
    f = tmp_path / "c.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(bf.FilterError, match=message):
        matrix_from_file(f)


def test_counts_files_with_two_matrices_are_refused(tmp_path):
    """JSON keeps the last of a key given twice, and 'counts' would win over 'confusion':
    either would pick a matrix in silence."""
    study, flat = json.dumps(bf.STUDY_COUNTS.tolist()), json.dumps([[5] * 7] * 7)
    f = tmp_path / "twice.json"
    f.write_text(f'{{"counts": {study},\n "counts": {flat}}}')
    with pytest.raises(bf.FilterError, match=r"twice.json: key 'counts' given twice"):
        matrix_from_file(f)
    f.write_text(f'{{"counts": {study}, "confusion": {flat}}}')
    with pytest.raises(bf.FilterError, match="'counts' and 'confusion' .* disagree"):
        matrix_from_file(f)
    f.write_text(f'{{"counts": {study}, "confusion": {study}}}')
    np.testing.assert_allclose(matrix_from_file(f, alpha=0.0),
                               bf.matrix_from_counts(bf.STUDY_COUNTS, 0.0))


def test_counts_files_that_are_not_comma_separated_text_are_named(tmp_path):
    spaced = tmp_path / "spaced.csv"
    spaced.write_text("\n".join(" ".join(map(str, r)) for r in bf.STUDY_COUNTS) + "\n")
    with pytest.raises(bf.FilterError, match=r"spaced\.csv: line 1: not a row of "
                                             r"comma-separated numbers"):
        matrix_from_file(spaced)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(bf.FilterError, match=r"binary\.csv: not UTF-8 text"):
        matrix_from_file(binary)


def test_every_counts_file_the_project_writes_loads(tmp_path):
    """The shipped exports and training's validation confusions (keys beyond the export's),
    and a saved `perception export --json` line, all read as the matrices they state."""
    from pathlib import Path

    pkg = Path(__file__).resolve().parents[1] / "perception"
    files = sorted(pkg.glob("*/perception_matrix*.json")) + sorted(
        pkg.glob("*/validation_confusion.json"))
    assert len(files) >= 4
    for f in files:
        doc = json.loads(f.read_text())
        m = matrix_from_file(f)
        assert m.shape == (7, 7) and np.allclose(m.sum(axis=1), 1.0), f
        if "probabilities" in doc:
            np.testing.assert_allclose(m, doc["probabilities"], atol=1e-9)
    line = tmp_path / "export_line.json"
    line.write_text(json.dumps({"out": "x.json", "n_series": 385, "accuracy": 0.98,
                                "probabilities": M.tolist()}))
    np.testing.assert_allclose(matrix_from_file(line), M)


def test_a_scenario_counts_file_missing_or_a_folder_names_the_field(tmp_path):
    """'counts file not found: PATH' named neither the scenario field nor, for a folder, what
    was wrong."""
    from reliability.memory import matrix_from_config
    from twin.scenario import LoadScenario

    missing = LoadScenario(data=f"memory: {{counts_file: '{tmp_path / 'nope.json'}'}}")
    with pytest.raises(FileNotFoundError, match=r"memory\.counts_file: counts file not found"):
        matrix_from_config(missing.memory, 3)
    (tmp_path / "d.json").mkdir()
    folder = LoadScenario(data=f"memory: {{counts_file: '{tmp_path / 'd.json'}'}}")
    with pytest.raises(IsADirectoryError, match=r"memory\.counts_file: counts file .*d\.json "
                                                r"is a folder"):
        matrix_from_config(folder.memory, 3)


def test_bayes_stop_costs_do_not_depend_on_what_the_process_decided_before():
    """Inner nodes' continue costs were memoised (process-wide) from earlier decisions' trees,
    pruned relative to those roots: the same belief's cost, and so a stop near a tie, depended
    on the decisions made before it in the process — on the unit order, so on --workers."""
    from reliability.memory import _SHARED_MEMOS

    b0 = np.array([0.05, 0.1, 0.2, 0.3, 0.2, 0.1, 0.05])
    s_hat, _ = bf.estimate(b0[None, :])
    pred = bf.predict(b0[None, :], -s_hat, None, "drop")
    pred = pred / pred.sum()
    pz = pred @ M
    # the beliefs after the next stroke, as the policy's own tree makes them
    children = [pred[0] * M.T[z] / pz[0, z] for z in range(7)]

    def costs(decided_before):
        _SHARED_MEMOS.clear()
        p = BayesStopPolicy(M, gamma_target=0.999, max_iterations=6, prune=1e-4)
        if decided_before:
            p.stop_decision(b0, 0)
        for c in children:
            p.stop_decision(c, 1)
        return [p._memo[p._key(c, 4)] for c in children]

    try:
        assert costs(decided_before=True) == costs(decided_before=False)
    finally:
        _SHARED_MEMOS.clear()


def test_a_counts_file_that_is_no_regular_file_is_named_by_its_kind_not_opened(tmp_path):
    """A FIFO given as --counts (or memory.counts_file) was "counts file not found" (and the
    notes of perception.selection, which read it first, blocked on it for ever); a symlink
    loop too. Now its kind, or what the system says of the path, checked before any open
    (`read_counts_text`); a folder and a missing file keep their messages."""
    import os

    from hang_guard import fail_if_blocked

    from reliability.memory import read_counts_document

    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    with fail_if_blocked():
        for read in (load_counts_file, matrix_from_file, read_counts_document):
            with pytest.raises(bf.FilterError, match=r"counts file .*fifo\.json: not a regular "
                                                     r"file \(a FIFO\)"):
                read(fifo)
    with pytest.raises(bf.FilterError, match=r"loop\.json: Too many levels of symbolic "
                                             "links"):
        load_counts_file(loop)
    with pytest.raises(IsADirectoryError, match="is a folder"):
        load_counts_file(tmp_path)
    with pytest.raises(FileNotFoundError, match="counts file not found"):
        load_counts_file(tmp_path / "gone.json")


def test_a_counts_file_with_a_bom_reads_as_without_and_its_document_likewise(tmp_path):
    """The memory reads a counts file with a UTF-8 BOM (an editor's "UTF-8 with BOM");
    `read_counts_document`, which perception.selection's notes read, gives the same document
    (their own reader failed on the BOM and dropped their warnings). A byte that is no UTF-8
    is named at its place in the file, the BOM counted."""
    from reliability.memory import read_counts_document

    doc = {"counts": bf.STUDY_COUNTS.tolist(), "in_training_split": 300, "n_series": 472}
    plain, bom = tmp_path / "plain.json", tmp_path / "bom.json"
    plain.write_text(json.dumps(doc))
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    assert read_counts_document(bom) == read_counts_document(plain) == doc
    assert np.array_equal(load_counts_file(bom)[1], load_counts_file(plain)[1])
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"\xef\xbb\xbf72,\xff\n")
    with pytest.raises(bf.FilterError, match=r"bad\.csv: not UTF-8 text \(invalid start byte "
                                             r"at byte 6\)"):
        load_counts_file(bad)
    with pytest.raises(bf.FilterError, match="dup.json: key 'counts' given twice"):
        (tmp_path / "dup.json").write_text('{"counts": [], "counts": []}')
        read_counts_document(tmp_path / "dup.json")


@pytest.mark.parametrize("breaker", ["\x0c", "\x1c", "\x1d", "\x1e", "\x85", "\u2028",
                                     "\u2029", "\x0b"])
def test_a_counts_csv_breaks_lines_only_at_newlines(tmp_path, breaker):
    """A counts CSV was split with str.splitlines, which also breaks at a form feed, \\x1c-\\x1e,
    \\x85 or U+2028: a comment holding one gave "line 2: not a row ...: 'b'", and every line
    number after it was one too far. Lines end at \\r\\n, \\r or \\n, as the series files'."""
    rows = "\n".join(",".join(map(str, r)) for r in bf.STUDY_COUNTS)
    f = tmp_path / "c.csv"
    f.write_text(f"# a{breaker}b\n{rows}\n", encoding="utf-8")
    assert np.array_equal(load_counts_file(f)[1], bf.STUDY_COUNTS)
    # a bad row after it is named at its own line (the 8th: the comment, 6 rows, then it)
    bad = rows.splitlines()
    bad[6] = "1,2,3"
    f.write_text(f"# a{breaker}b\n" + "\n".join(bad) + "\n", encoding="utf-8")
    with pytest.raises(bf.FilterError, match=r"c\.csv: line 8: 3 values, expected 7"):
        load_counts_file(f)
    # \r\n and a lone \r still end lines
    f.write_text("# a\r\n" + rows.replace("\n", "\r") + "\r", encoding="utf-8", newline="")
    assert np.array_equal(load_counts_file(f)[1], bf.STUDY_COUNTS)


def test_a_cr_only_counts_json_names_the_right_line_and_a_deep_one_is_refused(tmp_path):
    """json numbers lines by \\n alone: a CR-only file's every error was "line 1"; 200,000
    nested '[' was a RecursionError traceback."""
    from reliability.memory import load_counts_file

    p = tmp_path / "cr.json"
    p.write_bytes(b'{\r "counts": [\r  [1,0,0,0,0,0,0],\r  [1,0,0,0,0,0,0]\r'
                  b'  [1,0,0,0,0,0,0]\r ]\r}\r')
    with pytest.raises(bf.FilterError, match=r"cr.json: line 5: not valid JSON"):
        load_counts_file(p)
    p.write_bytes(p.read_bytes().replace(b"\r", b"\r\n"))  # (CRLF: the same line)
    with pytest.raises(bf.FilterError, match=r"cr.json: line 5: not valid JSON"):
        load_counts_file(p)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(bf.FilterError, match="nested too deeply"):
        load_counts_file(deep)


def _look_ahead(p, belief, remaining):
    """BayesStopPolicy's continue cost by its documented meaning, written out as a recursion:
    one stroke (cost 1) after the greedy action u = -ŝ, then, for each perception z with its
    predictive probability p(z | b), the cheaper of stopping, λ·(1 - P'(M)), and what is left:
    giving up (μ) at the cap, else the continue cost of the updated belief with a stroke less."""
    n = p.n
    s_hat, _ = bf.estimate(belief)
    pred = bf.predict(belief, -s_hat, p.kernel, p.boundary)
    pred = pred / pred.sum()
    cost = 1.0
    for z in range(-n, n + 1):
        pz = float(pred @ p.matrix[:, z + n])
        if pz == 0:
            continue
        post, _ = bf.update(pred, z, p.matrix)
        stop = p.false_stop_cost * (1.0 - post[n])
        later = p.no_stop_cost if remaining == 1 else _look_ahead(p, post, remaining - 1)
        cost += pz * min(stop, later)
    return cost


def test_bayes_stop_continue_cost_is_the_hand_computed_look_ahead():
    # A belief whose argmax (+2) is not M: the look-ahead must move by -ŝ = -2 (a move by +2
    # pushes the +2 mass to the edge and the rest past it), and after a perception of -2 the
    # child's largest entry is not P(M): the stop cost is λ·(1 - P(M)), not λ·(1 - max).
    Ms = bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5)
    b = np.array([0, 0, 0, 0.3, 0, 0.7, 0])
    rng = np.random.default_rng(4)
    beliefs = [b, rng.dirichlet(np.ones(7)), rng.dirichlet(np.full(7, 0.3))]
    for options in ({}, {"boundary": "clip", "no_stop_cost": 0.5},
                    {"kernel": bf.transition_kernel(3, 0.5, 0.1)}):
        p = BayesStopPolicy(Ms, max_iterations=3, false_stop_cost=2.0, **options)
        for belief in beliefs:
            for remaining in (1, 2):
                got = p._continue_cost(belief, remaining)
                assert got == pytest.approx(_look_ahead(p, belief, remaining), abs=1e-12), \
                    (options, belief, remaining)
    # the snippet's figure: pred = (0.3 at -2, 0.7 at M); z = -2 is likely from -2 (stop there
    # costs λ·(1 - P(M)) ≈ 2 > μ = 1: give up), z = 0 from M (stop, cheap)
    p = BayesStopPolicy(Ms, max_iterations=2, false_stop_cost=2.0)
    pred = np.array([0, 0.3, 0, 0.7, 0, 0, 0])
    hand = 1.0 + sum((pred @ Ms[:, z + 3])
                     * min(2.0 * (1 - bf.update(pred, z, Ms)[0][3]), 1.0) for z in range(-3, 4))
    assert p._continue_cost(b, 1) == pytest.approx(hand, abs=1e-12)


def test_from_scenario_smooths_the_studys_counts_with_memory_alpha():
    # Without a counts_file the study's counts are read, smoothed by `memory.alpha` all the same.
    from twin.scenario import LoadScenario

    p = MemoryModule.from_scenario(LoadScenario(data="memory: {alpha: 0.5}"))
    assert np.allclose(p.matrix, bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5), rtol=1e-14, atol=0)
    assert np.all(p.matrix > 0)  # (α = 0 keeps Table 2's zeros)


def test_single_episode_truth_moves_with_the_recorded_action_and_inserted_is_the_truth():
    # A record's action u_i is executed before its stroke (records.IterationRecord), so the
    # true status of stroke i is clip(s_{i-1} + u_i, -n, n), s_{-1} = s0 (u_0 = 0); `inserted`
    # is whether the FFC really is in M at that stroke, not whether the memory thinks so.
    # (A filter unsure of an α = 0.5 world, so estimates often differ from the truth.)
    truth = bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5)
    p = MemoryModule(bf.matrix_from_counts(bf.STUDY_COUNTS, 0.5), max_iterations=6)
    rng = np.random.default_rng(21)
    s0s = np.random.default_rng(22).integers(-3, 4, 700)
    outcomes = []
    moved = told_apart = 0
    for s0 in s0s:
        ep = run_matrix_episode(p, int(s0), rng, truth_matrix=truth)
        prev = int(s0)
        for it in ep.iterations:
            assert it.true_status == min(max(prev + it.action, -3), 3), (s0, ep.iterations)
            assert it.inserted == int(it.true_status == 0)
            moved += it.action != 0
            told_apart += (it.estimate == 0) != (it.true_status == 0)
            prev = it.true_status
        assert ep.outcome == ("no_stop" if not ep.iterations[-1].stop else
                              "correct_stop" if prev == 0 else "false_stop")
        outcomes.append(ep.outcome)
    assert moved > 100 and told_apart > 5  # (the checks above had something to check)
    # ... and the outcomes are those of the vectorised tier, to the sampling error
    batch = summarize(run_matrix_episodes(p, np.random.default_rng(23).integers(-3, 4, 50_000),
                                          np.random.default_rng(24), truth_matrix=truth))
    for name in ("correct_stop", "false_stop", "no_stop"):
        share = outcomes.count(name) / len(outcomes)
        q = batch[f"p_{name}"]
        assert abs(share - q) <= 4.5 * math.sqrt(max(q * (1 - q), 1e-4) / len(outcomes)), name


def test_summarize_by_hand():
    # Outcome codes (algorithm1.OUTCOME_CODES): 0 correct stop, 1 false stop, 2 no stop.
    # E[insertions | stop] over the two stopped episodes only, (1 + 3)/2; the zero-mass rate
    # is the share of episodes with at least one zero-mass update (1 of 4), not a mean count.
    s = summarize({"outcome": np.array([0, 0, 2, 2]), "insertions": np.array([1, 3, 10, 10]),
                   "zero_mass_events": np.array([0, 3, 0, 0])})
    assert s["episodes"] == 4
    assert s["e_insertions_given_stop"] == 2.0
    assert s["e_insertions_all"] == 6.0
    assert s["zero_mass_rate"] == 0.25
    assert (s["p_correct_stop"], s["p_false_stop"], s["p_no_stop"]) == (0.5, 0.0, 0.5)
    assert s["se_correct_stop"] == pytest.approx(math.sqrt(0.25 / 4))
