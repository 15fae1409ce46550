"""Evaluation runs: one agent in one world for a measured stretch of simulated time."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

from csweep_mj.core.metrics import EventRecord
from csweep_mj.core.world import Agent


@dataclass(frozen=True)
class RunMeasure:
    """What a measured stretch of a run gives.

    Attributes:
        dps: detections per second in the window.
        adt: average detection time (s; ``core.metrics``), None when no event counts.
        dps_upper_bound: the instance's long-run upper bound on DPS.
        events_total: events that occurred in the window.
        adt_events: the events ADT averages (those of the window and those pending when it
            opened).
        detections: events detected in the window.
        sim_time_s: simulated seconds measured.
        decisions: decisions taken in the window (a decision under way when the window opens
            belongs to the warm-up; its detections in the window count).
    """

    dps: float
    adt: float | None
    dps_upper_bound: float
    events_total: int
    adt_events: int
    detections: int
    sim_time_s: float
    decisions: int

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict."""
        return asdict(self)


@dataclass(frozen=True)
class Decision:
    """One decision of a run, as the trace writes it.

    Attributes:
        t_s: when it was taken (seconds since reset).
        action: the goal cell chosen.
        duration_s: seconds it took.
        detections: events it detected.
    """

    t_s: float
    action: int
    duration_s: float
    detections: int


@dataclass
class RunTrace:
    """Every event and decision of an evaluation run: enough to recompute ADT and DPS.

    Attributes:
        start_s: where the measurement window opened (0: no warm-up).
        end_s: when the run ended.
        events: every event, in order of occurrence.
        decisions: every decision, warm-up included.
    """

    start_s: float = 0.0
    end_s: float = 0.0
    events: list[EventRecord] = field(default_factory=list)
    decisions: list[Decision] = field(default_factory=list)

    def jsonl_lines(self) -> Iterator[str]:
        """The trace as JSON lines: one ``run`` line, then the events, then the decisions."""
        yield json.dumps({"type": "run", "start_s": self.start_s, "end_s": self.end_s})
        for event in self.events:
            yield json.dumps({"type": "event", **asdict(event)})
        for decision in self.decisions:
            yield json.dumps({"type": "decision", **asdict(decision)})


def evaluate(
    world: Any,
    agent: Agent,
    *,
    seed: int,
    steps_s: float,
    warmup_s: float = 0.0,
    options: dict[str, Any] | None = None,
    trace: RunTrace | None = None,
    progress: Callable[[float], None] | None = None,
) -> RunMeasure:
    """Runs ``agent`` in ``world`` for ``warmup_s + steps_s`` simulated seconds and measures the
    last ``steps_s``.

    The warm-up is invisible to the agent: the run goes on through the window's start, and only
    the counting starts there (``MetricsLedger.start_window``). The last decision is cut at the
    run's end, so exactly ``steps_s`` seconds are measured. With no warm-up (the default) the
    metrics are the paper's, over every event since the start.

    Args:
        world: a world (see ``csweep_mj.core.world``).
        agent: the agent, built for ``world``.
        seed: the run seed given to ``world.reset``.
        steps_s: simulated seconds measured (> 0).
        warmup_s: simulated seconds run first, not measured (>= 0).
        options: further reset options of the world (e.g. a start position).
        trace: filled with every event and decision of the run when given.
        progress: called with the simulated seconds run so far after each decision.
    """
    if not steps_s > 0:
        raise ValueError(f"--steps must be positive, got {steps_s}")
    if not warmup_s >= 0:
        raise ValueError(f"--warmup must not be negative, got {warmup_s}")
    reset_options = {**(options or {}), "time_limit_s": warmup_s + steps_s}
    obs, info = world.reset(seed=seed, options=reset_options)
    metrics = world.metrics
    if trace is not None:
        metrics.record_events()
    if warmup_s > 0:
        metrics.start_window(warmup_s)
    agent.reset(obs, info)
    decisions = 0
    truncated = False
    while not truncated:
        t_s = float(info["time_s"])
        action = agent.act(obs, info)
        obs, reward, _, truncated, info = world.step(action)
        agent.observe(action, reward, obs, info)
        decisions += t_s >= warmup_s
        if trace is not None:
            trace.decisions.append(
                Decision(t_s, int(action), float(info["duration_s"]), int(info["detections"]))
            )
        if progress is not None:
            progress(float(info["time_s"]))
    now_s = world.time_s
    if trace is not None:
        trace.start_s, trace.end_s, trace.events = metrics.start_s, now_s, metrics.events
    adt = metrics.adt(now_s)
    return RunMeasure(
        dps=metrics.dps(now_s),
        adt=None if math.isnan(adt) else adt,
        dps_upper_bound=world.dps_upper_bound,
        events_total=metrics.n_occurred,
        adt_events=metrics.n_adt_events,
        detections=metrics.n_detected,
        sim_time_s=now_s - metrics.start_s,
        decisions=decisions,
    )
