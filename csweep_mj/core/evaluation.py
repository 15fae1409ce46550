"""Evaluation runs: one agent in one world for a measured stretch of simulated time."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from csweep_mj.core.world import Agent


@dataclass(frozen=True)
class RunMeasure:
    """What a measured stretch of a run gives.

    Attributes:
        dps: detections per second in the window.
        adt: average detection time of the window's events (s), None when none occurred.
        dps_upper_bound: the instance's long-run upper bound on DPS.
        events_total: events that occurred in the window.
        detections: events detected in the window.
        sim_time_s: simulated seconds measured.
        decisions: decisions taken in the window.
    """

    dps: float
    adt: float | None
    dps_upper_bound: float
    events_total: int
    detections: int
    sim_time_s: float
    decisions: int

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict."""
        return asdict(self)


def _drive(world: Any, agent: Agent, obs: Any, info: dict[str, Any]) -> tuple[Any, dict, int]:
    """Runs decisions until the world's time limit truncates the run."""
    decisions = 0
    truncated = False
    while not truncated:
        action = agent.act(obs, info)
        obs, reward, _, truncated, info = world.step(action)
        agent.observe(action, reward, obs, info)
        decisions += 1
    return obs, info, decisions


def evaluate(
    world: Any,
    agent: Agent,
    *,
    seed: int,
    steps_s: float,
    warmup_s: float = 0.0,
    options: dict[str, Any] | None = None,
) -> RunMeasure:
    """Runs ``agent`` in ``world`` for ``warmup_s`` then measures ``steps_s`` simulated seconds.

    The warm-up's last decision is cut at ``warmup_s`` (the robot stops there), the measurement
    window then starts, and the window's last decision is cut at its end, so exactly ``steps_s``
    seconds are measured.

    Args:
        world: a world (see ``csweep_mj.core.world``).
        agent: the agent, built for ``world``.
        seed: the run seed given to ``world.reset``.
        steps_s: simulated seconds measured (> 0).
        warmup_s: simulated seconds run first, not measured (>= 0).
        options: further reset options of the world (e.g. a start position).
    """
    if not steps_s > 0:
        raise ValueError(f"--steps must be positive, got {steps_s}")
    if warmup_s < 0:
        raise ValueError(f"--warmup must not be negative, got {warmup_s}")
    reset_options = {**(options or {}), "time_limit_s": warmup_s or steps_s}
    obs, info = world.reset(seed=seed, options=reset_options)
    agent.reset(obs, info)
    if warmup_s > 0:
        obs, info, _ = _drive(world, agent, obs, info)
        world.metrics.start_window(world.time_s)
        world.set_time_limit(world.time_s + steps_s)
    _, _, decisions = _drive(world, agent, obs, info)
    metrics = world.metrics
    now_s = world.time_s
    adt = metrics.adt(now_s)
    return RunMeasure(
        dps=metrics.dps(now_s),
        adt=None if math.isnan(adt) else adt,
        dps_upper_bound=world.dps_upper_bound,
        events_total=metrics.n_occurred,
        detections=metrics.n_detected,
        sim_time_s=now_s - metrics.start_s,
        decisions=decisions,
    )
