"""What made an artifact: the versions of ffc-twin and the libraries whose numbers it depends
on, written into every output a user may look at later (a study's report and summary, a model's
training.json, a dataset's offsets.csv header, a HIL log's start event, `simulate --json`), so a
figure can be traced to the code that made it. Never hashed or compared on resume."""

from __future__ import annotations

from datetime import UTC, datetime
from importlib import metadata


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def versions() -> dict:
    """{ffc_twin_version, drake_version, torch_version, numpy_version} of this process."""
    import numpy as np

    from twin import __version__

    return {"ffc_twin_version": __version__, "drake_version": _version("drake"),
            "torch_version": _version("torch"), "numpy_version": np.__version__}


def utc_now() -> str:
    """The current UTC time, to the second, ISO 8601 with a Z."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
