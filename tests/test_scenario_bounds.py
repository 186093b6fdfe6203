"""Scenario values that once passed validation and then misbehaved: a coarse monitor or poll
period, an arm model that is not one, a start time Drake aborts on, a perception poll longer
than the controller waits, a sensor rate that asks for GiB."""

import math
import re

import numpy as np
import pytest

from twin.scenario import LoadScenario, Scenario, ScenarioError, ValidateScenario


def _load(text: str):
    return LoadScenario(data=f"Default:\n  {text}\n", scenario_name="Default")


def _file(tmp_path, body: str):
    f = tmp_path / "s.yaml"
    f.write_text("Default:\n" + body)
    return f


# --- 1. motion.monitor_period / motion.poll_period ------------------------------------------
@pytest.mark.parametrize("text, field", [
    ("motion: {monitor_period: 0.6}", "motion.monitor_period"),
    ("motion: {poll_period: 1.0}", "motion.poll_period"),
    # the divergence guard: 0.05 s at 10 mm/s is 0.5 mm inside a wall before a check
    ("motion: {insert_speed: 0.01, monitor_period: 0.05}", "motion.monitor_period"),
    # settle 0 and the ascent in the stroke: only one poll between two strokes
    ("motion: {settle_time: 0.0, stroke_includes_ascent: true, monitor_period: 0.02}",
     "motion.monitor_period"),
])
def test_coarse_periods_are_refused_naming_the_field(tmp_path, text, field):
    f = _file(tmp_path, f"  random_seed: 0\n  {text}\n")
    with pytest.raises(ScenarioError, match=rf"s\.yaml:3 .*`{re.escape(field)}` = .*must be "
                                            r"at most [0-9.]+ s"):
        LoadScenario(filename=f)


def test_the_default_periods_are_well_inside_their_bounds():
    from twin.station_config import monitor_period_limit, poll_period_limit

    m = Scenario().motion
    assert m.poll_period < 0.2 * poll_period_limit(m)
    assert m.monitor_period < 0.2 * monitor_period_limit(m)[0]


@pytest.mark.slow
def test_periods_at_their_bounds_still_read_the_stroke_right():
    """At the largest accepted periods an aligned stroke still inserts and a blocked one does
    not (at monitor_period 0.6 an aligned one read blocked: the ticks missed its bottom)."""
    from twin.station import run_cycle
    from twin.station_config import monitor_period_limit, poll_period_limit

    m = Scenario().motion
    poll = math.floor(poll_period_limit(m) / 1e-3) * 1e-3  # a whole number of plant steps
    s = _load(f"motion: {{poll_period: {poll}, monitor_period: "
              f"{0.999 * monitor_period_limit(m)[0]}}}")
    assert run_cycle(s, 0.0)["inserted"] is True
    assert run_cycle(s, 0.7)["inserted"] is False


def test_truth_inserted_gives_the_stroke_just_ended_before_the_monitor_latches_it():
    """The cycle completes at a poll between two monitor ticks: truth.inserted must already be
    this stroke's outcome there (it read -1, "none yet", until the next tick)."""
    from pydrake.systems.analysis import Simulator

    from twin import ports
    from twin.primitive import cycle_times
    from twin.station import MakeStation

    # No settle and the ascent in the stroke: the stroke ends at the cycle's end, 1.861 s,
    # completed at the poll at 1.862 s (14 ms polls), latched at the tick at 1.872 s (13 ms).
    poll, period = 0.014, 0.013
    s = _load(f"motion: {{settle_time: 0.0, stroke_includes_ascent: true, poll_period: {poll}, "
              f"monitor_period: {period}}}")
    station = MakeStation(s, offset_mm=0.0)
    ctx = station.CreateDefaultContext()
    station.GetInputPort(ports.ARM_CYCLE_COMMAND).FixValue(ctx, [1.0, 0.0])
    sim = Simulator(station, ctx)
    t_end = cycle_times(s, 0.0)[-1]
    done = math.ceil(t_end / poll - 1e-9) * poll
    tick = math.ceil(t_end / period - 1e-9) * period  # the monitor's first tick after it
    assert done < tick - 5e-3
    sim.AdvanceTo(0.5 * (done + tick))
    assert station.GetOutputPort(ports.ARM_STATUS).Eval(ctx)[0] == 1  # completed
    assert station.GetOutputPort(ports.TRUTH_INSERTED).Eval(ctx)[0] == 1.0
    sim.AdvanceTo(tick + 0.01)  # latched: the same
    assert station.GetOutputPort(ports.TRUTH_INSERTED).Eval(ctx)[0] == 1.0


