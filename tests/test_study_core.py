"""Study plan, store and batched Algorithm 1 (no tiers, no CLI)."""

import sqlite3

import numpy as np
import pytest

from reliability.filter import STUDY_COUNTS, matrix_from_counts
from reliability.memory import MemoryModule, NoMemoryPolicy
from studies import seeds
from studies.batched import run_batched, to_episodes
from studies.store import IDENTITY_KEYS, StoreError, StudyStore, scenario_differences


def test_unit_size_one_is_seedsequence_spawn():
    units = seeds.plan_units(11, 5, 1, (-1.75, 1.75))
    children = np.random.SeedSequence(11).spawn(5)
    for u, child in zip(units, children, strict=True):
        rng = np.random.default_rng(child.spawn(2)[0])
        assert u.offsets_mm[0] == pytest.approx(-1.75 + 3.5 * rng.random())
        assert u.seeds[0] == rng.integers(0, 2**31 - 1, size=1, dtype=np.int64)[0]


def test_plan_is_deterministic_and_unit_independent():
    a = seeds.plan_units(3, 2500, 1000, (-1.0, 2.0))
    b = seeds.plan_units(3, 2500, 1000, (-1.0, 2.0), only=[2])
    assert [len(u.offsets_mm) for u in a] == [1000, 1000, 500]
    np.testing.assert_array_equal(a[2].offsets_mm, b[0].offsets_mm)
    np.testing.assert_array_equal(a[2].trials, np.arange(2000, 2500))
    allo = np.concatenate([u.offsets_mm for u in a])
    assert allo.min() >= -1.0 and allo.max() <= 2.0
    assert abs(allo.mean() - 0.5) < 0.05  # uniform over the range
    c = seeds.plan_units(4, 2500, 1000, (-1.0, 2.0))
    assert not np.array_equal(a[0].offsets_mm, c[0].offsets_mm)
    r1, r2 = a[1].episode_rng().random(3), b[0].episode_rng().random(3)
    assert not np.array_equal(r1, r2)  # units 1 and 2 differ
    np.testing.assert_array_equal(a[2].episode_rng().random(3), b[0].episode_rng().random(3))


def test_plan_rejects_bad_input():
    with pytest.raises(ValueError, match="trials must be >= 1"):
        seeds.plan_units(0, 0, 1, (0, 1))
    with pytest.raises(ValueError, match="lo <= hi"):
        seeds.plan_units(0, 3, 1, (1, 0))


def _identity(**kw):
    d = {k: "x" for k in IDENTITY_KEYS}
    d.update(kw)
    return d


@pytest.mark.parametrize("fails", ["connect", "identity"])
def test_a_store_that_cannot_be_made_leaves_nothing_that_blocks_the_folder(tmp_path,
                                                                          monkeypatch, fails):
    """A full disk while the store was made left an empty study.sqlite (then 'already holds a
    study', and with --resume 'not a study store') or, writing the identity, an sqlite
    traceback."""
    import studies.store as store_mod

    out = tmp_path / "s"
    full = sqlite3.OperationalError("database or disk is full")
    if fails == "connect":
        real = store_mod.sqlite3.connect

        def connect(*args, **kwargs):
            real(*args, **kwargs).close()  # (sqlite made its file, as on a full disk)
            raise full

        monkeypatch.setattr(store_mod.sqlite3, "connect", connect)
    else:
        def transaction(self):
            raise full

        monkeypatch.setattr(StudyStore, "transaction", transaction)
    with pytest.raises(StoreError, match="cannot write the study there .*disk is full.*free "
                                         "the space"):
        StudyStore.open_for(out, _identity(), "yaml", resume=False)
    assert not list(out.glob("study.sqlite*"))
    monkeypatch.undo()  # space freed: the same command works
    StudyStore.open_for(out, _identity(), "yaml", resume=False).close()


def _sqlite_error(kind, tmp_path):
    """A real sqlite3 error of `kind` (its sqlite_errorcode set by SQLite itself)."""
    if kind == "full":
        conn = sqlite3.connect(":memory:")
        conn.execute("CREATE TABLE t (x)")
        conn.execute("PRAGMA max_page_count = 2")
        statement = "INSERT INTO t VALUES (zeroblob(100000))"
    elif kind == "readonly":
        db = tmp_path / "ro.sqlite"
        sqlite3.connect(db).execute("CREATE TABLE t (x)").connection.close()
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        statement = "INSERT INTO t VALUES (1)"
    else:  # "notadb"
        (tmp_path / "junk.sqlite").write_bytes(b"garbage\n" * 100)
        conn = sqlite3.connect(tmp_path / "junk.sqlite")
        statement = "SELECT * FROM sqlite_master"
    with pytest.raises(sqlite3.Error) as e:
        conn.execute(statement)
    conn.close()
    return e.value


