import re

import pytest

from twin.scenario import (
    PATH_FIELDS,
    DumpScenario,
    LoadScenario,
    Scenario,
    ScenarioError,
    default_scenario_file,
)


def test_default_scenario_file_loads_and_matches_study(repo_root):
    s = LoadScenario()
    assert default_scenario_file().is_file()
    assert s.ffc.pins == 15 and s.ffc.pitch == pytest.approx(1e-3)
    assert s.regions.width_mm == pytest.approx(0.5) and s.regions.n == 3
    assert s.socket.clearance == pytest.approx(0.5e-3)
    assert s.memory.gamma_target == pytest.approx(0.999)
    assert s.study.offset_margin_mm == pytest.approx(1.5)
    assert s.plant_config.discrete_contact_approximation == "sap"


@pytest.mark.parametrize("name", ["Defaults", "OneOfEverything"])
def test_test_scenarios_load(repo_root, name):
    s = LoadScenario(filename=repo_root / "studies/scenarios/test_scenarios.yaml", scenario_name=name)
    assert isinstance(s, Scenario)


def test_defaults_equal_dataclass_defaults(repo_root):
    s = LoadScenario(filename=repo_root / "studies/scenarios/test_scenarios.yaml",
                     scenario_name="Defaults")
    assert DumpScenario(s) == DumpScenario(Scenario())


