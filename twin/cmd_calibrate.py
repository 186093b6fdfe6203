"""`ffc-twin calibrate edges|fit`: twin calibration.

- `edges`: find the insertable region M = [P_L, P_R] by bisection in the twin (twin/edges.py),
  print it and, with `--write FILE`, set `regions.edges_mm` of `--scenario-name` in FILE. The
  scenario measured is `--scenario`'s; without `--scenario`, FILE's own where FILE holds that
  scenario (it once measured the packaged default, writing its edges into FILE), else the
  packaged default; the output names it. The edges it prints, writes and gives in --json
  `edges_mm` are the final brackets' midpoints (each within tol/2 of the true edge; the
  packaged regions.edges_mm were made so); `brackets_mm` keeps each bracket's [inserted,
  blocked] ends. Edges further off the geometric capture range than the controllers' warning
  allows (twin.scenario_fit.edges_fit) are noted.
- `fit`: fit the sensor/contact model to real recordings (twin/calibrate_sensor.py).
"""

import sys

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_quiet_argument,
    add_scenario_arguments,
    emit_json,
    load_scenario_from_args,
    out_file_type,
)
from twin.edges import DEFAULT_SEARCH_MM, DEFAULT_TOL_MM, VERIFY_BEYOND_MM


def add_arguments(parser):
    modes = parser.add_subparsers(dest="calibrate_mode", metavar="MODE")
    modes.required = True
    edges = modes.add_parser(
        "edges", help="find P_L, P_R by bisection in the twin",
        description="Find the insertable region M = [P_L, P_R] (mm) by bisection on twin "
                    "insertion strokes, as the study did on the rig.")
    add_scenario_arguments(edges)
    edges.add_argument("--tol-mm", type=float, default=DEFAULT_TOL_MM,
                       help=f"bisection stops when the bracket is this narrow (mm, default "
                            f"{DEFAULT_TOL_MM:g}); each probe is one physics stroke (about 1 s "
                            "here): 3 + 2·ceil(log2(bracket / tol)) strokes in all, bracket "
                            "= half the capture range + --search-mm (19 at the defaults)")
    edges.add_argument("--search-mm", type=float, default=DEFAULT_SEARCH_MM,
                       help="blocked bracket: this far beyond the geometric edge (mm, default "
                            f"{DEFAULT_SEARCH_MM:g})")
    edges.add_argument("--verify-step-mm", type=float, default=0.0,
                       help="re-probe offsets from 0 to "
                            f"{VERIFY_BEYOND_MM:g} mm past each edge found at this step "
                            "(mm; 0 = off; those inside an edge's final bracket skipped) and "
                            "report the outcomes that disagree with M; at most half the "
                            f"geometric capture range + {VERIFY_BEYOND_MM:g} mm")
    edges.add_argument("--write", metavar="FILE", default=None, type=out_file_type,
                       help="set regions.edges_mm of --scenario-name in this scenario YAML to "
                            "the brackets' midpoints (the file is rewritten: its comments are "
                            "lost). Without --scenario the scenario measured is FILE's own "
                            "(--scenario-name in it) where FILE holds it, else the packaged "
                            "default; --scenario measures another (the output names which)")
    add_json_argument(edges)
    add_quiet_argument(edges)
    fit = modes.add_parser(
        "fit", help="fit the sensor/contact model to real recordings",
        description="Fit the sensor/contact model to real recordings. A converged fit writes "
                    "scenario.yaml beside its report (exit 0). One that does not converge "
                    "writes only fit_failed.json (its end point's values included) and exits 1: "
                    "stopped by --max-nfev, a cost not below the start, or a stall: a stop on "
                    "--tol (the cost or the step stopped changing) while one Jacobian step "
                    "along the gradient would still lower the cost by more than 1 %, i.e. the "
                    "optimiser's steps kept failing short of a minimum. The report gives the "
                    "stop, the first-order optimality, and the evaluation counts of the "
                    "winning start and of the whole run.")
    from twin import calibrate_sensor

    calibrate_sensor.add_arguments(fit)


