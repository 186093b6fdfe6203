"""Append-only SQLite store of a study: one row per iteration, one per trial and variant.

Layout (`study.sqlite` in the output folder; a WAL journal while a run writes it, switched back
to a rollback journal when the run closes it, so that a finished store is one file that a
reader without write access to its folder can open — a WAL file needs its `-shm` beside it):
- `meta(key, value)`: the study's identity — scenario YAML and its SHA-256, tier, seed, trials,
  unit size, variants, offset range, model/bank fingerprints, the memory's p(z|s) (its file's
  SHA-256 `memory_counts`, its text `memory_counts_text`). Written once when the store is
  created; `--resume` refuses a folder whose identity differs and names what differs.
- `trials(trial, variant, unit, initial_offset_mm, seed, outcome, insertions, fault)`.
- `iterations(trial, variant, iteration, action, true_status, true_offset_mm, perception,
  estimate, reliability, inserted, zero_mass, stop)`.
- `units(unit, variant, n_trials, wall_s)`: the completion marker of one unit of work.
- `runs(run, versions, first_unit_utc)`: one row per run (invocation) that committed a unit,
  with `twin.provenance.versions()` of its process (JSON) and the UTC time of its first unit;
  `unit_runs(unit, variant, run)`: the run that computed each unit, written in the unit's
  transaction. A store made before these tables has units without a run: their versions are
  "unknown" (`unit_versions`). Versions are not part of the identity: a newer ffc-twin resumes
  an older one's study (the report lists each version set with its units).
While a run holds the study, `.study.lock` beside the store names it (its pid and host: a
second run's refusal names them; `_lock_study`).

A unit's trial rows, iteration rows and its marker are written in ONE transaction, committed as
soon as the unit finishes. A `kill -9` therefore leaves whole units or nothing (SQLite's
atomic commit), and `--resume` reruns exactly the units without a marker. Rows are only ever
inserted; primary keys make a duplicated row an error instead of a silent double count. Before
it resumes, `--resume` checks the committed rows are a study's own (`rows_problem`: each unit's
trial count, each trial's outcome and insertions, the iteration rows): a store edited
or damaged since is refused, naming the table, the row and the field. A store
killed while it was made (before its meta was committed) holds no study: the next run, plain or
`--resume`, starts the study in it (`_holds_no_study`); one with any row is never taken over.
"""

import hashlib
import json
import math
import os
import sqlite3
from pathlib import Path

from reliability.records import EpisodeRecord, IterationRecord

STORE_NAME = "study.sqlite"
# The layout of the rows that make a study's results (meta, units, trials, iterations), part of
# the identity. The tables `runs` and `unit_runs` were added beside them without changing it:
# an older store resumes (its units' versions unknown), and an older version resumes a newer
# store (it ignores them; the units it adds have no run).
SCHEMA_VERSION = "1"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS units (
    unit INTEGER NOT NULL, variant TEXT NOT NULL, n_trials INTEGER NOT NULL, wall_s REAL,
    PRIMARY KEY (unit, variant));
