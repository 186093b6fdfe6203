"""The typed Scenario that drives everything, loaded the way Drake's hardware_sim does.

`LoadScenario(filename=..., scenario_name=..., data=...)` reads YAML with
`pydrake.common.yaml.yaml_load_typed`: unknown keys and wrong types fail with Drake's message,
which names the field. Every default is valid (`Defaults: {}` in `test_scenarios.yaml`).
A scenario file is a map of named scenarios; `scenario_name` picks one. YAML anchors and
aliases (`&base`, `*base`, `<<: *base`; Drake's loader drops top-level `_name` keys, a place
for templates) may share blocks between scenarios; a text whose aliases, once expanded, add
more than MAX_YAML_VALUES values to the ones it writes out is refused before anything expands
it (`check_yaml_expansion`); a file of many scenarios written out, however large, is not.
An integer YAML 1.1 reads in another base than the command-line options do (`010` octal 8,
`0x10`, `0b11`, `1:30` base 60) is refused in a number field, and an unquoted number in a text
field, naming the file and line (`_check_number_forms`).

No `from __future__ import annotations` here: yaml_load_typed needs real type objects.
"""

import dataclasses as dc
import math
import sys
import typing
from importlib import resources
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed, yaml_load, yaml_load_typed
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.analysis import SimulatorConfig
from pydrake.visualization import VisualizationConfig

from perception.config import PerceptionConfig
from reliability.config import MemoryConfig
from studies.config import StudyConfig
from twin.hardware_config import (
    MIN_REALTIME_RATE,
    HardwareConfig,
    hardware_problems,
    loopback_problem,
)
from twin.regions import offset_range
from twin.sensor_config import SensorConfig, ValidateSensorConfig, chip_position_problem
from twin.station_config import (
    ArmConfig,
    FfcConfig,
    GripperConfig,
    MotionConfig,
    PadConfig,
    SocketConfig,
    station_problems,
)

DEFAULT_SCENARIO_NAME = "Default"


def _default_plant_config() -> MultibodyPlantConfig:
    # SAP with near-rigid threshold 0: the default 1.0 lets a light pad+FFC sink into the socket
    # wall (shared/docs/drake-notes.md).
    return MultibodyPlantConfig(
        time_step=1e-3,
        discrete_contact_approximation="sap",
        contact_model="hydroelastic_with_fallback",
        sap_near_rigid_threshold=0.0,
    )


def _default_visualization() -> VisualizationConfig:
    # Meshcat only on request (`--meshcat`); no LCM publishing (no multicast here).
    return VisualizationConfig(lcm_bus="", publish_period=1 / 32, enable_meshcat_creation=False)


# `visualization` is Drake's VisualizationConfig, applied to the meshcat that `simulate
# --meshcat` and `view` start (twin.meshcat_viz.AddStationVisualization) as Drake's
# ApplyVisualizationConfig would, except for LCM: publish_period, publish_illustration,
# default_illustration_color, publish_proximity (a "proximity" layer, hidden until switched on
# in meshcat's controls), default_proximity_color, initial_proximity_alpha, publish_contacts
# (the contact forces, scaled for this station's ~0.1-5 N), delete_on_initialization_event
# and enable_alpha_sliders. The fields below have no effect here and must keep their default,
# so a value set in them is refused rather than ignored:
_UNUSED_VISUALIZATION = {
    "lcm_bus": "this project publishes no LCM (meshcat only)",
    "enable_meshcat_creation": "meshcat is started by `simulate --meshcat` and `view` alone",
    "publish_inertia": "the meshcat views draw no inertia (pydrake binds no InertiaVisualizer), "
                       "so Drake's default true stays as it is",
}


@dc.dataclass
class RegionConfig:
    # Region width δ (mm) = connector clearance; n regions each side of M.
    width_mm: float = 0.5
    n: int = 3
    # Insertable region M = [P_L, P_R] (mm); `ffc-twin calibrate edges` measures it in the twin
    # (default station, bisection to 0.005 mm: clearance 0.5 + chamfers 2 × 0.15 = 0.8 mm
    # geometric; brackets' midpoints -0.4175 / +0.4212 mm, 0.839 mm wide; kept symmetric as the
    # geometry is, at their mean).
    edges_mm: list[float] = dc.field(default_factory=lambda: [-0.419, 0.419])


@dc.dataclass
class Scenario:
    random_seed: int = 0
    plant_config: MultibodyPlantConfig = dc.field(default_factory=_default_plant_config)
    simulator_config: SimulatorConfig = dc.field(default_factory=SimulatorConfig)
    visualization: VisualizationConfig = dc.field(default_factory=_default_visualization)
    regions: RegionConfig = dc.field(default_factory=RegionConfig)
    arm: ArmConfig = dc.field(default_factory=ArmConfig)
    gripper: GripperConfig = dc.field(default_factory=GripperConfig)
    pad: PadConfig = dc.field(default_factory=PadConfig)
    ffc: FfcConfig = dc.field(default_factory=FfcConfig)
    socket: SocketConfig = dc.field(default_factory=SocketConfig)
    motion: MotionConfig = dc.field(default_factory=MotionConfig)
    sensor: SensorConfig = dc.field(default_factory=SensorConfig)
    perception: PerceptionConfig = dc.field(default_factory=PerceptionConfig)
    memory: MemoryConfig = dc.field(default_factory=MemoryConfig)
    study: StudyConfig = dc.field(default_factory=StudyConfig)
    hardware: HardwareConfig = dc.field(default_factory=HardwareConfig)