@pytest.mark.parametrize("kind, message", [
    ("full", r"cannot resume the study from it \(database or disk is full\); free the space "
             r"\(or fix the permission\), then run the same command with --resume \(every "
             r"finished unit is kept in it\)"),
    ("readonly", r"cannot resume the study from it \(attempt to write a readonly database\); "
                 r"free the space \(or fix the permission\)"),
    ("notadb", r"not a readable study store \(file is not a database\); the study cannot be "
               r"resumed from it: choose another --out"),
])
def test_a_store_that_cannot_be_opened_for_resume_says_whether_it_is_kept(
        tmp_path, monkeypatch, kind, message):
    """A full disk while --resume opened the store read as a corrupt one: 'not a readable
    study store (database or disk is full) ... choose another --out', for a store that resumed
    whole once space was freed. Only an error of its content means it is lost."""
    out = tmp_path / "s"
    st = StudyStore.open_for(out, _identity(), "yaml", resume=False)
    st.write_rows(0, "with_memory", [(0, "with_memory", 0, 0.1, 5, "correct_stop", 1, "")],
                  [(0, "with_memory", 0, 0, 0, 0.1, 0, 0, 0.99, 1, 0, 1)], 0.01)
    st.close()
    error = _sqlite_error(kind, tmp_path)
    real_meta = StudyStore.meta

    def meta(self):
        raise error

    monkeypatch.setattr(StudyStore, "meta", meta)
    with pytest.raises(StoreError, match=message):
        StudyStore.open_for(out, _identity(), "yaml", resume=True)
    monkeypatch.setattr(StudyStore, "meta", real_meta)  # fixed: the same resume works
    st = StudyStore.open_for(out, _identity(), "yaml", resume=True)
    assert st.done_units() == {(0, "with_memory")}
    st.close()


def _corrupt_beyond_meta(path):
    """A store whose meta page reads and whose rows' pages are garbage (the reviewer's repro:
    8000 bytes of 0xff at 60000 in a 300-trial study's store)."""
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.seek(8 * 4096)  # (pages 1-7: the schema, meta, units and the tables' roots)
        f.write(b"\xff" * (size - 8 * 4096))


def _store_with_rows(out, n=400):
    st = StudyStore.open_for(out, _identity(), "yaml", resume=False)
    st.write_rows(0, "with_memory",
                  [(t, "with_memory", 0, 0.1, t, "correct_stop", 1, "") for t in range(n)],
                  [(t, "with_memory", i, 0, 0, 0.1, 0, 0, 0.99, 1, 0, 1)
                   for t in range(n) for i in range(3)], 0.01)
    st.close()
    return out / "study.sqlite"


def test_a_store_corrupt_beyond_its_meta_is_refused_on_resume(tmp_path):
    """Only the meta page was read on --resume: a store corrupt beyond it resumed, then the
    report's read of its rows ended in a traceback ("database disk image is malformed"). Its
    quick_check now refuses it as the corrupt store it is."""
    path = _store_with_rows(tmp_path / "s")
    assert path.stat().st_size > 12 * 4096
    _corrupt_beyond_meta(path)
    st = StudyStore(path)  # (its meta still reads: what --resume checked before)
    assert st.meta()["tier"] == "x"
    st.conn.close()
    # (quick_check's own error, or the problems it lists)
    with pytest.raises(StoreError, match=r"study.sqlite: not a readable study store \(database "
                                         r"disk image is malformed.*\); the study cannot be "
                                         r"resumed from it: choose another --out"):
        StudyStore.open_for(tmp_path / "s", _identity(), "yaml", resume=True)
    # refused, the folder is not left locked: the refusal repeats (not "in use")
    with pytest.raises(StoreError, match="not a readable study store"):
        StudyStore.open_for(tmp_path / "s", _identity(), "yaml", resume=True)