# --- 2. arm.model_url ------------------------------------------------------------------------
@pytest.mark.parametrize("url, why", [
    ("package://ffc_twin_models/arm/nope.urdf", "does not exist"),
    ("/etc/passwd", "must be a package:// or file:// URL"),
    ("file:///etc/passwd", "not a URDF/SDF model file"),
    ("package://nopkg/arm.urdf", "unknown package 'nopkg'"),
    ("package://drake/examples/pendulum/Pendulum.urdf", "no frame base_link or tool0"),
    ("", "is empty"),
])
def test_a_bad_arm_model_url_names_file_line_and_field(tmp_path, url, why):
    f = _file(tmp_path, f"  arm:\n    kp: [2.0e4, 2.0e4, 1.0e4, 2.0e3, 2.0e3, 1.0e3]\n"
                        f"    model_url: '{url}'\n")
    with pytest.raises(ScenarioError, match=rf"s\.yaml:4 .*`arm\.model_url` = .*{re.escape(why)}"):
        LoadScenario(filename=f)


def test_an_unparsable_arm_model_is_named(tmp_path):
    bad = tmp_path / "arm.urdf"
    bad.write_text("<robot name='x'><link name='a'/></robot")
    with pytest.raises(ScenarioError, match=r"`arm\.model_url` = .*Drake cannot parse"):
        _load(f"arm: {{model_url: 'file://{bad}'}}")


def test_the_shipped_arm_and_a_file_url_of_it_are_accepted():
    from twin.models import model_package_dir

    _load(f"arm: {{model_url: 'file://{model_package_dir() / 'arm' / 'arm6.urdf'}'}}")