# Upper bounds of the integer fields that size arrays (a typo of 1e9 must not allocate GiB).
MAX_FFC_LINKS = 100
MAX_ITERATIONS = 1000
MAX_SERIES_LENGTH = 1024
# sensor.sample_rate (Hz): each sample is a Drake event and a row of every stroke; the
# published rig samples at 45 Hz, and a 1e9 Hz typo asked `dataset generate` for 11 GiB.
MAX_SAMPLE_RATE = 10_000.0
# simulator_config.start_time (s): the time limits count from it; beyond this, a double's
# spacing (1e-10 s at 1e6) starts to eat into the plant step.
MAX_START_TIME = 1.0e6
# perception.poll_period (s) against the sequencer's wait for a stroke's perception
# (twin.controller.MEMORY_TIMEOUT_S = 1 s): each stroke waits up to one poll for it.
POLL_PERIOD_TIMEOUT_FRACTION = 0.1
# The text fields that name a file, folder, device or model file's URL. A NUL character in one
# (YAML's "\0" escape) names nothing the system can open: `ValidateScenario` refuses it,
# naming the field, where `simulate` ended in a traceback ("embedded null byte") at the
# path's first use.
PATH_FIELDS = ("arm.model_url", "perception.model_dir", "memory.counts_file", "study.out_dir",
               "hardware.sensor_device", "hardware.emulator_data_dir", "hardware.log_file")


class ScenarioError(ValueError):
    """A scenario that parses but describes something impossible; names the field and value."""


def default_scenario_file() -> Path:
    return Path(str(resources.files("studies.scenarios") / "default.yaml"))


def _fields_of(schema):
    """(name, type) pairs of our dataclasses and of Drake's bound config structs."""
    if dc.is_dataclass(schema):
        hints = typing.get_type_hints(schema)
        return [(f.name, hints[f.name]) for f in dc.fields(schema)]
    fields = getattr(schema, "__fields__", None)
    if fields is not None:
        return [(f.name, f.type) for f in fields]
    return None


def _scalar_fits(value, schema):
    """Whether `value` is of scalar field type `schema` (bool, int, float, str; a bool is no
    number here); None for any other type."""
    import numbers

    if schema is bool:
        return isinstance(value, bool)
    if schema is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if schema is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if schema is str:
        return isinstance(value, str)
    return None


def _check_node(node, schema, path: str, where: str, lines=None):
    """Name the dotted field path of an unknown key or a wrong type before Drake parses it.

    Drake's own message names the key but not its section; this walker adds the section, the
    file and (from `lines`, {field path: line}) the line. Types it does not know (e.g. Rgba)
    are left to Drake.
    """
    lines = lines or {}
    fields = _fields_of(schema)

    def at(p):
        line = lines.get(p) or lines.get(p.rpartition(".")[0])
        return f"{where}:{line}" if line else where

    if fields is not None:
        if node is None:
            # `memory:` with nothing under it is YAML null, which Drake's loader cannot apply.
            what = f"`{path}`" if path else "the scenario"
            raise ScenarioError(f"{at(path)}: {what} is empty (YAML null): give its fields, write "
                                "`{}` for its defaults, or leave the key out")
        if not isinstance(node, dict):
            raise ScenarioError(f"{at(path)}: `{path or '<root>'}` must be a mapping, got {node!r}")
        known = dict(fields)
        for key, value in node.items():
            sub = f"{path}.{key}" if path else str(key)
            if key == "_tag":
                # pydrake's yaml_load turns `!Name {...}` into this key: a tag selects a
                # variant's alternative, and no scenario field is a variant.
                raise ScenarioError(
                    f"{at(path)}: `{path or '<root>'}` carries the YAML tag `{value}`: no "
                    "scenario field takes a tag (they select a variant's type in Drake's "
                    "scenarios); write the mapping without it")
            if key not in known:
                raise ScenarioError(
                    f"{at(sub)}: unknown scenario key `{sub}` (known in `{path or '<root>'}`: "
                    f"{', '.join(sorted(known))})")
            _check_node(value, known[key], sub, where, lines)
        return
    origin = typing.get_origin(schema)
    if origin is list:
        if not isinstance(node, list):
            raise ScenarioError(f"{at(path)}: `{path}` must be a list, got {node!r}")
        (item,) = typing.get_args(schema) or (None,)
        for i, value in enumerate(node):
            if item is not None:
                _check_node(value, item, f"{path}[{i}]", where, lines)
        return
    ok = _scalar_fits(node, schema)
    if ok is None:
        return
    if schema is float and isinstance(node, str):
        # YAML 1.1 reads `1.0e9` (no exponent sign) as a string; Drake's typed loader still
        # parses it as a float, so accept any string that is a finite-or-not float literal.
        try:
            float(node)
            ok = True
        except ValueError:
            ok = False
    if not ok:
        raise ScenarioError(
            f"{at(path)}: scenario field `{path}` must be {schema.__name__}, got {node!r}")


def _field_lines(node, where: str, prefix: str = "") -> dict:
    """{dotted field path: 1-based line of its key} of a composed YAML mapping node. A key
    repeated in one mapping is an error here: PyYAML and Drake's loader keep the last one
    silently."""
    import yaml

    lines = {}
    if isinstance(node, yaml.MappingNode):
        seen = {}
        merged = []  # the mappings a `<<: *anchor` (or `<<: [*a, *b]`) brings in
        for key_node, value_node in node.value:
            key, mark = key_node.value, key_node.start_mark
            if key_node.tag == "tag:yaml.org,2002:merge":
                sources = value_node.value if isinstance(value_node, yaml.SequenceNode) \
                    else [value_node]
                merged.extend(sources)
                continue
            if isinstance(key_node, yaml.ScalarNode) and key in seen:
                raise ScenarioError(f"{where}:{mark.line + 1}:{mark.column + 1}: not valid YAML: "
                                    f"duplicate key `{key}` (first at line {seen[key]})")
            seen[key] = mark.line + 1
            path = f"{prefix}{key}"
            lines[path] = mark.line + 1
            lines.update(_field_lines(value_node, where, path + "."))
        # A merged key names the line where the anchor wrote it. The merge is shallow: a key
        # written here replaces the merged one whole (its sub-keys too), and of several merged
        # mappings the first to give a key wins, as YAML has it.
        for source in merged:
            for path, line in _field_lines(source, where, prefix).items():
                top = path[len(prefix):].split(".", 1)[0]
                if top not in seen:
                    lines.setdefault(path, line)
    return lines


