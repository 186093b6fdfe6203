"""`ffc-twin dataset generate --per-region N --out DIR --seed S [--workers W]`.

Runs the twin over continuous offsets drawn uniformly within each region (labels −n..n of the
scenario) with the scenario's domain randomisation (`sensor.randomization`) and writes the series
in the published format (`index.txt` + one `x y z` file per series, via
`perception.data.write_folder`) plus `offsets.csv` (the true offset of each series and, for
`--engine physics`, whether its stroke inserted: a label the physics contradicts, from
regions.edges_mm that do not fit the geometry, is warned of; its first line names the seed,
engine, regions.width_mm, sensor.sample_rate and the versions: `twin.dataset.stamp_line`,
which `perception train` records whole in its training.json, `dataset_stamps`, for each
--synthetic folder that has it). Series j is
seeded from child j of `SeedSequence(S)`, so any `--workers` gives the same files. DIR is a new
or empty folder, or one an earlier `dataset generate` wrote (replaced with --force); one run
writes it at a time.
"""

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_quiet_argument,
    add_scenario_arguments,
    emit_json,
    out_dir_type,
    progress,
    seed_type,
)


def add_arguments(parser):
    sub = parser.add_subparsers(dest="dataset_command", metavar="ACTION")
    sub.required = True
    g = sub.add_parser("generate", help="generate a labelled synthetic dataset",
                       description=__doc__.split("\n\n")[1])
    g.add_argument("--per-region", type=int, required=True, metavar="N",
                   help="series per region (label)")
    g.add_argument("--out", required=True, metavar="DIR", type=out_dir_type, help="output folder")
    g.add_argument("--seed", type=seed_type, default=None,
                   help="random seed (default: the scenario's random_seed)")
    g.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    g.add_argument("--engine", choices=("surrogate", "physics"), default="surrogate",
                   help="surrogate: the calibrated quasi-static contact model (fast, default); "
                        "physics: one Drake insertion per series (twin.station.run_cycle; "
                        "it draws no grip misalignment: sensor.randomization's yaw_deg_range "
                        "and pitch_deg_range act only in the surrogate, warned of when set "
                        "otherwise than packaged)")
    g.add_argument("--force", action="store_true",
                   help="replace a dataset an earlier `dataset generate` wrote in DIR (any other "
                        "non-empty DIR is refused, with --force too)")
    add_scenario_arguments(g)
    add_json_argument(g)
    add_quiet_argument(g)


MAX_PER_REGION = 100_000
# Every series is held in memory (float64 x, y, z) until the dataset is written: refused
# beyond this, before any work (the published-like default, 69 samples, fits 100,000 per
# region of 7 regions in 1.1 GiB).
MAX_DATASET_BYTES = 2 * 1024**3


def _check_size(scenario, engine: str, per_region: int) -> None:
    """Refuse (CliError) a dataset whose series would not fit MAX_DATASET_BYTES, and warn of
    series the recorder cuts to `sensor.max_samples`, before any series is generated (as
    `simulate` refuses a scenario whose strokes do not fit before it runs)."""
    import warnings

    from twin import dataset as D
    from twin.scenario_fit import ScenarioFitWarning

    s = scenario.sensor
    _, many = D.expected_lengths(scenario, engine)
    kept = min(many, s.max_samples)
    series = per_region * (2 * scenario.regions.n + 1)
    need = series * kept * 3 * 8
    if need > MAX_DATASET_BYTES:
        raise CliError(f"{series:,} series of up to {kept:,} samples (sensor.sample_rate = "
                       f"{s.sample_rate:g} Hz, sensor.max_samples = {s.max_samples}) would "
                       f"hold {need / 1024**3:.3g} GiB in memory; at most "
                       f"{MAX_DATASET_BYTES / 1024**3:g} GiB: lower --per-region (at most "
                       f"{max(1, per_region * MAX_DATASET_BYTES // need):,} here) or the "
                       "samples per stroke")
    if many > s.max_samples:
        fields = "sensor.surrogate" if engine == "surrogate" else "motion"
        warnings.warn(f"strokes of up to {many:,} samples (sensor.sample_rate = "
                      f"{s.sample_rate:g} Hz and the stroke of {fields}) are cut to their "
                      f"first sensor.max_samples = {s.max_samples}, as the sensor's recorder "
                      "keeps them", ScenarioFitWarning, stacklevel=2)


