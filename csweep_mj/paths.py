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
ROUTES_DIR = ASSETS_DIR / "routes"
ROS_MAPS_DIR = ASSETS_DIR / "maps"

SHIPPED_KINDS: dict[str, tuple[tuple[Path, str], ...]] = {
    "scenes": ((SCENES_DIR, ".xml"),),
    "policies": ((POLICIES_DIR, ".pt"),),
    "routes": ((ROUTES_DIR, ".json"),),
    "maps": ((GRIDS_DIR, ".txt"), (ROS_MAPS_DIR, ".yaml")),
}
"""What ships, by kind: the folders and file suffix of each kind's files. A shipped file's name
is its path under its folder without the suffix (``house/house_dependent``, ``house20``)."""


def shipped_files(kind: str) -> dict[str, Path]:
    """The shipped files of ``kind`` (a key of ``SHIPPED_KINDS``), by name, sorted by name."""
    found = {}
    for folder, suffix in SHIPPED_KINDS[kind]:
        for path in sorted(folder.rglob(f"*{suffix}")):
            found.setdefault(path.relative_to(folder).with_suffix("").as_posix(), path)
    return dict(sorted(found.items()))


def resolve_shipped(kind: str, text: str) -> Path:
    """The file a command-line value names: the path itself where it exists (a path always
    wins), else the shipped file of ``kind`` of that name (``house_default``,
    ``house/house_dependent``, with or without its suffix), else the path as given (whose
    reader then says it cannot be read)."""
    path = Path(text)
    if path.exists():
        return path
    files = shipped_files(kind)
    name = text.removesuffix(path.suffix) if path.suffix else text
    return files.get(name, path)
