"""`ffc-twin hil emulator` (serve the emulated rig) and `ffc-twin hil run` (one Algorithm 1
episode against real I/O or the emulator, same iteration table as `simulate`)."""

import json
import os
import re
import sys
import warnings
from pathlib import Path

from twin.cli_common import (
    SEED_MAX,
    CliError,
    add_json_argument,
    add_scenario_arguments,
    emit_json,
    finite_float,
    host_type,
    in_path_type,
    listen_port_type,
    load_scenario_from_args,
    nonnegative_float,
    out_file_type,
    pid_alive,
    port_type,
    positive_float,
    positive_int,
    seed_type,
)
from twin.hardware_config import FAULTS, MAX_EMULATOR_SAMPLE_RATE


def _emulator_rate(text: str) -> float:
    """argparse type of `hil emulator --rate`: a finite number in [0, MAX_EMULATOR_SAMPLE_RATE]
    Hz (1e8 Hz kept the emulator writing samples for seconds between two looks at its sockets
    and signals)."""
    import argparse

    value = nonnegative_float(text)
    if value > MAX_EMULATOR_SAMPLE_RATE:
        raise argparse.ArgumentTypeError(
            f"must be at most {MAX_EMULATOR_SAMPLE_RATE:g} Hz (the real sensor streams at 45 Hz; "
            f"0 = sensor.sample_rate), got {value:g}")
    return value


def _scenario_where(args, *fields: str) -> str:
    """`file:line (scenario `Name`)` where the command's scenario sets the first of `fields`
    (`twin.scenario_fit.scenario_where`)."""
    from twin.scenario_fit import scenario_where

    return scenario_where(getattr(args, "scenario", None), getattr(args, "scenario_name", None),
                          *fields)


