"""What ships with the package, one line per file: ``csweep list scenes|policies|routes|maps``.

A shipped file is named by its path under its kind's folder without the suffix
(``paths.shipped_files``); every command that takes a scene, policy, route or map accepts that
name as well as a path (``paths.resolve_shipped``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from csweep_mj.paths import REPO_ROOT, SHIPPED_KINDS, shipped_files

_XML_COMMENT = re.compile(r"<!--(.*?)-->", re.DOTALL)


def _first_sentence(text: str) -> str:
    """The text's first sentence on one line (its whole text when it has no full stop)."""
    flat = " ".join(text.split())
    end = flat.find(". ")
    return flat if end < 0 else flat[: end + 1]


def _scene_line(path: Path) -> str:
    comment = _XML_COMMENT.search(path.read_text())
    return _first_sentence(comment.group(1)) if comment else "an MJCF scene"


def _route_line(path: Path) -> str:
    route = json.loads(path.read_text())
    n = len(route.get("waypoints_m", []))
    return f"{n} waypoints: {_first_sentence(str(route.get('description', '')))}"


def _map_line(path: Path) -> str:
    if path.suffix == ".yaml":
        return "a ROS map_server map (its image beside it): csweep import-map NAME --out SCENE"
    from csweep_mj.core.grid_map import load_grid_map

    grid = load_grid_map(path)
    height, width = grid.shape
    return f"a {height} x {width} gridworld map ({grid.free_cells.size} free cells): --map NAME"


def _policy_line(path: Path) -> str:
    from csweep_mj.agents.checkpoint import load_policy

    meta = load_policy(path).metadata
    details, (height, width) = meta.world_details, meta.world.grid_shape
    if meta.world.world_kind == "grid":
        world = f"gridworld, {details.get('events')} bound {details.get('bound')}"
        world += f" instance {details.get('instance')}"
    else:
        world = f"{meta.world.world_kind} scene {Path(str(details.get('scene'))).stem}"
    robots = int(details.get("robots", 1))
    if robots > 1:
        team = " --team-channel" if details.get("team_channel") else ""
        world += f", a team of {robots} (--robots {robots}{team})"
    card = path.with_suffix(".md")
    shown = card.relative_to(REPO_ROOT) if card.is_relative_to(REPO_ROOT) else card
    return f"{world}, {height} x {width} cells; card: {shown if card.is_file() else 'none'}"


_DESCRIBE = {
    "scenes": _scene_line,
    "policies": _policy_line,
    "routes": _route_line,
    "maps": _map_line,
}


def catalog_lines(kind: str) -> list[str]:
    """One line per shipped file of ``kind``: its name, then what it is.

    Raises:
        ValueError: ``kind`` is not one of ``SHIPPED_KINDS``.
    """
    if kind not in SHIPPED_KINDS:
        raise ValueError(f"unknown kind {kind!r}: one of {', '.join(SHIPPED_KINDS)}")
    files = shipped_files(kind)
    width = max((len(name) for name in files), default=0)
    return [f"{name:<{width}}  {_DESCRIBE[kind](path)}" for name, path in files.items()]
