"""Where the project's shipped files live: in the checkout, or inside an installed package.

A checkout (and the editable install made from it) keeps ``assets/`` and ``policies/`` at its
top. A wheel (``pip install .``) ships them as package data, ``csweep_mj/_assets`` and
``csweep_mj/_policies`` (``pyproject.toml``), found here through ``importlib.resources``.
The demo's outputs go under the checkout's ``recordings/``, or, for an installed package, under
``recordings/`` in the current folder.
"""

from importlib import resources
from pathlib import Path

PACKAGE_DIR = Path(str(resources.files("csweep_mj")))
REPO_ROOT = PACKAGE_DIR.parent
"""The checkout's root, where the package runs from a checkout (its parent folder otherwise)."""


def _shipped(name: str) -> Path:
    """The folder ``name`` ("assets", "policies"): the package's copy where it has one."""
    packaged = PACKAGE_DIR / f"_{name}"
    return packaged if packaged.is_dir() else REPO_ROOT / name


IN_CHECKOUT = not (PACKAGE_DIR / "_assets").is_dir()
"""Whether the package runs from a checkout (not from an installed wheel)."""
ASSETS_DIR = _shipped("assets")
GRIDS_DIR = ASSETS_DIR / "grids"
POLICIES_DIR = _shipped("policies")
RECORDINGS_DIR = REPO_ROOT / "recordings" if IN_CHECKOUT else Path("recordings")
SCENES_DIR = ASSETS_DIR / "scenes"