def add_arguments(parser):
    sub = parser.add_subparsers(dest="hil_command", metavar="SUBCOMMAND")
    sub.required = True
    emu = sub.add_parser("emulator", help="serve an emulated arm (TCP) + tactile sensor (pty)",
                         description="Serve the arm protocol on loopback TCP and the tactile "
                                     "stream on a pseudo-terminal, backed by replay of "
                                     "recordings or by the twin.")
    add_scenario_arguments(emu)
    emu.add_argument("--backend", choices=("replay", "twin"), default=None,
                     help="default: hardware.emulator_backend")
    emu.add_argument("--data", metavar="DIR", default=None, type=in_path_type,
                     help="published-format folder for replay (default: "
                          "hardware.emulator_data_dir)")
    emu.add_argument("--offset", type=finite_float, metavar="MM", default=None,
                     help="hidden true initial offset (mm; default hardware.emulator_offset_mm)")
    emu.add_argument("--seed", type=seed_type, default=None,
                     help="seed of the idle noise, the replay's series choice and the twin's "
                          "sensor noise (default: scenario random_seed), each restarted for "
                          "every arm client from (seed, session 0, 1, ...); in the ready file, "
                          "and a `hil run --emulator-info` record's seed / emulator_seed, with "
                          "its emulator_session")
    emu.add_argument("--host", default=None, type=host_type,
                     help="listening address (default hardware.arm_host)")
    emu.add_argument("--port", type=listen_port_type, default=None,
                     help="TCP port (default hardware.arm_port; 0 = any free port)")
    emu.add_argument("--allow-remote", action="store_true",
                     help="allow a non-loopback listening address")
    emu.add_argument("--serial-link", metavar="PATH", default=None,
                     help="symlink to the pseudo-terminal (default hardware.sensor_device; "
                          "\"\" = none: the pty's own name is in the ready file)")
    emu.add_argument("--rate", type=_emulator_rate, default=None, metavar="HZ",
                     help="sample rate of the stream (default hardware.emulator_sample_rate; "
                          "0 = the sensor's rate; at most "
                          f"{MAX_EMULATOR_SAMPLE_RATE:g}). Another rate than the scenario's "
                          "sensor.sample_rate is a test mode: `hil run` then faults its "
                          "strokes as lost or too many samples unless its scenario sets "
                          "hardware.min_sample_fraction: 0 (--speed alone does not: a descent "
                          "lasts at least its series at --rate, the twin's dwell and ascent "
                          "streamed while the arm dwells and ascends)")
    emu.add_argument("--speed", type=positive_float, default=None,
                     help="motion speed factor (default hardware.emulator_speed)")
    emu.add_argument("--fault", default=None, metavar="NAME",
                     help="inject a fault at --fault-stroke: " + ", ".join(FAULTS))
    emu.add_argument("--fault-stroke", type=positive_int, default=None,
                     help="1-based stroke of the fault (default hardware.fault_stroke; needs "
                          "--fault or hardware.fault)")
    emu.add_argument("--journal", metavar="FILE", default="", type=_optional_out_file,
                     help="JSON-lines event journal")
    emu.add_argument("--ready-file", metavar="FILE", default="", type=_optional_out_file,
                     help="write {pid, host, arm_port, serial, seed, ...} here once serving "
                          "(rewritten with serial null once the sensor is gone: sensor_drop)")
    emu.add_argument("--max-seconds", type=nonnegative_float, default=0.0,
                     help="exit after this many seconds (0 = run until SIGTERM)")
    run = sub.add_parser("run", help="run one Algorithm 1 episode against the hardware ports",
                         description="Run one closed-loop episode on the hardware station "
                                     "(real rig or emulator) and print the iteration table.")
    add_scenario_arguments(run)
    run.add_argument("--no-memory", action="store_true", help="the study's no-memory baseline")
    run.add_argument("--emulator-info", metavar="FILE", default=None, type=in_path_type,
                     help="ready file of `hil emulator`: takes the serial device, arm port "
                          "and host, and records its seed as the episode's seed / "
                          "emulator_seed, with the emulator_session its hello gives (null "
                          "without it: a real rig); refused when its emulator is no longer "
                          "running")
    run.add_argument("--sensor-device", metavar="PATH", default=None, type=in_path_type,
                     help="override hardware.sensor_device (with --emulator-info too: the "
                          "record's seed / emulator_seed is then null, the stream not known "
                          "to be that emulator's)")
    run.add_argument("--arm-port", type=port_type, default=None,
                     help="override hardware.arm_port")
    run.add_argument("--log", metavar="FILE", default=None, type=out_file_type,
                     help="episode log, JSON lines written as iterations happen "
                          "(default hardware.log_file; not standard output or error)")
    add_json_argument(run)


def _optional_out_file(text: str) -> str:
    """An output file, or "" for none."""
    return out_file_type(text) if text else text


def run(args) -> int:
    if args.hil_command == "emulator":
        return _run_emulator(args)
    return _run_episode(args)


