"""A real `ffc-twin study` killed with SIGKILL mid-run continues with --resume: no lost and no
duplicated rows, and the final results equal an uninterrupted run's."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

ARGS = ["--perception", "matrix", "--trials", "20000", "--unit-size", "100", "--workers", "2",
        "--seed", "3", "--quiet"]
TOTAL_UNITS = 200 * 2


def _study(out, *extra):
    return [sys.executable, "-m", "twin.cli", "study", *ARGS, "--out", str(out), *extra]


def _units(db):
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)
        try:
            return con.execute("SELECT COUNT(*) FROM units").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def _tables(db):
    con = sqlite3.connect(db)
    try:
        trials = con.execute("SELECT * FROM trials ORDER BY variant, trial").fetchall()
        its = con.execute("SELECT * FROM iterations ORDER BY variant, trial, iteration").fetchall()
        units = con.execute("SELECT unit, variant, n_trials FROM units ORDER BY unit, variant"
                            ).fetchall()
    finally:
        con.close()
    return trials, its, units


def _wait_for_units(proc, db, units, before):
    """Until the running study `proc` has committed `units` units to `db`."""
    deadline = time.monotonic() + 120
    while _units(db) < units:
        assert proc.poll() is None, f"the study ended before {before}"
        assert time.monotonic() < deadline, "the study committed nothing in 120 s"
        time.sleep(0.02)


def _strip(summary):
    summary = dict(summary)
    summary.pop("wall_s")
    summary.pop("info")
    return summary


@pytest.mark.slow
def test_kill9_then_resume_equals_uninterrupted(tmp_path):
    killed = tmp_path / "killed"
    db = killed / "study.sqlite"
    proc = subprocess.Popen(_study(killed), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for_units(proc, db, 10, "it could be killed")
    finally:
        # The study and the pool workers it forked share the new session's process group.
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    done = _units(db)
    assert 10 <= done < TOTAL_UNITS, done
    trials, _, units = _tables(db)
    assert len(trials) == sum(n for _, _, n in units)  # whole units only

    r = subprocess.run(_study(killed, "--resume", "--json"), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"resuming: {done} (unit, variant) runs already committed" in r.stdout
    resumed_info = json.loads((killed / "summary.json").read_text())["info"]
    assert resumed_info["units_run_now"] == TOTAL_UNITS - done

    clean = tmp_path / "clean"
    r2 = subprocess.run(_study(clean, "--json"), capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0, r2.stderr
    a, b = _tables(db), _tables(clean / "study.sqlite")
    assert len(a[0]) == 2 * 20000
    assert a == b  # no lost, no duplicated, identical rows
    sa = json.loads((killed / "summary.json").read_text())
    sb = json.loads((clean / "summary.json").read_text())
    assert _strip(sa) == _strip(sb)
    ja = json.loads(r.stdout.strip().splitlines()[-1])
    jb = json.loads(r2.stdout.strip().splitlines()[-1])
    ja.pop("wall_s"), jb.pop("wall_s")
    assert ja == jb


@pytest.mark.slow
def test_a_second_run_on_a_running_studys_folder_is_refused(tmp_path):
    # A requeued job beside the old one: both computed the same units and the second to commit
    # one died on its primary key (a traceback advising --resume). Now the store's lock refuses
    # the second at once, and the first finishes every unit.
    out = tmp_path / "s"
    db = out / "study.sqlite"
    proc = subprocess.Popen(_study(out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        _wait_for_units(proc, db, 5, "the second run started")
        second = subprocess.run(_study(out, "--resume"), capture_output=True, text=True,
                                timeout=120)
        assert proc.poll() is None, "the first run ended before the second was refused"
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    assert second.returncode == 2, second.stderr
    assert (f"is in use by another ffc-twin study that is still running (pid {proc.pid} holds "
            "study.sqlite)") in second.stderr  # (the pid: .study.lock, beside the store)
    assert "Traceback" not in second.stderr
    assert proc.wait(timeout=300) == 0, proc.stderr.read()
    assert _units(db) == TOTAL_UNITS


def _corrupt(db):
    """The reviewer's repro: 8000 bytes of 0xff at 60000, beyond the meta page."""
    with open(db, "r+b") as f:
        f.seek(60000)
        f.write(b"\xff" * 8000)


def test_a_store_corrupt_beyond_its_meta_is_one_error_line_on_resume(tmp_path, capsys,
                                                                    monkeypatch):
    """--resume read only the meta page: a store corrupt beyond it resumed, then the report died
    in a traceback (`sqlite3.DatabaseError: database disk image is malformed` in
    iteration_table). Its quick_check refuses it; a corrupt page met later (past the check) is
    the same one line, not a traceback."""
    from studies.store import StudyStore
    from twin.cli import main

    out = tmp_path / "s"
    argv = ["study", "--perception", "matrix", "--trials", "300", "--workers", "1", "--out",
            str(out), "--quiet"]
    assert main(argv) == 0
    db = out / "study.sqlite"
    real = db.read_bytes()
    _corrupt(db)
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err
    assert (f"{db}: not a readable study store (database disk image is malformed" in err
            and "choose another --out" in err), err
    # a corrupt page the check did not see (gone bad since): the report's read of it
    db.write_bytes(real)
    broken = tmp_path / "broken.sqlite"
    broken.write_bytes(real)
    _corrupt(broken)
    con = sqlite3.connect(broken)
    try:
        with pytest.raises(sqlite3.DatabaseError) as e:
            con.execute("SELECT * FROM iterations").fetchall()
    finally:
        con.close()

    def iteration_table(self, variant):
        raise e.value

    monkeypatch.setattr(StudyStore, "iteration_table", iteration_table)
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        f"ffc-twin: error: {db}: not a readable study store (database disk image is "
        "malformed); the study cannot be resumed from it: choose another --out (its CSVs, if "
        "written, are beside it)"], err