def _models_read(scenario) -> str:
    """What the shipped models read of a series: their own T (each model's TcnConfig, its
    config.json: 66 for both), not the scenario's perception.length, which is the T a model
    `perception train` trains on this scenario's strokes would read (every inference path reads
    at the model's own T: perception.config.PerceptionConfig)."""
    import dataclasses as dc

    from perception.model import ModelError, model_length
    from perception.selection import DOMAINS, model_dir_for

    # The packaged models (the twin's and the recordings'), as perception.model_dir "" picks
    # them; one folder where the twin model is absent.
    shipped = dc.replace(scenario, perception=dc.replace(scenario.perception, model_dir=""))
    folders = dict.fromkeys(model_dir_for(shipped, domain) for domain in DOMAINS)
    try:
        lengths = sorted({model_length(folder) for folder in folders})
    except ModelError:  # (a broken install: say only the scenario's own T)
        lengths = []
    length = scenario.perception.length
    said = (f"the shipped models read the first {' or '.join(str(t) for t in lengths)}"
            if lengths else "")
    if lengths == [length]:
        return said
    trained = (f"a model trained with this scenario would read the first perception.length = "
               f"{length}")
    return f"{said} ({trained})" if said else trained


def _warn_stroke_fit(scenario, engine: str, lengths) -> None:
    """Series far from the strokes the scenario's perception model was trained on, as warnings
    (a dataset may be meant for a model of another length, but a 1000 Hz sensor's ~1500
    samples, or strokes clipped by sensor.saturation, should not pass unremarked as `simulate`
    warns of them). The range is the one `simulate` holds the scenario's strokes to
    (`twin.scenario_fit.stroke_fit`): the model's own training series' where its training.json
    records them (`stroke_samples`, `scenario_model_strokes`; warned beyond TRAINED_RANGE_SLACK
    past its ends), else the published recordings' 58-75 (the shipped models record none); the
    warning says which. The lengths are the generated ones: the surrogate engine's stroke comes
    from sensor.surrogate, the physics engine's from motion, and both run at
    sensor.sample_rate."""
    import warnings

    from perception.model import ModelError, model_length
    from perception.selection import model_dir_for
    from twin.scenario_fit import (
        PUBLISHED_PEAK_COUNTS,
        PUBLISHED_STROKE_SAMPLES,
        TRAINED_RANGE_SLACK,
        ScenarioFitWarning,
        scenario_model_strokes,
        trained_range,
    )

    few, many = int(min(lengths)), int(max(lengths))
    fields = "sensor.surrogate" if engine == "surrogate" else "motion"
    series = (f"the dataset's series have {few}-{many} samples (at sensor.sample_rate = "
              f"{scenario.sensor.sample_rate:g} Hz and the stroke of {fields})")
    model = model_dir_for(scenario, "twin")  # (the model `simulate` perceives these strokes with)
    own = (f" (perception.model_dir {model} records no stroke_samples of its own)"
           if scenario.perception.model_dir else "")
    try:
        trained = scenario_model_strokes(scenario)
    except ModelError as e:  # (the dataset is written: its model's bad record is said, not raised)
        trained, own = None, f" (the scenario's model's own range cannot be read: {e})"
    low, high, _ = trained_range(trained)  # (the range `simulate`'s stroke_fit holds them to)
    if few < low or many > high:
        try:  # (what the scenario's model reads: its own T; a broken folder: nothing said)
            said = f"reads the first T = {model_length(model)}"
        except ModelError:
            said = ""
        if trained is None:
            lo, hi = PUBLISHED_STROKE_SAMPLES
            # (a model of the scenario's own reads at its own T; the shipped ones at theirs)
            what = (f"the scenario's perception model {said}" if scenario.perception.model_dir
                    and said else _models_read(scenario))
            warnings.warn(f"{series}; the published strokes have {lo}-{hi}{own}, and {what}",
                          ScenarioFitWarning, stacklevel=2)
        else:
            lo, hi = trained
            warnings.warn(f"{series}; the scenario's perception model {model} was trained on "
                          f"strokes of {lo}-{hi} samples (stroke_samples in its training.json; "
                          f"warned beyond {100 * TRAINED_RANGE_SLACK:g} % past them)"
                          + (f", and {said}" if said else ""),
                          ScenarioFitWarning, stacklevel=2)
    if scenario.sensor.saturation < PUBLISHED_PEAK_COUNTS:
        warnings.warn(f"sensor.saturation = {scenario.sensor.saturation:g} counts is below the "
                      f"largest published reading ({PUBLISHED_PEAK_COUNTS:g}): the dataset's "
                      "strokes clip where the recorded sensor did not", ScenarioFitWarning,
                      stacklevel=2)


