"""The person-follower oracle: the ceiling of person events, beside ``dps_upper_bound``.

At every decision it drives to the cell where the person stands now, which no real agent can
know (it reads the world's event process): events are left along the person's walk, so a robot
on its heels finds them sooner than any sweeper. It is a reference for what person events allow,
not a policy to compare fairly.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from csweep_mj.core.events import EventKind


class PersonFollowerAgent:
    """Goes to the person's current cell at every decision (an oracle).

    Args:
        world: a gridworld with person events (it reads ``world.events.person_cell``).
        seed: unused (the rule is deterministic); kept for a uniform constructor.

    Raises:
        ValueError: the world has no person events.
    """

    name = "person-follower"

    def __init__(self, world: Any, seed: int = 0) -> None:
        del seed
        spec = getattr(world, "event_spec", None)
        if spec is None or spec.kind is not EventKind.PERSON:
            raise ValueError("agent person-follower needs person events (--events person)")
        self._world = world

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Nothing to forget."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The person's cell now."""
        return int(self._world.events.person_cell)

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Learns nothing."""
