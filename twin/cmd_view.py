"""`ffc-twin view`: serve the twin live in meshcat at a printed http://127.0.0.1:PORT.

By default it runs closed-loop episodes (Algorithm 1) in real time with the belief bars, ghost
FFCs, overlay text and tactile traces of `twin.meshcat_viz`, and the operator controls in the
meshcat panel: "Run next iteration" (with `--step`, each stroke but an episode's last waits for
it; after an episode, it starts the next one), "Stop", and the γ_target slider (applied from the next episode; the red
line in the bars moves at once). `--station-only` serves the idle station instead (no perception
model needed). It runs until Ctrl-C, the Stop button, or `--duration S` seconds of wall clock.
No display is needed: the server only serves the page. `--record FILE.html` writes the last
episode as a self-contained replay.
"""

import math
import sys
import time

from twin.cli_common import (
    CliError,
    add_json_argument,
    add_scenario_arguments,
    emit_json,
    host_type,
    interrupts_held,
    load_scenario_from_args,
    note_offset_beyond_regions,
    out_file_type,
    seed_type,
)

POLL_S = 0.05  # wall seconds between looks at the controls while paused
DEFAULT_VARIANT = "with_memory"


def add_arguments(parser):
    # Measured: 25 episodes at --realtime 0, +3.1 MB of resident memory each after the third.
    parser.epilog = (
        "Memory: each episode builds a new diagram (its sensor seed and γ_target are fixed when "
        "it is built), and pydrake never frees a diagram holding Python systems (Drake issue "
        "#22515): the process grows by about 3 MB an episode, some 300 MB over 100. Restart "
        "`view` for a long session; `study` recycles its workers and does not grow.")
    add_scenario_arguments(parser)
    parser.add_argument("--offset", type=float, default=0.0, metavar="MM",
                        help="initial lateral offset of the FFC (mm, + = right = world +x)")
    parser.add_argument("--seed", type=seed_type, default=None,
                        help="sensor-noise seed of the first episode (default: random_seed); "
                             "each further episode uses the next one")
    # default None: a --variant given with --station-only (no controller) is refused
    parser.add_argument("--variant", default=None,
                        help=f"controller variant: {DEFAULT_VARIANT} (default), without_memory, "
                             "or a policy of reliability.memory.POLICIES (not with "
                             "--station-only)")
    parser.add_argument("--host", default="127.0.0.1", type=host_type,
                        help="address to serve on (default 127.0.0.1; a non-loopback address "
                             "needs --allow-remote: the page drives the twin)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="serve on a non-loopback --host (every interface for 0.0.0.0)")
    parser.add_argument("--port", type=int, default=None,
                        help="meshcat port (default: first free from 7000; 0 = any free "
                             "port, the one taken is printed); a busy one moves to the next "
                             "free port, and says so")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds of wall clock (default: until Ctrl-C/Stop)")
    parser.add_argument("--realtime", type=float, default=1.0, metavar="RATE",
                        help="target real-time rate (default 1; 0 = as fast as possible, else at "
                             "least 0.01)")
    parser.add_argument("--step", action="store_true",
                        help="pause after each stroke but an episode's last until 'Run next "
                             "iteration' is clicked (the button in the meshcat page's controls, "
                             "or the N key; Q or 'Stop' ends); not with --station-only")
    parser.add_argument("--station-only", action="store_true",
                        help="serve the idle station, no controller (no perception model needed)")
    parser.add_argument("--no-ghosts", action="store_true", help="no ghost FFCs")
    parser.add_argument("--record", metavar="FILE.html", default=None, type=out_file_type,
                        help="write the last episode as a self-contained HTML replay")
    add_json_argument(parser)


def _check_args(args, scenario) -> list[str]:
    """Refuse bad options (CliError) before meshcat starts; the notes for the --json line."""
    from twin.hil_emulator import EmulatorError, check_bind_address

    try:
        check_bind_address(args.host, args.allow_remote)
    except EmulatorError as e:
        raise CliError(f"--host: {str(e).replace('hardware.allow_remote / ', '')}") from None
    if not math.isfinite(args.offset) or abs(args.offset) > scenario.arm.max_lateral_mm:
        raise CliError(f"--offset {args.offset}: must be a finite number of mm within "
                       f"±{scenario.arm.max_lateral_mm} (arm.max_lateral_mm)")
    notes = [] if args.station_only else \
        [n for n in [note_offset_beyond_regions(scenario, args.offset)] if n]
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise CliError(f"--duration {args.duration}: must be a number of seconds > 0")
    from twin.hardware_config import MIN_REALTIME_RATE

    # (a tiny positive rate made Drake's pacing sleep in C++ for hours, deaf to SIGTERM)
    if not (math.isfinite(args.realtime)
            and (args.realtime == 0 or args.realtime >= MIN_REALTIME_RATE)):
        raise CliError(f"--realtime {args.realtime}: must be 0 (as fast as possible) or at "
                       f"least {MIN_REALTIME_RATE:g}")
    if args.port is not None and not (args.port == 0 or 1024 <= args.port <= 65535):
        raise CliError(f"--port {args.port}: must be 0 or 1024..65535")
    if args.record is not None:
        from twin.meshcat_replay import check_html_path

        try:
            check_html_path(args.record)
        except (ValueError, OSError) as e:
            raise CliError(f"--record: {e}") from None
    if args.variant is not None:
        from twin.episode import _check_variant

        try:
            _check_variant(args.variant)
        except ValueError as e:
            raise CliError(f"--variant: {e}") from None
        if args.station_only:
            raise CliError(f"--variant {args.variant}: --station-only serves the idle station, "
                           "with no controller to run a variant: drop one of them")
    if args.step and args.station_only:
        raise CliError("--step: --station-only serves the idle station, which runs no strokes "
                       "to pause after: drop one of them")
    return notes


def _variant(args) -> str:
    return DEFAULT_VARIANT if args.variant is None else args.variant


def _wait_after_stroke(step: bool, iteration: int, seen: int, last: bool) -> bool:
    """--step: pause for a click once a new stroke was processed (`iteration` > `seen`), unless
    it was the episode's last (`last`: memory.stop, or the cap of memory.max_iterations
    strokes): the episode then only ascends to its end (controller.done), so a click would run
    no stroke; the between-episodes prompt follows instead."""
    return bool(step) and iteration > seen and not last


class _Session:
    """Wall-clock budget, Stop button and Ctrl-C, checked between simulation chunks."""

    def __init__(self, duration, controls, on_wait=None):
        self.on_wait = on_wait  # called while paused (tests click the buttons from it)
        self.t0 = time.monotonic()
        self.duration = duration
        self.controls = controls
        self.reason = ""
        self.late = []  # SIGINT/SIGTERM that came once the session was ending (signal numbers)

    def interrupted(self, e: KeyboardInterrupt) -> None:
        """A Ctrl-C / SIGTERM: the session's end, or, once it is ending, a late signal."""
        import signal

        if self.reason:
            self.late.append(signal.SIGTERM if _interrupt_reason(e) == "SIGTERM" else
                             signal.SIGINT)
        else:
            self.reason = _interrupt_reason(e)

    def over(self) -> bool:
        if self.reason:
            return True
        if self.duration is not None and time.monotonic() - self.t0 >= self.duration:
            self.reason = f"--duration {self.duration:g} s reached"
        elif self.controls.stop_requested():
            self.reason = "Stop clicked"
        return bool(self.reason)

    def wait_for_click(self, clicks_seen: int) -> bool:
        """Block until 'Run next iteration' was clicked more than `clicks_seen` times."""
        while True:
            if self.on_wait is not None:
                self.on_wait()
            if self.over():
                return False
            if self.controls.next_clicks() > clicks_seen:
                return True
            time.sleep(POLL_S)


def _interrupt_reason(e: KeyboardInterrupt) -> str:
    """The session's stop reason for a KeyboardInterrupt: SIGTERM (twin.cli.Terminated) or
    Ctrl-C. By its `signum`, not its class: run as `python -m twin.cli`, the raised class is
    `__main__.Terminated`, another class than twin.cli's."""
    import signal

    return "SIGTERM" if getattr(e, "signum", None) == signal.SIGTERM else "Ctrl-C"


def _build(scenario, args, meshcat, seed, classifier=None):
    """(diagram, done_fn, iteration_fn, last_fn, outcome_fn) of one episode, or of the idle
    station (whose outcome_fn gives None). last_fn: the latest stroke ends the episode (the
    policy stopped, or it was the memory.max_iterations-th)."""
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from twin import ports
    from twin.meshcat_viz import AddEpisodeVisualization

    if args.station_only:
        from twin.station import MakeStation

        builder = DiagramBuilder()
        station = builder.AddNamedSystem("station", MakeStation(
            scenario, offset_mm=args.offset, seed=seed, meshcat=meshcat))
        idle = builder.AddSystem(ConstantVectorSource([0.0, 0.0]))
        builder.Connect(idle.get_output_port(), station.GetInputPort(ports.ARM_CYCLE_COMMAND))
        AddEpisodeVisualization(builder, scenario, meshcat, sources=[station])
        diagram = builder.Build()
        return (diagram, (lambda root: False), (lambda root: 0), (lambda root: False),
                (lambda root: None))
    from twin.controller import CONTROLLER_DONE
    from twin.episode import BuildEpisodeDiagram, episode_record

    ep = BuildEpisodeDiagram(scenario, args.offset, seed, _variant(args), meshcat=meshcat,
                             classifier=classifier)
    done_port = ep.controller.GetOutputPort(CONTROLLER_DONE)
    it_port = ep.controller.GetOutputPort("memory.iteration")
    stop_port = ep.controller.GetOutputPort("memory.stop")

    def done(root):
        return done_port.Eval(ep.controller.GetMyContextFromRoot(root))[0] > 0.5

    def iteration(root):
        return int(it_port.Eval(ep.controller.GetMyContextFromRoot(root))[0])

    def last(root):
        ctx = ep.controller.GetMyContextFromRoot(root)
        return (stop_port.Eval(ctx)[0] > 0.5
                or it_port.Eval(ctx)[0] >= scenario.memory.max_iterations)

    def outcome(root):
        record = episode_record(ep, root, scenario, args.offset, seed, _variant(args))
        return f"{record.outcome}: {record.fault}" if record.fault else record.outcome

    return ep.diagram, done, iteration, last, outcome


def serve(scenario, args, meshcat, controls, classifier=None, out=None, on_wait=None):
    """Run episodes (or the idle station) live in `meshcat` until the session ends.

    Returns (episodes, session, recorder): one dict per episode, the _Session (its `reason`
    says why it ended) and the last Recorder (None without `args.record`). `classifier`
    replaces the scenario's perception model and `on_wait()` runs while paused for a click
    (both for tests; Meshcat must be driven from this thread).
    """
    import dataclasses as dc

    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

    from twin.episode import SIM_FAULTS, sim_fault
    from twin.meshcat_replay import Recorder
    from twin.meshcat_viz import GHOSTS

    out = out or sys.stdout
    seed = scenario.random_seed if args.seed is None else args.seed
    session = _Session(args.duration, controls, on_wait)
    episodes = []
    clicks = controls.next_clicks()
    recorder = None
    try:
        while not session.over():
            gamma = controls.gamma_target()
            s = dc.replace(scenario, memory=dc.replace(scenario.memory, gamma_target=gamma))
            try:
                diagram, done, iteration, last, outcome = _build(s, args, meshcat, seed,
                                                                 classifier)
            except Exception as e:  # the perception model, an impossible offset, ...
                from perception.model import ModelError

                if isinstance(e, ModelError):
                    raise CliError(f"perception model: {e} (or use --station-only)") from None
                raise
            simulator = Simulator(diagram)
            ApplySimulatorConfig(s.simulator_config, simulator)
            simulator.set_target_realtime_rate(args.realtime)
            recorder = Recorder(meshcat, diagram) if args.record else None
            if recorder is not None:
                recorder.start()
            simulator.Initialize()
            if args.no_ghosts:
                meshcat.SetProperty(GHOSTS, "visible", False, 0.0)
            root = simulator.get_mutable_context()
            t0 = root.get_time()  # simulator_config.start_time: "s sim" counts from it
            seen = 0
            chunk = s.visualization.publish_period
            belief = diagram.GetSubsystemByName("meshcat_belief")
            shown_gamma = gamma
            fault = ""
            try:
                while not session.over() and not done(root):
                    if controls.gamma_target() != shown_gamma:  # the red line follows the slider
                        shown_gamma = controls.gamma_target()
                        belief.set_gamma_target(root.get_time(), shown_gamma)
                    if _wait_after_stroke(args.step, iteration(root), seen, last(root)):
                        seen = iteration(root)
                        print(f"  iteration {seen - 1} done; click 'Run next iteration'",
                              file=out, flush=True)
                        if not session.wait_for_click(clicks):
                            break
                        clicks = controls.next_clicks()
                    try:
                        simulator.AdvanceTo(root.get_time() + chunk)
                    except SIM_FAULTS as e:  # (as `simulate`: the episode ends, its results stay)
                        fault = sim_fault(e, root.get_time())
                        break
            except KeyboardInterrupt as e:
                # Ctrl-C / SIGTERM mid-episode ends it as Stop does: the episode is still listed,
                # printed and published below (else the replay had no animation, the JSON no
                # episode), and the session then ends.
                session.interrupted(e)
            # A signal while the episode is listed and published comes after it (a second
            # Ctrl-C here once lost the episode from the JSON and cut its animation short).
            with interrupts_held():
                finished = done(root)
                result = f"fault: {fault}" if fault else outcome(root) if finished else None
                episodes.append({"seed": seed, "gamma_target": gamma,
                                 "finished": bool(finished),
                                 # (to 1 ns: 0.059, not 0.059000000000000004)
                                 "sim_time": round(root.get_time() - t0, 9),
                                 "iterations": iteration(root), "outcome": result})
                if args.station_only:
                    print(f"  idle station served for {root.get_time() - t0:.2f} s sim",
                          file=out, flush=True)
                else:
                    ended = "finished" if finished else "faulted" if fault else "interrupted"
                    print(f"  episode {len(episodes)}: {ended} after {iteration(root)} "
                          "iteration(s)" + (f" ({result})" if result else "")
                          + f", {root.get_time() - t0:.2f} s sim", file=out, flush=True)
                if recorder is not None:
                    recorder.publish()
            if not finished or args.station_only:
                break
            print("  click 'Run next iteration' for another episode (γ_target from the "
                  "slider), Stop to end", file=out, flush=True)
            if not session.wait_for_click(clicks):
                break
            clicks = controls.next_clicks()
            seed += 1
        if not session.reason:
            session.over()
    except KeyboardInterrupt as e:  # while building an episode or waiting between two
        session.interrupted(e)
    return episodes, session, recorder


def run(args) -> int:
    import signal

    from twin.episode import episode_signals
    from twin.meshcat_replay import save_replay
    from twin.meshcat_viz import OperatorControls, StartMeshcat, listens_on_all_interfaces
    from twin.scenario_fit import scenario_source

    scenario = load_scenario_from_args(args)
    notes = _check_args(args, scenario)
    try:
        meshcat = StartMeshcat(host=args.host, port=args.port, stream=sys.stdout)
    except (RuntimeError, ValueError) as e:
        # StartMeshcat's own errors name meshcat, the host and the ports tried; Drake's do not.
        what = str(e)
        if not what.startswith("meshcat: "):
            what = f"meshcat on --host {args.host} --port {args.port or 'auto'}: {what}"
        raise CliError(what) from None
    url = meshcat.web_url()
    print(f"meshcat: serving the twin at {url} (Ctrl-C to stop)", flush=True)
    if listens_on_all_interfaces(args.host):
        print(f"meshcat: listening on all interfaces (--host {args.host}): from another "
              f"machine, open port {meshcat.port()} at this machine's address", flush=True)
    controls = OperatorControls(meshcat, scenario.memory.gamma_target)
    with scenario_source(args.scenario, args.scenario_name):  # (its fit warnings name the file)
        episodes, session, recorder = serve(scenario, args, meshcat, controls)
    # The session has ended: a Ctrl-C or SIGTERM from now on (a second press, a supervisor's
    # SIGTERM after it) is noted, not raised, until the replay and the --json line are out
    # (one raised from the replay's write lost both, with nothing said).
    with episode_signals() as guard:
        guard.record_only()
        saved = True
        if args.record and recorder is not None:
            saved = save_replay(meshcat, args.record, sys.stdout)
        elif args.record:
            # Stopped before the first episode was built: nothing was recorded, and a file
            # already at that path is another session's (it stays as it was).
            print(f"meshcat: no replay written to {args.record}: stopped before an episode was "
                  "shown", file=sys.stderr, flush=True)
            saved = False
        print(f"meshcat: stopped ({session.reason or 'done'})", flush=True)
        controls.remove()
        if args.json:  # (with the signals noted up to now)
            late = list(getattr(session, "late", [])) + guard.late
            said = notes + [_late_note(s, session.reason) for s in dict.fromkeys(late)]
            emit_json({"url": url, "port": meshcat.port(), "stopped": session.reason or "done",
                       "episodes": episodes, "record": args.record if saved else None}
                      | ({"notes": said} if said else {}))
    late = list(getattr(session, "late", [])) + guard.late
    for signum in dict.fromkeys(late):
        print(f"note: {_late_note(signum, session.reason)}", file=sys.stderr, flush=True)
    # Ctrl-C is how a viewer session normally ends (like Stop or --duration: 0, its replay and
    # JSON written), a second one too; stopped from outside by SIGTERM, first or late, it exits
    # 143 (= 128 + SIGTERM) as every command does, the replay and JSON written all the same.
    faulted = any(str(e["outcome"] or "").startswith("fault") for e in episodes)
    terminated = session.reason == "SIGTERM" or signal.SIGTERM in late
    return 143 if terminated else 0 if saved and not faulted else 1


def _late_note(signum: int, reason: str) -> str:
    """What a SIGINT/SIGTERM that came while the session was ending did: nothing but wait."""
    import signal

    what = "SIGTERM" if signum == signal.SIGTERM else "Ctrl-C"
    return (f"{what} while the session was ending ({reason or 'done'}): noted; the replay and "
            "--json line are written all the same" + (", exit 143" if what == "SIGTERM" else ""))
