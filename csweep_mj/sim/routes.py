"""Human-like routes: the paper's off-policy data comes from a person driving the robot.

The paper (section V-C) trains in Gazebo "off-policy where data is gathered by having the robot
navigate through a human generated path roughly covering the whole room". A route file is that
path, as the ordered waypoints a person would send the robot to.

Route file (JSON, ``assets/routes/*.json``; see ``assets/routes/README.md``)::

    {
      "format": "csweep_mj.route",
      "version": 1,
      "description": "free text",
      "waypoints_m": [[x, y], [x, y], ...],
      "pause_s": 0
    }

``waypoints_m`` are world coordinates in metres, at least two, all finite. The route is a closed
loop: after the last waypoint the robot drives to the first again. ``pause_s`` (optional, a
whole number of seconds, default 0) is how long the robot stops after each drive, as a person
driving it stops to look around. ``RouteAgent`` drives it as an agent of the shared interface:
each decision is the next waypoint's costmap cell, and each second of a pause is one decision of
its own, the robot's own cell (the house world's one-second wait). A waypoint that is not a valid
goal at the moment (the cubicle stands on it, or it is too close to a wall) is skipped, as a
person steering around furniture would skip it; a pause where the robot's cell is not a valid
goal (it stopped in a wall's margin) is cut short.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROUTE_FORMAT = "csweep_mj.route"
ROUTE_VERSION = 1
ROUTE_KEYS = ("format", "version", "description", "waypoints_m", "pause_s")
"""Every key a route file may hold (another is a typo that would be ignored)."""


class RouteError(ValueError):
    """A route file that cannot be read or driven."""


@dataclass(frozen=True)
class Route:
    """A closed route of waypoints.

    Attributes:
        path: the file it was read from.
        description: its free-text description.
        waypoints_m: (n, 2) float64 world x, y of the waypoints, in driving order.
        pause_s: seconds (one-second waits) the robot stops after each drive.
    """

    path: Path
    description: str
    waypoints_m: np.ndarray
    pause_s: int = 0


def load_route(path: str | Path) -> Route:
    """Reads and checks a route file (see the module docstring).

    Raises:
        RouteError: the file is missing, not JSON, or not a route of this format.
    """
    path = Path(path)
    try:
        raw = json.loads(path.read_text(), object_pairs_hook=_unique_keys)
    except FileNotFoundError:
        raise RouteError(f"route file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RouteError(f"route file {path} cannot be read ({exc})") from None
    except RouteError as exc:
        raise RouteError(f"route file {path} {exc}") from None
    if not isinstance(raw, dict) or raw.get("format") != ROUTE_FORMAT:
        raise RouteError(f'{path} is not a route file (no "format": "{ROUTE_FORMAT}")')
    unknown = sorted(set(raw) - set(ROUTE_KEYS))
    if unknown:
        raise RouteError(f"{path}: unknown keys {unknown} (a route holds {', '.join(ROUTE_KEYS)})")
    if type(raw.get("version")) is not int or raw["version"] != ROUTE_VERSION:
        raise RouteError(
            f"{path} has route version {raw.get('version')}, this csweep_mj reads {ROUTE_VERSION}"
        )
    try:
        waypoints = np.asarray(raw["waypoints_m"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise RouteError(f"{path}: waypoints_m must be a list of [x, y] pairs in metres") from None
    if waypoints.ndim != 2 or waypoints.shape[1] != 2 or len(waypoints) < 2:
        raise RouteError(f"{path}: waypoints_m must hold at least two [x, y] pairs")
    if not np.all(np.isfinite(waypoints)):
        raise RouteError(f"{path}: every waypoint must be finite")
    pause_s = raw.get("pause_s", 0)
    if isinstance(pause_s, bool) or not isinstance(pause_s, int) or pause_s < 0:
        raise RouteError(f"{path}: pause_s must be a whole number of seconds >= 0, got {pause_s!r}")
    if not isinstance(raw.get("description", ""), str):
        raise RouteError(f"{path}: description must be text")
    return Route(
        path=path,
        description=raw.get("description", ""),
        waypoints_m=waypoints,
        pause_s=pause_s,
    )


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's pairs as a dict, refusing a key given twice (JSON keeps the last)."""
    keys = [key for key, _ in pairs]
    repeated = sorted({key for key in keys if keys.count(key) > 1})
    if repeated:
        raise RouteError(f"repeats the keys {repeated}")
    return dict(pairs)


def route_length_m(route: Route) -> float:
    """Length of one lap of the closed route, straight from waypoint to waypoint."""
    closed = np.vstack([route.waypoints_m, route.waypoints_m[:1]])
    return float(np.sum(np.linalg.norm(np.diff(closed, axis=0), axis=1)))


class RouteAgent:
    """Drives a route in a house world: each decision is the next waypoint that is a valid goal,
    or, for ``route.pause_s`` decisions after each drive, the robot's own cell (a wait).

    Args:
        world: the house world (it must offer ``cell_of``).
        route: the route.
        start_index: the waypoint to drive to first.
    """

    name = "route"

    def __init__(self, world: Any, route: Route, start_index: int = 0) -> None:
        self._world = world
        self._route = route
        self._next = start_index % len(route.waypoints_m)
        self._pause_left = 0

    @property
    def next_index(self) -> int:
        """The waypoint the next decision drives to (before skipping invalid ones)."""
        return self._next

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Nothing to forget: the route goes on where it was."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The robot's own cell while a pause lasts, else the cell of the next waypoint that is
        a valid goal now.

        Raises:
            RouteError: no waypoint of the route is a valid goal.
        """
        mask = info["action_mask"]
        here = info["robot_cell"]
        if self._pause_left > 0 and mask[here]:
            self._pause_left -= 1
            return int(here)
        self._pause_left = self._route.pause_s
        n = len(self._route.waypoints_m)
        for _ in range(n):
            x_m, y_m = self._route.waypoints_m[self._next]
            self._next = (self._next + 1) % n
            cell = self._world.cell_of(float(x_m), float(y_m))
            if mask[cell] and cell != here:
                return int(cell)
        raise RouteError(f"no waypoint of route {self._route.path} is a reachable goal")

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """A route does not learn."""


def nearest_waypoint(route: Route, x_m: float, y_m: float) -> int:
    """Index of the waypoint nearest ``(x_m, y_m)``."""
    d = np.hypot(route.waypoints_m[:, 0] - x_m, route.waypoints_m[:, 1] - y_m)
    return int(np.argmin(d))


def check_route_inside(route: Route, contains: Any, describe: str) -> None:
    """Refuses a route with a waypoint off the floor.

    Args:
        route: the route.
        contains: ``contains(x_m, y_m) -> bool`` of the floor extent.
        describe: the floor extent in words, for the message.

    Raises:
        RouteError: a waypoint lies off the floor.
    """
    for i, (x_m, y_m) in enumerate(route.waypoints_m.tolist()):
        if not (math.isfinite(x_m) and contains(x_m, y_m)):
            raise RouteError(
                f"route {route.path}: waypoint {i} ({x_m:g}, {y_m:g}) m is off the floor "
                f"({describe})"
            )