def test_a_bad_arm_model_is_a_one_line_error_in_the_cli(tmp_path, capsys):
    from twin.cli import main

    f = _file(tmp_path, "  arm: {model_url: package://ffc_twin_models/arm/nope.urdf}\n")
    assert main(["calibrate", "edges", "--scenario", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ffc-twin: error: ") and len(err.strip().splitlines()) == 1
    assert "s.yaml:2" in err and "arm.model_url" in err and "Traceback" not in err


def test_a_bad_arm_model_set_after_loading_is_a_scenario_error():
    from twin.station import MakeStation

    s = LoadScenario()
    s.arm.model_url = "package://ffc_twin_models/arm/nope.urdf"
    with pytest.raises(ScenarioError, match=r"arm\.model_url"):
        MakeStation(s)


# --- 3. simulator_config.start_time ----------------------------------------------------------
@pytest.mark.parametrize("value", [".nan", ".inf", "-1.0", "1.0e9"])
def test_start_time_must_be_finite_and_in_range(value):
    with pytest.raises(ScenarioError, match=r"`simulator_config\.start_time` = .*must be a "
                                            r"finite time in \[0, "):
        _load(f"simulator_config: {{start_time: {value}}}")


@pytest.mark.slow
def test_a_cycle_from_a_later_start_time_is_the_same_cycle():
    """start_time 100 made Drake abort (AdvanceTo a time already past); the cycle's limit now
    counts from the start time and the stroke is the same cycle (its length, outcome and
    timing; its samples may fall at another phase of the free-running 45 Hz grid)."""
    from twin.station import run_cycle

    base = run_cycle(LoadScenario(), 0.3, seed=2)
    late = run_cycle(_load("simulator_config: {start_time: 100.0}"), 0.3, seed=2)
    assert late["inserted"] == base["inserted"]
    assert late["sim_time"] == pytest.approx(base["sim_time"], abs=1e-6)
    assert late["t"][0] >= 100.0
    assert len(late["series"].counts) == len(base["series"].counts)


@pytest.mark.slow
def test_an_episode_from_a_later_start_time_runs_its_full_length():
    """start_time 5 quietly shortened the episode (its limit was an absolute time): two
    cycles that never stop end as no_stop, not as a time-limit fault."""
    from test_episode_sim import Always

    from twin.episode import run_episode

    s = _load("simulator_config: {start_time: 5.0}\n  memory: {max_iterations: 2}")
    rec = run_episode(s, 0.0, 0, "with_memory", classifier=Always(1))
    assert rec.outcome == "no_stop" and rec.insertions == 2, rec.fault


# --- 4. perception.poll_period ---------------------------------------------------------------
def test_a_perception_poll_longer_than_the_controller_waits_is_refused():
    from twin.controller import MEMORY_TIMEOUT_S

    with pytest.raises(ScenarioError, match=r"`perception\.poll_period` = 5\.0: must be at most "
                                            r"0\.1 s: the controller waits 1 s"):
        _load("perception: {poll_period: 5.0}")
    assert _load("perception: {poll_period: 0.1}").perception.poll_period <= \
        0.1 * MEMORY_TIMEOUT_S


def test_the_largest_perception_poll_is_perceived_within_the_timeout():
    """A stroke completed right after a perception poll waits one whole poll for it: at the
    largest accepted poll the sequencer still gets its perception before its timeout."""
    from twin.controller import MEMORY_TIMEOUT_S, WAIT_MEMORY, ControllerLog, next_step
    from twin.scenario import POLL_PERIOD_TIMEOUT_FRACTION

    poll = POLL_PERIOD_TIMEOUT_FRACTION * MEMORY_TIMEOUT_S
    log = ControllerLog(step=WAIT_MEMORY, seq=1, t_wait=0.0)
    common = dict(arm_status=[1, 0, 0, 0], z=0, memory_stop=False, next_action=0, estimate=0,
                  reliability=0.5, zero_mass_count=0, max_iterations=10, n=3,
                  memory_timeout=MEMORY_TIMEOUT_S)
    # no perception yet one poll later (+ the memory's 5 ms): still waiting, no fault
    waiting = next_step(log, t=poll + 0.005, perception_seq=0, memory_iteration=0, **common)
    assert not waiting.done
    got = next_step(waiting, t=poll + 0.01, perception_seq=1, memory_iteration=1, **common)
    assert len(got.rows) == 1 and got.fault == ""


# --- 5. sensor.sample_rate -------------------------------------------------------------------
def test_an_unbounded_sample_rate_is_refused(tmp_path):
    f = _file(tmp_path, "  sensor: {sample_rate: 1.0e9}\n")
    with pytest.raises(ScenarioError, match=r"s\.yaml:2 .*`sensor\.sample_rate` = 1000000000\.0: "
                                            r"must be at most 10000 Hz"):
        LoadScenario(filename=f)
    assert _load("sensor: {sample_rate: 10000.0}").sensor.sample_rate == 10000.0


# --- the one-of-everything scenario still passes every new bound ----------------------------
def test_one_of_everything_passes_the_new_bounds(repo_root):
    s = LoadScenario(filename=repo_root / "studies/scenarios/test_scenarios.yaml",
                     scenario_name="OneOfEverything")
    ValidateScenario(s)
    assert np.isfinite(s.simulator_config.start_time)
    from twin.scenario_fit import hardware_fit

    assert hardware_fit(s) == []  # hil run takes it too



# --- every float: NaN and inf refused, named ---------------------------------------------------
# No field takes inf for "no limit" (each limit has a finite off value, 0 = no check, or none),
# so every one refuses NaN and ±inf. `socket.housing_width: .inf` got through to a Drake
# assertion before this.


def _float_leaves(schema=Scenario, prefix=""):
    """(dotted path, type) of every float and list[float] leaf, through our dataclasses and
    Drake's bound config structs (their `__fields__`)."""
    import dataclasses
    import typing

    if dataclasses.is_dataclass(schema):
        hints = typing.get_type_hints(schema)
        fields = [(f.name, hints[f.name]) for f in dataclasses.fields(schema)]
    else:
        fields = [(f.name, f.type) for f in getattr(schema, "__fields__", None) or ()]
    for name, t in fields:
        if t is float or t == list[float]:
            yield prefix + name, t
        elif dataclasses.is_dataclass(t) or getattr(t, "__fields__", None):
            yield from _float_leaves(t, f"{prefix}{name}.")


FLOAT_LEAVES = list(_float_leaves())


def _body(path: str, value: str) -> str:
    *sections, leaf = path.split(".")
    return "".join(f"{'  ' * i}{s}:\n" for i, s in enumerate(sections)) + \
        f"{'  ' * len(sections)}{leaf}: {value}\n"


def _values(path, t):
    """YAML texts of the non-finite values to try: the value itself, or each list element in
    turn (the rest at their defaults)."""
    specials = (".nan", ".inf", "-.inf")
    if t is float:
        return list(specials)
    current = LoadScenario(validate=False)
    for p in path.split("."):
        current = getattr(current, p)
    items = [repr(float(x)) for x in current] or ["0.0"]
    return ["[" + ", ".join(v if j == i else x for j, x in enumerate(items)) + "]"
            for i in range(len(items)) for v in specials]


def test_the_float_walk_reaches_every_section():
    paths = {p for p, _ in FLOAT_LEAVES}
    assert {"plant_config.time_step", "simulator_config.start_time", "socket.housing_width",
            "sensor.surrogate.tilt", "sensor.randomization.yaw_deg_range", "hardware.home_pose",
            "visualization.publish_period", "memory.actuation_sigma_mm"} <= paths
    assert len(paths) > 120


@pytest.mark.parametrize("path, t", FLOAT_LEAVES, ids=[p for p, _ in FLOAT_LEAVES])
def test_non_finite_values_are_refused_naming_the_field(path, t):
    for text in _values(path, t):
        with pytest.raises(ScenarioError) as e:
            LoadScenario(data=_body(path, text))
        assert f"`{path}`" in str(e.value), (text, str(e.value))


# --- sensor.x0 / y0 within one period, the chip on the pad -----------------------------------
@pytest.mark.parametrize("text, field, why", [
    # mm typed as m: loaded, and moved the rest y reading from -311.2 to +127.1 counts
    ("sensor: {y0: -1.0}", "sensor.y0", r"\|y0\| <= sensor.wavelength/2 = 0.0082 m"),
    ("sensor: {x0: 0.00821}", "sensor.x0", r"\|x0\| <= sensor.wavelength/2 = 0.0082 m"),
    ("sensor: {wavelength: 0.004, x0: -0.0021}", "sensor.x0", r"= 0.002 m"),
    ("sensor: {chip_position: [0.0051, 0.0]}", "sensor.chip_position",
     r"pad-x = 0.0051 m lies off the pad: \|p_x\| must be <= pad.size\[1\]/2 = 0.005 m"),
    ("sensor: {chip_position: [0.0, -0.0091]}", "sensor.chip_position",
     r"pad-y = -0.0091 m lies off the pad: \|p_y\| must be <= pad.size\[0\]/2 = 0.009 m"),
])
def test_sensor_positions_out_of_their_range_are_refused(tmp_path, text, field, why):
    f = _file(tmp_path, f"  random_seed: 0\n  {text}\n")
    with pytest.raises(ScenarioError, match=rf"s\.yaml:3 .*`{re.escape(field)}` = .*{why}"):
        LoadScenario(filename=f)


def test_sensor_positions_at_their_bounds_and_the_calibrated_ones_load():
    s = Scenario()
    half = 0.5 * s.sensor.wavelength
    _load(f"sensor: {{x0: {half}, y0: {-half}}}")
    _load(f"sensor: {{chip_position: [{0.5 * s.pad.size[1]}, {-0.5 * s.pad.size[0]}]}}")
    assert abs(s.sensor.y0) < half and abs(s.sensor.x0) < half
    ValidateScenario(s)
    # A smaller pad puts the calibrated chip off it (a default: no line to name).
    with pytest.raises(ScenarioError, match=r"^scenario field `sensor\.chip_position` = "
                                            r".*pad\.size\[1\]/2 = 0\.004 m"):
        _load("pad: {size: [0.018, 0.008, 0.001]}")


def test_the_physics_fit_keeps_the_chip_where_the_check_accepts_it():
    """`calibrate fit --engine physics` bounds the chip to the pad: its corners load."""
    from twin.calibrate_sensor import physics_sensor_params

    s = Scenario()
    b = {n: (lo, hi) for n, lo, hi, _ in physics_sensor_params(s)}
    for px in b["chip_px"]:
        for py in b["chip_py"]:
            _load(f"sensor: {{chip_position: [{px}, {py}]}}")


@pytest.mark.parametrize("move", [float("nan"), float("inf"), "1.0", True])
def test_run_cycle_refuses_a_lateral_move_that_is_no_finite_number(move):
    """NaN became Simulator.AdvanceTo's end time (Drake aborted the process) and inf never
    returned; both are refused before anything is built."""
    from twin.station import run_cycle

    with pytest.raises(ValueError, match=r"run_cycle: lateral_move_mm must be a finite number "
                                         r"\(mm\), got"):
        run_cycle(LoadScenario(), 0.0, move)


# --- 6. values that passed validation and then crashed, hung or faulted unnamed -------------
def test_a_latency_line_beyond_the_stroke_buffer_is_refused(tmp_path):
    """latency 1e9 s passed and then asked numpy for 1006 GiB when the sensor was built."""
    from twin.sensor_config import MAX_STROKE_SAMPLES, SensorConfig, ValidateSensorConfig

    f = _file(tmp_path, "  sensor: {latency: 1.0e+9}\n")
    with pytest.raises(ScenarioError, match=r"s\.yaml:2 .*`sensor\.latency` = 1000000000\.0: "
                                            r"must be at most 100000 samples at "
                                            r"sensor\.sample_rate = 45 Hz"):
        LoadScenario(filename=f)
    with pytest.raises(ValueError, match=r"`sensor\.latency`"):
        ValidateSensorConfig(SensorConfig(latency=1.0, sample_rate=1e6))
    most = MAX_STROKE_SAMPLES / 45.0  # just inside: exactly the buffer's length
    assert _load(f"sensor: {{latency: {most!r}}}").sensor.latency == most
    with pytest.raises(ScenarioError, match=r"`sensor\.latency`"):
        _load(f"sensor: {{latency: {(MAX_STROKE_SAMPLES + 1) / 45.0!r}}}")
    ValidateSensorConfig(SensorConfig())


@pytest.mark.parametrize("text", ["socket: {slot_gap: 0.005}", "socket: {housing_depth: 0.0007}",
                                  "socket: {housing_depth: 0.0016}",
                                  "socket: {slot_gap: 0.0031}"])
def test_a_slot_gap_that_leaves_no_front_and_back_wall_is_refused(tmp_path, text):
    """slot_gap >= housing_depth passed and then Drake aborted the process in Box() (the
    front/back walls' thickness (housing_depth - slot_gap)/2 <= 0)."""
    f = _file(tmp_path, f"  {text}\n")
    with pytest.raises(ScenarioError, match=r"s\.yaml:2 .*`socket\.slot_gap` = .*front/back "
                                            r"housing walls .*socket\.housing_depth = .*at least "
                                            r"0\.5 mm"):
        LoadScenario(filename=f)


@pytest.mark.parametrize("text", ["socket: {}", "socket: {housing_depth: 0.0017}",
                                  "socket: {slot_gap: 0.003}"])
def test_the_thinnest_accepted_walls_are_boxes_drake_builds(text):
    from twin.station import _contact_pads, _socket_boxes

    s = _load(text)
    sizes = [size for _, size, _ in _socket_boxes(s) + _contact_pads(s)]
    assert all(v > 0 for size in sizes for v in size)
    assert min(size[1] for name, size, _ in _socket_boxes(s) if name.startswith("wall_") and
               "low" not in name) >= 0.5e-3 - 1e-12


def test_the_default_pad_damping_ratios_are_as_documented():
    from twin.station_config import MAX_DAMPING_RATIO

    s = Scenario()
    dt, p = s.plant_config.time_step, s.pad
    assert [c * dt / p.mass for c in p.force_damping] == pytest.approx([0.25, 0.25, 0.5])
    assert [c * dt / p.inertia for c in p.torque_damping] == pytest.approx([1.0, 1.0, 1.0])
    assert max(c * dt / p.inertia for c in p.torque_damping) <= MAX_DAMPING_RATIO * (1 + 1e-9)
    ValidateScenario(s)


@pytest.mark.parametrize("text, field, why", [
    # SIM_DIVERGED at t = 0.03 s, blaming motion.max_penetration
    ("pad: {force_damping: [50, 50, 50]}", "pad.force_damping",
     r"\[0\] = 50 N·s/m gives c·dt/pad\.mass = 2\.5 .*must be at most 1\.5 \(at most 30 N·s/m"),
    ("pad: {force_damping: [5, 5, 31]}", "pad.force_damping", r"\[2\] = 31 N·s/m"),
    # Drake: "initial guess for line search is NaN"
    ("pad: {torque_damping: [0.01, 0.01, 0.01]}", "pad.torque_damping",
     r"c·dt/pad\.inertia = 5 .*must be at most 1\.5"),
    ("pad: {torque_damping: [0.002, 0.0031, 0.002]}", "pad.torque_damping", r"\[1\] = 0\.0031"),
    # gravity sag past the approach height: "diverged" at t = 0
    ("pad: {force_stiffness: [1, 1, 1]}", "pad.force_stiffness", r"sag 0\.1967 m"),
    ("pad: {mass: 10}", "pad.force_stiffness", r"sag 0\.04905 m .*pad\.mass"),
])
def test_explicit_pad_damping_and_sag_beyond_their_bounds_are_refused(tmp_path, text, field,
                                                                      why):
    f = _file(tmp_path, f"  {text}\n")
    with pytest.raises(ScenarioError, match=rf"s\.yaml:2 .*`{re.escape(field)}` = .*{why}"):
        LoadScenario(filename=f)


def test_pad_damping_and_sag_just_inside_their_bounds_load():
    from twin.station import pad_rest_deformation

    s = Scenario()
    _load("pad: {force_damping: [30.0, 30.0, 30.0]}")  # c·dt/m = 1.5
    # The defaults leave room for a coarser step (c·dt/I = 1.0 at 1 ms: a bound of 1 refused
    # any step over 1 ms, or a pad.inertia 0.5 % smaller)
    _load("plant_config: {time_step: 0.00125}")
    _load("pad: {inertia: 1.99e-6}")
    # the sag just under approach_height - lip_height (the formula the station starts from)
    clear = s.motion.approach_height - s.socket.lip_height
    hanging = float(-pad_rest_deformation(s)[0] * s.pad.force_stiffness[0])
    k = 1.001 * hanging / clear
    t = _load(f"pad: {{force_stiffness: [{k!r}, 2000.0, 5000.0]}}")
    assert -pad_rest_deformation(t)[0] < clear
    with pytest.raises(ScenarioError, match=r"`pad\.force_stiffness`.* sag "):
        _load(f"pad: {{force_stiffness: [{0.999 * hanging / clear!r}, 2000.0, 5000.0]}}")


@pytest.mark.slow
def test_the_largest_accepted_pad_damping_and_ik_tolerances_still_run_a_cycle():
    """At the bounds a cycle runs clean and still tells an insertion from a block (50 N·s/m
    diverged in 0.03 s)."""
    from twin.station import run_cycle

    s = _load("pad: {force_damping: [30.0, 30.0, 30.0]}\n"
              "  arm: {ik_position_tolerance: 5.0e-6, ik_orientation_tolerance: 6.25e-3}")
    assert run_cycle(s, 0.0)["inserted"] is True
    assert run_cycle(s, 0.9)["inserted"] is False


@pytest.mark.parametrize("text, field, why", [
    # MOTION_TIMEOUT blaming arm.kp / arm.kd
    ("arm: {ik_position_tolerance: 1.0e+9}", "arm.ik_position_tolerance",
     r"must be at most 5e-06 m: the IK accepts a waypoint up to 10× it off"),
    ("arm: {ik_position_tolerance: 5.1e-6}", "arm.ik_position_tolerance", r"at most 5e-06 m"),
    ("arm: {tracking_tolerance: 1.0e-6}", "arm.ik_position_tolerance", r"at most 5e-08 m"),
    ("arm: {ik_orientation_tolerance: 1.0e+9}", "arm.ik_orientation_tolerance",
     r"must be at most 0\.00625 rad: .*ffc\.free_length"),
    ("arm: {ik_orientation_tolerance: 0.2, tracking_tolerance: 0.1}",
     "arm.ik_orientation_tolerance", r"at most 0\.1 rad"),
    # 1e-6 ran silently for hours (wall time ~ 1/period)
    ("motion: {monitor_period: 1.0e-6}", "motion.monitor_period",
     r"must be >= plant_config\.time_step = 0\.001 s"),
    ("motion: {monitor_period: 9.0e-4}", "motion.monitor_period",
     r"must be >= plant_config\.time_step = 0\.001 s"),
    ("plant_config: {time_step: 0.002}\n  motion: {monitor_period: 0.001}",
     "motion.monitor_period", r"must be >= plant_config\.time_step = 0\.002 s"),
    # a tight divergence bound asks for sub-step ticks, but not below a tenth of a step
    ("motion: {max_penetration: 1.0e-6, monitor_period: 1.0e-5}", "motion.monitor_period",
     r"must be >= plant_config\.time_step / 10 = 0\.0001 s"),
])
def test_ik_tolerances_and_monitor_periods_beyond_their_bounds_are_refused(text, field, why):
    with pytest.raises(ScenarioError, match=rf"`{re.escape(field)}` = .*{why}"):
        _load(text)


def test_ik_tolerances_at_their_bounds_load():
    _load("arm: {ik_position_tolerance: 5.0e-6, ik_orientation_tolerance: 6.25e-3}")
    _load("arm: {ik_position_tolerance: 5.0e-5, tracking_tolerance: 1.0e-3}")


def test_monitor_periods_at_their_lower_bounds_load():
    _load("motion: {monitor_period: 0.001}")
    # (tests/test_station_sim.py's tight guard: 0.4 ms ticks at a 1 ms step)
    _load("motion: {max_penetration: 1.0e-6, monitor_period: 4.0e-4}")
    _load("motion: {max_penetration: 1.0e-6, monitor_period: 1.0e-4}")
    _load("motion: {max_penetration: 2.5e-7, monitor_period: 1.0e-4}")
    with pytest.raises(ScenarioError, match=r"`motion\.max_penetration` = 1e-09: must be at "
                                            r"least .* = 2\.5e-07 m"):
        _load("motion: {max_penetration: 1.0e-9}")


def test_a_tiny_positive_realtime_rate_is_refused():
    """1e-9 hung in Drake's C++ pacing sleep, deaf to SIGTERM (`simulate`)."""
    for rate in ("1.0e-9", "0.0099"):
        with pytest.raises(ScenarioError, match=r"`simulator_config\.target_realtime_rate` = "
                                                r".*must be 0 \(as fast as possible\) or at "
                                                r"least 0\.01"):
            _load(f"simulator_config: {{target_realtime_rate: {rate}}}")
    for rate in (0.0, 0.01, 1.0, 1000.0):
        _load(f"simulator_config: {{target_realtime_rate: {rate}}}")


def test_the_hardware_diagram_is_never_run_faster_than_real_time():
    """`hil run` paces the hardware diagram at hardware.target_realtime_rate; its drivers keep
    wall-clock time and its limits count sim seconds: at 3 (or 0, unpaced) a limit could pass
    with the arm mid-cycle (a PacingWarning told the user to make the call hil run makes)."""
    for rate in ("1.0e-9", "0.0099", "0.0", "1.01", "3.0"):
        with pytest.raises(ScenarioError, match=r"`hardware\.target_realtime_rate` = .*must be "
                                                r"0\.01\.\.1 \(1 = real time"):
            _load(f"hardware: {{target_realtime_rate: {rate}}}")
    for rate in (0.01, 0.5, 1.0):
        _load(f"hardware: {{target_realtime_rate: {rate}}}")


def test_the_surrogate_tilt_is_bounded_as_the_grip_roll_is(tmp_path):
    f = _file(tmp_path, "  sensor:\n    surrogate: {tilt: 1.0e+9}\n")
    with pytest.raises(ScenarioError, match=r"s\.yaml:3 .*`sensor\.surrogate\.tilt` = "
                                            r"1000000000\.0: must be an angle within ±0\.1 rad"):
        LoadScenario(filename=f)
    _load("sensor: {surrogate: {tilt: -0.09}, randomization: {yaw_deg_range: [0.0, 0.0]}}")
    _load("ffc: {roll: 0.1}")
    with pytest.raises(ScenarioError, match=r"`ffc\.roll`"):
        _load("ffc: {roll: 0.1001}")
    # each series' yaw draw adds to the tilt (twin.dataset.randomized)
    with pytest.raises(ScenarioError, match=r"`sensor\.randomization\.yaw_deg_range` = "
                                            r"\[-10\.0, 10\.0\]: its end -10 deg .* beyond "
                                            r"±0\.1 rad"):
        _load("sensor: {randomization: {yaw_deg_range: [-10.0, 10.0]}}")
    _load("sensor: {randomization: {yaw_deg_range: [-5.0, 5.0]}}")
    _load("sensor: {randomization: {enabled: false, yaw_deg_range: [-10.0, 10.0]}}")