def scenario_leaf_paths(schema=Scenario, prefix=""):
    """{dotted path: type} of every leaf of our dataclasses under `schema` (lists and dicts are
    leaves). Drake's config structs (plant_config, simulator_config, visualization) are leaves
    too: their fields are Drake's, not ours to add."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(schema)
    out = {}
    for f in dataclasses.fields(schema):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            out.update(scenario_leaf_paths(t, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = t
    return out


def _flat_keys(node, prefix=""):
    if not isinstance(node, dict):
        return {prefix.rstrip(".")}
    keys = {prefix.rstrip(".")} if prefix else set()
    for k, v in node.items():
        keys |= _flat_keys(v, f"{prefix}{k}.")
    return keys


def test_one_of_everything_sets_every_field(repo_root):
    """CONTRIBUTING: every key goes into OneOfEverything; 11 were missing while this test
    compared only the top-level sections."""
    from pydrake.common.yaml import yaml_load

    tree = yaml_load(filename=str(repo_root / "studies/scenarios/test_scenarios.yaml"))
    missing = set(scenario_leaf_paths()) - _flat_keys(tree["OneOfEverything"])
    assert not missing, f"add to OneOfEverything: {sorted(missing)}"


def test_the_leaf_walker_sees_nested_fields():
    paths = scenario_leaf_paths()
    assert paths["socket.contact_friction"] is float
    assert paths["sensor.surrogate.tilt"] is float
    assert "sensor.randomization.gain_scale_range" in paths and "plant_config" in paths
    assert "sensor" not in paths and "sensor.surrogate" not in paths


def test_one_of_everything_paths_load(repo_root, monkeypatch):
    """Its path-valued fields name real files, read the way the runs read them (relative to
    the working directory: the repository root)."""
    from perception.model import load_model
    from reliability.memory import load_counts_file

    monkeypatch.chdir(repo_root)
    s = LoadScenario(filename=repo_root / "studies/scenarios/test_scenarios.yaml",
                     scenario_name="OneOfEverything")
    model = load_model(s.perception.model_dir)
    assert model.check_session(s.perception.session) == s.perception.session != ""
    kind, _ = load_counts_file(s.memory.counts_file, s.regions.n)
    assert kind in ("counts", "probabilities")


def test_misspelt_key_names_field():
    with pytest.raises(ScenarioError, match=r"regions\.widht_mm"):
        LoadScenario(data="regions: {widht_mm: 0.5}")


def test_misspelt_key_in_drake_section_names_field():
    with pytest.raises(ScenarioError, match=r"plant_config\.time_stepp"):
        LoadScenario(data="plant_config: {time_stepp: 0.001}")


def test_wrong_type_names_field():
    with pytest.raises(ScenarioError, match=r"memory\.gamma_target"):
        LoadScenario(data="memory: {gamma_target: high}")


def test_file_error_names_file(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("Default:\n  sensr: {}\n")
    with pytest.raises(ScenarioError, match=r"bad\.yaml.*sensr"):
        LoadScenario(filename=f)


@pytest.mark.parametrize("text, where", [
    ("Default:\n  memory:\n    gamma_target: [0.5\n  x: 1\n", r"bad\.yaml:4:4: not valid YAML"),
    ("Default:\n\tmemory: {}\n", r"bad\.yaml:2:1: not valid YAML.*'\\t'"),
])
def test_yaml_syntax_error_names_file_line_and_column(tmp_path, text, where):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ScenarioError, match=where):
        LoadScenario(filename=f)


def test_impossible_value_in_a_file_names_the_file(tmp_path):
    f = tmp_path / "range.yaml"
    f.write_text("Default:\n  memory:\n    gamma_target: 1.5\n")
    with pytest.raises(ScenarioError, match=r"range\.yaml:3 \(scenario `Default`\): .*"
                                            r"memory\.gamma_target"):
        LoadScenario(filename=f)


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n"])
def test_an_empty_scenario_file_is_said_so(tmp_path, text):
    f = tmp_path / "e.yaml"
    f.write_text(text)
    with pytest.raises(ScenarioError, match=r"e\.yaml: holds nothing \(empty, or comments "
                                            r"only\): .*`Default: \{\}` for the defaults"):
        LoadScenario(filename=f)


@pytest.mark.parametrize("kwargs, words", [
    # Drake's yaml_load read data="" as no data and opened filename None: a TypeError
    ({"data": ""}, r"<scenario text>: the scenario is empty \(YAML null\)"),
    ({"data": "", "scenario_name": "Default"}, r"<scenario text>: holds nothing"),
    ({"data": {"random_seed": 3}}, r"`data` must be YAML text \(a str\), got dict"),
])
def test_scenario_text_that_is_empty_or_no_text_is_said_so(kwargs, words):
    with pytest.raises(ScenarioError, match=words):
        LoadScenario(**kwargs)


def test_a_scenario_path_that_is_a_folder_is_said_so(tmp_path):
    with pytest.raises(ScenarioError, match=r"scenario file .* is a folder \(give a YAML"):
        LoadScenario(filename=tmp_path)


def test_a_scenario_path_that_is_a_fifo_or_a_symlink_loop_is_said_so(tmp_path):
    """A FIFO or a symlink loop given as --scenario was "scenario file not found": its kind, or
    what the system says of the path, checked before anything opens it (a FIFO's open blocks
    for ever). A dangling symlink is still not found. (The command runs in a process of its
    own, with a timeout: a regression fails there however the command treats its
    signals.)"""
    import os
    import subprocess
    import sys

    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    r = subprocess.run([sys.executable, "-m", "twin.cli", "simulate", "--scenario", str(fifo),
                        "--offset", "0"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"scenario file {fifo}: not a regular file (a FIFO): give a YAML file" in r.stderr
    with pytest.raises(ScenarioError, match=r"scenario file .*fifo\.yaml: not a regular "
                                            r"file \(a FIFO\): give a YAML file"):
        LoadScenario(filename=fifo)
    loop = tmp_path / "loop.yaml"
    loop.symlink_to(tmp_path / "loop2.yaml")
    (tmp_path / "loop2.yaml").symlink_to(loop)
    with pytest.raises(ScenarioError, match=r"loop\.yaml: Too many levels of symbolic "
                                            "links"):
        LoadScenario(filename=loop)
    (tmp_path / "dangling.yaml").symlink_to(tmp_path / "gone.yaml")
    with pytest.raises(FileNotFoundError, match="scenario file not found"):
        LoadScenario(filename=tmp_path / "dangling.yaml")


@pytest.mark.parametrize("field", PATH_FIELDS)
def test_a_nul_character_in_a_path_field_is_refused_naming_the_field(tmp_path, field):
    """A NUL in a path field (YAML's "\\0"; `perception.model_dir: "/tmp/a\\0b"`) ended
    `simulate` in a traceback (ValueError: embedded null byte) where the path was first used:
    refused by ValidateScenario, naming the field and the line."""
    section, name = field.split(".")
    f = tmp_path / "s.yaml"
    f.write_text(f'Default:\n  {section}:\n    {name}: "/tmp/a\\0b"\n')
    with pytest.raises(ScenarioError, match=rf"s\.yaml:3 .*`{re.escape(field)}` = "
                                            r"'/tmp/a\\x00b': holds a NUL character"):
        LoadScenario(filename=f)


def test_every_text_field_that_names_a_path_is_checked_for_a_nul():
    """PATH_FIELDS lists every text field whose name says it holds a path (…_dir, …_file,
    …_device, …_url): a path field added later is checked too, or this fails."""
    from twin.scenario import _fields_of

    named = {f"{section}.{name}" for section, schema in _fields_of(Scenario)
             for name, kind in _fields_of(schema) or ()
             if kind is str and name.endswith(("_dir", "_file", "_device", "_url", "_path"))}
    assert len(named) == 7 and named <= set(PATH_FIELDS)


def test_unknown_scenario_name(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("A: {}\n")
    with pytest.raises(ScenarioError, match="no scenario named `B`"):
        LoadScenario(filename=f, scenario_name="B")


@pytest.mark.parametrize("text, field", [
    ("memory: {gamma_target: 1.0}", "memory.gamma_target"),
    ("socket: {clearance: 0.0}", "socket.clearance"),
    ("regions: {edges_mm: [0.3, -0.3]}", "regions.edges_mm"),
    ("regions: {n: 11}", "regions.n` = 11: must be an integer 1..10"),
    ("study: {trials: 0}", "study.trials"),
    ("hardware: {arm_host: 10.0.0.5}", "hardware.arm_host"),
    ("random_seed: -1", "random_seed"),
    ("random_seed: 9223372036854775808", "random_seed` = 9223372036854775808: must be an integer "
                                         "0..9223372036854775807"),
    ("regions: {edges_mm: [-.inf, .inf]}", "regions.edges_mm"),
    ("memory: {actuation_sigma_mm: .inf}", "memory.actuation_sigma_mm"),
    ("memory: {actuation_sigma_mm: 50}", "memory.actuation_sigma_mm` = 50.0: must not exceed "
                                          "the workspace width 3.838 mm"),
    ("memory: {boundary: wrap}", "memory.boundary"),
    ("study: {offset_margin_mm: .inf}", "study.offset_margin_mm"),
    ("study: {offset_range_mm: [-.inf, 1.0]}", "study.offset_range_mm"),
    ("simulator_config: {integration_scheme: bogus}", "simulator_config.integration_scheme"),
    # Drake's own enums and bounds, refused when loaded (a station build raised them raw, a
    # negative max_step_size made every study trial a SIM_DIVERGED fault with exit 0).
    ("plant_config: {discrete_contact_approximation: foo}",
     "plant_config.discrete_contact_approximation` = 'foo': Drake refuses it"),
    ("plant_config: {contact_model: foo}", "plant_config.contact_model"),
    ("plant_config: {contact_surface_representation: foo}",
     "plant_config.contact_surface_representation"),
    ("plant_config: {penetration_allowance: 0.0}", "plant_config.penetration_allowance"),
    ("simulator_config: {max_step_size: -1}", "simulator_config.max_step_size"),
    ("simulator_config: {accuracy: 2}", "simulator_config.accuracy"),
    ("simulator_config: {target_realtime_rate: -1}", "simulator_config.target_realtime_rate"),
    ("visualization: {publish_period: 0}", "visualization.publish_period"),
])
def test_impossible_values_name_field(text, field):
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        LoadScenario(data=text)


def test_the_bounds_themselves_are_valid():
    """What the messages promise at their edges: n = 10, a point-like M (P_L = P_R: the filter
    and the region map handle it) and a study margin of 0 (offsets drawn inside M only)."""
    from twin.regions import offset_range

    assert LoadScenario(data="regions: {n: 10}").regions.n == 10
    s = LoadScenario(data="regions: {edges_mm: [0.2, 0.2]}\nstudy: {offset_margin_mm: 0.0}")
    assert s.regions.edges_mm == [0.2, 0.2] and s.study.offset_margin_mm == 0.0
    assert offset_range(s.regions.edges_mm, s.study.offset_margin_mm) == (0.2, 0.2)


def test_a_bool_in_an_integer_field_is_refused_from_python_too():
    """YAML's `true` is refused by Drake's loader; a scenario edited in Python (dc.replace) is
    checked by ValidateScenario, where True would pass isinstance(.., int) and count as 1."""
    import dataclasses as dc

    from twin.scenario import ValidateScenario

    s = LoadScenario()
    with pytest.raises(ScenarioError, match=r"regions\.n"):
        ValidateScenario(dc.replace(s, regions=dc.replace(s.regions, n=True)))
    with pytest.raises(ScenarioError, match=r"random_seed"):
        LoadScenario(data="random_seed: true")


@pytest.mark.parametrize("text, message", [
    ("Default:\n  memory:\n", ":2: `memory` is empty (YAML null)"),
    # Unknown keys and wrong types name their line as value errors do.
    ("Default:\n  random_seed: 1\n  memory: {gamma_targt: 0.9}\n",
     ":3: unknown scenario key `memory.gamma_targt`"),
    ("Default:\n  memory:\n    alpha: 0.1\n    gamma_target: high\n",
     ":4: scenario field `memory.gamma_target` must be float, got 'high'"),
    # A Drake variant tag on a plain section: said as such, not as an unknown key `_tag`.
    ("Default:\n  memory: !MemoryConfig {alpha: 0.1}\n",
     ":2: `memory` carries the YAML tag `!MemoryConfig`: no scenario field takes a tag"),
    # Values of Drake's own types that its loader refuses: the file, not a raw RuntimeError.
    ("Default:\n  visualization: {default_illustration_color: {rgba: [1, 2]}}\n",
     ": Drake's loader refuses the scenario: Rgba must contain either 3 or 4 elements"),
    ("Default:\n  plant_config:\n", "`plant_config` is empty"),
    ("Default:\n", "the scenario is empty"),
    ("Default:\n  memory:\n    alpha: 0.5\n    alpha: 0.7\n",
     ":4:5: not valid YAML: duplicate key `alpha` (first at line 3)"),
    # memory.enabled was accepted and ignored (the memory ran); the run chooses the variant.
    ("Default:\n  memory:\n    enabled: false\n", ":3: unknown scenario key `memory.enabled`"),
])
def test_null_sections_and_repeated_keys_are_errors(tmp_path, text, message):
    f = tmp_path / "s.yaml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as e:
        LoadScenario(filename=f)
    assert message in str(e.value) and str(f) in str(e.value)


def test_dump_round_trips(tmp_path):
    s = LoadScenario(data="random_seed: 5\nregions: {edges_mm: [-0.4, 0.35]}")
    f = tmp_path / "d.yaml"
    f.write_text(DumpScenario(s))
    t = LoadScenario(filename=f)
    assert t.random_seed == 5 and t.regions.edges_mm == [-0.4, 0.35]


def test_dump_round_trips_the_documented_ways(tmp_path, repo_root):
    """DumpScenario's text loads back field for field from a file or as data= with the name;
    as data= alone it is a body, and its top-level name an unknown key."""
    s = LoadScenario(filename=repo_root / "studies/scenarios/test_scenarios.yaml",
                     scenario_name="OneOfEverything")
    text = DumpScenario(s, "Mine")
    f = tmp_path / "mine.yaml"
    f.write_text(text)
    assert DumpScenario(LoadScenario(filename=f, scenario_name="Mine"), "Mine") == text
    assert DumpScenario(LoadScenario(data=text, scenario_name="Mine"), "Mine") == text
    default = DumpScenario(s)
    f.write_text(default)
    assert DumpScenario(LoadScenario(filename=f)) == default  # "Default": no name needed
    with pytest.raises(ScenarioError, match=r"<scenario text>:1: unknown scenario key `Default`"):
        LoadScenario(data=default)


def test_exponent_without_sign_is_a_float():
    s = LoadScenario(data="ffc: {hydroelastic_modulus: 1.0e9}")
    assert s.ffc.hydroelastic_modulus == pytest.approx(1e9)


def test_value_errors_name_the_line_they_were_set_on(tmp_path):
    """A bad value names file, line and field (not only the field), in a file and in text."""
    f = tmp_path / "bad.yaml"
    f.write_text("Default:\n  regions:\n    width_mm: 0.5\n  memory:\n    gamma_target: 0.999\n"
                 "    alpha: .nan\n")
    with pytest.raises(ScenarioError, match=rf"^{re.escape(str(f))}:6 \(scenario `Default`\): "
                                            r"scenario field `memory.alpha`"):
        LoadScenario(filename=f)
    with pytest.raises(ScenarioError, match=r"^<scenario text>:3: scenario field "
                                            r"`hardware.workspace_max`"):
        LoadScenario(data="random_seed: 1\nhardware:\n  workspace_max: [0.1, 0.1]\n")
    # Text over a file: the line of whichever sets the field, not the text's enclosing section.
    g = tmp_path / "edges.yaml"
    g.write_text("Default:\n  random_seed: 1\n  regions:\n    edges_mm: [0.5, -0.5]\n")
    with pytest.raises(ScenarioError, match=rf"^{re.escape(str(g))}:4 .*regions.edges_mm"):
        LoadScenario(filename=g, data="regions: {width_mm: 0.5}")
    # A value the text does not set (a default made invalid by another field) has no line.
    with pytest.raises(ScenarioError, match=r"^scenario field `socket.slot_gap`"):
        LoadScenario(data="ffc: {thickness: 1.0e-3}")


@pytest.mark.parametrize("written, reads, kind", [
    ("010", 8, "octal"), ("0x10", 16, "hexadecimal"), ("0b11", 3, "binary"),
    ("1:30", 90, "base-60"), ("-0x1_0", -16, "hexadecimal"), ("+010", 8, "octal")])
def test_an_integer_yaml_reads_in_another_base_is_refused_with_its_line(tmp_path, written,
                                                                        reads, kind):
    """YAML 1.1 read `random_seed: 010` as 8 (0x10 as 16, 0b11 as 3, 1:30 as 90), where
    `--seed 010` is 10 and the others are refused: one text meant two seeds."""
    f = tmp_path / "seed.yaml"
    f.write_text(f"Default:\n  regions: {{n: 3}}\n  random_seed: {written}\n")
    with pytest.raises(ScenarioError) as e:
        LoadScenario(filename=f)
    message = str(e.value)
    assert message.startswith(f"{f}:3: scenario field `random_seed` = {written} is YAML 1.1's "
                              f"{kind}"), message
    assert f"reads it as {reads}," in message and "write the decimal number" in message
    # in a text over the file, in another int field, in a float list, through a merge
    for data, where in ((f"random_seed: {written}", "<scenario text>:1: scenario field "
                         "`random_seed`"),
                        (f"ffc:\n  pins: {written}", "<scenario text>:2: scenario field "
                         "`ffc.pins`"),
                        (f"sensor: {{gain: [1, 2, {written}]}}", "<scenario text>:1: scenario "
                         "field `sensor.gain[2]`")):
        with pytest.raises(ScenarioError, match="^" + re.escape(where)):
            LoadScenario(data=data)
    with pytest.raises(ScenarioError, match=r"^<scenario text>:2: scenario field `random_seed`"):
        LoadScenario(data=f"_b: &b\n  random_seed: {written}\nDefault:\n  <<: *b\n",
                     scenario_name="Default")


def test_decimal_integers_and_quoted_text_stay_accepted():
    assert LoadScenario(data="random_seed: 10").random_seed == 10
    assert LoadScenario(data="random_seed: 1_000").random_seed == 1000
    # a leading zero that reads as the same number either way (`--seed 07` is 7 too)
    assert LoadScenario(data="random_seed: 07").random_seed == 7
    # a merged 010 that the scenario's own key replaces is never read
    assert LoadScenario(data="_b: &b\n  random_seed: 010\nDefault:\n  <<: *b\n"
                             "  random_seed: 4\n", scenario_name="Default").random_seed == 4
    # a text field takes digits in quotes; unquoted, YAML reads them as a number (010101 as the
    # octal 4161, which the type check named): said, with the quotes to write
    s = LoadScenario(data='perception: {session: "010101"}')
    assert s.perception.session == "010101"
    with pytest.raises(ScenarioError, match=r"^<scenario text>:2: scenario field "
                                            r"`perception.session` must be str: YAML reads the "
                                            r"unquoted 010101 as a number \(4161\); write it "
                                            r'in quotes, "010101"'):
        LoadScenario(data="perception:\n  session: 010101\n")


def test_a_scenario_file_that_is_not_utf8_is_named(tmp_path):
    f = tmp_path / "latin1.yaml"
    f.write_bytes("Default:\n  # café\n  memory: {alpha: 0.5}\n".encode("latin-1"))
    with pytest.raises(ScenarioError, match=rf"{f}: not UTF-8 text \(invalid continuation byte"):
        LoadScenario(filename=f)


@pytest.mark.parametrize("text, message", [
    # A value merged from an anchor (`<<: *b`) names the line the anchor wrote it on.
    ("Base: &b\n  memory:\n    gamma_target: 2.0\nDefault:\n  <<: *b\n",
     ":3 (scenario `Default`): scenario field `memory.gamma_target` = 2.0"),
    ("Base: &b\n  memory:\n    gama: 2.0\nDefault:\n  <<: *b\n",
     ":3: unknown scenario key `memory.gama`"),
    # The merge is shallow: a section written beside it replaces the merged one whole.
    ("Base: &b\n  memory:\n    gamma_target: 2.0\nDefault:\n  <<: *b\n  memory:\n"
     "    alpha: -1.0\n", ":7 (scenario `Default`): scenario field `memory.alpha` = -1.0"),
])
def test_merged_anchors_keep_their_line_numbers(tmp_path, text, message):
    f = tmp_path / "anchor.yaml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as e:
        LoadScenario(filename=f)
    assert f"{f}{message}" in str(e.value)


def test_a_scenario_nested_thousands_deep_is_a_scenario_error_naming_the_file(tmp_path):
    """Every reader of scenarios (bench station too) gets it from LoadScenario itself."""
    deep = tmp_path / "deep.yaml"
    deep.write_text("Default:\n  a: " + "[" * 3000 + "]" * 3000 + "\n")
    with pytest.raises(ScenarioError, match=r"deep\.yaml: nested too deeply"):
        LoadScenario(filename=deep)
    with pytest.raises(ScenarioError, match=r"<scenario text>: nested too deeply"):
        LoadScenario(data="a: " + "{b: " * 3000 + "1" + "}" * 3000)


def _laughs(levels: int, field: str = "bogus", flow: str = "{}") -> str:
    """A "billion laughs": level v holds 10 aliases of level v-1 (10^levels values), and the
    scenario `Default` sets `field` to the last level; `flow` "{}" nests mappings, "[]" lists."""
    o, c = flow

    def items(v):
        return ", ".join((f"k{i}: " if o == "{" else "") + (f"*l{v - 1}" if v else "1")
                         for i in range(10))

    lines = [f"l{v}: &l{v} {o}{items(v)}{c}" for v in range(levels + 1)]
    return "\n".join(lines) + f"\nDefault:\n  {field}: *l{levels}\n"


@pytest.mark.parametrize("field, flow", [("bogus", "{}"), ("random_seed", "[]")])
def test_nested_aliases_are_refused_before_any_reader_expands_them(tmp_path, field, flow):
    """A 900-byte "billion laughs" hung every scenario load with GiB of memory (the line map
    walked every alias again before the unknown key was refused; a list's repr in the type
    error would too): refused within a parse of the text, naming the file and the alias' line.
    (5 levels took 10 s unfixed and then named the key; 8 levels never ended.)"""
    import time

    f = tmp_path / "laughs.yaml"
    f.write_text(_laughs(5, field, flow))
    t0 = time.perf_counter()
    with pytest.raises(ScenarioError, match=rf"^{re.escape(str(f))}:\d+: its YAML aliases add "
                                            r"more than 100,000 values to the \d+ it writes "
                                            r"out \(the alias `\*l\d` here brings in [\d,]+; "
                                            r".*not a scenario"):
        LoadScenario(filename=f)
    # the same text given as text, as a HIL log's or a study store's stored scenario is
    with pytest.raises(ScenarioError, match=r"^<scenario text>:\d+: its YAML aliases add"):
        LoadScenario(data=_laughs(5, field, flow), scenario_name="Default")
    assert time.perf_counter() - t0 < 5


def test_an_alias_inside_its_own_anchor_is_refused():
    for text in ("Default: &a {memory: *a}\n", "Default:\n  regions: {edges_mm: &e [1, *e]}\n"):
        with pytest.raises(ScenarioError, match=r"^<scenario text>:\d+: the alias `\*[ae]` lies "
                                                r"inside the node `&[ae]` names"):
            LoadScenario(data=text, scenario_name="Default")


def test_anchors_shared_between_scenarios_keep_working(tmp_path):
    """A block shared by two scenarios of one file (an alias, a `<<:` merge, Drake's private
    `_name` template) loads as before the expansion bound; so does a file that shares a block
    many times, well within it."""
    f = tmp_path / "shared.yaml"
    f.write_text("_base: &b\n  memory: {alpha: 0.5}\n  random_seed: 4\n"
                 "Default:\n  <<: *b\n  regions: &r {width_mm: 0.4}\nOther: *b\n"
                 "Third:\n  <<: *b\n  regions: *r\n")
    for name, width in (("Default", 0.4), ("Other", 0.5), ("Third", 0.4)):
        s = LoadScenario(filename=f, scenario_name=name)
        assert (s.memory.alpha, s.random_seed, s.regions.width_mm) == (0.5, 4, width)
    many = tmp_path / "many.yaml"
    many.write_text(_laughs(3, "bogus").replace("Default:\n  bogus: *l3\n", "")
                    + "".join(f"S{i}:\n  memory: {{alpha: 0.5}}\n" for i in range(50)))
    assert LoadScenario(filename=many, scenario_name="S7").memory.alpha == 0.5


def test_a_large_file_of_many_scenarios_without_aliases_loads(monkeypatch):
    """The expansion bound counted the whole text, aliases or not: 200 dumped scenarios (1.1 MB,
    ~105,000 values, no alias) were "more than 100,000 YAML values: not a scenario". Only what
    aliases add is bounded: the text itself is read as large as it is."""
    from twin import scenario as S

    one = DumpScenario(LoadScenario(), "S0")
    assert one.startswith("S0:\n")
    many = "".join(one.replace("S0:", f"S{i}:", 1) for i in range(200))
    S.check_yaml_expansion(many, "many")  # (a parse, ~3 s: a whole load of it ~25 s)
    # the same at a bound of 1,000 (20 scenarios, ~10,000 values written out), loaded whole
    monkeypatch.setattr(S, "MAX_YAML_VALUES", 1000)
    monkeypatch.setattr(S, "YAML_ALIAS_RATIO", 10)
    some = "".join(one.replace("S0:", f"S{i}:", 1) for i in range(20)).replace(
        "random_seed: 0", "random_seed: 7", 4)  # (S0..S3)
    assert LoadScenario(data=some, scenario_name="S3").random_seed == 7
    # while aliases adding past it are refused (two levels of 10 aliases add 100 + 1,100),
    # and those within it (one level: 100) load beside the scenarios
    with pytest.raises(ScenarioError, match=r"^<scenario text>:3: its YAML aliases add more "
                                            r"than 1,000 values"):
        LoadScenario(data=_laughs(2, "random_seed", "[]"), scenario_name="Default")
    assert LoadScenario(data=_laughs(1, "bogus").replace("Default:\n  bogus: *l1\n", "")
                        + some, scenario_name="S1").random_seed == 7


def test_a_sweep_of_many_merges_of_one_base_loads():
    """200 scenarios each `<<: *base` over one whole dumped base add ~104,000 values, past the
    fixed 100,000 the bound once was ("not a scenario", though 0489b72 ran it in a second):
    their expansion grows with the text (YAML_ALIAS_RATIO), nested aliases' does not."""
    from pydrake.common.yaml import yaml_dump_typed

    body = yaml_dump_typed(LoadScenario())
    lines = ["Base: &base"] + ["  " + line for line in body.splitlines()]
    for i in range(200):
        lines += [f"Sweep{i:03d}:", "  <<: *base", f"  random_seed: {i}"]
    text = "\n".join(lines) + "\n"
    assert LoadScenario(data=text, scenario_name="Sweep150").random_seed == 150
    with pytest.raises(ScenarioError, match="its YAML aliases add more than 100,000 values"):
        LoadScenario(data=_laughs(6, "random_seed", "[]"), scenario_name="Default")


def test_an_explicit_tag_on_text_it_cannot_make_is_refused_with_its_line(tmp_path):
    """`random_seed: !!int "abc"` ended in a bare ValueError traceback from the YAML loader
    (naming no file): refused, naming the file and the line of the value."""
    path = tmp_path / "s.yaml"
    path.write_text('base: &b {alpha: 0.5}\nDefault:\n  memory:\n    <<: *b\n'
                    '  random_seed: !!int "abc"\n')
    with pytest.raises(ScenarioError, match=rf"{re.escape(str(path))}:5: not a value YAML can "
                                            r"make \(invalid literal for int"):
        LoadScenario(filename=str(path))