MATRIX = ["study", "--perception", "matrix", "--trials", "2000", "--quiet"]


def test_an_interrupt_while_the_store_is_made_leaves_nothing_that_blocks_the_folder(
        tmp_path, monkeypatch, capsys):
    """A SIGTERM (or Ctrl-C) right after the store file was made, before its identity: the
    half-made study.sqlite stayed (only a full disk's error removed it) and blocked the folder
    for good ('not a study store (no meta)' on --resume, 'already holds a study' without)."""
    from studies.store import StudyStore
    from twin.cli import main

    out = tmp_path / "s"
    real_init = StudyStore.__init__
    sent = []

    def init(self, path):
        real_init(self, path)
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(StudyStore, "__init__", init)
    assert main([*MATRIX, "--out", str(out)]) == 143
    assert "terminated (SIGTERM)" in capsys.readouterr().err
    assert not list(out.glob("study.sqlite*"))
    assert main([*MATRIX, "--out", str(out), "--resume"]) == 0, capsys.readouterr().err
    assert f"--resume: no study in {out} yet: starting one" in capsys.readouterr().out


def _leftover(db, kind):
    """The study.sqlite a run killed (-9) while it made the store leaves: the empty file its
    lock made, the 4096-byte file of WAL mode and no tables, or the schema without its meta."""
    db.parent.mkdir(parents=True)
    if kind == "empty":
        db.write_bytes(b"")
    elif kind == "no_tables":
        con = sqlite3.connect(db)
        con.execute("PRAGMA journal_mode=WAL")
        con.close()
    else:
        from studies.store import StudyStore

        st = StudyStore(db)
        st.close()


@pytest.mark.parametrize("kind", ["empty", "no_tables", "schema"])
@pytest.mark.parametrize("resume", [True, False])
def test_a_store_killed_while_it_was_made_is_no_study_yet(tmp_path, capsys, kind, resume):
    """kill -9 while the store was made (no handler runs: nothing removes it) left a store with
    no identity and no rows, which refused the folder for good. It holds no study: a fresh run
    and --resume start one in it, and say so in one line."""
    from twin.cli import main

    out = tmp_path / "s"
    db = out / "study.sqlite"
    _leftover(db, kind)
    argv = [*MATRIX, "--out", str(out)] + (["--resume"] if resume else [])
    assert main(argv) == 0, capsys.readouterr().err
    said = [ln for ln in capsys.readouterr().out.splitlines() if "held no study" in ln]
    assert said == [f"  {'--resume: ' if resume else ''}{db} held no study yet (left by a run "
                    "stopped while it made it): starting one"], said
    assert _units(db) == 2 and (out / "report.html").is_file()


def test_a_store_without_meta_but_with_results_is_never_taken_over(tmp_path, capsys):
    """Only a store that holds nothing of a study is one to start in: one with rows but no meta
    (or a table that is no study's) is refused as before, and left as it is."""
    from studies.store import StudyStore
    from twin.cli import main

    for name, fill in (("rows", "INSERT INTO units VALUES (0, 'with_memory', 1, 0.1)"),
                       ("other", "CREATE TABLE notes (x)")):
        out = tmp_path / name
        out.mkdir()
        db = out / "study.sqlite"
        StudyStore(db).close()
        con = sqlite3.connect(db)
        con.execute(fill)
        con.commit()
        con.close()
        before = _dump(db)
        assert main([*MATRIX, "--out", str(out), "--resume"]) == 2
        assert "not a study store (no meta); choose another --out" in capsys.readouterr().err
        assert main([*MATRIX, "--out", str(out)]) == 2
        assert "already holds a study" in capsys.readouterr().err
        assert _dump(db) == before


def _dump(db):
    con = sqlite3.connect(db)
    try:
        return list(con.iterdump())
    finally:
        con.close()


def test_a_leftover_store_beside_a_studys_results_is_refused(tmp_path, capsys):
    """The leftover rule is a plain run's: a folder with a study's results is not replaced."""
    from twin.cli import main

    out = tmp_path / "s"
    _leftover(out / "study.sqlite", "empty")
    (out / "summary.json").write_text("{}")
    assert main([*MATRIX, "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"{out} holds a study's results (summary.json) but no study in its study.sqlite" in err
    assert (out / "summary.json").read_text() == "{}"
