"""Scenario section of the perception module (TCN classifier)."""

import dataclasses as dc


@dc.dataclass
class PerceptionConfig:
    # Model folder (weights + TcnConfig); "" = the model shipped in the package.
    model_dir: str = ""
    # Fixed series length T fed to the TCN (the study's minimum length).
    length: int = 66
    normalize: bool = False
    # s between PerceptionSystem's checks for a new stroke (the TCN runs only on a new one).
    poll_period: float = 0.01
