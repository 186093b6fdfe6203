"""Does a scenario fit its models: strokes the perception model can read, region edges the
geometry gives, episodes that end in reasonable time?

Strokes
-------

The TCN reads the first T samples of a stroke (its TcnConfig.length, 66 for the shipped
models), pads a shorter one with its last sample and refuses one under T/2. It was trained on
strokes of as many samples as its training.json's `stroke_samples` records (`perception
train` writes it: `perception.train.training_stroke_samples`); a model that records none (the
shipped ones) on the published recordings' 58–75 (45 Hz over the recorded rig's descent and
dwell; the shipped twin model's strokes of the default scenario lie within it). A scenario that
changes `sensor.sample_rate`, `sensor.latency`, `sensor.max_samples` or the stroke's motion
(`motion.approach_height`, `insert_depth`, `insert_speed`, `settle_time`,
`stroke_includes_ascent`) changes what the model sees: a 100 Hz sensor gives 154 samples, of
which the model reads the first 43 %; a one-second latency fills the series with rest noise.
Each of those once ended an episode as a confident false stop with no warning.

`stroke_fit(scenario, model_length, trained_samples=...)` returns (errors, warnings), each a
message naming the fields: an error where the model cannot read the strokes at all (they are
refused, cut, or mostly not the stroke), a warning where they leave the range it was trained on
(a recorded range by more than TRAINED_RANGE_SLACK), saying whether that range is the model's
own training data's or the published recordings'.

Region edges
------------
`regions.edges_mm` [P_L, P_R] are measured in the twin (`ffc-twin calibrate edges`) for one
socket and FFC; they label every stroke (`truth.status`) and so decide whether a stop is
correct. Changed geometry with the old edges labels strokes M that do not insert (socket
clearance 0.2 mm: the geometry captures ±0.25 mm and the twin inserts up to about ±0.28, the
default edges say ±0.419). `edges_fit` warns when an edge is more than EDGES_TOLERANCE of the
half-width off ±half the capture range the geometry allows (clearance plus the chamfer
lead-ins; the shipped edges ±0.419 are 4.8 % beyond its ±0.400).

Hardware thresholds
-------------------
`hardware_fit` (the rig: `hardware=True`) refuses thresholds that fault every healthy stroke
and blame the device for a setting: `hardware.min_stroke_samples` above the samples a stroke
gives at `sensor.sample_rate` (every stroke "lost samples on <link>"), a
`hardware.stall_timeout` no longer than the gap between two samples of a healthy stream as the
driver sees it (one sample period plus one `hardware.update_period` poll: every stroke
"stream stalled"), and a descent whose bottom (`home_pose` z − `motion.approach_height` −
`insert_depth`) lies below `hardware.workspace_min` (every descent refused by the safety
check). A home pose outside the workspace box is `ValidateScenario`'s (`hardware_problems`).

Region width and reach
----------------------
`width_fit` (the twin) warns when `regions.width_mm` (δ) differs from `socket.clearance`, the
study's δ. `label_width_fit` (with the model, twin and rig) warns when it differs from the δ the
perception model's training labels mean (`perception.model.label_width_mm`, recorded by
`perception train`; 0.5 mm for the shipped models): the model reads its statuses on its own δ
(at δ = 0.3 mm the default model read a 0.8 mm offset +1 where the truth was +2; a 0.2 mm
socket with δ = 0.2 mm, no width_fit warning, read strokes one or two regions too low, unsaid).
`reach_fit` (the rig) warns when the largest
correction the driver accepts, `hardware.max_action_regions` × δ from `hardware.home_pose`,
leaves the workspace box in x (δ = 2 mm faulted the run on its first large correction).

Randomisation
-------------
`randomization_fit` (for `dataset generate --engine physics`) refuses a `sensor.randomization`
range whose extreme draw gives a station ValidateScenario would refuse
(`twin.station_config.randomization_problems`: the engine builds each series' station with the
pad and FFC stiffness, FFC friction, stroke speed and depth scaled by the draw). Unchecked, the
first such series failed naming the scaled field, one the user never set (depth ×4: "motion.
insert_depth = 0.003924: must be less than socket.slot_depth"). It is not ValidateScenario's:
the ranges act only there, and a scenario whose motion sits within the default ±1 % speed
draw of a bound still simulates.

Run time
--------
`runtime_fit` warns when one simulated episode's sim-time bound, in plant steps, would take
over an hour of wall time (a 1e-9 s plant step: ~950 h).

`check_fit` raises the errors as one ScenarioError and issues the warnings as
`ScenarioFitWarning`.

Where
-----
The scenario object does not know the file it was loaded from, and the controller that runs
`check_fit` is built deep inside a command. A command names its scenario for the block that
builds controllers with `scenario_source(filename, scenario_name)`: inside it each error and
warning of `check_fit` leads with `scenario_where(...)`, `file:line (scenario `Name`)` of the
first field it names that the file sets, as the commands' own scenario errors do.
"""