def _warn_misalignment_unused(scenario, engine: str) -> None:
    """Warn (once, before any work) that `--engine physics` applies no yaw/pitch draw: its
    station holds the FFC square in the gripper (`twin.dataset.physics_scenario`); only the
    surrogate tips the stroke. Said where the scenario asks for a misalignment other than the
    packaged ranges' (those are the surrogate's, as --help and the README say; a warning on every
    default physics dataset would be noise) and other than none ([0, 0])."""
    import warnings

    from twin.scenario_fit import ScenarioFitWarning
    from twin.sensor_config import SensorRandomization

    r = scenario.sensor.randomization
    if engine != "physics" or not r.enabled:
        return
    packaged = SensorRandomization()
    asked = []
    for name in ("yaw_deg_range", "pitch_deg_range"):
        lo, hi = (float(v) for v in getattr(r, name))
        if (lo, hi) != (0.0, 0.0) and [lo, hi] != [float(v) for v in getattr(packaged, name)]:
            asked.append(f"sensor.randomization.{name} = [{lo:g}, {hi:g}]")
    if asked:
        warnings.warn(f"{' and '.join(asked)} (deg) not applied: --engine physics draws no "
                      "grip misalignment (its station holds the FFC square); only the "
                      "surrogate engine applies yaw and pitch", ScenarioFitWarning,
                      stacklevel=2)


def _warn_edges_fit(scenario, filename, scenario_name) -> None:
    """Warn (before any work) of regions.edges_mm off the twin's geometry
    (`twin.scenario_fit.edges_fit`, the warning `simulate` and `study` give, led as theirs by
    the file and line that set the edges): they label every series, so stale edges write
    strokes that do not insert as M, and others that do as blocked, into training data."""
    import warnings

    from twin.scenario_fit import ScenarioFitWarning, edges_fit, named_fields, scenario_where

    for note in edges_fit(scenario):
        where = scenario_where(filename, scenario_name, *named_fields(note))
        warnings.warn(f"{where}: {note}", ScenarioFitWarning, stacklevel=2)


# Series named in a warning of series that saw no contact, or whose label the physics
# contradicts (all are counted).
NAMED_SERIES = 3


def _warn_label_contradictions(scenario, results) -> None:
    """Warn (after a physics run) of series whose label the physics contradicts
    (`twin.dataset.label_contradictions`: labelled M but not inserted, or inserted outside M,
    farther than the edges' measuring tolerance from both edges), counted and a few named, as
    `simulate` and `study` note such strokes (`studies.store.StudyStore.truth_note`, the same
    rule). They are written all the same, with offsets.csv's `inserted` column saying which;
    the surrogate has no physics outcome (its strokes follow the labels)."""
    import warnings

    from perception.evaluate import status_names
    from twin import dataset as D
    from twin.edges import DEFAULT_TOL_MM, no_insertion_advice
    from twin.scenario_fit import ScenarioFitWarning

    edges = scenario.regions.edges_mm
    bad, known = D.label_contradictions(results, edges, DEFAULT_TOL_MM)
    if not bad:
        return
    n = scenario.regions.n
    names = dict(zip(range(-n, n + 1), status_names(n), strict=True))
    shown = ", ".join(f"{D.series_name(i)} ({names[label]}, offset {offset:+.3f} mm, "
                      f"{'inserted' if inserted else 'not inserted'})"
                      for i, label, offset, inserted in bad[:NAMED_SERIES])
    lo, hi = (float(e) for e in edges)
    # (no stroke inserted at all, on edges that fit the geometry: the stroke's depth, as a
    # study's note says, `StudyStore.truth_note`)
    advice = (None if any(getattr(r, "inserted", None) for r in results)
              else no_insertion_advice(scenario))
    if advice:
        why = f"the dataset teaches those labels, and {advice}"
    else:
        why = (f"regions.edges_mm = [{lo:g}, {hi:g}] do not fit this geometry, and the dataset "
               "teaches those labels; measure them with `ffc-twin calibrate edges --write`")
    warnings.warn(f"{len(bad)} of {known} series farther than {DEFAULT_TOL_MM:g} mm from the "
                  "edges have a label the physics contradicts (M but not inserted, or inserted "
                  f"outside M; offsets.csv's `inserted` column), e.g. {shown}"
                  f"{', ...' if len(bad) > NAMED_SERIES else ''}: {why}",
                  ScenarioFitWarning, stacklevel=2)


