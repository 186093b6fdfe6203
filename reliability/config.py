"""Scenario section of the memory module (Bayes filter, Algorithm 1)."""

import dataclasses as dc


@dc.dataclass
class MemoryConfig:
    # (Whether an episode uses the memory is the run's choice, not the scenario's: `simulate
    # --variant`, `hil run --no-memory`, `study --variants`, `view --variant`.)
    gamma_target: float = 0.999
    # Iteration cap K: an episode that has not stopped after K insertions is a "no stop".
    max_iterations: int = 10
    # Additive smoothing α of the confusion counts (0 reproduces the study).
    alpha: float = 0.0
    # Perception counts file (from `ffc-twin perception export`). "": where a TCN perceives
    # (simulate, view, hil run, the physics and bank study tiers) the perceiving model's own
    # export (its folder's perception_matrix.json), else — no TCN, or a model without an
    # export — the study's Table 2 counts (`perception.selection.model_matrix`).
    counts_file: str = ""
    # Lateral positioning error σ (mm) of an action; 0 gives the study's pure shift (Eq. 1).
    actuation_sigma_mm: float = 0.0
    # Eq. 1 at the ends of S: "drop" the belief mass pushed past ±n (the study) or "clip" it to
    # ±n (consistent with the world, where an offset past n·δ is still labelled ±n).
    boundary: str = "drop"