import contextlib
import contextvars
import math
import re
import warnings

from twin.scenario import ScenarioError

# The published strokes: 58–75 samples, and their largest |reading| on any channel.
PUBLISHED_STROKE_SAMPLES = (58, 75)
# A model's recorded training range (`perception.train.training_stroke_samples`) is that of one
# dataset's draws, a few samples wide, where the published range spans the recordings' own
# spread about 69; and the surrogate engine's strokes (`dataset generate`'s default) run a few %
# shorter than the motion's that `stroke_samples` computes (45 Hz: 67-69 against 69-70; 90 Hz:
# 133-137 against 138-139). Strokes are warned of beyond this share past a recorded range's ends.
TRAINED_RANGE_SLACK = 0.05
# The largest published reading, |count| 606.54 (unlabeled/240306-37; the labelled folders peak
# at 591.6): a saturation below it clips strokes the real sensor did not.
PUBLISHED_PEAK_COUNTS = 606.54
EDGES_TOLERANCE = 0.1  # of the half-width (the shipped edges: 4.8 %)


class ScenarioFitWarning(UserWarning):
    """The scenario's strokes leave the range the perception model was trained on, or its
    region edges do not match its geometry."""


def stroke_duration(scenario) -> float:
    """Seconds `stroke.active` is 1 in a cycle (twin.primitive): descent and dwell, plus the
    ascent with `motion.stroke_includes_ascent`."""
    m = scenario.motion
    stroke = m.approach_height + m.insert_depth
    t = stroke / m.insert_speed + m.settle_time
    if m.stroke_includes_ascent:
        t += stroke / m.ascend_speed
    return t


def stroke_samples(scenario) -> tuple[int, int]:
    """(fewest, most) samples the sensor takes over one stroke: the stroke is the half-open
    window of `stroke_duration` D on the sensor's fixed grid, so it holds floor(D·f) or
    ceil(D·f) samples, by where the grid falls (45 Hz: D·f = 69.3, recorded 69)."""
    samples = stroke_duration(scenario) * scenario.sensor.sample_rate
    return math.floor(samples), math.ceil(samples)


def trained_range(trained_samples) -> tuple[float, float, str]:
    """(low, high, said): the stroke lengths (samples) a model trained on `trained_samples`
    (fewest, most; its training.json's, `perception.train.training_stroke_samples`) reads
    without a warning, TRAINED_RANGE_SLACK beyond both ends, and how to say them; None: a
    model that records none, taken as trained on PUBLISHED_STROKE_SAMPLES, as they are."""
    if trained_samples is None:
        lo, hi = PUBLISHED_STROKE_SAMPLES
        return lo, hi, (f"strokes of {lo}-{hi} samples, the published recordings' (its "
                        "training.json records no stroke_samples of its own)")
    lo, hi = (int(v) for v in trained_samples)
    return (lo * (1 - TRAINED_RANGE_SLACK), hi * (1 + TRAINED_RANGE_SLACK),
            f"strokes of {lo}-{hi} samples, its training data's (stroke_samples in its "
            "training.json)")