CREATE TABLE IF NOT EXISTS trials (
    trial INTEGER NOT NULL, variant TEXT NOT NULL, unit INTEGER NOT NULL,
    initial_offset_mm REAL NOT NULL, seed INTEGER NOT NULL, outcome TEXT NOT NULL,
    insertions INTEGER NOT NULL, fault TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (trial, variant)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS iterations (
    trial INTEGER NOT NULL, variant TEXT NOT NULL, iteration INTEGER NOT NULL,
    action INTEGER NOT NULL, true_status INTEGER NOT NULL, true_offset_mm REAL,
    perception INTEGER NOT NULL, estimate INTEGER NOT NULL, reliability REAL,
    inserted INTEGER NOT NULL, zero_mass INTEGER NOT NULL, stop INTEGER NOT NULL,
    PRIMARY KEY (trial, variant, iteration)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS runs (
    run INTEGER PRIMARY KEY, versions TEXT NOT NULL, first_unit_utc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS unit_runs (
    unit INTEGER NOT NULL, variant TEXT NOT NULL, run INTEGER NOT NULL,
    PRIMARY KEY (unit, variant)) WITHOUT ROWID;
"""

# Keys of `meta` that define the study; a resume must match all of them.
IDENTITY_KEYS = ("schema", "scenario_sha256", "tier", "seed", "trials", "unit_size", "variants",
                 "offset_range_mm", "model", "bank", "memory_counts")


# ... of them, those that hold by content what the scenario names by path (`open_for`'s
# `by_content` fields: the model folder, the memory's p(z|s) file).
CONTENT_KEYS = ("model", "memory_counts")


# What a finished study writes beside its store (studies/report.py).
REPORT_FILES = ("summary.json", "summary.csv", "trials.csv", "iterations.csv",
                "iterations.csv.gz", "per_iteration.csv", "report.html")


class StoreError(ValueError):
    """The output folder cannot hold / continue this study (message says why)."""


def scenario_hash(yaml_text: str) -> str:
    return hashlib.sha256(yaml_text.encode("utf-8")).hexdigest()


def _nan_to_none(x):
    x = float(x)
    return None if math.isnan(x) else x


def scenario_differences(stored_yaml: str, this_yaml: str, most: int = 6,
                         ignore=()) -> str:
    """The dotted fields two dumped scenarios set differently, `a.b: stored X, this run Y`
    joined ("" when either text does not parse, or they differ only in form), leaving out the
    fields in `ignore`. A text whose aliases stand for more values than a scenario
    (`twin.scenario.check_yaml_expansion`: a stored text edited into a "billion laughs") does
    not parse here either: walking it, comparing or printing its values would expand them."""
    import yaml

    from twin.scenario import ScenarioError, check_yaml_expansion

    def flat(node, prefix=""):
        if isinstance(node, dict):
            out = {}
            for key, value in node.items():
                out.update(flat(value, f"{prefix}{key}."))
            return out
        return {prefix[:-1]: node}

    def body(text):
        node = yaml.safe_load(text) or {}
        # The dump's one top-level key is the scenario's name, not a field.
        return next(iter(node.values())) if isinstance(node, dict) and len(node) == 1 else node

    try:
        for text in (stored_yaml, this_yaml):
            check_yaml_expansion(text, "")
        a, b = flat(body(stored_yaml)), flat(body(this_yaml))
    except (yaml.YAMLError, ScenarioError):
        return ""
    keys = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k) and k not in ignore]
    text = "; ".join(f"{k}: stored {a.get(k)!r}, this run {b.get(k)!r}" for k in keys[:most])
    return text + (f"; and {len(keys) - most} more field(s)" if len(keys) > most else "")


def _rehashed(stored: dict, rehash):
    """`rehash` of a stored study's scenario text: that text read by this version and hashed
    as this run's is (None without one). It gives this run's hash for a study an earlier
    version stored under another identity — hashed over its whole text, or before this
    version added a scenario field (absent from the stored text, read at its default: a new
    field's default is the behaviour before it, e.g. the plant's relaxation times) — and for
    no other study: the stored text is the full scenario after defaults, so any field it sets
    otherwise still differs."""
    text = stored.get("scenario_yaml")
    if rehash is None or text is None:
        return None
    try:
        return rehash(text)
    except Exception:  # noqa: BLE001 - a text this version cannot read is another study
        return None


class StudyStore:
    """The single writer of a study's SQLite file (the parent process)."""

    def __init__(self, path: Path, schema: bool = True):
        """`schema` False: the tables are not made (a store opened for `--resume` until its
        checks pass: a refused resume leaves a store of an older version as it was)."""
        self.path = Path(path)
        self._lock = None  # the study's lock (`open_for`: a `_StudyLock`), released by close()
        # made by `open_for` over a store file that held no study (`_holds_no_study`)
        self.leftover = False
        self._run = None  # this run's row of `runs`, made with its first unit (write_rows)
        self.conn = sqlite3.connect(str(self.path), isolation_level=None)  # explicit BEGIN
        self.conn.execute("PRAGMA journal_mode=WAL")
        # NORMAL in WAL mode: a committed unit survives a process kill (not an OS crash);
        # the unit is rerun after a power loss, which resume handles the same way.
        self.conn.execute("PRAGMA synchronous=NORMAL")
        if schema:
            self.conn.executescript(_SCHEMA)

    # -- identity ---------------------------------------------------------------------------
    @classmethod
    def open_for(cls, out_dir: Path, identity: dict, scenario_yaml: str, resume: bool, *,
                 rehash=None, by_content=(), max_insertions=None):
        """Create a new store in `out_dir`, or reopen it for `--resume` after checking identity.

        `rehash(scenario_yaml)`: this run's scenario hash of a stored scenario text (read by
        this version: a field added since takes its default), for a study an earlier version
        stored under another hash (over its whole text, or before a field was added): it is
        this study where that gives this run's hash (`_rehashed`). `by_content`:
        scenario fields (dotted) this run's hash leaves out because their content is checked by
        another key; not named as a difference. `max_insertions`: the study's K
        (memory.max_iterations), the most insertions a resumed store's trial may hold
        (`rows_problem`; None: not bounded above).

        Raises StoreError before any work when the folder holds another study (or any study
        without `--resume`), when its committed rows are no study's own (`rows_problem`), or
        when another running study holds it (naming its pid): the store keeps an exclusive
        lock on its file until `close` (`_lock_study`).
        """
        out_dir = Path(out_dir)
        path = out_dir / STORE_NAME
        identity = {k: str(v) for k, v in identity.items()}
        missing = [k for k in IDENTITY_KEYS if k not in identity]
        if missing:
            raise ValueError(f"study identity lacks {missing}")
        lock = _lock_study(out_dir, path) if path.exists() else None
        try:
            store = cls._open_locked(out_dir, path, identity, scenario_yaml, resume, lock,
                                     rehash, tuple(by_content), max_insertions)
        except BaseException:
            if lock is not None:
                lock.close()
            raise
        return store

    @classmethod
    def _open_locked(cls, out_dir, path, identity, scenario_yaml, resume, lock, rehash,
                     by_content, max_insertions):
        leftover = lock is not None and _holds_no_study(path)
        if lock is not None and not leftover:  # the store existed (locked by open_for)
            if not resume:
                raise StoreError(
                    f"{out_dir} already holds a study ({path.name}); pass --resume to continue "
                    f"it, or choose another --out")
            store = None
            try:
                store = cls(path, schema=False)
                stored = store.meta()
            except sqlite3.Error as e:
                if store is not None:
                    store.close()
                raise StoreError(_unreadable_store(path, e)) from None
            if not stored:
                store.close()
                raise StoreError(f"{path}: not a study store (no meta); choose another --out")
            diffs = []
            for k in IDENTITY_KEYS:
                if stored.get(k) != identity[k] and not (
                        k == "scenario_sha256" and _rehashed(stored, rehash) == identity[k]):
                    a, b = stored.get(k), identity[k]
                    if k == "scenario_sha256":
                        stored_yaml = stored.get("scenario_yaml", "")
                        fields = scenario_differences(stored_yaml, scenario_yaml,
                                                      ignore=by_content)
                        if not fields and any(stored.get(c) != identity[c]
                                              for c in CONTENT_KEYS):
                            # Only fields held by content differ, and their content does (a
                            # p(z|s) file given now and not then: the hashed text blanks its
                            # path one way with a file, another without): that key's own line
                            # names it (below), not a bare pair of hashes.
                            continue
                        what = fields or f"stored sha256 {str(a)[:12]}…, this run {b[:12]}…"
                        diffs.append(f"scenario differs ({what}; the stored text is the full "
                                     "scenario after defaults, so a new version of ffc-twin "
                                     "with other packaged defaults differs too)")
                    elif k == "memory_counts":
                        diffs.append(f"the memory's p(z|s) differs (stored: {_counts_named(a)}; "
                                     f"this run: {_counts_named(b)})")
                    else:
                        diffs.append(f"{k}: stored {a!r}, this run {b!r}")
            if diffs:
                store.close()
                raise StoreError(f"refusing to resume into {out_dir}: it holds another study — "
                                 + "; ".join(diffs))
            # Its pages beyond meta: a store corrupt there resumed, then the report's read of
            # its rows ended the run in a traceback ("database disk image is malformed").
            # quick_check reads every page once (no index cross-check): measured 0.065 s on a
            # 100,000-trial matrix study's 29 MB store (page cache warm), whose --resume takes
            # 8 s, its rows read by the report anyway.
            try:
                problems = [r[0] for r in store.conn.execute("PRAGMA quick_check(3)")]
                if problems != ["ok"]:  # (one line each, less the "*** in database main ***")
                    lines = [ln for p in problems for ln in str(p).splitlines()
                             if ln.strip() and not ln.startswith("***")]
                    raise sqlite3.DatabaseError("database disk image is malformed (PRAGMA "
                                                f"quick_check: {'; '.join(lines[:3])})")
            except sqlite3.Error as e:
                store.close()
                raise StoreError(_unreadable_store(path, e)) from None
            # ... and its rows a study's own: a store edited by hand (an outcome 'banana',
            # insertions -7, a trial's rows deleted) resumed, and its report counted them.
            try:
                problem = store.rows_problem(stored, max_insertions)
            except sqlite3.Error as e:
                store.close()
                raise StoreError(_unreadable_store(path, e)) from None
            if problem:
                store.close()
                raise StoreError(f"{path}: not this study's rows as it wrote them (edited or "
                                 f"damaged since): {problem}; the study cannot be resumed from "
                                 "it: restore the store from a copy, or choose another --out")
            try:  # (the tables a store of an older version lacks: `runs`, `unit_runs`)
                store.conn.executescript(_SCHEMA)
            except sqlite3.Error as e:
                store.close()
                raise StoreError(_unreadable_store(path, e)) from None
            store._lock = lock
            return store
        # No store, or one that holds no study (`leftover`: a run stopped while it made it, by
        # kill -9 or a power loss, before its identity was committed): `--resume` starts the
        # study as a plain run would (a requeued job passes it every time), by the same rule.
        # A study's report without its store (deleted to save space: it is the largest file)
        # is still a study's results: not replaced in silence; any other file in the folder is
        # not a study's and stays as it is.
        found = [n for n in REPORT_FILES if (out_dir / n).exists()]
        if found:
            held = f"no study in its {STORE_NAME}" if leftover else f"no {STORE_NAME}"
            raise StoreError(f"{out_dir} holds a study's results ({', '.join(found)}) but "
                             f"{held}: a new study there would replace them; choose another "
                             "--out, or move them away")
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StoreError(f"{out_dir}: cannot write the study there ({e}); choose another "
                             "--out") from None
        # Locked before the store exists: of two runs starting together one makes it. (A
        # leftover is made into the study in place, under open_for's lock: no other run can
        # take the folder between.)
        own_lock = lock is None
        if own_lock:
            lock = _lock_study(out_dir, path, new=True)
        store, found = None, False
        try:
            store = cls(path)
            store._lock = lock
            # made by a run that held the lock just before this one: as found (below)
            found = bool(store.meta())
            if not found:
                with store.transaction():
                    rows = dict(identity)
                    rows["scenario_yaml"] = scenario_yaml
                    store.conn.executemany("INSERT INTO meta(key, value) VALUES (?, ?)",
                                           sorted(rows.items()))
        except BaseException as e:
            # A store without its identity holds nothing, but would block the folder
            # ("already holds a study", then "not a study store"): removed, under the lock, so
            # no other run is writing it. On a full disk, and on an interrupt (Ctrl-C, SIGTERM)
            # while it is made: the study never started, and the same command starts it.
            if store is not None:
                store.conn.close()
            for part in () if found else (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
                try:
                    part.unlink()
                except OSError:
                    pass
            if own_lock:  # (else open_for's, closed by open_for)
                lock.close()
            if not isinstance(e, (OSError, sqlite3.Error)):
                raise
            raise StoreError(f"{out_dir}: cannot write the study there ({e}); free the space "
                             "or choose another --out") from None
        store.leftover = leftover
        if found:
            store.close()
            return cls.open_for(out_dir, identity, scenario_yaml, resume,
                                rehash=rehash, by_content=by_content,
                                max_insertions=max_insertions)
        return store

    def meta(self) -> dict:
        return dict(self.conn.execute("SELECT key, value FROM meta"))

    # -- writing ----------------------------------------------------------------------------
    def transaction(self):
        return _Transaction(self.conn)

    def done_units(self) -> set:
        """{(unit, variant)} whose completion marker is committed."""
        return {(u, v) for u, v in self.conn.execute("SELECT unit, variant FROM units")}

    def write_unit(self, unit: int, variant: str, trials, episodes, wall_s: float):
        """Write one finished unit (its episodes, in trial order) and its marker, atomically."""
        trial_rows, iter_rows = [], []
        for trial, ep in zip(trials, episodes, strict=True):
            trial_rows.append((int(trial), ep.variant, int(unit), float(ep.initial_offset_mm),
                               int(ep.seed), ep.outcome, int(ep.insertions), ep.fault or ""))
            for it in ep.iterations:
                iter_rows.append((int(trial), ep.variant, int(it.iteration), int(it.action),
                                  int(it.true_status), _nan_to_none(it.true_offset_mm),
                                  int(it.perception), int(it.estimate),
                                  _nan_to_none(it.reliability), int(it.inserted),
                                  int(bool(it.zero_mass)), int(bool(it.stop))))
        self.write_rows(unit, variant, trial_rows, iter_rows, wall_s)

    def write_rows(self, unit: int, variant: str, trial_rows, iter_rows, wall_s: float):
        """One unit's rows, its marker and the run that computed it, in one transaction (this
        run's `runs` row is made with its first unit: a run that adds none leaves none)."""
        run = self._run
        with self.transaction():
            if run is None:
                from twin.provenance import utc_now, versions

                run = self.conn.execute(
                    "INSERT INTO runs (versions, first_unit_utc) VALUES (?, ?)",
                    (identity_json(versions()), utc_now())).lastrowid
            self.conn.executemany("INSERT INTO trials VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                                  trial_rows)
            self.conn.executemany(
                "INSERT INTO iterations VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", iter_rows)
            self.conn.execute("INSERT INTO units VALUES (?, ?, ?, ?)",
                              (int(unit), variant, len(trial_rows), float(wall_s)))
            # (OR REPLACE: a row left by a unit whose other rows were deleted since, by hand,
            # to have it rerun; the marker is the unit's truth, this table only says who ran it)
            self.conn.execute("INSERT OR REPLACE INTO unit_runs VALUES (?, ?, ?)",
                              (int(unit), variant, run))
        self._run = run  # (committed: a rolled-back first unit made no run)

    # -- reading ----------------------------------------------------------------------------
    def unit_versions(self) -> list:
        """Every version set that computed committed units, in the order they first ran:
        [{ffc_twin_version, drake_version, torch_version, numpy_version, units}] (`units`:
        (unit, variant) runs); units no run recorded (no `unit_runs` row: computed by an
        ffc-twin that records none, before or after the recorded runs) have each version
        "unknown", listed last (when they ran is not known)."""
        from twin.provenance import versions

        unknown = dict.fromkeys(versions(), "unknown")
        rows = self.conn.execute(
            "SELECT r.versions, COUNT(*) FROM units u LEFT JOIN unit_runs ur "
            "ON ur.unit = u.unit AND ur.variant = u.variant LEFT JOIN runs r ON r.run = ur.run "
            "GROUP BY r.versions ORDER BY r.versions IS NULL, MIN(r.run)").fetchall()
        out = []
        for text, n in rows:
            try:
                found = json.loads(text) if text is not None else unknown
            except ValueError:  # (not this version's JSON: said as it is)
                found = {"versions": text}
            out.append(dict(found if isinstance(found, dict) else {"versions": text},
                            units=int(n)))
        return out

    def rows_problem(self, stored: dict, max_insertions=None) -> str:
        """Why the committed rows are not the study's own as its runs wrote them ("" when they
        are), naming the table, the row and the field: a unit marker whose n_trials is not
        the unit's trial count (min(unit size, trials - unit · unit size), from the identity
        in `stored`, the store's meta) or not the trial rows it has; a trial row without a
        marker, outside the study's trials or in another unit than its trial's; an outcome
        none of `reliability.records.OUTCOMES`; insertions not an integer in
        0..`max_insertions` (the study's K; None: >= 0); iteration rows other than the
        trials' insertions in total (one row per stroke; the trial whose rows differ is named).
        A few aggregate queries, about one scan of each table (measured on a 100,000-trial
        matrix store, 200,000 trial and 400,000 iteration rows: ~0.25 s, beside its
        quick_check's 0.12 s); the per-unit and per-trial counts are grouped only where the
        totals disagree (without the identity's trials and unit size, always per unit)."""
        from reliability.records import OUTCOMES

        def as_int(key):
            try:
                value = int(stored.get(key))
            except (TypeError, ValueError):
                return None
            return value if value >= 1 else None

        trials, size = as_int("trials"), as_int("unit_size")
        try:
            variants = json.loads(stored.get("variants") or "")
        except ValueError:
            variants = None
        if not (isinstance(variants, list) and all(isinstance(v, str) for v in variants)):
            variants = None
        known = trials is not None and size is not None
        K = max_insertions

        def row(trial, variant):
            return f"row (trial {trial!r}, variant {variant!r})"

        # Each trial's fields, in one scan.
        names = {f"o{i}": o for i, o in enumerate(OUTCOMES)}
        hit = self.conn.execute(
            f"SELECT trial, variant, unit, outcome, insertions FROM trials WHERE outcome NOT IN "
            f"({', '.join(':' + k for k in names)}) OR typeof(insertions) != 'integer' "
            "OR insertions < 0 OR (:k IS NOT NULL AND insertions > :k) "
            "OR typeof(trial) != 'integer' OR typeof(unit) != 'integer' OR (:trials IS NOT NULL "
            "AND (trial < 0 OR trial >= :trials OR trial / :size != unit)) LIMIT 1",
            dict(names, k=K, trials=trials if known else None, size=size)).fetchone()
        if hit is not None:
            trial, variant, unit, outcome, insertions = hit
            at = f"table trials, {row(trial, variant)}"
            if outcome not in OUTCOMES:
                return f"{at}: outcome {outcome!r} is none of {', '.join(OUTCOMES)}"
            if not isinstance(insertions, int) or insertions < 0 or (
                    K is not None and insertions > K):
                most = f"0..{K} (K = memory.max_iterations)" if K is not None else ">= 0"
                return f"{at}: insertions {insertions!r} is not an integer {most}"
            if not isinstance(trial, int) or (known and not 0 <= trial < trials):
                return (f"{at}: trial {trial!r} is not one of the study's trials"
                        + (f" 0..{trials - 1}" if known else " (an integer)"))
            return (f"{at}: unit {unit!r} is not the trial's unit"
                    + (f" {trial // size} (trials in units of {size})" if known else ""))
        # Each unit marker: one of the study's units and variants, with its trial count.
        if known or variants is not None:
            names = {f"v{i}": v for i, v in enumerate(variants or ())}
            n_units = -(-trials // size) if known else None
            hit = self.conn.execute(
                "SELECT unit, variant, n_trials FROM units WHERE (:units IS NOT NULL AND "
                "(typeof(unit) != 'integer' OR unit < 0 OR unit >= :units OR "
                "n_trials != MIN(:size, :trials - unit * :size)))"
                + (f" OR variant NOT IN ({', '.join(':' + k for k in names)})"
                   if variants is not None else "") + " LIMIT 1",
                dict(names, units=n_units, size=size, trials=trials)).fetchone()
            if hit is not None:
                unit, variant, n = hit
                at = f"table units, row (unit {unit!r}, variant {variant!r})"
                if variants is not None and variant not in variants:
                    return (f"{at}: variant {variant!r} is none of the study's "
                            f"({', '.join(variants)})")
                if not isinstance(unit, int) or not 0 <= unit < n_units:
                    return f"{at}: unit {unit!r} is not one of the study's units 0..{n_units - 1}"
                return (f"{at}: n_trials {n!r}, but the unit has "
                        f"{min(size, trials - unit * size)} trials ({trials} trials in units of "
                        f"{size})")
        # Each trial row under a marker, and each marker over its trial rows.
        hit = self.conn.execute(
            "SELECT trial, variant, unit FROM trials t WHERE NOT EXISTS (SELECT 1 FROM units u "
            "WHERE u.unit = t.unit AND u.variant = t.variant) LIMIT 1").fetchone()
        if hit is not None:
            return (f"table trials, {row(hit[0], hit[1])}: unit {hit[2]!r} has no completion "
                    "marker in table units")
        n_trials, marked, n_iterations, insertions = self.conn.execute(
            "SELECT (SELECT COUNT(*) FROM trials), (SELECT TOTAL(n_trials) FROM units), "
            "(SELECT COUNT(*) FROM iterations), (SELECT TOTAL(insertions) FROM trials)"
        ).fetchone()
        # With the trials distinct (the key) and each within its unit (checked above), equal
        # totals mean each unit holds its n_trials; without the identity's sizes, grouped.
        if not known or n_trials != marked:
            hit = self.conn.execute(
                "SELECT u.unit, u.variant, u.n_trials, COALESCE(c.n, 0) FROM units u LEFT JOIN "
                "(SELECT unit, variant, COUNT(*) AS n FROM trials GROUP BY unit, variant) c "
                "ON c.unit = u.unit AND c.variant = u.variant WHERE COALESCE(c.n, 0) != "
                "u.n_trials LIMIT 1").fetchone()
            if hit is not None:
                return (f"table units, row (unit {hit[0]!r}, variant {hit[1]!r}): n_trials "
                        f"{hit[2]!r}, but table trials holds {hit[3]} of its rows")
        if n_iterations != insertions:
            # (each trial's rows counted along the key of iterations: no sort)
            hit = self.conn.execute(
                "SELECT t.trial, t.variant, t.insertions, "
                "(SELECT COUNT(*) FROM iterations i WHERE i.trial = t.trial AND "
                "i.variant = t.variant) AS n FROM trials t WHERE n != t.insertions LIMIT 1"
            ).fetchone()
            if hit is not None:
                return (f"table iterations, {row(hit[0], hit[1])}: {hit[3]} rows, but the "
                        f"trial's insertions are {hit[2]} (one row per stroke)")
            hit = self.conn.execute(
                "SELECT trial, variant FROM iterations i WHERE NOT EXISTS (SELECT 1 FROM "
                "trials t WHERE t.trial = i.trial AND t.variant = i.variant) LIMIT 1").fetchone()
            if hit is not None:
                return f"table iterations, {row(hit[0], hit[1])}: no such trial in table trials"
        return ""

    def count(self, table: str) -> int:
        if table not in ("trials", "iterations", "units"):
            raise ValueError(table)
        return self.conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]

    def truth_disagreements(self, edges_mm, tol_mm: float) -> tuple[int, int]:
        """(strokes whose label and physics disagree, strokes with a known physics outcome
        farther than `tol_mm` from both edges `edges_mm`): truth.status M but not inserted, or
        inserted outside M (stale regions.edges_mm). Strokes within the edges' measuring
        tolerance may go either way and are left out."""
        lo, hi = (float(e) for e in edges_mm)
        bad, known = self.conn.execute(
            "SELECT SUM((true_status = 0) != (inserted = 1)), COUNT(*) FROM iterations "
            "WHERE inserted >= 0 AND abs(true_offset_mm - ?) > ? AND abs(true_offset_mm - ?) > ?",
            (lo, tol_mm, hi, tol_mm)).fetchone()
        return int(bad or 0), int(known)

    def inserted_strokes(self) -> int:
        """Strokes with a known physics outcome that inserted (anywhere, labels aside)."""
        return int(self.conn.execute(
            "SELECT COUNT(*) FROM iterations WHERE inserted = 1").fetchone()[0])

    def truth_note(self, edges_mm, tol_mm: float, outcome: str = "", scenario=None) -> str:
        """`truth_disagreements` as the note a physics study and `simulate` print ("" when
        none); `outcome`: the one episode's (simulate), said to be the label's; `scenario`: the
        one the strokes ran on (None: the edges are named).

        Where no stroke inserted at all and the scenario's edges fit its geometry
        (`twin.scenario_fit.edges_fit` says nothing), the contradictions are M strokes that did
        not insert although M lies where the socket captures: the note names the stroke's
        depth (`twin.edges.no_insertion_advice`: a 0.76 mm stroke was accepted and never
        inserted, while `calibrate edges` refuses such a station) rather than regions.edges_mm.
        Edges off the geometry are named even then (a few strokes, none of them within the
        true capture range, insert nowhere either)."""
        bad, known = self.truth_disagreements(edges_mm, tol_mm)
        if not bad:
            return ""
        whose = (f", and the outcome ({outcome.replace('_', ' ')}) is the label's, not the "
                 "physics'" if outcome else "")
        head = f"truth: {bad} of {known} strokes farther than {tol_mm} mm from the edges have "
        if scenario is not None and not self.inserted_strokes():
            from twin.edges import no_insertion_advice

            if advice := no_insertion_advice(scenario):
                return (head + f"a label the physics contradicts (truth.status M but not "
                        f"inserted){whose}: {advice}")
        return (head + "a label the physics contradicts (truth.status M but not inserted, or "
                f"inserted outside M){whose}: regions.edges_mm do not fit this geometry; "
                "measure them with `ffc-twin calibrate edges --write`")

    def trial_table(self, variant: str):
        """numpy columns of one variant's trials, in trial order (`fault`: the fault's text,
        "" where the trial did not end on one)."""
        import numpy as np

        rows = self.conn.execute(
            "SELECT trial, initial_offset_mm, seed, outcome, insertions, fault FROM trials "
            "WHERE variant = ? ORDER BY trial", (variant,)).fetchall()
        if not rows:
            return {"trial": np.zeros(0, int), "initial_offset_mm": np.zeros(0),
                    "seed": np.zeros(0, int), "outcome": np.zeros(0, "<U12"),
                    "insertions": np.zeros(0, int), "fault": np.zeros(0, object)}
        t, off, seed, outcome, ins, fault = zip(*rows, strict=True)
        return {"trial": np.array(t), "initial_offset_mm": np.array(off, float),
                "seed": np.array(seed), "outcome": np.array(outcome),
                "insertions": np.array(ins), "fault": np.array(fault, dtype=object)}

    def iteration_table(self, variant: str):
        """numpy columns of one variant's iterations, ordered by (trial, iteration)."""
        import numpy as np

        cols = ("trial", "iteration", "action", "true_status", "true_offset_mm", "perception",
                "estimate", "reliability", "inserted", "zero_mass", "stop")
        floats = ("true_offset_mm", "reliability")  # NULL (a fault's row) -> NaN
        n = self.conn.execute("SELECT COUNT(*) FROM iterations WHERE variant = ?",
                              (variant,)).fetchone()[0]
        out = {c: np.empty(n, float if c in floats else np.int64) for c in cols}
        cursor = self.conn.execute(
            f"SELECT {', '.join(cols)} FROM iterations WHERE variant = ? "
            "ORDER BY trial, iteration", (variant,))
        # In blocks into the columns (all rows as Python tuples at once: a peak of 133 MB for
        # 418,680 rows, 76 MB so). float64 holds every integer column exactly.
        at = 0
        while rows := cursor.fetchmany(65536):
            block = np.array(rows, dtype=np.float64)
            for j, c in enumerate(cols):
                out[c][at:at + len(rows)] = block[:, j]
            at += len(rows)
        if at != n:  # (a store is written by one study at a time: never, unless changed now)
            raise StoreError(f"{self.path}: {variant}'s iterations changed while read")
        return out

    def episode(self, trial: int, variant: str) -> EpisodeRecord:
        row = self.conn.execute(
            "SELECT initial_offset_mm, seed, outcome, insertions, fault FROM trials "
            "WHERE trial = ? AND variant = ?", (trial, variant)).fetchone()
        if row is None:
            raise KeyError(f"no trial {trial} / {variant} in {self.path}")
        its = [IterationRecord(iteration=r[0], action=r[1], true_status=r[2],
                               true_offset_mm=float("nan") if r[3] is None else r[3],
                               perception=r[4], estimate=r[5],
                               reliability=float("nan") if r[6] is None else r[6],
                               inserted=r[7], zero_mass=bool(r[8]), stop=bool(r[9]))
               for r in self.conn.execute(
                   "SELECT iteration, action, true_status, true_offset_mm, perception, "
                   "estimate, reliability, inserted, zero_mass, stop FROM iterations "
                   "WHERE trial = ? AND variant = ? ORDER BY iteration", (trial, variant))]
        return EpisodeRecord(variant=variant, initial_offset_mm=row[0], seed=row[1],
                             outcome=row[2], insertions=row[3], iterations=its, fault=row[4])

    def close(self):
        try:
            # At rest as one plain file (checkpoints the WAL, removes -wal and -shm; see the
            # module docstring). A store this fails on (a full disk; another connection still
            # open on it, an sqlite3 shell: "database is locked") stays a valid WAL store.
            self.conn.execute("PRAGMA journal_mode=DELETE")
        except sqlite3.Error:
            pass
        self.conn.close()
        if self._lock is not None:
            self._lock.close()
            self._lock = None


# SQLite's primary result codes of the storage, not of the store's content: a full disk or
# quota, an I/O error, a read-only file or folder (the -wal and -shm files a run makes beside the
# store), a file it cannot open. The store itself is whole: once fixed, the same --resume works.
_STORAGE_CODES = frozenset({sqlite3.SQLITE_FULL, sqlite3.SQLITE_IOERR, sqlite3.SQLITE_READONLY,
                            sqlite3.SQLITE_CANTOPEN, sqlite3.SQLITE_PERM})
# ... and of another program's lock on it (an sqlite3 shell, a backup).
_LOCK_CODES = frozenset({sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED})


def _unreadable_store(path: Path, e: sqlite3.Error) -> str:
    """Why `--resume` cannot open the study store `path` (sqlite3 error `e`) and what to do.
    Only an error of its content ("file is not a database", "malformed": SQLITE_NOTADB,
    SQLITE_CORRUPT, or a schema that is no study's) means the store is lost; a full disk, an
    I/O error, a read-only folder or a lock leave every finished unit in it (a full disk once
    read as a corrupt store: "choose another --out", for a study that resumed whole once
    space was freed). By the extended result code's primary part (`sqlite_errorcode`)."""
    code = getattr(e, "sqlite_errorcode", None)
    code = None if code is None else code & 0xFF
    if code in _STORAGE_CODES:
        return (f"{path}: cannot resume the study from it ({e}); free the space (or fix the "
                "permission), then run the same command with --resume (every finished unit "
                "is kept in it)")
    if code in _LOCK_CODES:
        return (f"{path}: cannot resume the study from it ({e}); another program holds a lock "
                "on it (an sqlite3 shell, a backup): close it, then run the same command with "
                "--resume (every finished unit is kept in it)")
    # not a database, truncated, malformed
    return (f"{path}: not a readable study store ({e}); the study cannot be resumed from it: "
            "choose another --out (its CSVs, if written, are beside it)")


# ... and of its content: the store is lost (not a database, a page malformed).
_CORRUPT_CODES = frozenset({sqlite3.SQLITE_CORRUPT, sqlite3.SQLITE_NOTADB})


def corrupt_store_message(path: Path, e: BaseException) -> str:
    """`_unreadable_store`'s message where `e` is an sqlite3 error of a store's content
    (SQLITE_CORRUPT, SQLITE_NOTADB) met by a read after the store opened (a page `--resume`'s
    quick_check passed and that went bad since, a store written corrupt this run); "" for any
    other error, which its reader handles as before."""
    code = getattr(e, "sqlite_errorcode", None) if isinstance(e, sqlite3.DatabaseError) else None
    if code is None or code & 0xFF not in _CORRUPT_CODES:
        return ""
    return _unreadable_store(path, e)


def _counts_named(memory_counts: str) -> str:
    """An identity's `memory_counts` as a resume's refusal names it."""
    if memory_counts == "study":
        return "the study's published Table 2 counts (no memory.counts_file)"
    if memory_counts is None:  # (a store written before its identity held the counts)
        return "none recorded (a study made before ffc-twin stored its p(z|s))"
    return f"memory.counts_file, content sha256 {str(memory_counts)[:12]}…"


_STUDY_TABLES = frozenset({"meta", "units", "trials", "iterations", "runs", "unit_runs"})


def _holds_no_study(path: Path) -> bool:
    """Whether the store file `path` holds no study at all: no identity (meta) and no rows, and
    no table but a study's (an empty file, or the schema without rows: a run killed while it
    made the store, before its identity was committed). Read under the study's lock (no
    other run writes it); a file SQLite cannot read (not a database, unreadable) is not said
    to be empty: its own refusal follows."""
    try:
        conn = sqlite3.connect(str(path), isolation_level=None)  # (it exists: locked)
    except sqlite3.Error:
        return False
    try:
        tables = {r[0] for r in conn.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not tables <= _STUDY_TABLES:
            return False
        return not any(conn.execute(f"SELECT EXISTS (SELECT 1 FROM {t})").fetchone()[0]
                       for t in sorted(tables))
    except sqlite3.Error:
        return False
    finally:
        conn.close()


# Beside the store while a run holds the study (`_lock_study`): flocked, it holds the run's pid
# and host (twin.cli_common.output_lock), which a second run's refusal names; removed when the
# store closes. Hidden, and no report file (REPORT_FILES).
LOCK_NAME = ".study.lock"


class _StudyLock:
    """A running study's hold on its folder (`_lock_study`): the flock on its store file (`fd`)
    and the `LOCK_NAME` file naming it (`holder`, an ExitStack of its output_lock), released
    together by `close`."""

    def __init__(self, fd: int, holder):
        self.fd, self.holder = fd, holder

    def close(self):
        try:
            os.close(self.fd)
        finally:
            self.holder.close()


def _lock_study(out_dir: Path, path: Path, new: bool = False) -> _StudyLock:
    """An exclusive lock on the study's store file (flock, separate from SQLite's own locks),
    or StoreError when another running study holds it: two runs on one --out (a requeued job
    beside the old one) would compute the same units and the second to commit one would fail
    on it. `new`: the store is about to be made; a file this call creates is removed again when
    it cannot be locked (an empty study.sqlite would read as a study).

    Taken after the `LOCK_NAME` file's (twin.cli_common.output_lock, which writes this run's
    pid and host into it): the refusal names the run that holds the study ("pid 30124"; the
    flock on study.sqlite alone named none). The store file's flock stays the study's lock, for
    a run of an earlier version (which takes that one only) and a program that locks it. The
    kernel drops both flocks when a run dies: a killed run's lock, and its `LOCK_NAME` file
    left behind, block no one."""
    import contextlib

    from twin.cli_common import output_lock

    def refusal(who: str) -> str:
        return (f"{out_dir} is in use by another ffc-twin study that is still running "
                f"({who or 'it'} holds {path.name}); wait for it to end, or choose another "
                "--out")

    holder = contextlib.ExitStack()
    holder.enter_context(output_lock(out_dir, LOCK_NAME, "ffc-twin study", StoreError,
                                     refusal=refusal))
    try:
        fd = _lock_store_file(out_dir, path, new, refusal)
    except BaseException:
        holder.close()
        raise
    return _StudyLock(fd, holder)


def _lock_store_file(out_dir: Path, path: Path, new: bool, refusal) -> int:
    """`_lock_study`'s flock on the store file `path`: its descriptor, or StoreError."""
    import errno
    import fcntl

    created = False
    try:
        if new:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
                created = True
            except FileExistsError:  # made by a run that started just before this one
                fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
        else:
            fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    except OSError as e:
        raise StoreError(f"{out_dir}: cannot write the study there ({e}); choose another "
                         "--out") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if created:
            path.unlink(missing_ok=True)
        if isinstance(e, BlockingIOError):
            # held without the LOCK_NAME file (a run of an earlier version, another program):
            # no pid to name
            raise StoreError(refusal("")) from None
        raise StoreError(f"{out_dir}: cannot lock {path.name} there "
                         f"({errno.errorcode.get(e.errno, e.errno)}: {e.strerror}; a network "
                         "file system without locking?): choose another --out on a local disk"
                         ) from None
    return fd


class _Transaction:
    def __init__(self, conn):
        self.conn = conn

    def __enter__(self):
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type, exc, tb):
        self.conn.execute("COMMIT" if exc_type is None else "ROLLBACK")
        return False


def identity_json(value) -> str:
    return json.dumps(value, sort_keys=True)
