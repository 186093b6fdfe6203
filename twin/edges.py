"""Find the insertable region M = [P_L, P_R] by bisection in the twin, as the study did on the rig.

The study: "the FFC is adjusted to the reference position, either at the left edge (P_L) or the
right edge (P_R), where is the most edge position that can be successfully inserted". Here each
probe is one insertion stroke of the twin (`twin.station.run_cycle`) at a lateral offset; the
bisection keeps an inserted offset `inside` and a blocked offset `outside` and halves the gap
until it is at most `tol_mm`; the edge reported is the last inserted offset.

The outcome need not be monotonic in the offset (chamfer/corner riding, shared/docs/drake-notes):
`verify_step_mm` > 0 re-probes offsets from the centre to VERIFY_BEYOND_MM (0.25 mm) past each
edge at that step (skipping those inside an edge's final bracket, where either outcome is
consistent) and reports in `non_monotonic` those whose outcome disagrees with M (blocked inside,
inserted outside), and in `verify_probes` how many it made; a step that would take more than
MAX_VERIFY_PROBES strokes, or one longer than the scan over the geometry (half the geometric
capture range plus VERIFY_BEYOND_MM: it would probe nothing), is refused before any stroke; edges
found inside the geometric ones shorten the scan, and a step longer than that one probes nothing
(`verify_probes` 0, which `calibrate edges` warns of rather than call the outcome monotonic).
"""

import dataclasses as dc
import math
from collections.abc import Callable

VERIFY_BEYOND_MM = 0.25
DEFAULT_TOL_MM = 0.01  # `ffc-twin calibrate edges --tol-mm`: the edges are known to this
DEFAULT_SEARCH_MM = 1.5  # `--search-mm`: the blocked bracket's start beyond the geometric edge
# Strokes the verification scan may take (each a physics stroke, ~2 s): 0.0013 mm steps over
# the default geometry; a step of 1e-9 mm asked for ~7e8.
MAX_VERIFY_PROBES = 1000
# How much deeper than motion.inserted_depth the default station's aligned stroke must be
# commanded to insert (mm): measured by bisection of motion.insert_depth at offset 0, inserted
# from 0.7841 mm, blocked at 0.7821 mm (inserted_depth 0.75 mm). The tip ends the stroke ~0.04
# mm above its commanded depth, the connector's grip pushing the pad up; 0.11 mm at
# insert_speed 5 mm/s or half the pad's axial stiffness, 0.003 mm without contacts, 0.8-1.25
# mm at socket.contact_modulus 1e6 (blocked at 1.3 mm, inserted at 2 mm): too dependent on the
# station for a bound on motion.insert_depth, quoted by `no_insertion_advice` as the default's.
DEFAULT_INSERT_MARGIN_MM = 0.035


def no_insertion_advice(scenario) -> str | None:
    """What to change where no stroke of `scenario` inserted at all (a study's, simulate's or a
    physics dataset's strokes), on edges that fit its geometry (`twin.scenario_fit.edges_fit`
    says nothing): nothing then places the insertable region elsewhere (stale edges would
    leave strokes that insert outside M), so the stroke's depth is named, not
    regions.edges_mm. None where the edges are off the geometry: a few strokes, none within
    the true capture range, insert nowhere either, and the edges are to blame."""
    from twin.scenario_fit import edges_fit

    if edges_fit(scenario):
        return None
    motion = scenario.motion
    depths = (f" ({motion.insert_depth * 1e3:.4g} mm against "
              f"{motion.inserted_depth * 1e3:.4g} mm)")
    return ("no stroke inserted at all, so none got motion.inserted_depth below the housing "
            f"top: motion.insert_depth must exceed it{depths} by what the connector's grip "
            f"(socket.contact_*) pushes the pad back (about {DEFAULT_INSERT_MARGIN_MM:g} mm with "
            "the default station, more at a faster motion.insert_speed, a softer pad or a "
            "firmer grip); deepen the stroke or ease the grip, then measure regions.edges_mm "
            "with `ffc-twin calibrate edges --write` (which needs an aligned stroke that "
            "inserts)")


