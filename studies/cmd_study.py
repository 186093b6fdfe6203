"""`ffc-twin study`: Monte Carlo reliability study of Algorithm 1, with and without memory.

Tiers (one per run):
- physics (default): the full Drake closed loop per trial (`twin.episode.run_episode`);
- `--perception matrix`: perceptions drawn from p(z|s) (no sensor, no TCN);
- `--sensor bank:DIR`: tactile series drawn from a bank folder, perceived by the TCN (a bank
  whose series leave the lengths the model was trained on is a warning and a report note:
  `bank_length_note`).

Every bad input is reported before any work: trials <= 0, an offset range outside the regions
the perception can name, an output folder holding another study (or any study without
`--resume`) or that is a model's or a dataset's (the bank's) folder, a missing model / counts
file / bank. (A module missing from the build, e.g. `twin/episode.py`, is an ImportError like
any other, not a refusal.)

Running on a Ray cluster: install the `cluster` extra on every node (`pip install
'ffc-twin[cluster]'`, same ffc-twin version and the same model/bank paths on each node), start
the cluster (`ray start --head` on one machine, `ray start --address HEAD:6379` on the others),
then on the head: `ffc-twin study --backend ray --ray-address auto --workers W ...`: at most W
tasks (one CPU each) run on the cluster at once. The study store and report stay on the machine
that runs the command; workers only return rows. Without --ray-address a local Ray of W CPUs is
started, listening on 127.0.0.1 only. Ray is joined or started before the study store is made: a
missing `ray` or an unreachable address is a refusal, not an empty study.
"""

import contextlib
import dataclasses as dc
import math
import sqlite3
import sys
import time
import warnings
from pathlib import Path

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_quiet_argument,
    add_scenario_arguments,
    emit_json,
    host_type,
    in_path_type,
    out_dir_type,
    progress,
    seed_type,
)
from twin.edges import DEFAULT_TOL_MM

STUDY_SCENARIO_NAME = "Study"
DEFAULT_UNIT = {"physics": 1, "matrix": 2000, "bank": 1000}
# A unit's trials are simulated and held in memory together (a matrix-tier unit of 1e5 trials:
# ~0.1 GB of rows), and the study lists its units up front: a typo of 1e12 trials must be an
# error, not an allocation until the OOM killer (2e9 matrix trials at the default unit size).
MAX_UNIT_SIZE = 100_000
MAX_UNITS = 1_000_000


def _runs(n: int) -> str:
    """A count of (unit, variant) runs, the store's unit of work (a --unit-size block of trials
    under one policy variant): the counts the messages give."""
    return f"{n} (unit, variant) run{'' if n == 1 else 's'}"


def add_arguments(parser):
    from twin.parallel import MAX_WORKERS

    add_scenario_arguments(parser)
    parser.add_argument("--trials", type=int, default=None,
                        help="trials per variant (default: scenario study.trials = 100)")
    parser.add_argument("--workers", type=int, default=None,
                        help=f"worker processes, 1..{MAX_WORKERS} (default: scenario "
                             "study.workers); --backend ray: the local Ray's CPUs, or "
                             "with --ray-address the most tasks run on the cluster at once "
                             "(any number)")
    parser.add_argument("--out", default=None, type=out_dir_type,
                        help="output folder, not a model's or a dataset's (default: "
                             "scenario study.out_dir)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the study in --out, redoing only unfinished trials")
    parser.add_argument("--seed", type=seed_type, default=None,
                        help="study seed (default: scenario random_seed)")
    parser.add_argument("--perception", choices=("tcn", "matrix"), default="tcn",
                        help="tcn: the TCN perceives tactile series (physics or bank); "
                             "matrix: draw z from p(z|s) directly")
    parser.add_argument("--sensor", default="physics", metavar="physics|bank:DIR",
                        help="where strokes' series come from: the Drake twin (physics) or a "
                             "bank folder in the published format (bank:DIR)")
    parser.add_argument("--model", default=None, metavar="DIR", type=in_path_type,
                        help="TCN model folder (default: scenario perception.model_dir, else "
                             "the shipped model of the tier's strokes: physics tier "
                             "perception/twin_model, trained on twin strokes (perception/"
                             "default_model if absent); bank tier perception/default_model, "
                             "trained on the published recordings)")
    parser.add_argument("--counts", default=None, metavar="FILE|study", type=in_path_type,
                        help="p(z|s) counts file for the memory module (default: scenario "
                             "memory.counts_file; for TCN tiers with none set, the model's "
                             "perception_matrix.json; `study` = the study's published Table 2 "
                             "counts)")
    parser.add_argument("--offset-range", nargs=2, type=float, default=None,
                        metavar=("LO", "HI"),
                        help="initial offsets uniform in [LO, HI] mm (default: scenario "
                             "study.offset_range_mm, else [P_L - m, P_R + m] with "
                             "m = study.offset_margin_mm)")
    parser.add_argument("--variants", default="with_memory,without_memory",
                        help="comma-separated policies of reliability.memory.POLICIES, each run "
                             "on the same offsets and seeds (default: with_memory,without_memory)")
    parser.add_argument("--backend", choices=("process", "ray"), default="process",
                        help="process: a local process pool of --workers; ray: Ray tasks on "
                             "--ray-address, else on a local Ray listening on 127.0.0.1 only "
                             "(needs the `cluster` extra; default: process)")
    parser.add_argument("--ray-address", default=None, type=host_type,
                        help="Ray cluster address, HOST:PORT or auto (default: $RAY_ADDRESS, "
                             "else a local Ray); a HOST:PORT is checked reachable within 10 s "
                             "before any work; --backend ray only")
    parser.add_argument("--unit-size", type=int, default=None,
                        help="trials per unit of work / commit (default: 1 physics, 2000 "
                             "matrix, 1000 bank)")
    parser.add_argument("--bank-neighbors", type=int, default=None,
                        help="bank tier with per-series offsets (meta.csv, or the offsets.csv "
                             "`dataset generate` writes): draw among the K nearest series "
                             "(default: scenario study.bank_neighbors)")
    parser.add_argument("--no-bank-cache", action="store_true",
                        help="bank tier: run the TCN on every stroke instead of once per series")
    parser.add_argument("--replay", default=None, metavar="auto|TRIAL[:VARIANT]",
                        help="embed a meshcat replay of one trial in report.html (physics; "
                             "needs twin.meshcat_replay)")
    add_quiet_argument(parser)
    add_json_argument(parser)


