"""Benchmark of the simulated station: real-time factor of one full insertion cycle.

`ffc-twin bench station [-- --repeats N --step S]`. For the link-chain and the rigid-strip FFC
(hydroelastic contact), aligned and 1 mm misaligned, it times one complete cycle
(translate/settle, descent, dwell, ascent, settle: `twin.primitive.cycle_times`) at the
scenario's plant step on one thread, excluding the diagram build, and reports the best of
`--repeats` runs:
- `rtf_*`: simulated s / wall s;
- `cpu_rtf_*`: simulated s / process CPU s (less sensitive to other load on the machine);
- `build_s_*`: building the station diagram (s), which `run_cycle` also pays per stroke.
Prints figures; asserts nothing.
"""

import argparse
import time

from twin.cli_common import positive_int


def _one(scenario, offset_mm):
    from pydrake.systems.analysis import Simulator

    from twin import ports
    from twin.station import MakeStation, cycle_duration

    t0 = time.perf_counter()
    station = MakeStation(scenario, offset_mm=offset_mm)
    build = time.perf_counter() - t0
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.0])
    sim = Simulator(station, ctx)
    sim.Initialize()
    m = scenario.motion
    t_end = cycle_duration(scenario, 0.0) + 2 * max(m.poll_period, m.monitor_period)
    w0, c0 = time.perf_counter(), time.process_time()
    sim.AdvanceTo(t_end)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    inserted = station.GetOutputPort(ports.TRUTH_INSERTED).Eval(ctx)[0]
    return t_end / wall, t_end / cpu, build, int(inserted)


def main(argv) -> dict:
    parser = argparse.ArgumentParser(prog="ffc-twin bench station")
    parser.add_argument("--repeats", type=positive_int, default=2)
    parser.add_argument("--step", type=float, default=None, help="plant time step (s)")
    parser.add_argument("--scenario", default=None)
    parser.add_argument("--scenario-name", default=None)
    args = parser.parse_args(argv)
    from twin.scenario import LoadScenario

    figures = {}
    for model in ("chain", "strip"):
        data = f"ffc: {{model: {model}}}"
        if args.step is not None:  # (0 included: the scenario check refuses it, named)
            data += f"\nplant_config: {{time_step: {args.step!r}}}"
        scenario = LoadScenario(filename=args.scenario, scenario_name=args.scenario_name,
                                data=data)
        for label, offset in (("aligned", 0.0), ("misaligned", 1.0)):
            best = None
            for _ in range(max(1, args.repeats)):
                r = _one(scenario, offset)
                best = r if best is None or r[0] > best[0] else best
            rtf, cpu_rtf, build, inserted = best
            key = f"{model}_{label}"
            figures[f"rtf_{key}"] = round(rtf, 2)
            figures[f"cpu_rtf_{key}"] = round(cpu_rtf, 2)
            figures[f"build_s_{key}"] = round(build, 3)
            figures[f"inserted_{key}"] = inserted
            print(f"{key:18s} rtf {rtf:6.2f}x  cpu_rtf {cpu_rtf:6.2f}x  build {build:.3f} s  "
                  f"inserted {inserted}  (time_step {scenario.plant_config.time_step} s)",
                  flush=True)
    figures["time_step"] = scenario.plant_config.time_step
    return figures