def _run_edges(args) -> int:
    import math

    from twin.cli_common import same_file
    from twin.edges import (
        SearchRangeError,
        ToleranceError,
        edges_target,
        find_edges,
        target_scenario,
        verify_reach_mm,
        write_edges,
    )
    from twin.scenario import DEFAULT_SCENARIO_NAME
    from twin.scenario_fit import EDGES_TOLERANCE, edges_off_geometry

    if not (math.isfinite(args.tol_mm) and args.tol_mm > 0):
        raise CliError(f"--tol-mm must be > 0, got {args.tol_mm}")
    if not (math.isfinite(args.search_mm) and args.search_mm > 0):
        raise CliError(f"--search-mm must be > 0, got {args.search_mm}")
    if not (math.isfinite(args.verify_step_mm) and args.verify_step_mm >= 0):
        raise CliError(f"--verify-step-mm must be >= 0 (0 = no verification), got "
                       f"{args.verify_step_mm}")
    name = args.scenario_name or DEFAULT_SCENARIO_NAME
    scenario = None
    if args.write:  # before the strokes: a file that cannot take the edges fails first
        try:
            edges_target(args.write, args.scenario_name)
            if args.scenario is None:
                # The file's own scenario, which the edges are for (the packaged default's
                # were measured and written into it, with no word).
                scenario = target_scenario(args.write, args.scenario_name)
        except ValueError as e:
            raise CliError(f"--write: {e}") from None
    source = args.write if scenario is not None else args.scenario  # None: the packaged one
    if scenario is None:
        scenario = load_scenario_from_args(args)
    from twin.provenance import scenario_record

    # {file, name, sha256} of the scenario measured, as simulate's and hil run's --json give
    # it; read now, before the strokes (--write rewrites the file it may be)
    measured_record = scenario_record(source, args.scenario_name)
    measured = (f"the packaged default scenario `{name}`" if source is None
                else f"scenario `{name}` of {source}" + (" itself" if source == args.write
                                                          else ""))
    from twin.scenario import ScenarioError
    from twin.scenario_fit import check_servo_fit

    try:  # (the file and line of the scenario measured, before any stroke)
        check_servo_fit(scenario, source, args.scenario_name)
    except ScenarioError as e:
        raise CliError(str(e)) from None
    # An edge located more coarsely than a tenth of a region moves every status near it.
    coarsest = 0.1 * scenario.regions.width_mm
    if args.tol_mm > coarsest:
        raise CliError(f"--tol-mm {args.tol_mm}: locates the edges only to within "
                       f"{args.tol_mm} mm; at most {coarsest:g} mm (a tenth of regions.width_mm)")

    def progress(offset, inserted):
        if not args.quiet:
            print(f"  probe {offset:+.4f} mm: {'inserted' if inserted else 'blocked'}",
                  file=sys.stderr, flush=True)

    try:
        result = find_edges(scenario, tol_mm=args.tol_mm, search_mm=args.search_mm,
                            verify_step_mm=args.verify_step_mm, progress=progress)
    except SearchRangeError as e:
        raise CliError(f"--search-mm: {e}") from None
    except ToleranceError as e:
        raise CliError(f"--tol-mm: {e}") from None
    except RuntimeError as e:
        raise CliError(str(e)) from None
    edges = result.midpoints_mm
    p_l, p_r = edges
    (li, lb), (ri, rb) = result.brackets_mm
    print(f"P_L = {p_l:+.4f} mm, P_R = {p_r:+.4f} mm, width {p_r - p_l:.4f} mm "
          f"(geometric capture range {result.geometric_range_mm:.4f} mm; {result.probes} strokes;"
          f" the midpoints of the brackets [inserted, blocked] = [{li:+.4f}, {lb:+.4f}], "
          f"[{ri:+.4f}, {rb:+.4f}] mm, each at most {args.tol_mm:g} mm wide)")
    if args.verify_step_mm > 0 and result.verify_probes == 0:
        # (edges found inside the geometric ones: the scan is shorter than the check allowed)
        print(f"ffc-twin: warning: nothing verified: --verify-step-mm "
              f"{args.verify_step_mm:g} is longer than the scan to {VERIFY_BEYOND_MM:g} mm past "
              f"the edges found (±{verify_reach_mm(edges):.3f} mm); a smaller step verifies them",
              file=sys.stderr)
    elif args.verify_step_mm > 0:
        print(f"verified at {result.verify_probes} offsets (every {args.verify_step_mm:g} mm to "
              f"{VERIFY_BEYOND_MM:g} mm past each edge): "
              + ("monotonic" if not result.non_monotonic else "see the warning on stderr"))
    if result.non_monotonic:
        print(f"ffc-twin: warning: blocked inside M at {result.non_monotonic} mm (non-monotonic "
              "outcome)", file=sys.stderr)
    share, half = edges_off_geometry(scenario, edges)
    if share > EDGES_TOLERANCE:
        # (the controllers' and studies' warning, twin.scenario_fit.edges_fit, then says so too)
        print(f"note: these edges lie {100 * share:.1f} % of the half-width off ±{half:.3f} mm, "
              "half the geometric capture range (socket.clearance plus the chamfer lead-ins): "
              f"more than the {100 * EDGES_TOLERANCE:g} % past which loading them in a "
              "controller or study warns (chamfer or corner riding moves an edge; "
              "--verify-step-mm checks that the outcome is monotonic)")
    if args.write:
        try:
            what = write_edges(args.write, args.scenario_name, edges)
        except ValueError as e:  # the file changed during the strokes (checked before them)
            raise CliError(f"--write: {e}") from None
        where = {"updated": f"scenario `{name}`",
                 "new scenario": f"a new scenario `{name}` (the file had none of that name; pass "
                                 "--scenario-name to pick one)",
                 "new file": "a new file holding only regions.edges_mm (load it over the "
                             "scenario they were measured on, or --write into that file)"}[what]
        if args.scenario is not None and not same_file(args.scenario, args.write):
            where += f"; measured on {measured} (--scenario)"
        elif args.scenario is None:
            where += f"; measured on {measured}"
        print(f"wrote regions.edges_mm = [{p_l:.4f}, {p_r:.4f}] to {args.write}, {where}")
    if args.json:
        emit_json({"edges_mm": edges, "width_mm": p_r - p_l,
                   "geometric_range_mm": result.geometric_range_mm,
                   "off_geometry_share": share,
                   "brackets_mm": result.brackets_mm, "probes": result.probes,
                   "verify_probes": result.verify_probes,
                   "non_monotonic": result.non_monotonic,
                   # the scenario measured (file null: the packaged default.yaml)
                   "scenario": measured_record})
    return 0


def run(args) -> int:
    if args.calibrate_mode == "edges":
        return _run_edges(args)
    from twin import calibrate_sensor

    if args.seed is None:
        args.seed = load_scenario_from_args(args).random_seed

    return calibrate_sensor.run(args)
