"""Per-iteration and per-episode records of Algorithm 1, shared by every tier.

The physics tier (`twin.episode`), the surrogate tiers (`studies`), the hardware run and the log
replay all produce these, so the study store, the report and the iteration table read one shape.
"""

import dataclasses as dc

# "unverified_stop": a stop on hardware that reports no ground truth (a real rig), where the
# belief cannot tell a correct stop from a false one; studies never produce it.
OUTCOMES = ("correct_stop", "false_stop", "no_stop", "fault", "unverified_stop")
UNVERIFIED_STOP = "unverified_stop"
# true_status of an iteration on hardware that reports no ground truth (real rig).
UNKNOWN_STATUS = -99


@dc.dataclass
class IterationRecord:
    iteration: int  # 0-based; iteration i's stroke happens after action i
    action: int  # u_i in units of δ, applied before this iteration's stroke (u_0 = 0)
    true_status: int  # s(e) at this stroke (clipped to -n..n)
    true_offset_mm: float  # continuous lateral offset at this stroke (nan on real hardware)
    perception: int  # z_i from the TCN or the matrix
    estimate: int  # ŝ after the update (= z_i without memory)
    reliability: float  # γ = max belief after the update (nan without memory)
    inserted: int  # 1 inserted, 0 blocked, -1 unknown (hardware without ground truth)
    zero_mass: bool = False  # the perception was impossible under the belief (recovered)
    stop: bool = False  # the policy stopped after this iteration


@dc.dataclass
class EpisodeRecord:
    variant: str  # "with_memory" | "without_memory" | another policy's name
    initial_offset_mm: float
    seed: int | None  # None: a hardware episode on a rig that draws no seed (`hil run`)
    outcome: str  # one of OUTCOMES
    insertions: int  # strokes made
    iterations: list[IterationRecord] = dc.field(default_factory=list)
    fault: str = ""  # what went wrong when outcome == "fault"

    def __post_init__(self):
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {self.outcome!r}")


def classify_outcome(stopped: bool, final_true_status: int) -> str:
    """A stop is correct only where the FFC really is in M (status 0)."""
    if not stopped:
        return "no_stop"
    return "correct_stop" if final_true_status == 0 else "false_stop"