# The most YAML values (scalars and collections) a scenario text's aliases may add to those it
# writes out, once expanded (an alias of a node of k values adds k - 1). Written out, the
# packaged default.yaml holds 41 values, hil.yaml 25, test_scenarios.yaml 478 and one whole
# DumpScenario 524; a file sharing a whole dumped scenario as a base among 100 others adds
# ~52,000. Nested aliases ("billion laughs": 10 aliases of 10 aliases ...) make a 900-byte text
# stand for 10^8 values: every reader that walks the text as a tree (the line map below, the
# field check, a message's repr of a value, Drake's typed loader) expanded them, for minutes
# and GiB. What the text writes out is not bounded here: a reader's work on it grows with
# the text (200 dumped scenarios, 1.1 MB, are 105,000 values: refused when the bound counted
# them too).
MAX_YAML_VALUES = 100_000
# Past MAX_YAML_VALUES, aliases may still add up to this many times the values the text writes
# out (each alias one): a sweep file of n scenarios each `<<: *base` over one whole dumped base
# adds ~130 per value written, at any n (200 such were refused at a fixed 100,000, though their
# expansion grows with the text), while nested aliases add 10^8 to ~100 written.
YAML_ALIAS_RATIO = 200


def check_yaml_expansion(text: str, where: str, most: int | None = None) -> None:
    """ScenarioError when YAML `text`'s aliases, expanded, add more than `most` values (None:
    `MAX_YAML_VALUES`), and more than `YAML_ALIAS_RATIO` times those it writes out, to them (naming `where`, the line of the alias that goes past it and what it brings
    in), or when an alias lies inside the node its anchor names (a recursive structure:
    endless).

    Counted over the parser's events, an alias as the size of its anchor's node, so the cost
    is one parse of the text whatever the aliases stand for. Syntax errors are the parser's
    yaml.YAMLError (the caller names them); an alias of no anchor is left to the composer's
    own error. Anchors and aliases within the bound (a block shared by two scenarios,
    `<<: *base` merges) are untouched."""
    import yaml

    most = MAX_YAML_VALUES if most is None else most
    written = 0  # values the text writes out, an alias as one
    sizes = {}  # anchor -> values its node stands for, aliases expanded
    open_ = []  # (anchor, values counted when its collection started) of the open collections
    total = 0  # values of the document so far, aliases expanded
    added = 0  # of those, what aliases added to the text's own (over all documents)
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.DocumentStartEvent):
            sizes.clear()  # (anchors are a document's own)
            continue
        if isinstance(event, yaml.AliasEvent):
            if any(anchor == event.anchor for anchor, _ in open_):
                raise ScenarioError(
                    f"{where}:{event.start_mark.line + 1}: the alias `*{event.anchor}` lies "
                    f"inside the node `&{event.anchor}` names (a recursive YAML structure, "
                    "endless when read as a tree): not a scenario")
            n = sizes.get(event.anchor, 1)
            added += n - 1
            written += 1
            if added > max(most, YAML_ALIAS_RATIO * written):
                raise ScenarioError(
                    f"{where}:{event.start_mark.line + 1}: its YAML aliases add more than "
                    f"{max(most, YAML_ALIAS_RATIO * written):,} values to the {written:,} it "
                    f"writes out (the alias `*{event.anchor}` here brings in {n:,}; a scenario "
                    "has about 500; the bound: MAX_YAML_VALUES, or YAML_ALIAS_RATIO times the "
                    "values written): not a scenario a reader should expand (nested aliases?); "
                    "a file of your own: write the scenarios out (DumpScenario) or split it")
        elif isinstance(event, (yaml.ScalarEvent, yaml.CollectionStartEvent)):
            n = 1
            written += 1
        elif isinstance(event, yaml.CollectionEndEvent):
            anchor, start = open_.pop()
            if anchor is not None:
                sizes[anchor] = total - start
            continue
        else:
            continue
        total += n
        if isinstance(event, yaml.CollectionStartEvent):
            open_.append((event.anchor, total - 1))
        elif isinstance(event, yaml.ScalarEvent) and event.anchor is not None:
            sizes[event.anchor] = 1


# YAML 1.1 (PyYAML, which Drake's loaders use) reads a plain integer in other bases too: a
# leading 0 is octal (`010` = 8), `0x10` hexadecimal (16), `0b11` binary (3), `1:30` base 60
# (90), with a sign and underscores as it allows; YAML 1.2 and the command-line options
# (Python's int(): `--seed 010` is 10, the others refused) read them otherwise. Where one reads
# as another number than int() makes of its text, a number field refuses it
# (`_check_number_forms`): one text meant two seeds. (`00`, `07`: the same number either way.)
_YAML_INT_TAG = "tag:yaml.org,2002:int"
_YAML_FLOAT_TAG = "tag:yaml.org,2002:float"
_YAML_INT_KINDS = ((r"[-+]?0b[0-1_]+", "binary"), (r"[-+]?0x[0-9a-fA-F_]+", "hexadecimal"),
                   (r"[-+]?0[0-7_]+", "octal (a leading 0)"),
                   (r"[-+]?[1-9][0-9_]*(?::[0-5]?[0-9])+", "base-60 (h:mm:ss)"))


