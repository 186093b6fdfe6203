"""Where the station's model files live: the Drake package `ffc_twin_models` (urdf/)."""

from importlib import resources
from pathlib import Path

PACKAGE_NAME = "ffc_twin_models"


def model_package_dir() -> Path:
    """Folder holding urdf/package.xml, from a source checkout or a non-editable install."""
    return Path(str(resources.files("urdf")))


def add_model_package(parser) -> None:
    """Register `package://ffc_twin_models/...` with a pydrake Parser's PackageMap."""
    pm = parser.package_map()
    if not pm.Contains(PACKAGE_NAME):
        pm.Add(PACKAGE_NAME, str(model_package_dir()))
