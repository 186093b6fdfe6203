"""Scenario section of Monte Carlo studies."""

import dataclasses as dc


@dc.dataclass
class StudyConfig:
    trials: int = 100
    # Initial offsets uniform in [P_L - margin, P_R + margin] mm (the study: 1.5 mm).
    offset_margin_mm: float = 1.5
    # An explicit [lo, hi] offset range (mm) instead of the margin; [] = use the margin.
    offset_range_mm: list[float] = dc.field(default_factory=list)
    workers: int = 2
    out_dir: str = "results/study"
    # Bank tier: a stroke draws one of the k bank series nearest its offset (with meta.csv).
    bank_neighbors: int = 5