def _merged_entries(node) -> list:
    """(key, value node) of a composed YAML mapping as the loader reads it: its own keys, then
    those its `<<` merges bring in that it does not write (shallow: a key written here replaces
    the merged one whole; of several merged mappings the first to give a key wins)."""
    import yaml

    entries, merged = [], []
    for key_node, value_node in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            merged.extend(value_node.value if isinstance(value_node, yaml.SequenceNode)
                          else [value_node])
        elif isinstance(key_node, yaml.ScalarNode):
            entries.append((key_node.value, value_node))
    given = {key for key, _ in entries}
    for source in merged:
        if isinstance(source, yaml.MappingNode):
            for key, value_node in _merged_entries(source):
                if key not in given:
                    given.add(key)
                    entries.append((key, value_node))
    return entries


def _check_number_forms(node, schema, path: str, where: str) -> None:
    """ScenarioError naming the file, line and field of a scalar that YAML 1.1 reads as an
    integer in another base than 10 (`_YAML_INT_KINDS`) where it sets a number field (int, or
    float, which takes it as the same number), and of an unquoted number where it sets a text
    field (`perception.session: 010101` read as the octal 4161: quoted, it is the text).

    Walks the composed YAML `node` (its scalars as written, with their lines) along the
    scenario's field types, through `<<` merges as the loader applies them (`_merged_entries`).
    What does not fit the schema (unknown keys, wrong shapes) is left to `_check_node`."""
    import re

    import yaml

    fields = _fields_of(schema)
    if fields is not None:
        if not isinstance(node, yaml.MappingNode):
            return
        known = dict(fields)
        for key, value_node in _merged_entries(node):
            if key in known:
                _check_number_forms(value_node, known[key], f"{path}.{key}" if path else key,
                                    where)
        return
    if typing.get_origin(schema) is list:
        (item,) = typing.get_args(schema) or (None,)
        if item is not None and isinstance(node, yaml.SequenceNode):
            for i, value in enumerate(node.value):
                _check_number_forms(value, item, f"{path}[{i}]", where)
        return
    if not isinstance(node, yaml.ScalarNode):
        return
    text, at = node.value, f"{where}:{node.start_mark.line + 1}"
    if node.tag not in (_YAML_INT_TAG, _YAML_FLOAT_TAG) or schema not in (int, float, str):
        return
    try:
        value = yaml.safe_load(text)
    except (yaml.YAMLError, ValueError):
        value = None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        value = None  # (an explicit `!!int` on a text no base reads: the loader's own error)
    if schema is str:
        if node.style is None:  # (unquoted: quoted with an explicit `!!int`, it was meant)
            raise ScenarioError(
                f"{at}: scenario field `{path}` must be str: YAML reads the unquoted {text} as "
                f"a number{'' if value is None else f' ({value})'}; write it in quotes, "
                f"\"{text}\", for the text")
        return
    if node.tag != _YAML_INT_TAG:
        return
    try:
        decimal = int(text)  # (as the command-line options read it: `_int_at_least`)
    except ValueError:
        decimal = None
    if decimal is None or decimal != value:
        kind = next((k for form, k in _YAML_INT_KINDS if re.fullmatch(form, text)),
                    "non-decimal")
        raise ScenarioError(
            f"{at}: scenario field `{path}` = {text} is YAML 1.1's {kind} notation: "
            + ("" if value is None else f"the scenario loader reads it as {value}, ")
            + f"where YAML 1.2 and the command-line options (`--seed {text}`) "
            + ("refuse it" if decimal is None else f"read it as {decimal}")
            + ": write the decimal number meant; a text value goes in quotes")


def _precheck(*, filename=None, data=None, child_name=None) -> dict:
    """Check the YAML before Drake's loader sees it (syntax, repeated keys, unknown keys and
    types, each named with file and line); returns {field path: line} for the value checks."""
    where = str(filename) if filename is not None else "<scenario text>"
    try:
        return _precheck_text(where, filename=filename, data=data, child_name=child_name)
    except RecursionError:
        # The YAML reader and the walkers recurse once per level: thousands of nested `[`/`{`
        # exhaust Python's stack (no scenario is nested more than a few levels).
        raise ScenarioError(f"{where}: nested too deeply (YAML more than "
                            f"~{sys.getrecursionlimit()} levels deep): not a scenario") from None


def _unconstructable_at(root) -> str:
    """":LINE" of the first scalar of the composed YAML `root` that PyYAML cannot construct
    (an explicit `!!int`/`!!float` tag on other text), "" when none is found."""
    import yaml

    loader = yaml.SafeLoader("")
    stack = [root]
    while stack:
        node = stack.pop()
        if isinstance(node, yaml.ScalarNode):
            try:
                loader.construct_object(node, deep=True)
            except ValueError:
                return f":{node.start_mark.line + 1}"
            except yaml.YAMLError:  # (a tag PyYAML has no constructor for: Drake's, `<<`)
                continue
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(reversed(node.value))
        elif isinstance(node, yaml.MappingNode):
            stack.extend(x for pair in reversed(node.value) for x in reversed(pair))
    return ""


