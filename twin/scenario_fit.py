"""Does a scenario fit its models: strokes the perception model can read, region edges the
geometry gives?

Strokes
-------

The TCN reads the first T samples of a stroke (its TcnConfig.length, 66 for the shipped
models), pads a shorter one with its last sample and refuses one under T/2. It was trained on
strokes of 58–75 samples (45 Hz over the recorded rig's descent and dwell). A scenario that
changes `sensor.sample_rate`, `sensor.latency`, `sensor.max_samples` or the stroke's motion
(`motion.approach_height`, `insert_depth`, `insert_speed`, `settle_time`,
`stroke_includes_ascent`) changes what the model sees: a 100 Hz sensor gives 154 samples, of
which the model reads the first 43 %; a one-second latency fills the series with rest noise.
Each of those once ended an episode as a confident false stop with no warning.

`stroke_fit(scenario, model_length)` returns (errors, warnings), each a message naming the
fields: an error where the model cannot read the strokes at all (they are refused, cut, or
mostly not the stroke), a warning where they leave the range it was trained on.

Region edges
------------
`regions.edges_mm` [P_L, P_R] are measured in the twin (`ffc-twin calibrate edges`) for one
socket and FFC; they label every stroke (`truth.status`) and so decide whether a stop is
correct. Changed geometry with the old edges labels strokes M that do not insert (socket
clearance 0.2 mm: the twin captures ±0.25 mm, the default edges say ±0.419). `edges_fit`
warns when P_R − P_L is more than EDGES_TOLERANCE off the capture range the geometry allows
(clearance plus the chamfer lead-ins; the shipped edges are 5 % above it).

`check_fit` raises the errors as one ScenarioError and issues the warnings as
`ScenarioFitWarning`.
"""

import warnings

from twin.scenario import ScenarioError

# The published strokes: 58–75 samples, and their largest |reading| on any channel.
PUBLISHED_STROKE_SAMPLES = (58, 75)
PUBLISHED_PEAK_COUNTS = 592.0


EDGES_TOLERANCE = 0.25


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


def stroke_samples(scenario) -> int:
    """Samples the sensor takes over one stroke (the first at its rising edge)."""
    return int(stroke_duration(scenario) * scenario.sensor.sample_rate) + 1


def stroke_fit(scenario, model_length: int) -> tuple[list[str], list[str]]:
    from twin.sensor import latency_samples

    s = scenario.sensor
    n = stroke_samples(scenario)
    lag = latency_samples(s)
    lo, hi = PUBLISHED_STROKE_SAMPLES
    stroke = (f"a stroke lasts {stroke_duration(scenario):.3f} s (motion), {n} samples at "
              f"sensor.sample_rate = {s.sample_rate:g} Hz")
    errors, notes = [], []
    if s.max_samples < min(n, model_length):
        errors.append(f"sensor.max_samples = {s.max_samples} keeps only the first "
                      f"{s.max_samples} samples, and {stroke}: every stroke would be cut")
    if n < model_length / 2:
        errors.append(f"{stroke}, under half the perception model's T = {model_length}: "
                      "every stroke would be refused")
    elif n > 2 * model_length:
        errors.append(f"{stroke}: the perception model reads the first T = {model_length}, "
                      f"under half of each stroke (it was trained on strokes of {lo}-{hi} "
                      "samples)")
    elif not lo <= n <= hi:
        notes.append(f"{stroke}; the perception model was trained on strokes of {lo}-{hi} "
                     f"samples (it reads the first T = {model_length}): expect misreadings")
    if lag and n - lag < model_length / 2:
        errors.append(f"sensor.latency = {s.latency:g} s delays every reading by {lag} samples "
                      f"and {stroke}: under half the model's T = {model_length} would be the "
                      "stroke")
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


def edges_fit(scenario) -> list[str]:
    """Warnings (none or one) on `regions.edges_mm` against the twin's geometry."""
    from twin.station import geometric_capture_range_mm

    lo, hi = scenario.regions.edges_mm
    width, geometric = hi - lo, geometric_capture_range_mm(scenario)
    if abs(width - geometric) <= EDGES_TOLERANCE * geometric:
        return []
    return [f"regions.edges_mm = [{lo:g}, {hi:g}] ({width:.3f} mm wide) is far from the "
            f"{geometric:.3f} mm this socket and FFC can capture (socket.clearance plus the "
            "chamfer lead-ins): the edges were measured for another geometry, and strokes "
            "labelled M (truth.status 0) may not insert; measure them with "
            "`ffc-twin calibrate edges --write`"]


def check_fit(scenario, model_length: int | None = None, *, edges: bool = True) -> list[str]:
    """Raise ScenarioError with every error of `stroke_fit` (skipped when `model_length` is
    None); warn (ScenarioFitWarning) each warning of it and, with `edges`, of `edges_fit`;
    return the warnings (a study's notes)."""
    errors, notes = stroke_fit(scenario, model_length) if model_length else ([], [])
    if errors:
        raise ScenarioError("; ".join(errors))
    if edges:
        notes = notes + edges_fit(scenario)
    for note in notes:
        warnings.warn(note, ScenarioFitWarning, stacklevel=2)
    return notes