def _warn_no_contact(scenario, results) -> None:
    """Warn of series that saw no contact (`twin.dataset.no_contact_series`: the rule by which
    `simulate`'s perception and the rig's driver refuse a stroke, hardware.min_stroke_peak_counts,
    0 = off): rest noise, or nothing, under a region's label. Said where every series is so, or
    most of one label's (the dataset cannot teach that region), counted and a few named; they
    are written all the same (a dataset cut before contact by `sensor.max_samples` may be meant).
    A stray one is not said: about 0.6 % of the default surrogate's M strokes peak below the 30
    counts (3 of 500 at --seed 0), though every published stroke peaks at 55 or more."""
    import warnings

    from perception.evaluate import no_contact_tally, status_names, tally_text
    from twin import dataset as D
    from twin.scenario_fit import ScenarioFitWarning

    floor = scenario.hardware.min_stroke_peak_counts
    dead = D.no_contact_series(results, floor)
    n = scenario.regions.n
    tally, most = no_contact_tally([label for _, label, _ in dead], [r[1] for r in results], n)
    if not most:
        return
    names = dict(zip(range(-n, n + 1), status_names(n), strict=True))
    shown = ", ".join(f"{D.series_name(i)} ({names[label]}, peak {peak:.1f})"
                      for i, label, peak in dead[:NAMED_SERIES])
    which = (f"every one of the {len(results)} series" if len(dead) == len(results) else
             f"{len(dead)} of {len(results)} series (" + tally_text(tally, most, n) + ")")
    warnings.warn(f"{which} saw no contact: their largest |counts| stays below "
                  f"hardware.min_stroke_peak_counts = {floor:g}, the rule by which `simulate` "
                  f"and the rig refuse a stroke; e.g. {shown}"
                  f"{', ...' if len(dead) > NAMED_SERIES else ''}. They are written with their "
                  "regions' labels, as rest noise: look at the scenario's sensor (gain, lsb, "
                  "saturation, sensor.randomization, max_samples), pad and ffc stiffness and the "
                  "stroke (sensor.surrogate; motion for --engine physics)",
                  ScenarioFitWarning, stacklevel=2)


def run(args) -> int:
    from pathlib import Path

    from twin import dataset as D
    from twin.cli_common import load_scenario_from_args

    if not 1 <= args.per_region <= MAX_PER_REGION:
        raise CliError(f"--per-region must be 1..{MAX_PER_REGION:,} (every series is held in "
                       f"memory until written), got {args.per_region}")
    from twin.parallel import MAX_WORKERS

    if not 1 <= args.workers <= MAX_WORKERS:
        raise CliError(f"--workers must be 1..{MAX_WORKERS}, got {args.workers}")
    scenario = load_scenario_from_args(args)
    seed = scenario.random_seed if args.seed is None else args.seed
    if seed < 0:
        raise CliError(f"--seed must be >= 0, got {seed}")
    out = Path(args.out)
    try:
        # Locked for the whole run (a second run into it is refused at once), and checked under
        # the lock, before any work (write_dataset checks again just before its swap).
        with D.output_lock(out):
            D.check_output(out, args.force)
            series = args.per_region * (2 * scenario.regions.n + 1)
            D.check_destinations(out, [D.series_name(i) for i in range(series)])
            return _generate(args, scenario, seed, out)
    except D.DatasetFolderError as e:
        raise CliError(str(e)) from None


def _generate(args, scenario, seed, out) -> int:
    import time

    import numpy as np

    from twin import dataset as D

    _check_size(scenario, args.engine, args.per_region)
    if args.engine == "physics":
        # Every randomised extreme must be a station the physics can build and run (a depth
        # scale of 4 was refused per series as `motion.insert_depth`, a field never set).
        from twin.scenario import ScenarioError
        from twin.scenario_fit import check_randomization_fit, check_servo_fit, scenario_source

        try:
            with scenario_source(args.scenario, args.scenario_name):
                check_servo_fit(scenario)
                check_randomization_fit(scenario)
        except ScenarioError as e:
            raise CliError(str(e)) from None
    _warn_misalignment_unused(scenario, args.engine)
    _warn_edges_fit(scenario, args.scenario, args.scenario_name)
    quiet = args.quiet or args.json
    t0 = time.perf_counter()

    def bar(it, total):
        return progress(it, total=total, desc="dataset", quiet=quiet)

    try:
        results = D.generate(scenario, args.per_region, seed, workers=args.workers,
                             engine=args.engine, progress=bar)
    except RuntimeError as e:
        raise CliError(str(e)) from None
    D.write_dataset(out, results, scenario, seed, args.engine, overwrite=args.force)
    wall = time.perf_counter() - t0
    lengths = np.array([len(r[3]) for r in results])
    _warn_stroke_fit(scenario, args.engine, lengths)
    _warn_no_contact(scenario, results)
    _warn_label_contradictions(scenario, results)
    workers = min(args.workers, len(results))  # the pool starts no more than there are series
    n = scenario.regions.n
    counts = {lab: sum(1 for r in results if r[1] == lab) for lab in range(-n, n + 1)}
    summary = {"out": str(out), "series": len(results), "per_region": counts, "seed": seed,
               "engine": args.engine, "workers": workers,
               "length_min": int(lengths.min()), "length_max": int(lengths.max()),
               "wall_s": round(wall, 3)}
    if not args.json:
        print(f"wrote {len(results)} series ({args.per_region} per region, labels {-n}..{n}) "
              f"to {out} in {wall:.1f} s; lengths {lengths.min()}–{lengths.max()} samples; "
              f"engine {args.engine}, seed {seed}, {workers} worker(s)")
    else:
        emit_json(summary)
    return 0
