"""Scenario section of the perception module (TCN classifier)."""

import dataclasses as dc


@dc.dataclass
class PerceptionConfig:
    # Model folder (weights + TcnConfig); "" = the shipped model for the strokes perceived
    # (perception.selection.model_dir_for): perception/twin_model for a simulated station,
    # perception/default_model for recordings and hardware.
    model_dir: str = ""
    # Series length T that `ffc-twin perception train` cuts/pads the series to (the study's
    # minimum length); the trained model saves it in its TcnConfig, and every inference path
    # (diagrams, bank studies, evaluate, export) reads series at the model's own T.
    length: int = 66
    normalize: bool = False
    # Recording session the real strokes belong to (hardware and `hil` episodes; simulated
    # strokes are the twin's own and ignore it): a model trained with session transitions on
    # labelled strokes of that session reports them in its labels.
    # "" = the model's anchor session's scale. A session the model has no label map for is an
    # error when the diagram is built.
    session: str = ""
    # s between PerceptionSystem's checks for a new stroke (the TCN runs only on a new one).
    poll_period: float = 0.01
