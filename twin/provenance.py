"""What made an artifact: the versions of ffc-twin and the libraries whose numbers it depends
on, written into every output a user may look at later (a study's report and summary, a model's
training.json, a dataset's offsets.csv header, a HIL log's start event, `simulate --json`), so a
figure can be traced to the code that made it. Never hashed or compared on resume. Beside
them training.json, `simulate --json`, `hil run --json` and `calibrate edges --json` record the
scenario they loaded by `scenario_record` ({file, name, sha256}); a study's summary keeps its
own (`info.scenario`, `scenario_sha256` of the scenario text), `calibrate fit`'s report.json its
{scenario, scenario_name}, and a HIL log's start line the whole scenario text."""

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


def scenario_record(file, name) -> dict:
    """{file, name, sha256} of the scenario a command loaded (`--scenario`, `--scenario-name`),
    for what it writes (training.json's `scenario`, the `simulate --json` and `hil run --json`
    records'): `file` absolute (None: the packaged default.yaml), `name` the scenario name
    (None: Default), `sha256` that of the file's bytes (the packaged default.yaml's where `file`
    is None; None where it can no longer be read). Read when called: call it once the scenario
    has loaded, before the run (a file edited meanwhile is not the one that ran)."""
    import hashlib
    from pathlib import Path

    from twin.scenario import DEFAULT_SCENARIO_NAME, default_scenario_file

    path = Path(file).resolve() if file else default_scenario_file()
    try:
        with open(path, "rb") as f:
            sha = hashlib.sha256(f.read()).hexdigest()
    except OSError:
        sha = None
    return {"file": str(path) if file else None, "name": name or DEFAULT_SCENARIO_NAME,
            "sha256": sha}


def utc_now() -> str:
    """The current UTC time, to the second, ISO 8601 with a Z."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