def _fingerprint_files(paths):
    import hashlib

    from perception.model import ModelError, safetensors_fingerprint

    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(Path(p).name.encode())
        digest = None
        if Path(p).suffix == ".safetensors":
            # its content, not its bytes: safetensors writes its metadata in another order
            # each time, and a re-saved identical model must still resume (a file that is no
            # weights file: its bytes; loading the model names what is wrong with it)
            with contextlib.suppress(ModelError):
                digest = safetensors_fingerprint(p).encode()
        h.update(digest if digest is not None else Path(p).read_bytes())
    return h.hexdigest()


def prepare(args):
    """Everything checked and resolved before any work: (spec, scenario, out_dir, identity)."""
    from twin.cli_common import load_scenario_from_args
    from twin.regions import offset_range
    from twin.scenario import DumpScenario, LoadScenario, ScenarioError

    scenario = load_scenario_from_args(args)
    r = scenario.regions
    st = scenario.study

    # Tier.
    if args.perception == "matrix":
        if args.sensor != "physics":
            raise CliError("--perception matrix draws z from p(z|s) and uses no sensor: drop "
                           f"--sensor {args.sensor}")
        tier = "matrix"
    elif args.sensor == "physics":
        tier = "physics"
    elif args.sensor.startswith("bank:") and len(args.sensor) > 5:
        tier = "bank"
    else:
        raise CliError(f"--sensor {args.sensor!r}: expected `physics` or `bank:DIR`")
    # Options of other tiers are refused rather than ignored (the summary would not show them).
    if tier == "matrix" and args.model is not None:
        raise CliError("--perception matrix runs no TCN: drop --model (the memory's p(z|s) "
                       "comes from --counts, e.g. --counts MODEL_DIR/perception_matrix.json)")
    if tier != "physics" and args.replay is not None:
        raise CliError(f"--replay records a physics episode; the {tier} tier has none")
    if tier != "bank" and (args.bank_neighbors is not None or args.no_bank_cache):
        raise CliError("--bank-neighbors / --no-bank-cache apply to the bank tier "
                       "(--sensor bank:DIR) only")
    if args.backend != "ray" and args.ray_address is not None:
        raise CliError(f"--ray-address {args.ray_address} is for --backend ray; --backend "
                       f"{args.backend} runs local processes: drop --ray-address, or give "
                       "--backend ray")

    # Where a scenario field's value came from, for its messages: file:line (scenario `Name`).
    from twin.scenario_fit import named_fields, scenario_where

    def set_at(*fields: str) -> str:
        return scenario_where(getattr(args, "scenario", None),
                              getattr(args, "scenario_name", None), *fields)

    trials = st.trials if args.trials is None else args.trials
    trials_given = f"--trials {trials}" if args.trials is not None else \
        f"study.trials = {trials} ({set_at('study.trials')})"
    if trials <= 0:
        raise CliError(f"{trials_given}: must be >= 1")
    workers = st.workers if args.workers is None else args.workers
    from studies.runner import ray_address_of
    from twin.parallel import MAX_WORKERS

    on_cluster = args.backend == "ray" and ray_address_of(args.ray_address) is not None
    if workers < 1 or (not on_cluster and workers > MAX_WORKERS):
        # a Ray cluster may run more; local processes (a local Ray's CPUs) beyond this are a typo
        given = f"--workers {workers}" if args.workers is not None else \
            f"study.workers = {workers} ({set_at('study.workers')})"
        raise CliError(f"{given}: must be 1..{MAX_WORKERS}"
                       + (f" with --backend {args.backend}"
                          + (" and no --ray-address" if args.backend == "ray" else "")
                          + " (a Ray cluster given by --ray-address may take more)"
                          if workers > MAX_WORKERS else ""))
    unit_size = DEFAULT_UNIT[tier] if args.unit_size is None else args.unit_size
    if unit_size <= 0:
        raise CliError(f"--unit-size {unit_size}: must be >= 1")
    if unit_size > MAX_UNIT_SIZE:
        raise CliError(f"--unit-size {unit_size}: at most {MAX_UNIT_SIZE:,} trials per unit (a "
                       "unit is simulated and held in memory at once)")
    if -(-trials // unit_size) > MAX_UNITS:
        raise CliError(f"{trials_given} in units of {unit_size} (--unit-size) is "
                       f"{-(-trials // unit_size):,} units, more than {MAX_UNITS:,}: fewer "
                       "trials, or larger units")
    neighbors = st.bank_neighbors if args.bank_neighbors is None else args.bank_neighbors
    if neighbors <= 0:
        raise CliError(f"--bank-neighbors {neighbors}: must be >= 1")
    # Into the scenario, so that its text (the study's identity) holds it: a resume with another
    # K would otherwise mix two studies' strokes under one report.
    st.bank_neighbors = neighbors
    variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    if not variants or len(set(variants)) != len(variants):
        raise CliError(f"--variants {args.variants!r}: give distinct policy names")
    seed = scenario.random_seed if args.seed is None else args.seed

    # Offset range inside the workspace the regions cover.
    if args.offset_range is not None:
        lo, hi = args.offset_range
        where = f"--offset-range {lo:g} {hi:g}"
    elif st.offset_range_mm:
        lo, hi = st.offset_range_mm
        where = (f"scenario study.offset_range_mm = {list(st.offset_range_mm)} "
                 f"({set_at('study.offset_range_mm')})")
    else:
        lo, hi = offset_range(r.edges_mm, st.offset_margin_mm)
        where = (f"scenario study.offset_margin_mm = {st.offset_margin_mm:g} "
                 f"({set_at('study.offset_margin_mm')})")
    ws_lo, ws_hi = offset_range(r.edges_mm, r.n * r.width_mm)  # the statuses -n..n
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise CliError(f"{where}: the offset range [{lo:g}, {hi:g}] mm must be finite numbers")
    if not (lo <= hi):
        raise CliError(f"{where}: the offset range [{lo:g}, {hi:g}] mm needs lo <= hi")
    tol = 1e-9
    if lo < ws_lo - tol or hi > ws_hi + tol:
        raise CliError(
            f"{where}: the offset range [{lo:g}, {hi:g}] mm lies outside the workspace "
            f"[{ws_lo:g}, {ws_hi:g}] mm (P_L - n·δ .. P_R + n·δ, regions.edges_mm = "
            f"{list(r.edges_mm)}, n = {r.n}, width_mm = {r.width_mm:g})")
    reach = scenario.arm.max_lateral_mm
    if tier == "physics" and max(abs(lo), abs(hi)) > reach + tol:
        # (the arm starts every trial at its offset: the first one beyond its reach stopped
        # the study after work, and a narrower range is then another study, not a --resume)
        raise CliError(f"{where}: the offset range [{lo:g}, {hi:g}] mm goes beyond the arm's "
                       f"lateral reach ±arm.max_lateral_mm = ±{reach:g} mm, where the physics "
                       "tier starts its trials: narrow the range or widen the reach")

    # Model (TCN tiers) and the memory's p(z|s).
    from studies.tiers import TierError, make_policy, resolve_model_dir

    model_dir, model_id, model_option, model_folder = "", "", "", ""
    if tier in ("physics", "bank"):
        chosen = args.model if args.model is not None else scenario.perception.model_dir
        if tier == "physics" and not chosen:
            # The twin's own strokes are perceived by the model trained on twin strokes.
            from perception.selection import model_dir_for

            chosen = model_dir_for(scenario, "twin")
        model_option = ("--model" if args.model is not None else
                        "perception.model_dir" if scenario.perception.model_dir else
                        "the shipped model")
        try:
            mdir = resolve_model_dir(chosen)
        except TierError as e:
            raise CliError(str(e)) from None
        model_dir = str(mdir.resolve()) if chosen else ""
        model_folder = str(mdir)  # (the shipped one too: --out there mixes files as well)
        scenario.perception.model_dir = model_dir
        from perception.model import (
            CONFIG_NAME,
            TRANSITIONS_NAME,
            WEIGHTS_NAME,
            ModelError,
            model_config,
            regions_mismatch,
        )

        # Read once, before any work: its statuses (the physics workers' controllers would
        # refuse another n one by one; the bank tier would read the model's -n..n on the
        # regions' scale in silence) and its length T (the bank's, the strokes' fit below).
        try:
            model_cfg = model_config(mdir)
        except ModelError as e:
            raise CliError(f"perception model: {e}") from None
        why = regions_mismatch(model_cfg.n, r.n, mdir)
        if why:
            raise CliError(f"perception model: {why}")

        # What the model is: its weights, config and session maps (not every JSON beside them:
        # a new export in the folder changed the id and refused the resume; the study's own
        # p(z|s) is stored and checked by itself).
        model_id = _fingerprint_files([mdir / name for name in
                                       (WEIGHTS_NAME, CONFIG_NAME, TRANSITIONS_NAME)
                                       if (mdir / name).is_file()])
    notes = []
    if args.counts is not None:
        if args.counts == "study":
            scenario.memory.counts_file = ""
        else:
            if why := _not_a_file(args.counts):
                raise CliError(f"--counts {args.counts}: {why}")
            _check_counts(args.counts, scenario)
            scenario.memory.counts_file = str(Path(args.counts).resolve())
    elif tier != "matrix" and not scenario.memory.counts_file:
        from perception.selection import model_matrix

        exported, why = model_matrix(str(mdir.resolve()))
        if exported is not None:
            scenario.memory.counts_file = str(exported)
            notes.append(f"memory p(z|s): the model's export {exported}")
        else:
            notes.append(f"memory p(z|s): the study's counts — {why}")
    if tier == "matrix":
        notes.append("memory p(z|s) and the perceptions drawn: "
                     + (f"memory.counts_file {scenario.memory.counts_file}"
                        if scenario.memory.counts_file else
                        "the study's published Table 2 counts (--counts FILE for another)"))
    if scenario.memory.counts_file and (why := _not_a_file(scenario.memory.counts_file)):
        raise CliError(f"memory.counts_file {scenario.memory.counts_file}: {why}")
    from perception.selection import reads_counts

    # Whether any variant's memory believes the p(z|s) (`--variants without_memory` alone: none
    # does, u = -z, and what is said of the file below would concern nothing the study runs).
    memory_reads = any(reads_counts(v) for v in variants)
    if tier != "matrix" and scenario.memory.counts_file and memory_reads:
        from perception.selection import CountsModelMismatchWarning, counts_mismatch_note

        # A named p(z|s) is used as named, but one exported from other weights is said
        # (the memory then believes another network's errors: analysis and measurement part).
        note = counts_mismatch_note(scenario.memory.counts_file, str(mdir.resolve()))
        if note:
            _warn(notes, note, CountsModelMismatchWarning)
    if scenario.memory.counts_file and (tier == "matrix" or memory_reads):
        from perception.selection import CountsTrainingOverlapWarning, training_overlap_note

        # The matrix tier draws its perceptions from this p(z|s) too, so there the simulated
        # perception itself is the optimistic one, with memory or without.
        note = training_overlap_note(scenario.memory.counts_file, drawn=tier == "matrix")
        if note:
            _warn(notes, note, CountsTrainingOverlapWarning)
    try:
        policies = [make_policy(scenario, v) for v in variants]
    except (TierError, ValueError) as e:
        raise CliError(f"memory policy: {e}") from None
    # Warned once, and kept as a note (the workers' controllers are silenced: studies.runner),
    # with the p(z|s) every tier's memory takes: scenario.memory.counts_file by now.
    from reliability.analysis import GammaCeilingWarning, gamma_ceiling_note

    for policy in policies:
        _, why = gamma_ceiling_note(policy, scenario.memory.actuation_sigma_mm)
        if why:
            _warn(notes, why, GammaCeilingWarning)

    bank_dir, bank_id = "", ""
    if tier == "bank":
        from studies.bank import Bank, BankError, bank_fingerprint

        given = args.sensor[5:]
        bank_dir = str(Path(given).resolve())
        try:
            # The bank is read at the length the model was trained at (its TcnConfig), not
            # perception.length: that is `perception train`'s setting, and series cut to
            # another length would be padded back to the model's with their last sample.
            length = model_cfg.length
            # (opened as given, so that its errors name the path so: resolved, a leading `~`
            # would be a folder of the working directory, with no note that it is one)
            # (series that saw no contact, by the rig's rule, are left out as the workers'
            # banks leave them out, from the same scenario: `studies.bank`)
            bank = Bank(given, length=length, n=r.n, neighbors=neighbors,
                        edges_mm=r.edges_mm, width_mm=r.width_mm,
                        min_peak_counts=scenario.hardware.min_stroke_peak_counts)
        except (BankError, ValueError, OSError) as e:
            raise CliError(f"--sensor {args.sensor}: {e}") from None
        if scenario.perception.length != length:
            notes.append(f"bank read at T = {length}, the model's length (perception.length = "
                         f"{scenario.perception.length} is the training setting)")
        # Batched per stroke instead of classified once: the same z up to float rounding, but a
        # resume must not mix the two.
        bank_id = bank_fingerprint(bank_dir) + ("" if not args.no_bank_cache else "|no-cache")
        notes.append(f"bank: {len(bank)} series, "
                     + (f"offsets from {bank.meta_path.name}" if bank.has_offsets
                        else "per region (no meta.csv or offsets.csv)"))
        if (dropped := bank.no_contact_note()) is not None:
            from studies.bank import BankNoContactWarning

            text, warn = dropped
            if warn:
                _warn(notes, text, BankNoContactWarning)
            else:
                notes.append(text)
        try:
            why = bank_length_note(given, bank.lengths, mdir, length)
        except ModelError as e:
            raise CliError(f"perception model: {e}") from None
        if why:
            # Said on stderr now (a warning, as the loader's are) and kept as a report note.
            _warn(notes, why, BankLengthWarning)
        from perception.cmd_common import training_overlap

        seen = training_overlap(mdir, bank.hashes)
        if seen:
            notes.append(f"bank: {seen} of its {len(bank)} series were in the model's training "
                         "split (split.json): the TCN reads them better than strokes it never "
                         "saw; a bank of held-out recordings measures perception as deployed")
    if tier == "physics":
        # Imported here, before any work: a build without it fails now, not in each worker.
        import twin.episode  # noqa: F401

        # Checked here, before any work, and kept as the report's notes (each worker's
        # controller would otherwise warn once per process).
        from twin.scenario_fit import ScenarioFitWarning, scenario_fit

        errors, fit_notes = scenario_fit(scenario, model_cfg.length)
        if errors:
            raise CliError("; ".join(f"scenario {set_at(*named_fields(e))}: {e}"
                                     for e in errors))
        for n in fit_notes:  # (led by the file and line, as simulate's: `check_fit`)
            _warn(notes, f"{set_at(*named_fields(n))}: {n}", ScenarioFitWarning)
    if args.backend == "ray":
        from studies.runner import RayUnavailable, _import_ray

        try:
            # imported, not only found: a ray whose import fails (a broken install, a
            # shadowing folder) would fail after the study store was made
            _import_ray()
        except RayUnavailable as e:
            raise CliError(str(e)) from None

    # Canonical scenario text (after overrides) and its hash: the study's identity.
    try:
        yaml_text = DumpScenario(scenario, STUDY_SCENARIO_NAME)
        LoadScenario(data=yaml_text, scenario_name=STUDY_SCENARIO_NAME)
    except ScenarioError as e:
        raise CliError(f"scenario: {e}") from None
    from studies.runner import StudySpec
    from studies.store import scenario_hash

    spec = StudySpec(scenario_yaml=yaml_text, scenario_name=STUDY_SCENARIO_NAME, tier=tier,
                     trials=trials, seed=seed, unit_size=unit_size, offset_range_mm=(lo, hi),
                     variants=variants, model_dir=model_dir, bank_dir=bank_dir,
                     bank_neighbors=neighbors, bank_cache=not args.no_bank_cache)
    # The memory's p(z|s) file is named by path in the scenario: its content is part of the
    # study (a resume after the file changed is refused), and kept in the store so that
    # `reliability replay` of the log uses the counts the study ran with.
    counts_text = (Path(scenario.memory.counts_file).read_text()
                   if scenario.memory.counts_file else None)
    # The identity's scenario hash leaves out the model folder's and the p(z|s) file's paths:
    # their contents are keys of their own (`model`, `memory_counts`), and the packaged ones'
    # paths move with the install (site-packages, a checkout), which refused an unchanged study.
    identity = spec.identity(scenario_hash(_without_content_paths(scenario, model_id)),
                             model_id, bank_id,
                             scenario_hash(counts_text) if counts_text else "study")
    # A study an earlier version stored (hashed over the whole text, paths included, or before
    # a scenario field was added) is this one where its text, read by this version and hashed
    # as this run's is, gives this run's hash.
    def rehash(stored_yaml):
        stored = LoadScenario(data=stored_yaml, scenario_name=STUDY_SCENARIO_NAME)
        return scenario_hash(_without_content_paths(stored, model_id))

    # the fields left out of this run's hash (not named as a difference when one is refused):
    # the model folder where a model perceives; the p(z|s) file's path always, given or not
    # (the hashed text has one blank for a file, another for none; `memory_counts` holds its
    # content or "study": a resume with --counts FILE of a study made without was refused by a
    # bare pair of hashes, or the path, beside the p(z|s) line that names it)
    by_content = tuple(f for f, left_out in zip(BY_CONTENT, (bool(model_id), True),
                                                strict=True) if left_out)
    accept = (rehash, by_content)
    if counts_text:
        identity["memory_counts_text"] = counts_text
    if args.out is None and not st.out_dir.strip():
        raise CliError("study.out_dir is empty (give a folder; `.` is the working directory)")
    out_dir = Path(args.out if args.out is not None else st.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise CliError(f"study.out_dir / --out {out_dir} is a file, not a folder")
    # Nor an input's folder, or any model's or dataset's (the matrix tier's --counts
    # MODEL_DIR/perception_matrix.json): the report, CSVs and store went among their files.
    from perception.model import WEIGHTS_NAME
    from twin.cli_common import refuse_out_dir_onto_inputs

    refuse_out_dir_onto_inputs(
        out_dir, "--out" if args.out is not None else "study.out_dir",
        [(model_option, model_folder), (f"--sensor {args.sensor}", bank_dir)],
        [(WEIGHTS_NAME, "a model"), ("index.txt", "a dataset")],
        "the study's files (report.html, study.sqlite, the CSV files)")
    return spec, scenario, out_dir, identity, accept, workers, notes


class BankLengthWarning(UserWarning):
    """A bank's series leave the lengths the perceiving model was trained on."""


WARNING = "warning: "  # a note that is a warning: said on stderr, not among stdout's notes


def _warn(notes: list, text: str, category: type[Warning]) -> None:
    """Warning `text` said now on stderr as the command's other warnings are (`category`, the
    class `simulate` and `analyze` warn it with: `ffc-twin: warning: ...` through twin.cli),
    and kept in `notes` (the report's, summary.json's and the --json line's) as `warning:
    text`. A study once printed these among its notes on stdout, after its header line."""
    warnings.warn(text, category, stacklevel=3)
    notes.append(f"{WARNING}{text}")


def bank_length_note(folder, lengths, model_dir, model_length: int) -> str | None:
    """A warning (None where there is none) on a bank whose series' `lengths` (samples each)
    leave the range the model in `model_dir`, reading T = `model_length`, was trained on, by
    `twin.scenario_fit.stroke_fit`'s rule: its training.json's `stroke_samples`
    (`perception.train.training_stroke_samples`) with TRAINED_RANGE_SLACK beyond its ends, else
    the published recordings' PUBLISHED_STROKE_SAMPLES as they are. The loader refuses only
    series over 2T: a bank of 80 Hz strokes (119-122 samples) once gave 8 of 10 false stops with
    no word. A ModelError where the model's training.json records a malformed range."""
    import numpy as np

    from perception.train import training_stroke_samples
    from twin.scenario_fit import TRAINED_RANGE_SLACK, trained_range

    lengths = np.asarray(lengths)
    if lengths.size == 0:
        return None
    recorded = training_stroke_samples(model_dir)
    low, high, trained = trained_range(recorded)
    if recorded is not None:
        trained += f", with {TRAINED_RANGE_SLACK:.0%} slack {low:g}-{high:g}"
    outside = int(np.count_nonzero((lengths < low) | (lengths > high)))
    if not outside:
        return None
    few, many = int(lengths.min()), int(lengths.max())
    count = f"{few}" if few == many else f"{few}-{many}"
    return (f"bank {folder}: {outside} of its {lengths.size} series lie outside the lengths the "
            f"perception model {model_dir} was trained on (the bank's series have {count} "
            f"samples; the model, {trained}), and it reads the first T = {model_length}: "
            "expect misreadings")


def _not_a_file(path) -> str:
    """Why the counts file `path` cannot be read ("" where it is a regular file, symlinks
    followed), by os.stat, never an open: a folder, not there, another kind of file (a FIFO,
    which `reliability analyze` and `simulate` named so, and this check called "not found"), or
    what the system says of the path (a symlink loop)."""
    from perception.data import FileProblem, path_note, regular_file_stat

    try:
        if regular_file_stat(path) is not None:
            return ""
    except FileProblem as e:
        if e.mode is None:
            return f"cannot read it: {e.text}"
        if e.is_folder:
            return "a folder, not a file (give the p(z|s) counts file)"
        return f"{e.text}: give the p(z|s) counts file"
    return f"file not found{path_note(path)}"


def _check_counts(path: str, scenario) -> None:
    """--counts read as the memory reads it, its errors named by the option (the policies'
    name it memory.counts_file, the scenario field it is put in)."""
    from reliability import filter as bf
    from reliability.memory import matrix_from_file

    try:
        matrix_from_file(path, scenario.memory.alpha, scenario.regions.n)
    except (OSError, bf.FilterError) as e:
        raise CliError(f"--counts {e}" if str(e).startswith(f"{path}:") else
                       f"--counts {path}: {e}") from None


# Scenario fields the study's identity holds by content, not by path (`_without_content_paths`).
BY_CONTENT = ("perception.model_dir", "memory.counts_file")


def _without_content_paths(scenario, model_id: str) -> str:
    """The study scenario's text with BY_CONTENT's paths replaced by what identifies them
    elsewhere: the model folder by the identity's `model`, a p(z|s) file by `memory_counts`."""
    from twin.scenario import DumpScenario

    blank = dc.replace(
        scenario,
        perception=dc.replace(scenario.perception, model_dir=(
            "(by content: the identity's model)" if model_id else
            scenario.perception.model_dir)),
        memory=dc.replace(scenario.memory, counts_file=(
            "(by content: the identity's memory_counts)" if scenario.memory.counts_file
            else "")))
    return DumpScenario(blank, STUDY_SCENARIO_NAME)


def _pick_replay(store, spec, which):
    import re

    if which == "auto":
        for v in spec.variants:
            row = store.conn.execute("SELECT trial FROM trials WHERE variant = ? AND outcome = "
                                     "'false_stop' ORDER BY trial LIMIT 1", (v,)).fetchone()
            if row:
                return row[0], v
        return 0, spec.variants[0]
    trial, colon, variant = which.partition(":")
    # TRIAL is digits (int() took " 1" and "1_0" too); a ':' must name a VARIANT ("1:" once
    # replayed the first variant, as if no ':' were there).
    if not re.fullmatch(r"-?[0-9]+", trial) or (colon and not variant):
        raise CliError(f"--replay {which!r}: expected auto or TRIAL[:VARIANT], e.g. 0 or "
                       f"0:{spec.variants[0]}")
    t = int(trial)
    variant = variant or spec.variants[0]
    # Checked before any work too: a finished study must not end in a refused replay.
    if not 0 <= t < spec.trials:
        raise CliError(f"--replay {which!r}: trial {t} is not one of this study's trials "
                       f"0..{spec.trials - 1}")
    if variant not in spec.variants:
        raise CliError(f"--replay {which!r}: variant {variant!r} is not one of this study's "
                       f"({', '.join(spec.variants)})")
    return t, variant


def run(args) -> int:
    from studies.runner import RayUnavailable, ray_session

    t0 = time.perf_counter()
    spec, scenario, out_dir, identity, accept, workers, notes = prepare(args)
    if args.replay is not None and args.replay != "auto":
        _pick_replay(None, spec, args.replay)  # checked before work
    with contextlib.ExitStack() as stack:
        if args.backend == "ray":
            # Ray joined or started before the study store is made: an address that cannot be
            # reached (ray.init retries one for minutes, silently) is a refusal, not an empty
            # study
            try:
                stack.enter_context(ray_session(workers, args.ray_address,
                                                note=lambda text: print(f"  {text}")))
            except RayUnavailable as e:
                raise CliError(str(e)) from None
        return _run(args, t0, spec, scenario, out_dir, identity, accept, workers, notes)


def _run(args, t0, spec, scenario, out_dir, identity, accept, workers, notes) -> int:
    from studies.runner import UnitOutOfMemory, WorkerDied, execute
    from studies.store import STORE_NAME, StoreError, StudyStore, corrupt_store_message
    # --resume where no study is (a requeued job passes it every time): a new study, said,
    # under a plain run's rules (StudyStore.open_for).
    nothing_to_resume = args.resume and not (out_dir / STORE_NAME).exists()
    try:
        store = StudyStore.open_for(out_dir, identity, spec.scenario_yaml, resume=args.resume,
                                    rehash=accept[0], by_content=accept[1],
                                    max_insertions=scenario.memory.max_iterations)
    except StoreError as e:
        raise CliError(str(e)) from None
    try:
        done_before = len(store.done_units())
        from studies import seeds as seeds_mod

        total = seeds_mod.n_units(spec.trials, spec.unit_size) * len(spec.variants) - done_before
        # (a local pool starts no more processes than there are (unit, variant) runs)
        started = f" ({max(total, 1)} started: one per unfinished (unit, variant) run)" \
            if args.backend == "process" and 0 < total < workers else ""
        print(f"study: {spec.tier} tier, {spec.trials} trials x {len(spec.variants)} variants "
              f"({', '.join(spec.variants)}), seed {spec.seed}, offsets "
              f"[{spec.offset_range_mm[0]:.3f}, {spec.offset_range_mm[1]:.3f}] mm, {workers} "
              f"worker(s){started}, backend {args.backend}, out {out_dir}")
        for note in notes:
            if not note.startswith(WARNING):  # (said on stderr when found: `_warn`)
                print(f"  {note}")
        if done_before:
            print(f"  resuming: {_runs(done_before)} already committed")
        elif store.leftover:
            # (a run stopped by kill -9 while it made the store: nothing of a study in it)
            print(f"  {'--resume: ' if args.resume else ''}{out_dir / STORE_NAME} held no "
                  "study yet (left by a run stopped while it made it): starting one")
        elif nothing_to_resume:
            print(f"  --resume: no study in {out_dir} yet: starting one")
        bar = progress(total=total, desc="study", quiet=args.quiet)

        def on_unit(done, n, k):
            bar.update(1)

        try:
            run_fig = execute(spec, store, workers=workers, backend=args.backend,
                              ray_address=args.ray_address, on_unit=on_unit)
        except KeyboardInterrupt:
            bar.close()
            print(f"ffc-twin study: stopped; {_runs(len(store.done_units()))} finished, kept "
                  f"in {out_dir / 'study.sqlite'}: run the same command with --resume to "
                  "finish it", file=sys.stderr)
            raise
        except WorkerDied as e:
            bar.close()
            print(f"ffc-twin study: {e} ({_runs(len(store.done_units()))} finished, in "
                  f"{out_dir / 'study.sqlite'})", file=sys.stderr)
            return 1
        except UnitOutOfMemory as e:
            bar.close()
            # (exit 1, as any command out of memory: the command ran, its resources failed)
            fewer = "fewer --workers or " if workers > 1 else ""
            print(f"ffc-twin study: {e}; {_runs(len(store.done_units()))} finished, kept in "
                  f"{out_dir / 'study.sqlite'}: run the same command with --resume with "
                  f"{fewer}more memory (a smaller --unit-size is a new study)", file=sys.stderr)
            return 1
        except sqlite3.OperationalError as e:
            bar.close()
            if "full" in str(e) or "disk" in str(e):
                fix = "free the space, then run"
            elif "locked" in str(e):
                fix = ("another program holds a lock on it (an sqlite3 shell, a backup): "
                       "close it, then run")
            else:
                fix = "run"
            raise CliError(f"the study store {out_dir / 'study.sqlite'}: {e}; "
                           f"{_runs(len(store.done_units()))} finished, kept in it: {fix} "
                           "the same command with --resume to finish it") from None
        except Exception as e:  # (a bug in a model or policy: its traceback follows)
            bar.close()
            if corrupt_store_message(store.path, e):
                raise  # (the store is lost: said below, with no "--resume once fixed")
            print(f"ffc-twin study: stopped by the error below; "
                  f"{_runs(len(store.done_units()))} finished, kept in "
                  f"{out_dir / 'study.sqlite'}: run the same command with --resume once it is "
                  "fixed", file=sys.stderr)
            raise
        finally:
            bar.close()
        try:
            full = _report(args, store, spec, scenario, out_dir, identity, notes, run_fig,
                           done_before, workers, t0)
        except KeyboardInterrupt:
            print(f"ffc-twin study: stopped while writing the report; every unit is kept in "
                  f"{out_dir / 'study.sqlite'}: run the same command with --resume to write "
                  "it", file=sys.stderr)
            raise
        except OSError as e:  # a full disk, a folder gone read-only: the units are safe
            where = e.filename or out_dir
            raise CliError(f"cannot write the report ({where}: {e.strerror or e}); every unit "
                           f"is kept in {out_dir / 'study.sqlite'}: free the space or fix the "
                           "folder, then run the same command with --resume to write it") \
                from None
        except MemoryError as e:  # (the report reads every iteration row of the store)
            print(f"ffc-twin study: out of memory while writing the report "
                  f"({e or 'MemoryError'}); every run is kept in {out_dir / 'study.sqlite'}: "
                  "run the same command with --resume where more memory is free to write it",
                  file=sys.stderr)
            return 1
    except sqlite3.DatabaseError as e:
        # A read of the store met a corrupt page (its rows, read by the work and the report):
        # the corrupt store's message, as --resume's quick_check gives, not a traceback.
        if why := corrupt_store_message(store.path, e):
            raise CliError(why) from None
        raise
    finally:
        store.close()
    _print_summary(full, out_dir)
    if args.json:
        from studies.summary import json_summary

        # The same wall time as summary.json and the report: this invocation up to the report
        # (its figures are drawn after it is measured).
        # (with the notes, warnings included, that the report and summary.json keep)
        emit_json(json_summary({v: full["per_variant"][v] for v in spec.variants},
                               full["wall_s"]) | ({"notes": notes} if notes else {}))
    return 0


def _report(args, store, spec, scenario, out_dir, identity, notes, run_fig, done_before,
            workers, t0):
    """The replay (if asked) and the report of a study whose units are all in `store`."""
    from studies import report

    replay_html = None
    if args.replay is not None:
        replay_html = _record_replay(store, spec, scenario, out_dir, args.replay)
    wall = time.perf_counter() - t0
    info = {"tier": spec.tier, "seed": spec.seed, "trials": spec.trials,
            "variants": ",".join(spec.variants), "unit_size": spec.unit_size,
            "workers": workers, "backend": args.backend,
            # (on --resume the file given now: its content matches the study's, or it is refused)
            "scenario": f"{getattr(args, 'scenario', None) or 'the packaged default.yaml'} "
                        f"(`{getattr(args, 'scenario_name', None) or 'Default'}`)",
            "scenario_sha256": identity["scenario_sha256"],
            "model": _model_named(spec),
            "memory_counts_file": scenario.memory.counts_file or "(the study's counts)",
            "bank": spec.bank_dir or "–", "bank_neighbors": spec.bank_neighbors,
            "units_run_now": run_fig["tasks_run"], "units_resumed": done_before,
            "busy_s": round(run_fig["busy_s"], 3)}
    if spec.tier == "bank":  # (the report's assumption names it)
        info["bank_offsets"] = _bank_offsets_file(spec.bank_dir) or "none (drawn per region)"
    if spec.tier == "physics":
        # (strokes within `calibrate edges`' default --tol-mm of an edge may go either way)
        if note := store.truth_note(scenario.regions.edges_mm, DEFAULT_TOL_MM,
                                    scenario=scenario):
            notes.append(note)
            print(f"  {note}")
    if notes:
        info["notes"] = "; ".join(notes)
    full = report.build(store, out_dir, scenario, tier=spec.tier, variants=spec.variants,
                        offset_range_mm=spec.offset_range_mm, wall_s=wall, info=info,
                        replay_html=replay_html)
    return dict(full, wall_s=wall)


def _model_named(spec) -> str:
    """The model folder the study's TCN perceived with, as the report names it: resolved (the
    bank tier's "" is the shipped perception/default_model, `studies.tiers.resolve_model_dir`);
    the matrix tier perceives nothing. (Not the study's identity: that keys the model by its
    content, `prepare`.)"""
    if spec.tier == "matrix":
        return "none (p(z|s) draws: no TCN)"
    from studies.tiers import TierError, resolve_model_dir

    try:
        return str(resolve_model_dir(spec.model_dir).resolve())
    except TierError as e:  # (checked before the work; gone since, the report says so)
        return f"{spec.model_dir or 'the shipped default'} ({e})"


def _bank_offsets_file(bank_dir: str) -> str:
    """The offsets file the bank tier read (`studies.bank.Bank`'s rule: meta.csv first), ""
    for none or no bank."""
    if not bank_dir:
        return ""
    from studies.bank import offsets_file

    path = offsets_file(bank_dir)
    return path.name if path is not None else ""


def _record_replay(store, spec, scenario, out_dir, which):
    import importlib.util

    if spec.tier != "physics":
        print("  replay: only the physics tier has a scene to replay; skipped", file=sys.stderr)
        return None
    if importlib.util.find_spec("twin.meshcat_replay") is None:
        print("  replay: twin.meshcat_replay is not in this build; skipped", file=sys.stderr)
        return None
    from twin.meshcat_replay import record_episode_html

    trial, variant = _pick_replay(store, spec, which)
    row = store.conn.execute("SELECT initial_offset_mm, seed FROM trials WHERE trial = ? AND "
                             "variant = ?", (trial, variant)).fetchone()
    if row is None:
        raise CliError(f"--replay: no trial {trial} of variant {variant} in this study")
    path = out_dir / f"replay_trial{trial}_{variant}.html"
    from twin.scenario_fit import ScenarioFitWarning

    with warnings.catch_warnings():  # (the report keeps them as notes already)
        warnings.simplefilter("ignore", ScenarioFitWarning)
        return Path(record_episode_html(scenario, float(row[0]), int(row[1]), variant, path))


def _print_summary(full, out_dir):
    from studies.report import _fmt, fault_text, in_ci_text

    for v in full["variants"]:
        s = full["per_variant"][v]
        h = full["headline"][v]
        # The analysis has no faults: compared over the trials without one (n/a if none).
        fs, ns = _fmt(h["analysis_false_stop"]), _fmt(h["analysis_no_stop"])
        ins = _fmt(h["analysis_e_insertions_all"], 3)
        if not h["trials_compared"]:
            exact = (f"exact analysis: false stop {fs}, no stop {ns}, E[ins] {ins}; compared: "
                     f"{in_ci_text(h, 'analysis_inside_ci')}")
        else:
            over = (f" vs the {h['trials_compared']} trials without a fault" if h["faults"]
                    else "")
            exact = (f"exact analysis{over}: false stop {fs} (in the measured CI95: "
                     f"{in_ci_text(h, 'analysis_inside_ci')}), no stop {ns} "
                     f"({in_ci_text(h, 'analysis_no_stop_inside_ci')}), E[ins] {ins} "
                     f"(measured {_fmt(h['measured_mean_insertions'], 3)})")
        print(f"{v:>15}: {s['trials']} trials, completed {s['completed']}, success rate "
              f"(completed) {_fmt(s['success_rate_completed'])} CI95 [{_fmt(s['ci95'][0])}, "
              f"{_fmt(s['ci95'][1])}], false stops {s['false_stops']}, no stop {s['no_stop']}, "
              f"faults {s['faults']}, mean insertions {_fmt(s['mean_insertions'], 3)} "
              f"(max {s['max_insertions']}); {exact}")
        if s["faults"]:
            print(f"{'':>15}  faults: {fault_text(s)}")
    print(f"report: {out_dir / 'report.html'}")
