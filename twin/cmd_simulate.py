"""`ffc-twin simulate`: one closed-loop episode (Algorithm 1) in the twin, its iteration table and
outcome (the study's per-test tables S2-S5)."""

import sys

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_scenario_arguments,
    emit_json,
    load_scenario_from_args,
    note_offset_beyond_regions,
    out_file_type,
    seed_type,
)

STUDY_COUNTS_WORDS = "the study's published Table 2 counts"


def add_arguments(parser):
    add_scenario_arguments(parser)
    parser.add_argument("--offset", type=float, required=True, metavar="MM",
                        help="initial lateral offset of the FFC from the slot centre (mm, + = "
                             "right = world +x)")
    parser.add_argument("--seed", type=seed_type, default=None,
                        help="sensor-noise seed (default: the scenario's random_seed)")
    parser.add_argument("--variant", default=None, metavar="POLICY",
                        help="controller variant, as `study --variants` names them: with_memory "
                             "(default, the study's memory module), without_memory (its "
                             "baseline), bayes_stop (Bayes-optimal stop rule)")
    parser.add_argument("--no-memory", action="store_true",
                        help="the study's baseline (= --variant without_memory): act on the raw "
                             "perception (u = -z), stop at the first z = 0")
    parser.add_argument("--meshcat", action="store_true",
                        help="show the episode in meshcat on 127.0.0.1 (recorded; replayable); "
                             "at a terminal (stdin and stderr) the viewer stays up until Enter")
    parser.add_argument("--record", "--meshcat-html", dest="meshcat_html", metavar="FILE.html",
                        default=None, type=out_file_type,
                        help="save the episode as a self-contained HTML replay (implies --meshcat)")
    add_json_argument(parser)


def run(args) -> int:
    import dataclasses as dc
    import math

    scenario = load_scenario_from_args(args)
    if not math.isfinite(args.offset):
        raise CliError(f"--offset {args.offset}: must be a finite number of mm")
    limit = scenario.arm.max_lateral_mm
    if abs(args.offset) > limit:
        raise CliError(f"--offset {args.offset} mm is outside the lateral workspace "
                       f"±{limit} mm (arm.max_lateral_mm)")
    notes = [n for n in [note_offset_beyond_regions(scenario, args.offset)] if n]
    seed = scenario.random_seed if args.seed is None else args.seed
    from reliability.memory import POLICIES

    if args.variant is not None and args.variant not in POLICIES:
        raise CliError(f"--variant {args.variant!r}: must be one of {', '.join(POLICIES)}")
    if args.no_memory and args.variant not in (None, "without_memory"):
        raise CliError(f"--no-memory is --variant without_memory: not with --variant "
                       f"{args.variant}")
    variant = args.variant or ("without_memory" if args.no_memory else "with_memory")
    no_memory = variant == "without_memory"
    meshcat = None
    if args.meshcat or args.meshcat_html:
        from twin.meshcat_replay import check_html_path
        from twin.meshcat_viz import StartMeshcat

        if args.meshcat_html:
            try:
                check_html_path(args.meshcat_html)
            except (ValueError, OSError) as e:
                raise CliError(f"--record: {e}") from None
        meshcat = StartMeshcat(host="127.0.0.1")  # loopback; a busy port moves on, and says so
        print(f"meshcat: {meshcat.web_url()}", file=sys.stderr)
    from perception.model import ModelError, weights_fingerprint
    from perception.selection import model_dir_for, model_matrix
    from twin.episode import format_iteration_table, run_episode
    from twin.provenance import scenario_record, versions
    from twin.scenario_fit import scenario_source

    # {file, name, sha256} of the scenario loaded, read before the episode (training.json
    # records a model's the same way)
    scenario_made = scenario_record(args.scenario, args.scenario_name)
    try:
        # What perceives and what the memory believes, as the controller picks them
        # (`perception.selection.perception_for`): said, so a user's model is seen to be used.
        model = model_dir_for(scenario, "twin")
        counts = scenario.memory.counts_file or str(model_matrix(model)[0] or "")
        # (the controller's scenario-fit warnings and errors name the file and scenario)
        with scenario_source(args.scenario, args.scenario_name):
            record = run_episode(scenario, args.offset, seed, variant, meshcat=meshcat)
    except ModelError as e:
        raise CliError(f"perception model: {e}") from e
    print(format_iteration_table(record))
    note = _note_truth_disagreements(scenario, record)
    if note:
        notes.append(note)
    # (without_memory acts on the raw perception: no belief, no p(z|s))
    alpha = scenario.memory.alpha
    print(f"perception: {model}; memory p(z|s): "
          + ("not used (without_memory)" if no_memory else (counts or STUDY_COUNTS_WORDS)
             + (f", smoothed by memory.alpha = {alpha:g}" if alpha > 0 else "")))
    saved = True
    if meshcat is not None and args.meshcat_html:
        from twin.meshcat_replay import save_replay

        saved = save_replay(meshcat, args.meshcat_html)
    if args.json:  # (the notes printed on stderr travel with the record)
        emit_json(dc.asdict(record) | {"perception_model": model,
                                       "model_sha256": weights_fingerprint(model),
                                       "counts_file": None if no_memory else counts,
                                       "alpha": None if no_memory else alpha}
                  | {"scenario": scenario_made} | versions()
                  | ({"notes": notes} if notes else {}))
    if meshcat is not None and _at_a_terminal():
        # The viewer lives as long as this process: held until Enter. The prompt goes to
        # stderr (input() wrote it on stdout, after the --json line that must come last).
        print("meshcat: press Enter to exit ", end="", file=sys.stderr, flush=True)
        sys.stdin.readline()
    return 1 if record.outcome == "fault" or not saved else 0


def _at_a_terminal() -> bool:
    """Whether someone at a terminal sees the meshcat prompt and can answer it: stdin and
    stderr both terminals. Where stderr is not one (`2>/dev/null`, a log) the prompt is
    unseen and the command waited with no word; it ends at once instead (the replay saved,
    the viewer gone with the process)."""
    def tty(stream) -> bool:
        try:
            return stream is not None and stream.isatty()
        except (ValueError, OSError):  # (a closed stream)
            return False

    return tty(sys.stdin) and tty(sys.stderr)


def _note_truth_disagreements(scenario, record) -> str:
    """Say (stderr) when the episode's strokes contradict their labels, as a physics study does
    (`study`'s note, by the same check: `StudyStore.truth_note`): the outcome is
    classified by the label (`reliability.records.classify_outcome`: a stop where truth.status
    is M is correct), which regions.edges_mm give, not by whether the stroke inserted. Where no
    stroke inserted at all, on edges that fit the geometry, the note names motion.insert_depth
    (with its and inserted_depth's values), not the edges. Returns
    the note ("" when none), for the --json record's `notes`."""
    from pathlib import Path

    from studies.store import StudyStore
    from twin.edges import DEFAULT_TOL_MM

    # The study's check and note read its store: this one episode in a throwaway in-memory one.
    store = StudyStore(Path(":memory:"))
    try:
        store.write_unit(0, record.variant, [0], [record], 0.0)
        note = store.truth_note(scenario.regions.edges_mm, DEFAULT_TOL_MM, record.outcome,
                                scenario=scenario)
    finally:
        store.close()
    if not note:
        return ""
    print(f"note: {note}", file=sys.stderr)
    return note