def _precheck_text(where, *, filename, data, child_name) -> dict:
    import yaml

    if filename is None and not isinstance(data, str):
        raise ScenarioError(f"{where}: `data` must be YAML text (a str), got "
                            f"{type(data).__name__} (a file: `filename=`)")
    try:
        text = Path(filename).read_text() if filename is not None else data
        # Before any reader expands its aliases (this module's walkers, Drake's loaders).
        check_yaml_expansion(text, where)
        root = yaml.compose(text, Loader=yaml.SafeLoader)  # Drake's `!Type` tags compose too
        # (Drake's yaml_load reads data="" as no data and then opens filename None)
        tree = yaml_load(filename=str(filename)) if filename is not None else \
            (yaml_load(data=data) if data.strip() else None)
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{where}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:  # unreadable (permissions), vanished since the check
        raise ScenarioError(f"{where}: cannot read: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        what = " ".join(str(x) for x in (getattr(e, "context", None),
                                        getattr(e, "problem", None)) if x) or str(e)
        raise ScenarioError(f"{where}{at}: not valid YAML: {what}") from None
    except ScenarioError:  # (a ValueError: check_yaml_expansion's refusal, as it is)
        raise
    except ValueError as e:
        # An explicit tag on a text it cannot make (`!!int "abc"`): composed, not constructed.
        raise ScenarioError(f"{where}{_unconstructable_at(root)}: not a value YAML can make "
                            f"({e})") from None
    lines = _field_lines(root, where)
    scenario_node = root
    if child_name is not None and isinstance(root, yaml.MappingNode):
        scenario_node = next((v for k, v in root.value if isinstance(k, yaml.ScalarNode)
                              and k.tag != "tag:yaml.org,2002:merge" and k.value == child_name),
                             None)
    if child_name is not None:
        if tree is None or (isinstance(text, str) and not text.strip()):
            raise ScenarioError(f"{where}: holds nothing (empty, or comments only): a scenario "
                                f"file holds `{child_name}:` and its fields (`{child_name}: {{}}` "
                                "for the defaults)")
        if not isinstance(tree, dict) or child_name not in tree:
            names = ", ".join(sorted(tree)) if isinstance(tree, dict) else "none"
            raise ScenarioError(f"{where}: no scenario named `{child_name}` (has: {names})")
        tree = tree[child_name]
        lines = {k[len(child_name) + 1:]: v for k, v in lines.items()
                 if k.startswith(child_name + ".")}
    # (before the type check: it would name `010101` for a text field as the number 4161)
    _check_number_forms(scenario_node, Scenario, "", where)
    _check_node(tree, Scenario, "", where, lines)
    return lines


def _line_of(message: str, sources):
    """(where, line) of the field a value error names (`scenario field `a.b` = ...`) in the
    first of `sources` ((where, {path: line}), the text applied last first) that sets it, else
    of its nearest enclosing section there; None when no source mentions it (a default)."""
    import re

    m = re.search(r"`([A-Za-z0-9_.]+)`", message)
    if not m:
        return None
    field = m.group(1)
    for exact in (True, False):
        for where, lines in sources:
            path = field
            while path:
                if path in lines:
                    return where, lines[path]
                if exact:
                    break
                path = path.rpartition(".")[0]
    return None


def _load_typed(where: str, **kwargs) -> Scenario:
    """Drake's typed loader; what it still refuses after the precheck (a value of one of its
    own types, e.g. an Rgba of two numbers) is a ScenarioError naming `where`."""
    try:
        return yaml_load_typed(schema=Scenario, **kwargs)
    except (RuntimeError, ValueError, TypeError) as e:
        raise ScenarioError(f"{where}: Drake's loader refuses the scenario: {e}") from None


def _check_scenario_file(path: Path) -> None:
    """Refuse a scenario file that is not a regular one (symlinks followed), by os.stat before
    anything opens it: FileNotFoundError where nothing is there; ScenarioError naming the file
    and its kind (a folder, a FIFO, whose open blocked for ever, a device) or what the system
    says of the path (a symlink loop: "Too many levels of symbolic links"), where both were
    once "scenario file not found"."""
    from perception.data import FileProblem, path_note, regular_file_stat

    try:
        there = regular_file_stat(path) is not None
    except FileProblem as e:
        if e.is_folder:
            raise ScenarioError(f"scenario file {path} is a folder (give a YAML file)") from None
        # (mode None, a symlink loop say: worded as the CLI words an OSError of a path)
        raise ScenarioError(f"{path}: {e.text}" if e.mode is None
                            else f"scenario file {path}: {e.text}: give a YAML file") from None
    except ValueError:  # (os.stat's "embedded null byte")
        raise ScenarioError(f"scenario file {str(path)!r}: holds a NUL character, which no "
                            "path can") from None
    if not there:  # (a dangling symlink too)
        raise FileNotFoundError(f"scenario file not found: {path}{path_note(path)}") from None


def LoadScenario(*, filename=None, scenario_name=None, data=None, validate=True) -> Scenario:
    """Load a Scenario from a YAML file and/or text, on top of the dataclass defaults.

    - Neither `filename` nor `data`: the packaged `default.yaml`, its scenario `scenario_name`
      (default "Default").
    - `filename`: a file of named scenarios (top-level keys); `scenario_name` picks one
      (default "Default"). `data`, if given too, is a scenario *body* (its fields at the top,
      no name: `data="random_seed: 3"`) applied on top of the file's scenario.
    - `data` alone: a scenario body on top of the dataclass defaults (not on default.yaml); with
      `scenario_name` as well, `data` is instead a text of named scenarios like a file's, and
      `scenario_name` picks one (`LoadScenario(data="Default:\\n  random_seed: 3\\n")` without
      it fails: `Default` is then read as an unknown field).
    """
    if filename is not None and not str(filename).strip():
        raise ScenarioError("scenario file: the path is empty")
    if scenario_name is not None and not str(scenario_name).strip():
        raise ScenarioError("scenario name: empty (leave it out for `Default`)")
    if filename is None and data is None:
        filename = default_scenario_file()
    result = Scenario()
    file_lines, data_lines = {}, {}
    if filename is not None:
        name = scenario_name or DEFAULT_SCENARIO_NAME
        path = Path(filename)
        _check_scenario_file(path)
        file_lines = _precheck(filename=path, child_name=name)
        result = _load_typed(str(path), filename=str(path), child_name=name, defaults=result)
    if data is not None:
        if filename is None and scenario_name is not None:
            data_lines = _precheck(data=data, child_name=scenario_name)
            result = _load_typed("<scenario text>", data=data, child_name=scenario_name,
                                 defaults=result)
        else:
            data_lines = _precheck(data=data)
            result = _load_typed("<scenario text>", data=data, defaults=result)
    if validate:
        try:
            ValidateScenario(result)
        except ScenarioError as e:
            # Where the value was set: the text given on top of the file, else the file.
            found = _line_of(str(e), [("<scenario text>", data_lines), ("file", file_lines)])
            if found is not None and found[0] == "<scenario text>":
                raise ScenarioError(f"<scenario text>:{found[1]}: {e}") from None
            if filename is None:
                raise
            at = f":{found[1]}" if found is not None else ""
            raise ScenarioError(f"{filename}{at} (scenario `{scenario_name or DEFAULT_SCENARIO_NAME}`"
                                f"): {e}") from None
    return result