def stroke_fit(scenario, model_length: int, *, hardware: bool = False,
               trained_samples: tuple[int, int] | None = None) -> tuple[list[str], list[str]]:
    """(errors, warnings) of the scenario's strokes for a model reading T = `model_length`
    samples, trained on strokes of `trained_samples` (fewest, most) samples (its training.json's,
    `perception.train.training_stroke_samples`; None: a model that records none, taken as
    trained on the published recordings' PUBLISHED_STROKE_SAMPLES). `hardware`: the rig's
    sensor, which has no recorder capacity or modelled latency of its own (`sensor.max_samples`,
    `sensor.latency` are the simulated sensor's)."""
    from twin.sensor import latency_samples

    s = scenario.sensor
    few, many = stroke_samples(scenario)
    lag = 0 if hardware else latency_samples(s)
    low, high, trained = trained_range(trained_samples)
    count = f"{few}" if few == many else f"{few}-{many}"
    stroke = (f"a stroke lasts {stroke_duration(scenario):.3f} s (motion), {count} samples at "
              f"sensor.sample_rate = {s.sample_rate:g} Hz")
    errors, notes = [], []
    if not hardware and s.max_samples < min(many, model_length):
        errors.append(f"sensor.max_samples = {s.max_samples} keeps only the first "
                      f"{s.max_samples} samples, and {stroke}: every stroke would be cut")
    if many < model_length / 2:
        errors.append(f"{stroke}, under half the perception model's T = {model_length}: "
                      "every stroke would be refused")
    elif few > 2 * model_length:
        errors.append(f"{stroke}: the perception model reads the first T = {model_length}, "
                      f"under half of each stroke (it was trained on {trained})")
    elif many < low or few > high:
        notes.append(f"{stroke}; the perception model was trained on {trained}, and reads "
                     f"the first T = {model_length}: expect misreadings")
    # Of the T samples the model reads, the first `lag` show the pad before the stroke.
    seen = min(many, model_length) - lag
    if lag and seen < model_length / 2:
        errors.append(f"sensor.latency = {s.latency:g} s delays every reading by {lag} samples "
                      f"and {stroke}: of the T = {model_length} samples the perception model "
                      f"reads, {max(seen, 0)} would be the stroke")
    elif lag:
        notes.append(f"sensor.latency = {s.latency:g} s delays every reading by {lag} "
                     "sample(s): the first ones of each series read the pad at rest, which the "
                     "perception model's training strokes did not (the calibrated sensor has "
                     "latency 0)")
    if s.saturation < PUBLISHED_PEAK_COUNTS:
        notes.append(f"sensor.saturation = {s.saturation:g} counts is below the largest "
                     f"published reading ({PUBLISHED_PEAK_COUNTS:g}): strokes clip where the "
                     "recorded sensor did not")
    return errors, notes


def edges_off_geometry(scenario, edges_mm=None) -> tuple[float, float]:
    """(share, half): how far `edges_mm` (default: the scenario's regions.edges_mm) lie from
    ±half, half the capture range the twin's geometry allows (mm), as the larger of the two
    edges' distances in units of half (`edges_fit` warns above EDGES_TOLERANCE)."""
    from twin.station import geometric_capture_range_mm

    lo, hi = scenario.regions.edges_mm if edges_mm is None else edges_mm
    half = 0.5 * geometric_capture_range_mm(scenario)
    return max(abs(lo + half), abs(hi - half)) / half, half


