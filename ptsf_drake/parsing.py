"""The models shipped with ptsf_drake, found through ``package://ptsf_drake/``.

The package holds Baxter's right arm (``baxter_right_arm.urdf``) and a
four-joint example arm (``arm4.urdf``); they are found from any working
directory, from a source checkout and from an installed wheel.
"""

from pathlib import Path

from pydrake.multibody.parsing import Parser

PACKAGE_NAME = "ptsf_drake"


def models_dir() -> Path:
    """Returns the folder holding ``package.xml`` and the robot models."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "models", here.parent / "models"):
        if (candidate / "package.xml").is_file():
            return candidate
    raise FileNotFoundError(
        f"ptsf_drake's models were not found next to {here}; the installation "
        "is incomplete (expected models/package.xml)"
    )


def ConfigureParser(parser: Parser) -> None:
    """Registers the ``ptsf_drake`` package so ``package://ptsf_drake/`` loads."""
    package_map = parser.package_map()
    if not package_map.Contains(PACKAGE_NAME):
        package_map.AddPackageXml(str(models_dir() / "package.xml"))
