import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PUBLISHED = Path(os.environ.get("FFC_TWIN_PUBLISHED", REPO.parent / "shared" / "data" / "published"))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="module")
def meshcat():
    """A Meshcat server on loopback, one per test module (its scene is that module's)."""
    from pydrake.geometry import Meshcat, MeshcatParams

    return Meshcat(MeshcatParams(host="127.0.0.1"))


@pytest.fixture(scope="session")
def published_data() -> Path:
    """The study's published recordings (../shared/data/published relative to the repo root)."""
    if not (PUBLISHED / "train_valid_set" / "index.txt").is_file():
        pytest.skip(f"published recordings not found at {PUBLISHED} (../shared is absent)")
    return PUBLISHED