def edges_fit(scenario) -> list[str]:
    """Warnings (none or one) on `regions.edges_mm` against the twin's geometry: each edge
    more than EDGES_TOLERANCE of the capture half-width away from ±half the capture range.
    Edges `calibrate edges` measured may lie that far off too (an asymmetric socket, chamfer
    or corner riding): the warning says how far, not that they are wrong."""
    lo, hi = scenario.regions.edges_mm
    share, half = edges_off_geometry(scenario)
    if share <= EDGES_TOLERANCE:
        return []
    return [f"regions.edges_mm = [{lo:g}, {hi:g}] lies {100 * share:.1f} % of the half-width "
            f"off the ±{half:.3f} mm this socket and FFC can capture geometrically "
            f"(socket.clearance plus the chamfer lead-ins; warned above "
            f"{100 * EDGES_TOLERANCE:g} %). Edges measured on this scenario can lie so far off "
            "(`calibrate edges` says so); edges set by hand or measured before its geometry "
            "changed label strokes M (truth.status 0) that may not insert, or others that may: "
            "measure this scenario's with `ffc-twin calibrate edges --scenario FILE --write "
            "FILE`"]


def _same_width(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(a, b)


def width_fit(scenario) -> list[str]:
    """Warnings (none or one) on `regions.width_mm` against the twin's socket: the study's
    region width δ is the connector clearance (the perception model's own δ is
    `label_width_fit`'s)."""
    width, clearance = scenario.regions.width_mm, scenario.socket.clearance * 1e3
    if _same_width(width, clearance):
        return []
    return [f"regions.width_mm = {width:g} differs from socket.clearance = {clearance:g} mm (the "
            "study's δ is the connector clearance): a status then means another mm range than "
            "the socket's"]


def label_width_fit(scenario, model_width_mm: float) -> list[str]:
    """Warnings (none or one) on `regions.width_mm` against the region width δ the perception
    model's training labels mean (`perception.model.label_width_mm`: 0.5 mm for the shipped
    models, NaN for one trained on folders of different widths). A model reads a stroke's
    status on its own δ: with regions.width_mm = 0.2 mm (and a 0.2 mm socket, its clearance)
    the shipped models read the strokes one or two regions too low in magnitude, unsaid."""
    width = scenario.regions.width_mm
    if math.isnan(model_width_mm):
        return [f"the perception model was trained on folders whose labels are regions of "
                f"different widths (its training.json: label_widths_mm), the scenario's "
                f"regions.width_mm = {width:g}: its statuses mean no one mm range"]
    if _same_width(width, model_width_mm):
        return []
    return [f"the perception model's labels are δ = {model_width_mm:g} mm regions, the "
            f"scenario's regions.width_mm = {width:g}: its statuses mean other mm ranges (a "
            f"status it reads is an offset in {model_width_mm:g} mm regions; train one on this "
            "scenario's strokes: `ffc-twin dataset generate --scenario FILE`, then "
            "`ffc-twin perception train --synthetic DIR --scenario FILE`)"]


def scenario_model_width(scenario, hardware: bool = False) -> float:
    """`perception.model.label_width_mm` of the model the scenario's controllers perceive with
    (`perception.selection.model_dir_for`: perception.model_dir, else the packaged model of
    the twin's strokes, or the recordings' for the rig)."""
    from perception.model import label_width_mm
    from perception.selection import model_dir_for

    return label_width_mm(model_dir_for(scenario, "real" if hardware else "twin"))


def scenario_model_strokes(scenario, hardware: bool = False) -> tuple[int, int] | None:
    """`perception.train.training_stroke_samples` of the model the scenario's controllers
    perceive with (`perception.selection.model_dir_for`, as `scenario_model_width`): the
    (fewest, most) samples of its training series, None where its training.json records none
    (the shipped models)."""
    from perception.selection import model_dir_for
    from perception.train import training_stroke_samples

    return training_stroke_samples(model_dir_for(scenario, "real" if hardware else "twin"))


# `scenario_fit`'s and `check_fit`'s default for `trained_samples`: the scenario's model's.
SCENARIO_MODEL = "the scenario's model"


def randomization_fit(scenario) -> list[str]:
    """Errors (none or one) of `sensor.randomization` for the physics engine of `dataset
    generate`, each as ValidateScenario words it (`scenario field `sensor.randomization.X` =
    [lo, hi]: ...`), naming the scaled field and its bound (module docstring, "Randomisation").
    Run on a validated scenario."""
    from twin.station_config import randomization_problems

    return _field_errors(randomization_problems(scenario))


def _field_errors(problems) -> list[str]:
    """(field, value, why) problems as ValidateScenario words them."""
    return [f"scenario field `{field}` = {value!r}: {why}" for field, value, why in problems]


def _raise_located(errors) -> None:
    """Raise ScenarioError with `errors` (none: nothing), each led by its file and line inside
    `scenario_source`."""
    if errors:
        raise ScenarioError("; ".join(_located(e) for e in errors))


def check_randomization_fit(scenario) -> None:
    """Raise ScenarioError with `randomization_fit`'s error (led by its file and line inside
    `scenario_source`, as `check_fit`'s)."""
    _raise_located(randomization_fit(scenario))


# Wall time of one plant step of this station (shared/docs/drake-notes.md: ~120 µs for a 1 ms
# step on one core), and the episode length past which a scenario is warned about.
STEP_WALL_S = 120e-6
SLOW_EPISODE_S = 3600.0


def slow_run(sim_s: float, dt: float) -> str | None:
    """None, or the tail of a warning ("… steps, about … h of wall time …") when `sim_s`
    seconds of sim time in plant steps of `dt` s would take over SLOW_EPISODE_S of wall time
    at STEP_WALL_S a step (for `runtime_fit` and `ffc-twin bench station`)."""
    wall = sim_s / dt * STEP_WALL_S
    if wall <= SLOW_EPISODE_S:
        return None
    return (f"in steps of plant_config.time_step = {dt:g} s: {sim_s / dt:.3g} steps, about "
            f"{wall / 3600:.3g} h of wall time at {STEP_WALL_S * 1e6:.0f} µs a step")


def runtime_fit(scenario) -> list[str]:
    """A warning (none or one) when the simulated episode's sim-time bound, in plant steps,
    would take over SLOW_EPISODE_S of wall time (plant_config.time_step 1e-9, a settle_time of
    1e9 s ran for hours before the episode's own limit)."""
    from twin.episode import episode_time_limit

    t_max = episode_time_limit(scenario)
    slow = slow_run(t_max, scenario.plant_config.time_step)
    if slow is None:
        return []
    return [f"an episode may run up to {t_max:.4g} s of sim time (memory.max_iterations = "
            f"{scenario.memory.max_iterations} cycles of the motion) {slow}"]


# The stream's jitter (samples) a stroke's count may show beyond floor/ceil of its duration ×
# rate, as the tactile driver allows it (twin.hardware: `_unfit_stroke`).
STROKE_JITTER_SAMPLES = 2


def hardware_fit(scenario) -> list[str]:
    """Errors (each naming its fields) of the rig's thresholds against the sensor's rate and
    the motion: settings under which every healthy stroke would end as a sensor fault or be
    refused (module docstring, "Hardware thresholds")."""
    h, rate = scenario.hardware, scenario.sensor.sample_rate
    errors = []
    _, most = stroke_samples(scenario)
    if h.min_stroke_samples > most + STROKE_JITTER_SAMPLES:
        errors.append(
            f"hardware.min_stroke_samples = {h.min_stroke_samples} is more than a stroke gives: "
            f"it lasts {stroke_duration(scenario):.3f} s (motion), at most {most} samples at "
            f"sensor.sample_rate = {rate:g} Hz: every stroke would end as \"samples were lost\" "
            f"(set it to {most} or fewer, 0 = no check)")
    # The driver stamps a sample when its poll reads it: a healthy stream shows gaps of up to
    # one sample period plus one poll period between two stamps.
    gap = 1.0 / rate + h.update_period
    if h.stall_timeout <= gap:
        errors.append(
            f"hardware.stall_timeout = {h.stall_timeout:g} s is not longer than the gap a "
            f"healthy stream shows: one sample period at sensor.sample_rate = {rate:g} Hz "
            f"({1e3 / rate:.3g} ms) plus one hardware.update_period = {h.update_period:g} s "
            f"poll ({1e3 * gap:.3g} ms in all): every stroke would end as \"stream stalled\" "
            "(the shipped 0.5 s allows about 20 samples' silence)")
    m = scenario.motion
    if len(h.home_pose) == 6 and len(h.workspace_min) == 3:
        bottom = h.home_pose[2] - m.approach_height - m.insert_depth
        if bottom < h.workspace_min[2]:
            errors.append(
                f"the descent ends at z = {bottom:.6g} m (hardware.home_pose z = "
                f"{h.home_pose[2]:g} m − motion.approach_height − motion.insert_depth), below "
                f"hardware.workspace_min z = {h.workspace_min[2]:g} m: the safety check would "
                "refuse every stroke")
    return errors


def reach_fit(scenario) -> list[str]:
    """Warnings (none or one) for the rig: the largest move the driver accepts
    (`hardware.max_action_regions` regions of δ) taken from the home pose must stay inside the
    workspace box, or the first such correction faults the rig (the safety check refuses it)."""
    h = scenario.hardware
    if len(h.home_pose) != 6 or len(h.workspace_min) != 3 or len(h.workspace_max) != 3:
        return []
    move = h.max_action_regions * scenario.regions.width_mm * 1e-3
    x, lo, hi = h.home_pose[0], h.workspace_min[0], h.workspace_max[0]
    if lo <= x - move and x + move <= hi:
        return []
    return [f"the largest correction the driver accepts, hardware.max_action_regions = "
            f"{h.max_action_regions} × regions.width_mm = {scenario.regions.width_mm:g} mm "
            f"= {1e3 * move:g} mm from hardware.home_pose x = {x:g} m, leaves the workspace x "
            f"[{lo:g}, {hi:g}] m: the safety check would refuse it and fault the rig (lower "
            "max_action_regions or widen the box)"]


def scenario_fit(scenario, model_length: int | None = None, *, hardware: bool = False,
                 model_width_mm: float | None = None,
                 trained_samples=SCENARIO_MODEL) -> tuple[list[str], list[str]]:
    """(errors, warnings) of every check here: the model's, `stroke_fit` and `label_width_fit`
    (skipped when `model_length` is None; `model_width_mm` the δ its labels mean, None: that of
    the scenario's model, `scenario_model_width`; `trained_samples` the (fewest, most) samples
    of its training strokes, None where it records none, by default the scenario's model's,
    `scenario_model_strokes`), for the rig (`hardware`) `hardware_fit` and `reach_fit` and, for
    the simulated station (a rig's edges are measured on it, and it runs at wall clock),
    `servo_fit`, `edges_fit`, `width_fit` and `runtime_fit`."""
    if model_length and isinstance(trained_samples, str) and trained_samples == SCENARIO_MODEL:
        trained_samples = scenario_model_strokes(scenario, hardware)
    errors, notes = (stroke_fit(scenario, model_length, hardware=hardware,
                                trained_samples=trained_samples) if model_length
                     else ([], []))
    if model_length:
        if model_width_mm is None:
            model_width_mm = scenario_model_width(scenario, hardware)
        notes = notes + label_width_fit(scenario, model_width_mm)
    if hardware:
        errors = errors + hardware_fit(scenario)
        notes = notes + reach_fit(scenario)
    else:
        errors = errors + servo_fit(scenario)
        notes = notes + edges_fit(scenario) + width_fit(scenario) + runtime_fit(scenario)
    return errors, notes


def servo_fit(scenario) -> list[str]:
    """Errors (none or more) of the motion speeds the simulated arm's servo cannot follow
    (`twin.station_config.servo_problems`; MakeStation refuses them too, this says it before
    any work), as ValidateScenario words them. The rig's arm follows its own limits."""
    from twin.station_config import servo_problems

    return _field_errors(servo_problems(scenario))


def scenario_where(filename, scenario_name, *fields: str) -> str:
    """`file:line (scenario `Name`)` where scenario `scenario_name` (None: "Default") of
    `filename` (None: the packaged default.yaml) sets the first of `fields` (dotted paths) it
    sets, as LoadScenario names the values it refuses; the file alone where it sets none (the
    dataclass defaults)."""
    from pathlib import Path

    from twin.scenario import DEFAULT_SCENARIO_NAME, _precheck, default_scenario_file

    filename = filename or default_scenario_file()
    name = scenario_name or DEFAULT_SCENARIO_NAME
    try:
        lines = _precheck(filename=Path(filename), child_name=name)
        line = next((lines[f] for f in fields if lines.get(f)), None)
    except Exception:  # noqa: BLE001 - it loaded a moment ago; a location is only a courtesy
        line = None
    return f"{filename}{f':{line}' if line else ''} (scenario `{name}`)"


def named_fields(message: str) -> list[str]:
    """The scenario fields (`section.field`, dotted) `message` names, in order."""
    import dataclasses as dc

    from twin.scenario import Scenario

    sections = {f.name for f in dc.fields(Scenario)}
    return [f for f in dict.fromkeys(re.findall(r"\b[a-z_]+(?:\.[a-z_]+)+\b", message))
            if f.split(".", 1)[0] in sections]


# (filename, scenario_name) of the scenario the running command loaded (`scenario_source`)
_SOURCE = contextvars.ContextVar("scenario_fit_source", default=None)


@contextlib.contextmanager
def scenario_source(filename, scenario_name):
    """Within the block, `check_fit`'s errors and warnings lead with `scenario_where` of the
    scenario file `filename` (None: the packaged default) and its scenario `scenario_name`:
    for a command whose controllers (`MakeController` runs `check_fit`) are built from it."""
    token = _SOURCE.set((filename, scenario_name))
    try:
        yield
    finally:
        _SOURCE.reset(token)


def _located(message: str) -> str:
    """`message` led by where the scenario of `scenario_source` sets the first field it
    names; as it is outside such a block."""
    source = _SOURCE.get()
    if source is None:
        return message
    return f"{scenario_where(*source, *named_fields(message))}: {message}"


def check_servo_fit(scenario, *source) -> None:
    """Raise ScenarioError with `servo_fit`'s errors, led by their file and line inside
    `scenario_source` (as `check_fit`'s), or of `source` = (filename, scenario_name) where
    given: MakeStation's simulated path, and before any work the commands that build
    stations without a controller (dataset --engine physics, calibrate edges, bench station,
    the twin emulator)."""
    with scenario_source(*source) if source else contextlib.nullcontext():
        _raise_located(servo_fit(scenario))


def check_fit(scenario, model_length: int | None = None, *, hardware: bool = False,
              model_width_mm: float | None = None, trained_samples=SCENARIO_MODEL) -> list[str]:
    """Raise ScenarioError with every error of `scenario_fit`; warn (ScenarioFitWarning) each
    of its warnings and return them. Inside `scenario_source` each leads with its file, line
    and scenario name (the returned warnings too)."""
    errors, notes = scenario_fit(scenario, model_length, hardware=hardware,
                                 model_width_mm=model_width_mm, trained_samples=trained_samples)
    _raise_located(errors)
    notes = [_located(note) for note in notes]
    for note in notes:
        warnings.warn(note, ScenarioFitWarning, stacklevel=2)
    return notes