def test_a_corrupt_page_met_by_a_later_read_has_the_corrupt_stores_message(tmp_path):
    """`corrupt_store_message`: what `ffc-twin study` says for SQLITE_CORRUPT / NOTADB met after
    the store opened (the report's reads); "" for an error of the storage, handled as before."""
    from studies.store import corrupt_store_message

    path = _store_with_rows(tmp_path / "s")
    _corrupt_beyond_meta(path)
    st = StudyStore(path)
    try:
        with pytest.raises(sqlite3.DatabaseError) as e:
            st.iteration_table("with_memory")
    finally:
        st.conn.close()
    assert corrupt_store_message(path, e.value) == (
        f"{path}: not a readable study store (database disk image is malformed); the study "
        "cannot be resumed from it: choose another --out (its CSVs, if written, are beside it)")
    assert "not a readable study store (file is not a database)" in corrupt_store_message(
        path, _sqlite_error("notadb", tmp_path))
    assert corrupt_store_message(path, _sqlite_error("full", tmp_path)) == ""
    assert corrupt_store_message(path, ValueError("malformed")) == ""


def test_store_refuses_other_study_and_duplicates(tmp_path):
    out = tmp_path / "s"
    st = StudyStore.open_for(out, _identity(scenario_sha256="aaa"), "yaml", resume=False)
    st.write_rows(0, "with_memory", [(0, "with_memory", 0, 0.1, 5, "correct_stop", 1, "")],
                  [(0, "with_memory", 0, 0, 0, 0.1, 0, 0, 0.99, 1, 0, 1)], 0.01)
    with pytest.raises(sqlite3.IntegrityError, match="UNIQUE|PRIMARY"):
        st.write_rows(0, "with_memory", [(0, "with_memory", 0, 0.1, 5, "correct_stop", 1, "")],
                      [], 0.01)
    assert st.count("trials") == 1 and st.done_units() == {(0, "with_memory")}
    st.close()
    with pytest.raises(StoreError, match="--resume"):
        StudyStore.open_for(out, _identity(scenario_sha256="aaa"), "yaml", resume=False)
    with pytest.raises(StoreError, match="scenario differs"):
        StudyStore.open_for(out, _identity(scenario_sha256="bbb"), "yaml", resume=True)
    with pytest.raises(StoreError, match="trials: stored 'x', this run '7'"):
        StudyStore.open_for(out, _identity(scenario_sha256="aaa", trials="7"), "y", resume=True)
    st = StudyStore.open_for(out, _identity(scenario_sha256="aaa"), "yaml", resume=True)
    ep = st.episode(0, "with_memory")
    assert ep.outcome == "correct_stop" and ep.iterations[0].stop
    assert st.meta()["scenario_yaml"] == "yaml"
    # while it is open, no other store takes the folder (the refusals above let it go)
    for resume in (True, False):
        with pytest.raises(StoreError, match="in use by another ffc-twin study"):
            StudyStore.open_for(out, _identity(scenario_sha256="aaa"), "yaml", resume=resume)
    st.close()
    StudyStore.open_for(out, _identity(scenario_sha256="aaa"), "yaml", resume=True).close()


def test_a_new_study_locks_its_folder_before_the_store_exists(tmp_path):
    import fcntl
    import os

    out = tmp_path / "s"
    out.mkdir()
    held = os.open(out / "study.sqlite", os.O_RDWR | os.O_CREAT)  # another run, mid-creation
    try:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(StoreError, match="in use by another ffc-twin study"):
            StudyStore.open_for(tmp_path / "s", _identity(scenario_sha256="aaa"), "y",
                                resume=False)
    finally:
        os.close(held)


# Holds the study in argv[1] (a run, as `ffc-twin study` opens its store) until stdin ends.
_HOLDER = """\
import sys
from studies.store import IDENTITY_KEYS, StudyStore
st = StudyStore.open_for(sys.argv[1], {k: "x" for k in IDENTITY_KEYS}, "yaml", resume=True)
print("locked", flush=True)
sys.stdin.read()
st.close()
"""