def _run_emulator(args) -> int:
    from twin import hil_emulator as emu

    scenario = load_scenario_from_args(args)
    h = scenario.hardware
    backend_name = args.backend or h.emulator_backend
    if backend_name == "twin":  # (its arm is the twin's servo: the file and line, up front)
        from twin.scenario import ScenarioError
        from twin.scenario_fit import check_servo_fit

        try:
            check_servo_fit(scenario, getattr(args, "scenario", None),
                            getattr(args, "scenario_name", None))
        except ScenarioError as e:
            raise CliError(f"hil emulator: {e}") from None
    data = args.data if args.data is not None else h.emulator_data_dir
    offset = args.offset if args.offset is not None else h.emulator_offset_mm
    # The option or the scenario field that set the offset, for its errors (the station's own
    # message says `offset_mm`, the name of its Python argument).
    given = (f"--offset {offset:g}" if args.offset is not None else
             f"{_scenario_where(args, 'hardware.emulator_offset_mm')}: scenario field "
             f"`hardware.emulator_offset_mm` = {offset!r}")
    limit = scenario.arm.max_lateral_mm
    if abs(offset) > limit:  # (the twin station's reach; a replay's offset alike)
        raise CliError(f"hil emulator: {given}: outside the lateral workspace "
                       f"±arm.max_lateral_mm = ±{limit:g} mm")
    seed = args.seed if args.seed is not None else scenario.random_seed
    fault = h.fault if args.fault is None else args.fault
    if args.fault_stroke is not None and not fault:
        # (a stroke with no fault to inject there injected nothing, said nothing)
        raise CliError(f"hil emulator: --fault-stroke {args.fault_stroke} needs --fault NAME "
                       f"(or hardware.fault): there is no fault to inject ({', '.join(FAULTS)})")
    host = h.arm_host if args.host is None else args.host
    allow_remote = args.allow_remote or h.allow_remote
    from twin.scenario import ScenarioError

    try:
        # Before the backend (the twin's station takes seconds to build): an address that
        # cannot be served is named at once.
        emu.check_bind_address(host, allow_remote)
        backend = emu.make_backend(scenario, backend_name, data_dir=data, offset_mm=offset,
                                   seed=seed)
        emulator = emu.Emulator(
            scenario, backend,
            host=host,
            port=h.arm_port if args.port is None else args.port,
            serial_link=h.sensor_device if args.serial_link is None else args.serial_link,
            rate=h.emulator_sample_rate if args.rate is None else args.rate,
            speed=h.emulator_speed if args.speed is None else args.speed,
            fault=fault,
            fault_stroke=h.fault_stroke if args.fault_stroke is None else args.fault_stroke,
            journal=args.journal, seed=seed,
            allow_remote=allow_remote)
    except ScenarioError as e:
        message = str(e)
        if message.startswith("offset_mm = "):  # (the twin station's start pose, unreachable)
            message = f"{given}:" + message.split(":", 1)[1]
        raise CliError(f"hil emulator: {message}") from None
    except (emu.EmulatorError, OSError) as e:
        raise CliError(f"hil emulator: {e}") from e
    emu.install_signal_handlers(emulator)

    written, announced = [], []

    def ready(info):
        # Called once serving, and again when the info changes (the sensor gone: serial null).
        if args.ready_file:
            try:
                emu.write_ready_file(args.ready_file, info)
            except OSError as e:
                if not written:
                    raise CliError(f"--ready-file {args.ready_file}: cannot write ({e})") \
                        from None
                # A rewrite that failed: the old file names a closed pty, so it goes (or is
                # said to be stale; the emulator serves on either way, mid-stroke maybe).
                try:
                    Path(args.ready_file).unlink(missing_ok=True)
                    fate = "removed"
                except OSError as gone:
                    fate = f"and cannot remove it ({gone}): it names a closed pty"
                print(f"ffc-twin hil emulator: --ready-file {args.ready_file}: cannot rewrite "
                      f"it ({e}); {fate}", file=sys.stderr, flush=True)
            if not written:
                written.append(Path(args.ready_file))
        try:
            print(json.dumps(info), flush=True)
        except OSError:  # (BrokenPipeError: the reader of stdout went away)
            if not announced:
                raise  # serving's first line: how a caller without --ready-file learns the ports
        announced.append(True)

    try:
        emulator.serve(max_seconds=args.max_seconds, ready=ready)
    finally:
        emulator.close()
        # A ready file left behind names a pty that another process may hold later (one a
        # newer emulator has rewritten since is that one's to remove).
        for path in written:
            try:
                if json.loads(path.read_text()).get("pid") == os.getpid():
                    path.unlink()
            except (OSError, ValueError, AttributeError):
                pass
    return _emulator_exit(emulator.stop_signal)


