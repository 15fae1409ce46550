"""Where the project's shipped files live (the package is installed editable from a checkout)."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
ASSETS_DIR = REPO_ROOT / "assets"
GRIDS_DIR = ASSETS_DIR / "grids"
POLICIES_DIR = REPO_ROOT / "policies"
RECORDINGS_DIR = REPO_ROOT / "recordings"
SCENES_DIR = ASSETS_DIR / "scenes"
