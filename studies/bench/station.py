"""Benchmark of the simulated station: real-time factor of one full insertion cycle.

`ffc-twin bench station [-- --repeats N --step S]`. For the link-chain and the rigid-strip FFC
(hydroelastic contact), aligned and 1 mm misaligned, it times one complete cycle
(translate/settle, descent, dwell, ascent, settle: `twin.primitive.cycle_times`) at the
scenario's plant step on one thread, excluding the diagram build, and reports the best of
`--repeats` runs. The scenario is `--scenario` (default: the packaged default.yaml) under
`--scenario-name`, its `simulator_config` applied as `run_cycle` applies it (a
`target_realtime_rate` paces the figures too):
- `rtf_*`: simulated s / wall s;
- `cpu_rtf_*`: simulated s / process CPU s (less sensitive to other load on the machine);
- `build_s_*`: building the station diagram (s), which `run_cycle` also pays per stroke.
Prints figures; asserts nothing. A cycle that diverges, does not complete, faults the arm or
never publishes its stroke is an error, as in `run_cycle` (`twin.station.check_cycle_status`,
then, untimed, `await_stroke`): its figures would time a stroke that never happened. Cycles
whose plant steps would take over an hour of wall time are warned of before any timing, as
`simulate` warns of a slow episode.
"""

import time

from studies.bench import bench_parser, run_as_script
from twin.cli_common import CliError, add_scenario_arguments, positive_int


def _span(scenario) -> float:
    """Sim seconds one timed cycle runs (`run_cycle`'s span of an aligned cycle)."""
    from twin.station import cycle_span

    return cycle_span(scenario, 0.0)


def _one(scenario, offset_mm):
    """(rtf, cpu_rtf, build s, inserted) of one cycle at `offset_mm`; StationError, as
    `run_cycle` raises it, for a cycle that diverged, did not complete or faulted (the arm
    stops where it is, and its figures timed a stroke that never happened)."""
    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

    from twin import ports
    from twin.station import MakeStation, StationError, await_stroke, check_cycle_status

    t0 = time.perf_counter()
    station = MakeStation(scenario, offset_mm=offset_mm)
    build = time.perf_counter() - t0
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.0])
    sim = Simulator(station, ctx)
    # As `run_cycle` runs a stroke: without the scenario's simulator_config the bench timed
    # another integrator, pacing and start time than the twin runs.
    ApplySimulatorConfig(scenario.simulator_config, sim)
    sim.Initialize()
    # From the clock's start (simulator_config.start_time), as `run_cycle` times the cycle.
    span = _span(scenario)
    t_end = ctx.get_time() + span
    w0, c0 = time.perf_counter(), time.process_time()
    try:
        sim.AdvanceTo(t_end)
    except RuntimeError as e:  # (the divergence guard: time and place, as run_cycle says it)
        raise StationError(f"offset_mm={offset_mm}: {e}") from None
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    # After the timing (an Eval is no part of the cycle), the checks run_cycle makes.
    check_cycle_status(station, ctx, t_end, scenario, offset_mm)
    try:  # (its stroke, published up to a sample period after the completion: twin.ports)
        await_stroke(sim, station, ctx, 1, scenario)
    except StationError:
        raise
    except RuntimeError as e:
        raise StationError(f"offset_mm={offset_mm}: {e}") from None
    inserted = station.GetOutputPort(ports.TRUTH_INSERTED).Eval(ctx)[0]
    return span / wall, span / cpu, build, int(inserted)