def _emulator_exit(signum: int) -> int:
    """The emulator's exit status once it has closed: 0 after --max-seconds, else as every
    ffc-twin command ends on a signal (README, "Command line"): Ctrl-C 130, SIGTERM 143 (the
    CLI's own handling of the KeyboardInterrupt raised here prints the line), SIGHUP 129."""
    import signal

    if signum in (signal.SIGTERM, signal.SIGINT):
        # `terminated`, not twin.cli.Terminated: run as `python -m twin.cli` (EmulatorProcess)
        # the running CLI is __main__, whose Terminated is another class than twin.cli's.
        interrupt = KeyboardInterrupt()
        interrupt.terminated = signum == signal.SIGTERM
        raise interrupt
    if signum:
        print(f"ffc-twin: hung up (signal {signum})", file=sys.stderr)
        return 128 + signum
    return 0


def _read_ready_file(path: Path) -> dict:
    """The serial device, arm port and host of a `hil emulator` ready file, checked: the right
    types, and its emulator still running (a stale file's pty may belong to another process
    now: opening it would take over that terminal)."""
    from perception.data import FileProblem, regular_file_stat

    where = f"--emulator-info {path}"
    # (checked before the open: a FIFO blocked `hil run` for ever; the emulator writes a file)
    try:
        there = regular_file_stat(path) is not None
    except FileProblem as e:  # (mode None: a symlink loop, a folder on the way unreadable)
        raise CliError(e.message(where, "not a ready file of `hil emulator`")) from None
    if not there:
        raise CliError(f"{where}: not found (the emulator writes it once it serves: start "
                       "`ffc-twin hil emulator --ready-file ...` first)") from None
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CliError(f"{where}: not a ready file of `hil emulator`: {e}") from None
    if not isinstance(info, dict):
        raise CliError(f"{where}: not a ready file of `hil emulator` (a JSON object with serial, "
                       f"arm_port, host, pid), got {type(info).__name__}")
    if "serial" in info and info["serial"] is None:
        raise CliError(f"{where}: its emulator's tactile sensor is gone (`serial` is null: its "
                       "pseudo-terminal was closed, as an injected sensor_drop does, and another "
                       "process may hold its number now): start the emulator again")
    kinds = {"serial": str, "arm_port": int, "host": str, "pid": int}
    for key, kind in kinds.items():
        value = info.get(key)
        if key == "pid" and value is None:
            continue  # written by hand (the emulator always writes its pid)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise CliError(f"{where}: `{key}` must be {'an integer' if kind is int else 'text'}, "
                           f"got {value!r}")
    seed = info.get("seed")  # (absent or null: written by hand, or by an older ffc-twin)
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)
                             or not 0 <= seed <= SEED_MAX):
        raise CliError(f"{where}: `seed` must be an integer 0..{SEED_MAX} (the emulator's "
                       f"--seed) or null, got {seed!r}")
    pid = info.get("pid")
    if pid is not None and not 0 < pid < 2 ** 31:  # 0 and -1 would signal a group, or all
        raise CliError(f"{where}: `pid` = {pid} is not a process id")
    if pid is not None and not pid_alive(pid):
        raise CliError(f"{where}: its emulator (pid {pid}) is not running: a stale file "
                       "(start the emulator again)")
    return info