def DumpScenario(scenario: Scenario, name: str = DEFAULT_SCENARIO_NAME) -> str:
    """YAML text of a scenario under the top-level key `name`: a file's form, so it loads back
    (every field equal) with `LoadScenario(filename=<a file holding it>, scenario_name=name)` or
    `LoadScenario(data=text, scenario_name=name)`. A file's `scenario_name` may be left out when
    `name` is "Default"; `data=`'s never (text without it is read as a body)."""
    return f"{name}:\n" + _indent(yaml_dump_typed(scenario))


def _indent(text: str) -> str:
    return "".join("  " + line if line.strip() else line for line in text.splitlines(True))


def _check(cond: bool, field: str, value, why: str):
    if not cond:
        raise ScenarioError(f"scenario field `{field}` = {value!r}: {why}")


def _finite_positive(field: str, value: float):
    _check(isinstance(value, (int, float)) and math.isfinite(value) and value > 0, field, value,
           "must be a finite number > 0")


# Drake's words for a plant_config field in the error it raises for a value it does not know.
_PLANT_FIELD_WORDS = {"contact_model": "contact_model",
                      "discrete_contact_approximation": "discrete_contact_approximation",
                      "hydroelastic contact representation": "contact_surface_representation"}


def _check_plant_config(config) -> None:
    """Drake's own check of plant_config (its enum names, its bounds): an empty plant built
    from it, so a value Drake does not know fails here, named, not when the station is built."""
    from pydrake.multibody.plant import AddMultibodyPlant
    from pydrake.systems.framework import DiagramBuilder

    for field in ("penetration_allowance", "stiction_tolerance"):
        _finite_positive(f"plant_config.{field}", getattr(config, field))
    # (Drake DEMANDs this one in its setter: pydrake ends the process with SystemExit)
    _check(math.isfinite(config.sap_near_rigid_threshold)
           and config.sap_near_rigid_threshold >= 0, "plant_config.sap_near_rigid_threshold",
           config.sap_near_rigid_threshold, "must be a finite number >= 0")
    try:
        AddMultibodyPlant(config, DiagramBuilder())
    except (Exception, SystemExit) as e:  # Drake's own wording (a DEMAND: SystemExit)
        field = next((f for words, f in _PLANT_FIELD_WORDS.items() if words in str(e)), None)
        name = f"plant_config.{field}" if field else "plant_config"
        value = getattr(config, field) if field else "…"
        _check(False, name, value, f"Drake refuses it: {e}")


MODEL_SUFFIXES = (".urdf", ".sdf")


