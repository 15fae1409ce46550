"""A team robot's own transitions (beyond the paper: ``RLearningConfig.team_transitions``).

A team world asks its robots for goals in turn, and Algorithm 1's transition runs from one
decision of the team to the next, whoever takes it (``"joint"``, the default): robot ``i``'s
choice is followed by robot ``j``'s seat, where ``i``'s trip shows only in the team channel, and
its reward is what the team found before ``j`` chose, mostly ``j``'s doing.

``"own"``: each robot's transition runs from its own decision to its own next one, as one
robot's does, with the seconds between them and the detections credited to that robot (the
first robot to see an event's source, the team world's ``info["robot_detections"]``). The other
robots are part of the world it acts in, and one network, one replay buffer and one rho serve
every robot (parameter sharing): rho estimates a robot's detections per second, the team's
divided by its size. The SMDP target needs the detections and the seconds, not the telescoping
reward (whose terms are the team's), so ``"own"`` goes with the ``smdp-rate`` reward.

``OwnTransitions`` keeps every robot's open decision (the state it decided in, the goal, what it
found and how long since) and stores it in the replay buffer when that robot decides again;
decisions still open when a run ends are dropped, as a run's last step is in a single robot's
segment of ``decisions_per_reset`` steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from csweep_mj.agents.replay import ReplayBuffer


def obs_capacity(buffer_size: int, decisions_per_reset: int, n_robots: int) -> int:
    """State slots that hold every state the last ``buffer_size`` own transitions name.

    A run of ``decisions_per_reset`` steps stores one state more than it has steps and closes
    at least ``decisions_per_reset - n_robots + 1`` own transitions (each robot's first
    decision of the run opens one and closes none), and a transition's first state is at most
    a run older than its last.
    """
    closed = max(decisions_per_reset - n_robots + 1, 1)
    runs = math.ceil(buffer_size / closed)
    return runs * (decisions_per_reset + 1) + decisions_per_reset + 2


@dataclass
class _Open:
    """A robot's decision not yet followed by its next."""

    state_id: int
    action: int
    detections: float = 0.0
    duration_s: float = 0.0


class OwnTransitions:
    """Stores a team's steps in ``buffer`` as each robot's own transitions (module docstring).

    Use: ``begin`` after each reset, then ``decided`` before each step and ``stepped`` after.

    Args:
        buffer: the replay buffer.
    """

    def __init__(self, buffer: ReplayBuffer) -> None:
        self.buffer = buffer
        self._open: dict[int, _Open] = {}
        self._state = -1
        self._robot = 0
        self._credited = np.zeros(0)

    def begin(self, obs: np.ndarray, info: dict[str, Any], rate_map: np.ndarray | None) -> None:
        """A new run from ``obs`` (a reset's), every robot's decision still to come."""
        self._open = {}
        self._note(obs, info, rate_map)

    def decided(self, action: int) -> None:
        """The robot whose decision was due chose ``action`` from the latest state."""
        self._open[self._robot] = _Open(self._state, action)

    def stepped(self, obs: np.ndarray, info: dict[str, Any], rate_map: np.ndarray | None) -> None:
        """The team ran to ``obs``, where ``info["robot"]`` decides: every open decision gains
        the step's seconds and its robot's detections, and that robot's closes."""
        credited = np.asarray(info["robot_detections"], dtype=np.float64)
        found = credited - self._credited
        for robot, open_ in self._open.items():
            open_.detections += float(found[robot])
            open_.duration_s += float(info["duration_s"])
        self._note(obs, info, rate_map)
        closed = self._open.pop(self._robot, None)
        if closed is not None:
            self.buffer.add_between(
                closed.state_id,
                self._state,
                closed.action,
                closed.detections,  # the smdp-rate target reads detections and seconds
                closed.detections,
                closed.duration_s,
            )

    def _note(self, obs: np.ndarray, info: dict[str, Any], rate_map: np.ndarray | None) -> None:
        self._state = self.buffer.add_state(obs, info["action_mask"], rate_map)
        self._robot = int(info["robot"])
        self._credited = np.asarray(info["robot_detections"], dtype=np.float64)