def _same_file(a: str, b: str) -> bool:
    """Whether paths `a` and `b` name one file: os.path.samefile where both exist (links,
    `..`), else their resolved paths."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def _check_log(path: str, inputs=(), model_dir=None) -> None:
    """Refuse a hil log that cannot be written, that is this command's standard output or
    error (`twin.episode.log_stream_problem`: its table and --json line would be mixed into
    the JSON lines), that another `hil run` is writing (its lock), that is one of the run's
    `inputs` ((what names it, path): the ready file, the sensor device, the scenario, the
    memory's p(z|s): the log appended to it once corrupted a ready file) or lies in the
    perception model's folder `model_dir` (its files are the model's), before the model loads
    and the arm moves, creating nothing: the episode makes its folders and the file when it
    starts (a refused run once left an empty log and folders)."""
    import argparse

    from twin.episode import LogLockedError, lock_log, log_stream_problem

    where = f"--log / hardware.log_file {path}"
    why = log_stream_problem(path)
    if why:
        raise CliError(f"{where}: {why}")
    for what, other in inputs:
        if other and _same_file(path, other):
            raise CliError(f"{where}: the same file as {what} {other}: the episode's log "
                           "would be appended to it; give another --log")
    if model_dir is not None:
        folder = Path(model_dir).resolve()
        if folder in Path(path).resolve().parents:
            raise CliError(f"{where}: inside the perception model's folder {folder} (its "
                           "files are the model's: the default p(z|s) export is one); give "
                           "another --log")
    try:
        out_file_type(path)  # (the nearest existing folder probed, nothing left behind)
    except argparse.ArgumentTypeError as e:
        raise CliError(f"{where}: cannot write ({e})") from None
    try:
        if Path(path).is_file():
            with open(path, "a") as f:  # (exists: nothing made; the lock goes with the close)
                lock_log(f)
    except LogLockedError as e:
        raise CliError(f"{where}: {e}") from None
    except OSError as e:
        raise CliError(f"{where}: cannot write ({e})") from None


def _run_episode(args) -> int:
    import dataclasses as dc

    from twin.episode import (
        EpisodeInterrupted,
        EpisodeLogError,
        format_iteration_table,
        run_hardware_episode,
    )

    scenario = load_scenario_from_args(args)
    h = scenario.hardware
    # The seed of the emulator whose sensor streams (its noise and its choice of series): None
    # on a real rig, and where --sensor-device names another sensor than the ready file's
    # (the session, from the emulator's hello, is then still recorded: it is the arm's).
    emulator_seed = None
    replay_folder = None  # (the folder the emulator's sensor replays, where it says so)
    if args.emulator_info:
        info = _read_ready_file(Path(args.emulator_info))
        h = dc.replace(h, sensor_device=info["serial"], arm_port=info["arm_port"],
                       arm_host=info["host"])
        emulator_seed = info.get("seed")
        replay_folder = info.get("replay_data")
    if args.sensor_device is not None:
        h = dc.replace(h, sensor_device=args.sensor_device)
        emulator_seed = replay_folder = None
    if args.arm_port is not None:
        h = dc.replace(h, arm_port=args.arm_port)
    if args.log is not None:
        h = dc.replace(h, log_file=args.log)
    scenario = dc.replace(scenario, hardware=h)
    from twin.scenario import ScenarioError, ValidateScenario

    try:  # the overrides pass the scenario's checks too (a ready file's host: loopback only)
        ValidateScenario(scenario)
    except ScenarioError as e:
        given = [o for o, v in (("--emulator-info", args.emulator_info),
                                ("--sensor-device", args.sensor_device),
                                ("--arm-port", args.arm_port)) if v is not None]
        raise CliError(f"{e}" + (f" (set by {', '.join(given)})" if given else "")) from None
    from twin.scenario_fit import hardware_fit

    # The rig's thresholds against the sensor's rate and the motion (MakeController checks
    # them too): named with the scenario file and line, before the log, the model or the arm.
    for problem in hardware_fit(scenario):
        # (a problem may name several fields: the line of one the file sets)
        raise CliError(f"{_scenario_where(args, *re.findall(r'hardware[.][a-z_]+', problem))}: "
                       f"{problem}")
    if h.arm_port == 0:
        # 0 = any free port: what the emulator may serve on, never what a run can connect to
        where = (f"--emulator-info {args.emulator_info}" if args.emulator_info and
                 args.arm_port is None else _scenario_where(args, "hardware.arm_port"))
        raise CliError(f"{where}: hardware.arm_port = 0 (any free port) is for `hil emulator`; "
                       f"`hil run` connects to the arm controller's port: give it (--arm-port, "
                       f"or --emulator-info of a running emulator)")
    if h.log_file:
        device = "--sensor-device" if args.sensor_device is not None else (
            f"the sensor device of --emulator-info {args.emulator_info}" if args.emulator_info
            else "hardware.sensor_device")
        from perception.model import resolve_model_dir

        _check_log(h.log_file, (("--emulator-info", args.emulator_info),
                                (device, h.sensor_device),
                                ("--scenario", getattr(args, "scenario", None)),
                                ("memory.counts_file", scenario.memory.counts_file)),
                   model_dir=resolve_model_dir(scenario.perception.model_dir))
    if not h.sensor_device:
        # (the driver's own SENSOR_LINK fault came after the model loaded and an empty table)
        where = (f"--emulator-info {args.emulator_info}: its `serial`" if args.emulator_info
                 else _scenario_where(args, "hardware.sensor_device"))
        raise CliError(f"{where}: hardware.sensor_device is empty: no tactile sensor to read; "
                       "give its serial device (--sensor-device PATH, or "
                       "hardware.sensor_device), or --emulator-info FILE of a running "
                       "`ffc-twin hil emulator`")
    variant = "without_memory" if args.no_memory else "with_memory"
    from perception.model import ModelError, weights_fingerprint
    from perception.selection import (
        ReplayTrainingOverlapWarning,
        model_dir_for,
        model_matrix,
        replay_overlap_note,
    )
    from twin.cmd_simulate import STUDY_COUNTS_WORDS
    from twin.provenance import scenario_record, versions

    # {file, name, sha256} of the scenario loaded, read before the run (as simulate's)
    scenario_made = scenario_record(getattr(args, "scenario", None),
                                    getattr(args, "scenario_name", None))

    def made(rec) -> dict:
        """What made the record, as `simulate --json` and the log's start line say it (the
        fingerprint the episode's start line holds: the folder may be retrained since; read
        here only for a record that holds none)."""
        sha = getattr(rec, "model_sha256", None) or weights_fingerprint(model)
        return ({"perception_model": model, "model_sha256": sha, "counts_file": counts,
                 "scenario": scenario_made} | versions())

    try:
        # What perceives and what the memory believes, as `simulate` says them
        # (`perception.selection.perception_for`, the real recordings' domain).
        model = model_dir_for(scenario, "real")
        if isinstance(replay_folder, str) and replay_folder:
            note = replay_overlap_note(replay_folder, model, scenario.regions.n)
            if note:
                warnings.warn(f"--emulator-info {args.emulator_info}: {note}",
                              ReplayTrainingOverlapWarning, stacklevel=1)
        counts = None if args.no_memory else \
            scenario.memory.counts_file or str(model_matrix(model)[0] or "")
        from twin.scenario_fit import scenario_source

        # (the fit checks' warnings, reach_fit's among them, name the file and scenario)
        with scenario_source(getattr(args, "scenario", None), getattr(args, "scenario_name", None)):
            record = run_hardware_episode(scenario, variant, emulator_seed=emulator_seed)
    except ModelError as e:
        raise CliError(f"perception model: {e}") from e
    except EpisodeLogError as e:
        raise CliError(f"--log / {e}") from None
    except EpisodeInterrupted as e:
        print(format_iteration_table(e.record), flush=True)
        if args.json:  # the record (outcome fault) is still the last stdout line
            emit_json(dc.asdict(e.record) | _emulator_fields(e.record, emulator_seed) | made(e.record))
        raise
    print(format_iteration_table(record))
    print(f"perception: {model}; memory p(z|s): "
          + ("not used (--no-memory)" if args.no_memory else counts or STUDY_COUNTS_WORDS))
    if args.json:
        emit_json(dc.asdict(record) | _emulator_fields(record, emulator_seed) | made(record))
    if record.outcome == "fault":
        print(f"ffc-twin hil run: fault: {record.fault}", file=sys.stderr)
        return 1
    return 0


def _emulator_fields(record, emulator_seed) -> dict:
    """The record's `emulator_seed` and `emulator_session` (twin.episode.HardwareEpisodeRecord;
    None where the record has none): together they name the emulator's draws for the run."""
    return {"emulator_seed": emulator_seed,
            "emulator_session": getattr(record, "emulator_session", None)}