def test_the_refusal_names_the_run_that_holds_the_study_and_a_killed_ones_blocks_no_one(
        tmp_path):
    """The refusal said only "another ffc-twin study ... (it holds study.sqlite)", where dataset
    generate, perception train and calibrate fit name the pid: the holder's pid is in
    .study.lock now. A run killed with SIGKILL leaves that file, and it blocks no one."""
    import os
    import signal
    import subprocess
    import sys

    from studies.store import LOCK_NAME

    out = tmp_path / "s"
    StudyStore.open_for(out, _identity(), "yaml", resume=False).close()
    assert sorted(p.name for p in out.iterdir()) == ["study.sqlite"]  # (removed at close)
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "locked\n"
        assert (out / LOCK_NAME).read_text() == f"{holder.pid} {os.uname().nodename}\n"
        for resume in (True, False):
            with pytest.raises(StoreError) as e:
                StudyStore.open_for(out, _identity(), "yaml", resume=resume)
            assert str(e.value) == (
                f"{out} is in use by another ffc-twin study that is still running (pid "
                f"{holder.pid} holds study.sqlite); wait for it to end, or choose another --out")
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.communicate()
    assert (out / LOCK_NAME).exists()  # (a killed run's, its flock gone with it)
    st = StudyStore.open_for(out, _identity(), "yaml", resume=True)
    assert (out / LOCK_NAME).read_text().split()[0] == str(os.getpid())
    st.close()
    assert sorted(p.name for p in out.iterdir()) == ["study.sqlite"]


def test_a_lock_files_holder_is_named_with_its_host_and_never_a_dead_one(tmp_path):
    """(twin.cli_common.lock_holder) The pid of a run on another machine (a folder on a shared
    file system) is named with that machine; a dead process of this machine is no holder (a
    killed run's file read just before the new holder wrote its own); a bare pid (an earlier
    version's file) is this machine's."""
    import os
    import subprocess
    import sys

    from twin.cli_common import lock_holder

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    here = os.uname().nodename
    assert lock_holder(f"{os.getpid()} {here}\n") == f"pid {os.getpid()}"
    assert lock_holder(f"{os.getpid()}\n") == f"pid {os.getpid()}"
    assert lock_holder(f"{dead.pid} {here}\n") == "" and lock_holder(f"{dead.pid}\n") == ""
    assert lock_holder(f"{dead.pid} node-b\n") == f"pid {dead.pid} on node-b"
    assert lock_holder("") == "" and lock_holder("junk node-b\n") == ""


def test_a_study_made_while_this_one_waited_for_the_lock_is_not_written_twice(tmp_path,
                                                                             monkeypatch):
    import studies.store as store_mod

    out = tmp_path / "s"
    real_lock = store_mod._lock_study

    def racing_lock(out_dir, path, new=False):  # another run makes its store just before
        monkeypatch.setattr(store_mod, "_lock_study", real_lock)
        StudyStore.open_for(out_dir, _identity(scenario_sha256="bbb"), "other", False).close()
        return real_lock(out_dir, path, new=new)

    monkeypatch.setattr(store_mod, "_lock_study", racing_lock)
    with pytest.raises(StoreError, match="already holds a study"):
        StudyStore.open_for(out, _identity(scenario_sha256="aaa"), "y", resume=False)
    st = StudyStore.open_for(out, _identity(scenario_sha256="bbb"), "other", resume=True)
    assert st.meta()["scenario_yaml"] == "other"
    st.close()
    # a --resume of that very study, racing so, resumes it (was: "pass --resume")
    (out / "study.sqlite").unlink()
    monkeypatch.setattr(store_mod, "_lock_study", racing_lock)
    st = StudyStore.open_for(out, _identity(scenario_sha256="bbb"), "other", resume=True)
    assert st.meta()["scenario_yaml"] == "other"
    st.close()