def _warn_if_slow(scenarios, repeats: int, step_given: bool) -> None:
    """Warn (ScenarioFitWarning, as `simulate` warns of a slow episode: twin.scenario_fit's
    `slow_run`) before timing cycles that would run for hours: 2 offsets × `repeats` cycles
    of each scenario (a 1e-9 s step: ~540 h at the default --repeats 2)."""
    import warnings

    from twin.scenario_fit import ScenarioFitWarning, slow_run

    dt = scenarios[0].plant_config.time_step  # (one step for both models: --step or the file)
    cycles = 2 * repeats * len(scenarios)
    sim_s = sum(2 * repeats * _span(sc) for sc in scenarios)
    slow = slow_run(sim_s, dt)
    if slow is not None:
        where = "--step" if step_given else "the scenario's plant_config.time_step"
        warnings.warn(f"bench station: {cycles} cycles ({len(scenarios)} FFC models × 2 offsets "
                      f"× --repeats {repeats}) run {sim_s:.4g} s of sim time ({where}) {slow}",
                      ScenarioFitWarning, stacklevel=2)


def main(argv, prog=None) -> dict:
    parser = bench_parser("station", prog, description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=positive_int, default=2,
                        help="cycles timed per FFC model and offset, the best kept (default 2)")
    parser.add_argument("--step", type=float, default=None,
                        help="plant time step (s) (default: the scenario's "
                             "plant_config.time_step)")
    add_scenario_arguments(parser)
    args = parser.parse_args(argv)
    from twin.scenario import LoadScenario, ScenarioError, default_scenario_file

    # Named explicitly: with the bench's own `data=` text and no file, LoadScenario reads no
    # file at all (the dataclass defaults, not default.yaml) and looks --scenario-name up in
    # that text.
    filename = args.scenario if args.scenario is not None else default_scenario_file()

    scenarios = {}
    for model in ("chain", "strip"):
        data = f"ffc: {{model: {model}}}"
        if args.step is not None:  # (0 included: the scenario check refuses it, named)
            data += f"\nplant_config: {{time_step: {args.step!r}}}"
        try:
            scenarios[model] = LoadScenario(filename=filename, scenario_name=args.scenario_name,
                                            data=data)
        except ScenarioError as e:
            if args.step is None:
                raise
            # Which of the two it is: the scenario as it is, or the step given for it.
            LoadScenario(filename=filename, scenario_name=args.scenario_name,
                         data=f"ffc: {{model: {model}}}")
            parser.error(f"--step {args.step:g}: the scenario refuses it as its "
                         f"plant_config.time_step ({e})")
    from twin.scenario_fit import check_servo_fit

    for s in scenarios.values():  # (the file and line, before any cycle)
        check_servo_fit(s, filename, args.scenario_name)
    # Both loaded before any timing: the estimate covers every cycle the bench will run.
    _warn_if_slow(list(scenarios.values()), max(1, args.repeats), args.step is not None)

    from twin.station import StationError

    figures = {}
    for model, scenario in scenarios.items():
        rate = scenario.simulator_config.target_realtime_rate
        pace = f"; paced at {rate}x by simulator_config" if rate > 0 else ""
        for label, offset in (("aligned", 0.0), ("misaligned", 1.0)):
            best = None
            for _ in range(max(1, args.repeats)):
                try:
                    r = _one(scenario, offset)
                except StationError as e:
                    # (one error line, nonzero exit: a faulted cycle has no figures to report)
                    raise CliError(f"bench station: the {model} FFC's {label} cycle (time_step "
                                   f"{scenario.plant_config.time_step:g} s): {e}") from None
                best = r if best is None or r[0] > best[0] else best
            rtf, cpu_rtf, build, inserted = best
            key = f"{model}_{label}"
            figures[f"rtf_{key}"] = round(rtf, 2)
            figures[f"cpu_rtf_{key}"] = round(cpu_rtf, 2)
            figures[f"build_s_{key}"] = round(build, 3)
            figures[f"inserted_{key}"] = inserted
            print(f"{key:18s} rtf {rtf:6.2f}x  cpu_rtf {cpu_rtf:6.2f}x  build {build:.3f} s  "
                  f"inserted {inserted}  (time_step {scenario.plant_config.time_step} s{pace})",
                  flush=True)
    figures["time_step"] = scenario.plant_config.time_step
    figures["target_realtime_rate"] = scenario.simulator_config.target_realtime_rate
    return figures


if __name__ == "__main__":
    run_as_script("station", main)