@dc.dataclass
class EdgeResult:
    # [P_L, P_R] as the last offsets that inserted (each bracket's inner end); `calibrate
    # edges` prints and writes `midpoints_mm` instead
    edges_mm: list[float]
    brackets_mm: list[list[float]]  # per side [inserted, blocked] at the end
    probes: int
    geometric_range_mm: float  # clearance + 2 chamfer lead-ins
    non_monotonic: list[float] = dc.field(default_factory=list)  # outcomes disagreeing with M
    verify_probes: int = 0  # strokes of the verification scan (among `probes`)

    @property
    def width_mm(self) -> float:
        return self.edges_mm[1] - self.edges_mm[0]

    @property
    def midpoints_mm(self) -> list[float]:
        """[P_L, P_R] (mm): the middle of each side's final [inserted, blocked] bracket, the
        estimate of an edge somewhere inside it (the inserted end is up to a bracket inside;
        the packaged regions.edges_mm were made so)."""
        return [0.5 * (inside + outside) for inside, outside in self.brackets_mm]


MAX_PROBES = 40  # bisection strokes per side


class ToleranceError(ValueError):
    """`tol_mm` finer than `MAX_PROBES` bisection strokes can reach from the search bracket."""


def bisect_edge(inserts: Callable[[float], bool], inside_mm: float, outside_mm: float,
                tol_mm: float, max_probes: int = MAX_PROBES):
    """Bisection between an inserted and a blocked offset; returns (inside, outside, probes)."""
    if not (math.isfinite(tol_mm) and tol_mm > 0):
        raise ValueError(f"tol_mm must be > 0, got {tol_mm!r}")
    probes = 0
    while abs(outside_mm - inside_mm) > tol_mm:
        if probes >= max_probes:
            raise RuntimeError(f"bisection did not reach {tol_mm} mm in {max_probes} probes")
        mid = 0.5 * (inside_mm + outside_mm)
        probes += 1
        if inserts(mid):
            inside_mm = mid
        else:
            outside_mm = mid
    return inside_mm, outside_mm, probes


class SearchRangeError(ValueError):
    """`search_mm` puts the blocked probe beyond the arm's lateral workspace, or too near the
    centre (that probe still inserts)."""


class VerifyStepError(ValueError, RuntimeError):
    """`verify_step_mm` asks the verification scan for more than MAX_VERIFY_PROBES strokes, or
    is longer than the scan (a RuntimeError too, which `ffc-twin calibrate edges` reports as a
    one-line error)."""