def arm_model_problem(url) -> str:
    """Why `arm.model_url` cannot be the station's arm ("" when it can): resolved with the
    PackageMap the station's Parser uses (`twin.models.add_model_package`), a URDF/SDF file
    that parses as one model with frames `base_link` and `tool0` and 6 actuated joints."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    from twin.models import PACKAGE_NAME, add_model_package

    if not isinstance(url, str) or not url.strip():
        return "is empty (give a package:// or file:// URL of a URDF/SDF arm model)"
    if not url.startswith(("package://", "file://")):
        return ("must be a package:// or file:// URL (Drake's Parser.AddModelsFromUrl; e.g. "
                f"package://{PACKAGE_NAME}/arm/arm6.urdf, or file:///abs/path/arm.urdf)")
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    add_model_package(parser)
    def first_line(e):  # (Drake's messages run over several lines)
        return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__

    try:
        path = Path(parser.package_map().ResolveUrl(url))
    except RuntimeError as e:
        return (f"Drake cannot resolve it ({first_line(e).removeprefix('error: ')}; known packages: "
                f"{', '.join(sorted(parser.package_map().GetPackageNames()))})")
    if not path.is_file():
        return f"resolves to {path}, which is {'a folder' if path.is_dir() else 'missing'}"
    if path.suffix.lower() not in MODEL_SUFFIXES:
        return f"resolves to {path}, not a URDF/SDF model file (.urdf or .sdf)"
    try:
        models = parser.AddModelsFromUrl(url)
    except RuntimeError as e:
        return f"Drake cannot parse {path}: {first_line(e)}"
    if len(models) != 1:
        return f"{path} holds {len(models)} models; the arm is one"
    missing = [f for f in ("base_link", "tool0") if not plant.HasFrameNamed(f, models[0])]
    if missing:
        return (f"{path} has no frame {' or '.join(missing)} (the station welds `base_link` "
                "to the world and the gripper to `tool0`)")
    if plant.num_actuators() != 6:
        return (f"{path} has {plant.num_actuators()} actuated joints; the station drives 6 "
                "(arm.kp, arm.kd)")
    return ""


def _check_visualization(v) -> None:
    _finite_positive("visualization.publish_period", v.publish_period)
    _check(math.isfinite(v.initial_proximity_alpha) and 0 <= v.initial_proximity_alpha <= 1,
           "visualization.initial_proximity_alpha", v.initial_proximity_alpha,
           "must lie in [0, 1]")
    default = _default_visualization()
    for field, why in _UNUSED_VISUALIZATION.items():
        value = getattr(v, field)
        _check(value == getattr(default, field), f"visualization.{field}", value,
               f"has no effect in ffc-twin: {why}; leave it out (default "
               f"{getattr(default, field)!r})")


def _check_types(value, schema, path: str):
    """Each field of a Scenario edited in Python holds its declared type (the YAML loader's
    values always do): `study.trials = 1.5`, `memory.gamma_target = "0.9"` or `memory = None`
    failed later as a TypeError or ran with the wrong number."""

    fields = _fields_of(schema)
    if fields is not None:
        _check(isinstance(value, schema), path or "<root>", value,
               f"must be a {schema.__name__}")
        if dc.is_dataclass(schema):  # (Drake's structs type their attributes themselves)
            for name, sub in fields:
                _check_types(getattr(value, name), sub, f"{path}.{name}" if path else name)
        return
    if typing.get_origin(schema) is list:
        _check(isinstance(value, list), path, value, "must be a list")
        (item,) = typing.get_args(schema)
        for i, v in enumerate(value):
            _check_types(v, item, f"{path}[{i}]")
        return
    ok = _scalar_fits(value, schema)
    if ok is not None:
        _check(ok, path, value, f"must be {schema.__name__}, got {type(value).__name__}")


def ValidateScenario(s: Scenario) -> None:
    """Reject impossible values before any work, naming the field and value."""
    _check_types(s, Scenario, "")
    for field in PATH_FIELDS:
        section, name = field.split(".")
        value = getattr(getattr(s, section), name)
        _check("\0" not in value, field, value, "holds a NUL character (\\0), which no path "
               "can hold (the system ends a name there)")
    # The upper bound is the stores' SQLite INTEGER (int64); `twin.cli_common.SEED_MAX` for --seed.
    _check(isinstance(s.random_seed, int) and 0 <= s.random_seed <= 2**63 - 1, "random_seed",
           s.random_seed, "must be an integer 0..9223372036854775807 (numpy's SeedSequence; "
           "stored as a 64-bit integer)")
    r = s.regions
    _finite_positive("regions.width_mm", r.width_mm)
    _check(isinstance(r.n, int) and 1 <= r.n <= 10, "regions.n", r.n, "must be an integer 1..10")
    _check(len(r.edges_mm) == 2 and all(math.isfinite(e) for e in r.edges_mm)
           and r.edges_mm[0] <= r.edges_mm[1], "regions.edges_mm",
           r.edges_mm, "must be finite [P_L, P_R] with P_L <= P_R")
    _finite_positive("plant_config.time_step", s.plant_config.time_step)
    _check_plant_config(s.plant_config)
    sim = s.simulator_config
    _finite_positive("simulator_config.max_step_size", sim.max_step_size)
    _check(math.isfinite(sim.accuracy) and 0 < sim.accuracy <= 1, "simulator_config.accuracy",
           sim.accuracy, "must lie in (0, 1]")
    _check(math.isfinite(sim.target_realtime_rate) and (
        sim.target_realtime_rate == 0 or sim.target_realtime_rate >= MIN_REALTIME_RATE),
           "simulator_config.target_realtime_rate", sim.target_realtime_rate,
           f"must be 0 (as fast as possible) or at least {MIN_REALTIME_RATE:g} (the wall "
           "clock's pace: 1 = real time; Drake's pacing sleeps in C++, where a signal does not "
           "reach it, and 1e-9 slept ~30 years per simulated second)")
    # Drake starts the context's clock there (ApplySimulatorConfig); every time limit here
    # (a cycle, an episode) counts from it. The periodic events (the plant's 1 ms step, the
    # sensor's 1/sample_rate samples, the polls) stay on grids from t = 0, as a free-running
    # rig's clocks do: a start time off those grids moves where the samples fall in a stroke
    # (up to one sample period; the series differ by that phase, ~15 counts in a sample at
    # the default 45 Hz) but not the stroke's length or physics.
    _check(isinstance(sim.start_time, (int, float)) and math.isfinite(sim.start_time)
           and 0 <= sim.start_time <= MAX_START_TIME, "simulator_config.start_time",
           sim.start_time, f"must be a finite time in [0, {MAX_START_TIME:g}] s (the sim "
           "clock's start; episodes and cycles run their full length from it)")
    _check_visualization(s.visualization)
    _finite_positive("socket.clearance", s.socket.clearance)
    _finite_positive("ffc.width", s.ffc.width)
    _finite_positive("ffc.thickness", s.ffc.thickness)
    _check(s.ffc.model in ("chain", "strip"), "ffc.model", s.ffc.model,
           "must be 'chain' or 'strip'")
    _check(s.ffc.model == "strip" or 2 <= s.ffc.links <= MAX_FFC_LINKS, "ffc.links",
           s.ffc.links, f"a chain needs 2 to {MAX_FFC_LINKS} links (each is a body and a joint "
           "of the plant; the shipped model has 4)")
    _check(s.socket.compliance in ("rigid", "compliant"), "socket.compliance",
           s.socket.compliance, "must be 'rigid' or 'compliant'")
    slot = s.ffc.width + s.socket.clearance
    _check(s.socket.housing_width > slot, "socket.housing_width", s.socket.housing_width,
           f"must exceed the slot width {slot:.6g} m (FFC width + clearance)")
    _check(s.ffc.pins >= 1, "ffc.pins", s.ffc.pins, "must be >= 1")
    _finite_positive("ffc.pitch", s.ffc.pitch)
    _check(abs(s.ffc.pins * s.ffc.pitch - s.ffc.width) <= 2 * s.ffc.pitch, "ffc.width",
           s.ffc.width, f"inconsistent with {s.ffc.pins} pins at {s.ffc.pitch} m pitch")
    m = s.memory
    _check(0.0 < m.gamma_target < 1.0, "memory.gamma_target", m.gamma_target,
           "must lie in (0, 1)")
    _check(1 <= m.max_iterations <= MAX_ITERATIONS, "memory.max_iterations", m.max_iterations,
           f"must lie in 1..{MAX_ITERATIONS} (the study's K is 10; the controller's log holds "
           "K rows)")
    _check(m.alpha >= 0 and math.isfinite(m.alpha), "memory.alpha", m.alpha,
           "must be a finite number >= 0")
    _check(math.isfinite(m.actuation_sigma_mm) and m.actuation_sigma_mm >= 0,
           "memory.actuation_sigma_mm", m.actuation_sigma_mm, "must be a finite number >= 0")
    lo, hi = offset_range(r.edges_mm, r.n * r.width_mm)  # the statuses -n..n
    span = hi - lo
    _check(m.actuation_sigma_mm <= span, "memory.actuation_sigma_mm", m.actuation_sigma_mm,
           f"must not exceed the workspace width {span:.4g} mm (P_R - P_L + 2n·δ): a move that "
           "lands anywhere is no action")
    from reliability.filter import BOUNDARIES

    _check(m.boundary in BOUNDARIES, "memory.boundary", m.boundary,
           f"must be one of {', '.join(BOUNDARIES)}")
    _check(s.study.trials >= 1, "study.trials", s.study.trials, "must be >= 1")
    # (no upper bound here: `ffc-twin study` bounds local processes, a Ray cluster may run more)
    _check(s.study.workers >= 1, "study.workers", s.study.workers, "must be >= 1")
    _check(math.isfinite(s.study.offset_margin_mm) and s.study.offset_margin_mm >= 0,
           "study.offset_margin_mm", s.study.offset_margin_mm, "must be a finite number >= 0")
    rng = s.study.offset_range_mm
    _check(len(rng) in (0, 2) and (len(rng) == 0 or (all(math.isfinite(x) for x in rng)
                                                      and rng[0] <= rng[1])),
           "study.offset_range_mm", rng, "must be [] or finite [lo, hi] with lo <= hi")
    from pydrake.systems.analysis import GetIntegrationSchemes

    schemes = GetIntegrationSchemes()
    _check(s.simulator_config.integration_scheme in schemes,
           "simulator_config.integration_scheme", s.simulator_config.integration_scheme,
           f"must be one of {', '.join(schemes)}")
    _check(s.study.bank_neighbors >= 1, "study.bank_neighbors", s.study.bank_neighbors,
           "must be >= 1")
    _check(8 <= s.perception.length <= MAX_SERIES_LENGTH, "perception.length",
           s.perception.length, f"must lie in 8..{MAX_SERIES_LENGTH} (the published strokes "
           "have 58-75 samples)")
    _finite_positive("perception.poll_period", s.perception.poll_period)
    from twin.controller import MEMORY_TIMEOUT_S

    most = POLL_PERIOD_TIMEOUT_FRACTION * MEMORY_TIMEOUT_S
    _check(s.perception.poll_period <= most, "perception.poll_period", s.perception.poll_period,
           f"must be at most {most:g} s: the controller waits {MEMORY_TIMEOUT_S:g} s for a "
           "stroke's perception before it faults the sensor link, and each stroke waits up "
           "to one poll for it")
    dt = s.plant_config.time_step
    # The check for a new stroke is cheap, but below a plant step it would run several times
    # per physics step for nothing (strokes complete at the sensor's sample ticks).
    _check(not (math.isfinite(dt) and dt > 0) or s.perception.poll_period >= dt,
           "perception.poll_period", s.perception.poll_period,
           f"must be >= plant_config.time_step = {dt} s")
    _finite_positive("sensor.sample_rate", s.sensor.sample_rate)
    _check(s.sensor.sample_rate <= MAX_SAMPLE_RATE, "sensor.sample_rate", s.sensor.sample_rate,
           f"must be at most {MAX_SAMPLE_RATE:g} Hz (the published rig samples at 45 Hz; "
           "every sample is a simulation event and a row of each stroke)")
    _check(len(s.sensor.gain) == 3, "sensor.gain", s.sensor.gain, "needs 3 values (x, y, z)")
    _check(len(s.sensor.noise_std) == 3, "sensor.noise_std", s.sensor.noise_std,
           "needs 3 values (x, y, z)")
    try:
        ValidateSensorConfig(s.sensor)
    except ValueError as e:
        raise ScenarioError(str(e)) from None
    problem = chip_position_problem(s.sensor, s.pad.size)
    _check(not problem, "sensor.chip_position", s.sensor.chip_position, problem)
    h = s.hardware
    # (the emulator's rule for its listening address: what it serves, a run may connect to)
    problem = "" if h.allow_remote else loopback_problem(h.arm_host)
    _check(not problem, "hardware.arm_host", h.arm_host,
           f"{problem}: only loopback addresses unless hardware.allow_remote is true")
    _finite_positive("hardware.read_timeout", h.read_timeout)
    for field, value, why in hardware_problems(h):
        _check(False, field, value, why)
    for field, value, why in station_problems(s):
        _check(False, field, value, why)
    problem = arm_model_problem(s.arm.model_url)
    _check(not problem, "arm.model_url", s.arm.model_url, problem)
