"""Scenario section of Monte Carlo studies."""

import dataclasses as dc


@dc.dataclass
class StudyConfig:
    trials: int = 100
    # Initial offsets uniform in [P_L - margin, P_R + margin] mm (the study: 1.5 mm).
    offset_margin_mm: float = 1.5
    workers: int = 2
    out_dir: str = "results/study"