def test_a_folder_that_cannot_be_locked_is_named_so_and_left_without_a_store(tmp_path,
                                                                             monkeypatch):
    # flock failing for another reason than a holder (NFS without lockd, Lustre without flock)
    # read "in use by another study", and left an empty study.sqlite that read as a study.
    import errno
    import fcntl

    def no_locks(fd, op):
        raise OSError(errno.ENOSYS, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    out = tmp_path / "s"
    with pytest.raises(StoreError, match=r"cannot lock study\.sqlite there \(ENOSYS: Function "
                                         r"not implemented; a network file system"):
        StudyStore.open_for(out, _identity(scenario_sha256="aaa"), "y", resume=False)
    assert list(out.iterdir()) == []


def test_batched_matches_study_rules():
    M = matrix_from_counts(STUDY_COUNTS)
    mem = MemoryModule(M, gamma_target=0.999, max_iterations=10, n=3)
    nom = NoMemoryPolicy(M, max_iterations=10, n=3)
    # A perception that is always right: memory needs 2 strokes from R2, no-memory stops at once
    # in M; from R2 both move by -2 and stop in M.
    def oracle(s, e, rng):
        return s

    edges, w = [-0.25, 0.25], 0.5
    offs = np.array([0.0, 0.8, -1.6])  # M, R2, L3
    kw = dict(edges_mm=edges, width_mm=w, n=3, max_iterations=10)
    rng = np.random.default_rng(0)
    a = to_episodes(run_batched(mem, "with_memory", [0, 1, 2], offs, [1, 2, 3], oracle, rng,
                                **kw))
    b = to_episodes(run_batched(nom, "without_memory", [0, 1, 2], offs, [1, 2, 3], oracle, rng,
                                **kw))
    assert [e.outcome for e in a] == ["correct_stop"] * 3
    assert [e.outcome for e in b] == ["correct_stop"] * 3
    assert [e.insertions for e in b] == [1, 2, 2]
    assert b[1].iterations[1].action == -2 and b[1].iterations[1].true_status == 0
    assert b[1].iterations[1].true_offset_mm == pytest.approx(-0.2)
    assert all(e.insertions >= 2 for e in a)  # one stroke never reaches γ = 0.999
    assert a[0].iterations[-1].reliability >= 0.999 and a[0].iterations[-1].stop

    # A perception stuck one region right of the truth: without memory it stops where it
    # perceives M, i.e. in L1 — a false stop.
    def biased(s, e, rng):
        return np.minimum(s + 1, 3)

    c = to_episodes(run_batched(nom, "without_memory", [0], [-0.5], [0], biased, rng, **kw))
    assert c[0].outcome == "false_stop" and c[0].iterations[0].true_status == -1


def test_a_compressed_log_has_the_same_bytes_whenever_it_is_written(tmp_path, monkeypatch):
    import gzip
    import time

    from studies.report import _write_csv

    rows = [(i, "with_memory", i % 3) for i in range(50)]
    files = []
    for k, now in enumerate((1.0e9, 1.7e9)):  # gzip's header carried the time of writing
        monkeypatch.setattr(time, "time", lambda now=now: now)
        path = tmp_path / f"run{k}" / "iterations.csv.gz"
        path.parent.mkdir()
        _write_csv(path, ["trial", "variant", "x"], rows)
        files.append(path.read_bytes())
    assert files[0] == files[1]
    with gzip.open(tmp_path / "run0" / "iterations.csv.gz", "rt", newline="") as f:
        text = f.read()
    assert text.startswith("trial,variant,x\r\n0,with_memory,0\r\n") and text.count("\r\n") == 51


def test_a_store_hashed_as_before_resumes_where_its_text_rehashes_to_this_runs(tmp_path):
    """The scenario hash now leaves out the model's and p(z|s)'s paths: a study an earlier
    version stored (the hash over its whole text) resumes where its text, hashed as this run's
    is, gives this run's hash; so does one stored before a scenario field was added (its text,
    read now, takes the field's default)."""
    from studies.store import scenario_hash

    out = tmp_path / "s"
    text = "S:\n  perception: {model_dir: /old/place}\n"
    StudyStore.open_for(out, _identity(scenario_sha256=scenario_hash(text)), text,
                        resume=False).close()
    new = "paths-left-out"
    with pytest.raises(StoreError, match="scenario differs"):
        StudyStore.open_for(out, _identity(scenario_sha256=new), "y", resume=True)
    with pytest.raises(StoreError, match="scenario differs"):  # another text's hash
        StudyStore.open_for(out, _identity(scenario_sha256=new), "y", resume=True,
                            rehash=lambda t: "something else")
    StudyStore.open_for(out, _identity(scenario_sha256=new), "y", resume=True,
                        rehash=lambda t: new if "/old/place" in t else "").close()
    other = tmp_path / "o"  # stored with the paths left out, before a field was added
    StudyStore.open_for(other, _identity(scenario_sha256="h"), text, resume=False).close()
    with pytest.raises(StoreError, match="scenario differs"):
        StudyStore.open_for(other, _identity(scenario_sha256=new), "y", resume=True,
                            rehash=lambda t: "h")  # its text, read now, is still not this run
    StudyStore.open_for(other, _identity(scenario_sha256=new), "y", resume=True,
                        rehash=lambda t: new).close()


def test_the_fields_held_by_content_are_not_named_as_a_difference():
    a = "S:\n  perception: {model_dir: /a}\n  memory: {gamma_target: 0.999}\n"
    b = "S:\n  perception: {model_dir: /b}\n  memory: {gamma_target: 0.99}\n"
    assert "model_dir" in scenario_differences(a, b)
    assert scenario_differences(a, b, ignore=("perception.model_dir",)) == \
        "memory.gamma_target: stored 0.999, this run 0.99"


def _study_store(out, trials=5, size=2, variants=("with_memory", "without_memory"),
                 identity=None):
    """A store of `trials` trials in units of `size` (identity as the study writes it, unless
    given), each trial two strokes (insertions 2), every unit committed."""
    import json

    if identity is None:
        identity = _identity(trials=str(trials), unit_size=str(size),
                             variants=json.dumps(list(variants)))
    st = StudyStore.open_for(out, identity, "yaml", resume=False)
    for v in variants:
        for u in range(-(-trials // size)):
            ts = range(u * size, min((u + 1) * size, trials))
            st.write_rows(u, v, [(t, v, u, 0.1, t, "correct_stop", 2, "") for t in ts],
                          [(t, v, i, 0, 0, 0.1, 0, 0, 0.99, 1, 0, int(i == 1))
                           for t in ts for i in range(2)], 0.01)
    st.close()
    return out / "study.sqlite"


@pytest.mark.parametrize("edit, message", [
    ("UPDATE trials SET outcome = 'banana' WHERE trial = 3 AND variant = 'with_memory'",
     "table trials, row (trial 3, variant 'with_memory'): outcome 'banana' is none of"),
    ("UPDATE trials SET insertions = 11 WHERE trial = 3 AND variant = 'with_memory'",
     "table trials, row (trial 3, variant 'with_memory'): insertions 11 is not an integer "
     "0..10"),
    ("UPDATE trials SET insertions = 'two' WHERE trial = 3",
     "row (trial 3, variant 'with_memory'): insertions 'two' is not an integer"),
    ("UPDATE trials SET unit = 0 WHERE trial = 3 AND variant = 'with_memory'",
     "table trials, row (trial 3, variant 'with_memory'): unit 0 is not the trial's unit 1 "
     "(trials in units of 2)"),
    ("UPDATE trials SET trial = 7 WHERE trial = 4 AND variant = 'with_memory'",
     "row (trial 7, variant 'with_memory'): trial 7 is not one of the study's trials 0..4"),
    ("UPDATE units SET n_trials = 1 WHERE unit = 1 AND variant = 'with_memory'",
     "table units, row (unit 1, variant 'with_memory'): n_trials 1, but the unit has 2 trials "
     "(5 trials in units of 2)"),
    ("UPDATE units SET variant = 'other' WHERE unit = 1 AND variant = 'with_memory'",
     "table units, row (unit 1, variant 'other'): variant 'other' is none of the study's "
     "(with_memory, without_memory)"),
    ("INSERT INTO units VALUES (3, 'with_memory', 0, 0.0)",
     "table units, row (unit 3, variant 'with_memory'): unit 3 is not one of the study's units "
     "0..2"),
    ("DELETE FROM units WHERE unit = 2 AND variant = 'without_memory'",
     "table trials, row (trial 4, variant 'without_memory'): unit 2 has no completion marker"),
    ("DELETE FROM trials WHERE trial = 2 AND variant = 'with_memory'",
     "table units, row (unit 1, variant 'with_memory'): n_trials 2, but table trials holds 1 of "
     "its rows"),
    ("DELETE FROM iterations WHERE trial = 2 AND variant = 'with_memory' AND iteration = 1",
     "table iterations, row (trial 2, variant 'with_memory'): 1 rows, but the trial's "
     "insertions are 2 (one row per stroke)"),
    ("INSERT INTO iterations VALUES (9, 'with_memory', 0, 0, 0, 0.1, 0, 0, 0.99, 1, 0, 1)",
     "table iterations, row (trial 9, variant 'with_memory'): no such trial in table trials"),
])
def test_a_store_whose_rows_are_not_the_studys_own_is_refused_on_resume(tmp_path, edit,
                                                                       message):
    """A hand-edited or damaged store resumed silently, its report counting what it held
    (an outcome 'banana', insertions -7, a deleted trial): refused, naming table, row and
    field; the store as written resumes."""
    import json

    identity = _identity(trials="5", unit_size="2",
                         variants=json.dumps(["with_memory", "without_memory"]))
    path = _study_store(tmp_path / "s")
    StudyStore.open_for(tmp_path / "s", identity, "yaml", resume=True,
                        max_insertions=10).close()
    db = sqlite3.connect(path)
    db.executescript(edit)
    db.close()
    with pytest.raises(StoreError, match="not this study's rows as it wrote them") as e:
        StudyStore.open_for(tmp_path / "s", identity, "yaml", resume=True, max_insertions=10)
    assert message in str(e.value)


def test_a_store_is_checked_per_unit_without_the_identitys_sizes(tmp_path):
    """Without an identity's trials and unit size (an older or odd meta) each unit's trial
    count is still checked against its marker."""
    path = _study_store(tmp_path / "s", identity=_identity())
    db = sqlite3.connect(path)
    db.execute("DELETE FROM trials WHERE trial = 0 AND variant = 'with_memory'")
    db.execute("UPDATE trials SET unit = 0 WHERE trial = 2 AND variant = 'with_memory'")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match=r"table units, row \(unit 1, variant 'with_memory'\): "
                                         r"n_trials 2, but table trials holds 1 of its rows"):
        StudyStore.open_for(tmp_path / "s", _identity(), "yaml", resume=True)


def _store_of_an_older_version(out):
    """`out`, a study folder whose store holds one unit and lacks the tables added since
    (`runs`, `unit_runs`), as an older ffc-twin made it."""
    st = StudyStore.open_for(out, _identity(), "yaml", resume=False)
    st.write_rows(0, "a", [(0, "a", 0, 0.1, 5, "no_stop", 0, "")], [], 0.01)
    st.close()
    with sqlite3.connect(out / "study.sqlite") as db:
        db.executescript("DROP TABLE unit_runs; DROP TABLE runs;")
    db.close()
    return out


def test_each_run_that_adds_units_records_its_versions(tmp_path, monkeypatch):
    """`unit_versions`: every version set with its (unit, variant) runs, in the order they
    first ran; runs of the same versions are one set; a run whose first unit rolled back, or
    that added none, records nothing; units of a store made before the tables: unknown."""
    import twin

    out = _store_of_an_older_version(tmp_path / "s")
    for version, units in (("0.1.0", (1, 2)), ("0.2.0", ()), ("0.1.0", (3,)), ("0.3.0", (4,))):
        monkeypatch.setattr(twin, "__version__", version)
        st = StudyStore.open_for(out, _identity(), "yaml", resume=True)
        if version == "0.3.0":
            with pytest.raises(sqlite3.IntegrityError):  # (its first unit rolls back)
                st.write_rows(0, "a", [(0, "a", 0, 0.1, 5, "no_stop", 0, "")], [], 0.01)
        for u in units:
            st.write_rows(u, "a", [(u, "a", u, 0.1, 5, "no_stop", 0, "")], [], 0.01)
        st.close()
    st = StudyStore.open_for(out, _identity(), "yaml", resume=True)
    assert [(e["ffc_twin_version"], e["units"]) for e in st.unit_versions()] == \
        [("0.1.0", 3), ("0.3.0", 1), ("unknown", 1)]
    assert st.unit_versions()[-1]["numpy_version"] == "unknown"
    assert st.conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 3
    st.close()


def test_a_refused_resume_leaves_a_store_of_an_older_version_as_it_was(tmp_path):
    """A resume refused (another study's identity) added the tables an older store lacks
    (`runs`, `unit_runs`) to a store it did not take; one that passes its checks adds them."""
    out = _store_of_an_older_version(tmp_path / "s")

    def tables():
        with sqlite3.connect(out / "study.sqlite") as db:
            names = {r[0] for r in db.execute("SELECT name FROM sqlite_master "
                                              "WHERE type = 'table'")}
        db.close()
        return names

    before = tables()
    with pytest.raises(StoreError, match="refusing to resume"):
        StudyStore.open_for(out, _identity(seed="8"), "yaml", resume=True)
    assert tables() == before
    StudyStore.open_for(out, _identity(), "yaml", resume=True).close()
    assert tables() == before | {"runs", "unit_runs"}


def test_a_stored_scenario_of_nested_aliases_names_no_fields_and_ends():
    """A store's scenario text edited into a "billion laughs" (10 aliases of 10 aliases ...,
    a kB) hung the resume's refusal: the field walk expanded every alias. It names no field
    (the refusal gives the hashes)."""
    import time

    laughs = "l0: &l0 {a: 1, b: 2}\n" + "".join(
        f"l{v}: &l{v} [" + ", ".join([f"*l{v - 1}"] * 10) + "]\n" for v in range(1, 7)) + \
        "S:\n  memory: *l6\n"
    t0 = time.perf_counter()
    assert scenario_differences(laughs, "S:\n  memory: {alpha: 0.5}\n") == ""
    assert scenario_differences("S:\n  memory: {alpha: 0.5}\n", laughs) == ""
    assert time.perf_counter() - t0 < 5


def test_the_truth_note_counts_strokes_whose_label_the_physics_contradicts():
    """One text for a physics study's note and simulate's (`StudyStore.truth_note`): an M
    stroke that did not insert, far from the edges, is counted; one within the tolerance of an
    edge, which may go either way, is not; simulate's names the outcome as the label's."""
    from pathlib import Path

    from reliability.records import EpisodeRecord, IterationRecord

    def stroke(i, status, offset, inserted):
        return IterationRecord(iteration=i, action=0, true_status=status, true_offset_mm=offset,
                               perception=status, estimate=status, reliability=0.9,
                               inserted=inserted)

    store = StudyStore(Path(":memory:"))
    try:
        assert store.truth_note((-0.25, 0.25), 0.02) == ""
        ep = EpisodeRecord("with_memory", 0.0, 1, "correct_stop", 3,
                           [stroke(0, 0, 0.0, 0), stroke(1, 0, 0.24, 0), stroke(2, 0, 0.1, 1)])
        store.write_unit(0, "with_memory", [0], [ep], 0.0)
        note = store.truth_note((-0.25, 0.25), 0.02)
        assert note.startswith("truth: 1 of 2 strokes farther than 0.02 mm from the edges")
        assert "outcome" not in note and "calibrate edges --write" in note
        assert "and the outcome (correct stop) is the label's" in \
            store.truth_note((-0.25, 0.25), 0.02, "correct_stop")
    finally:
        store.close()


def test_with_actuation_noise_every_tier_lands_the_first_stroke_off_and_says_it_truly():
    """σ > 0: the physics arm lands every stroke ε off its target, the first (a zero move) too,
    and the memory's kernel and the exact analysis apply T(.|s, u = 0) at iteration 0. The bank
    tier once skipped ε there (its first stroke at the commanded offset), and the matrix tier
    recorded the initial offset beside a status its kernel had already moved (12 % of rows)."""
    import dataclasses as dc

    from studies.seeds import plan_units
    from studies.tiers import MatrixTier
    from twin.regions import status_of_offset
    from twin.scenario import DumpScenario, LoadScenario

    M = matrix_from_counts(STUDY_COUNTS)
    nom = NoMemoryPolicy(M, max_iterations=3, n=3)
    edges, w = [-0.25, 0.25], 0.5
    offs = np.linspace(-1.6, 1.6, 40)
    kw = dict(edges_mm=edges, width_mm=w, n=3, max_iterations=3)
    cols = run_batched(nom, "without_memory", np.arange(40), offs, np.arange(40),
                       lambda s, e, rng: s, np.random.default_rng(0), actuation_sigma_mm=0.1,
                       **kw)
    first = cols.iterations["iteration"] == 0
    e = cols.iterations["true_offset_mm"][first]
    assert np.all(e != offs)  # ε at the first stroke too
    assert np.std(e - offs) == pytest.approx(0.1, rel=0.35)
    assert np.array_equal(status_of_offset(e, edges, w, 3, clip=True),
                          cols.iterations["true_status"][first])
    # σ = 0: no draw, the first stroke at the commanded offset, as before
    exact = run_batched(nom, "without_memory", np.arange(40), offs, np.arange(40),
                        lambda s, e, rng: s, np.random.default_rng(0), **kw)
    assert np.array_equal(exact.iterations["true_offset_mm"][
        exact.iterations["iteration"] == 0], offs)

    units = plan_units(7, 300, 300, (-1.75, 1.75))
    for sigma, known in ((0.1, False), (0.0, True)):
        s = LoadScenario()
        s = dc.replace(s, memory=dc.replace(s.memory, actuation_sigma_mm=sigma,
                                            max_iterations=3))
        tier = MatrixTier({"scenario_yaml": DumpScenario(s, "Default"),
                           "scenario_name": "Default"})
        c = tier.run_unit(units[0], "without_memory")
        at0 = c.iterations["true_offset_mm"][c.iterations["iteration"] == 0]
        if known:
            assert np.array_equal(at0, units[0].offsets_mm)
        else:
            assert np.all(np.isnan(at0))  # (the status moved through the kernel: unknown)