def verify_probes(step_mm: float, edges_mm) -> int:
    """Strokes the verification scan takes at `step_mm` from the centre to VERIFY_BEYOND_MM past
    each edge of `edges_mm` (the final brackets' probes it skips not subtracted)."""
    if not step_mm > 0:
        return 0
    return sum(int((abs(e) + VERIFY_BEYOND_MM + 1e-9) // step_mm) for e in edges_mm)


def verify_reach_mm(edges_mm) -> float:
    """How far from the centre the verification scan reaches on the nearer side of `edges_mm`
    (mm): VERIFY_BEYOND_MM past that edge. A longer step probes nothing on that side."""
    return min(abs(e) for e in edges_mm) + VERIFY_BEYOND_MM


def _check_verify_step(step_mm: float, edges_mm, what: str) -> None:
    n = verify_probes(step_mm, edges_mm)
    if n > MAX_VERIFY_PROBES:
        reach = sum(abs(e) + VERIFY_BEYOND_MM for e in edges_mm)
        raise VerifyStepError(
            f"--verify-step-mm {step_mm:g}: the verification scan would take {n:,} strokes "
            f"over {what}; at most {MAX_VERIFY_PROBES} (a step of at least "
            f"{math.ceil(reach / MAX_VERIFY_PROBES * 1e4 - 1e-6) / 1e4:g} mm)")


def find_edges(scenario, tol_mm: float = DEFAULT_TOL_MM, search_mm: float = DEFAULT_SEARCH_MM,
               verify_step_mm: float = 0.0, inserts: Callable[[float], bool] = None,
               progress=None) -> EdgeResult:
    """P_L and P_R (mm) of `scenario`'s station by bisection on run_cycle outcomes.

    `inserts(offset_mm) -> bool` defaults to one twin stroke at that offset; `search_mm` is how
    far beyond the geometric edge the blocked bracket starts (it must be blocked there).
    """
    from twin.station import geometric_capture_range_mm, run_cycle

    if inserts is None:
        def inserts(offset_mm):
            result = run_cycle(scenario, offset_mm)
            if progress is not None:
                progress(offset_mm, result["inserted"])
            return result["inserted"]

    geometric = geometric_capture_range_mm(scenario)
    if verify_step_mm > 0:  # before any stroke, on the edges the geometry gives
        _check_verify_step(verify_step_mm, [0.5 * geometric] * 2,
                           "the geometric capture range")
        scan = verify_reach_mm([0.5 * geometric] * 2)
        if verify_step_mm > scan + 1e-9:  # (a step of 5 mm once "verified" with no probe)
            raise VerifyStepError(
                f"--verify-step-mm {verify_step_mm:g}: the verification scan runs from the "
                f"centre to {VERIFY_BEYOND_MM:g} mm past each edge, ±{scan:.3f} mm over the "
                f"geometric capture range {geometric:.3f} mm: a longer step probes nothing; at "
                f"most {scan:.3f} mm (a fraction of it for a scan of several offsets)")
    reach = scenario.arm.max_lateral_mm
    if 0.5 * geometric + search_mm > reach:
        raise SearchRangeError(f"search_mm = {search_mm:g}: the blocked probe at ±"
                               f"{0.5 * geometric + search_mm:.3f} mm (half the geometric "
                               f"capture range {geometric:.3f} mm plus search_mm) lies beyond "
                               f"the lateral workspace ±arm.max_lateral_mm = ±{reach:g} mm; "
                               f"at most {reach - 0.5 * geometric:.3f}")
    bracket = 0.5 * geometric + search_mm
    if bracket / 2.0 ** MAX_PROBES > tol_mm:  # before any stroke (each is a physics run)
        raise ToleranceError(f"tol_mm = {tol_mm:g}: {MAX_PROBES} bisection strokes per side "
                             f"narrow the {bracket:.3f} mm bracket to "
                             f"{bracket / 2.0 ** MAX_PROBES:.3g} mm at best")
    if not inserts(0.0):
        raise RuntimeError("the aligned stroke (offset 0 mm) does not insert: no region M to "
                           "bisect (check socket.clearance, socket.chamfer, motion.insert_depth)")
    probes = 1
    edges, brackets = [], []
    for side in (-1.0, 1.0):
        far = side * (0.5 * geometric + search_mm)
        probes += 1
        if inserts(far):
            # A SearchRangeError, as the workspace check's: the CLI names --search-mm.
            raise SearchRangeError(
                f"search_mm = {search_mm:g}: the probe at {far:+.3f} mm (half the geometric "
                f"capture range {geometric:.3f} mm plus search_mm) still inserts, so the edge "
                "lies beyond it: a larger value is needed (at most "
                f"{reach - 0.5 * geometric:.3f}, the lateral workspace)")
        inside, outside, n = bisect_edge(inserts, 0.0, far, tol_mm)
        probes += n
        edges.append(inside)
        brackets.append([inside, outside])
    bad, checked = [], 0
    if verify_step_mm > 0:
        # Edges far wider than the geometry's would scan longer than the first check said.
        _check_verify_step(verify_step_mm, edges, "the edges found")
        # Scan each side from the centre to `VERIFY_BEYOND_MM` past the edge: an outcome that
        # disagrees with M (blocked inside, inserted outside) is non-monotonic.
        for inside, outside in brackets:
            k = 1
            while k * verify_step_mm <= abs(inside) + VERIFY_BEYOND_MM + 1e-9:
                e = math.copysign(k * verify_step_mm, inside)
                k += 1
                if abs(inside) < abs(e) < abs(outside):
                    continue  # inside the final bracket: either outcome is consistent
                probes += 1
                checked += 1
                if inserts(e) != (abs(e) <= abs(inside)):
                    bad.append(round(e, 6))
    return EdgeResult(edges_mm=edges, brackets_mm=brackets, probes=probes,
                      geometric_range_mm=geometric, non_monotonic=bad, verify_probes=checked)


def edges_target(path, scenario_name: str) -> tuple:
    """(tree, what) of the YAML file `write_edges` will set `regions.edges_mm` in, checked
    (call it before the strokes run, so a bad file fails first): what = "updated", "new
    scenario" (the file lacks that name) or "new file". ValueError names the file."""
    return _edges_target(path, scenario_name)[:2]


def target_scenario(path, scenario_name: str):
    """The scenario `scenario_name` (None: Default) of the YAML file `path`, as `calibrate edges
    --write path` measures it when no --scenario is given: loaded, with valid edges in place of
    its own where they are its only fault (their values do not enter a stroke; `edges_target`
    takes such a scenario). None where the file, or that scenario in it, is not there.
    ValueError (naming the file) as `edges_target`'s."""
    return _edges_target(path, scenario_name)[2]


def _edges_target(path, scenario_name: str) -> tuple:
    """(tree, what, scenario) for `edges_target` and `target_scenario`; scenario None unless
    what is "updated"."""
    from pathlib import Path

    import yaml
    from pydrake.common.yaml import yaml_load

    from perception.data import FileProblem, regular_file_stat
    from twin.scenario import DEFAULT_SCENARIO_NAME

    name = scenario_name or DEFAULT_SCENARIO_NAME
    p = Path(path)
    try:  # (before yaml_load opens it: a FIFO blocked `calibrate edges --write` for ever)
        st = regular_file_stat(p)
    except FileProblem as e:  # (mode None: a symlink loop, a folder on the way unreadable)
        raise ValueError(e.message(p, "not a scenario YAML file")) from None
    if st is None:  # (a dangling symlink too: the write creates its target)
        return {}, "new file", None
    try:
        tree = yaml_load(filename=str(p)) or {}
    except (yaml.YAMLError, RuntimeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not a scenario YAML file ({str(e).splitlines()[0]})") from None
    if not isinstance(tree, dict):
        raise ValueError(f"{p}: not a map of named scenarios")
    node = tree.get(name)
    if node is not None and not isinstance(node, dict):
        raise ValueError(f"{p}: scenario `{name}` is not a mapping")
    regions = (node or {}).get("regions")
    if regions is not None and not isinstance(regions, dict):
        raise ValueError(f"{p}: `{name}.regions` is not a mapping")
    if name not in tree:
        return tree, "new scenario", None
    # The scenario the edges go into must load: written into one with a misspelt key it
    # stayed unloadable, with no word. Its edges are what this command replaces, so a
    # scenario whose only fault they are is taken (loaded with valid ones in their place).
    from twin.scenario import LoadScenario, RegionConfig, ScenarioError

    try:
        return tree, "updated", LoadScenario(filename=p, scenario_name=name)
    except ScenarioError as e:
        problem = e
    if "regions.edges_mm" in str(problem):
        patched = dict(tree)
        patched[name] = dict(node or {}, regions=dict(regions or {},
                                                edges_mm=RegionConfig().edges_mm))
        try:
            return tree, "updated", LoadScenario(data=yaml.safe_dump(patched),
                                                 scenario_name=name)
        except ScenarioError as e2:
            problem = e2
    raise ValueError(f"{p}: scenario `{name}` there does not load ({problem}); mend it first")


def write_edges(path, scenario_name: str, edges_mm) -> str:
    """Set `regions.edges_mm` of one scenario in a YAML file, keeping everything else. Returns
    what was there before (see `edges_target`)."""
    from pydrake.common.yaml import yaml_dump

    from twin.scenario import DEFAULT_SCENARIO_NAME

    name = scenario_name or DEFAULT_SCENARIO_NAME
    tree, what = edges_target(path, scenario_name)
    node = tree.get(name) or {}
    tree[name] = node
    regions = node.get("regions") or {}
    node["regions"] = regions
    regions["edges_mm"] = [round(float(e), 4) for e in edges_mm]
    # In one piece: the file is usually the user's only copy of their scenarios (a full disk
    # once cut it mid-line, unloadable).
    from twin.cli_common import write_atomic

    write_atomic(path, yaml_dump(tree))
    return what
