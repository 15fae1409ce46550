"""Gridworld benchmarks: decisions per second per agent, ADT-greedy decision time, path step."""

from __future__ import annotations

import time

import numpy as np

from csweep_mj.agents import make_agent
from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.core.grid_map import bfs_path_reference
from csweep_mj.core.gridworld import make_gridworld

RANDOM_DECISIONS_PER_S_TARGET = 20_000.0
ADT_GREEDY_DECISION_MS_TARGET = 1.0


def _decision_rate(agent_name: str, n_decisions: int, repeats: int) -> float:
    """Median decisions per second of ``agent_name`` on binomial, bound 1, instance 0."""
    world = make_gridworld("binomial", 1, 0)
    for cell in world.free_cells:  # the path tables are built once per map, outside the timing
        world.path_table(int(cell))
    agent = make_agent(agent_name, world, seed=0)
    obs, info = world.reset(seed=0)
    agent.reset(obs, info)

    def run() -> None:
        nonlocal obs, info
        for _ in range(n_decisions):
            action = agent.act(obs, info)
            obs, reward, _, _, info = world.step(action)
            agent.observe(action, reward, obs, info)

    return n_decisions / median_seconds(run, repeats)


def _path_step_rates(n_pairs: int) -> tuple[float, float]:
    """(table lookups per second, pure-Python BFS per second) on the same random pairs."""
    world = make_gridworld("binomial", 1, 0)
    rng = np.random.default_rng(0)
    pairs = rng.choice(world.free_cells, size=(n_pairs, 2)).tolist()
    for src, _ in pairs:
        world.path_table(src)
    paths = world.shortest_paths

    start = time.perf_counter()
    for src, dst in pairs:
        paths.path(src, dst)
    lookup_s = time.perf_counter() - start
    blocked = world.grid_map.blocked
    start = time.perf_counter()
    for src, dst in pairs:
        bfs_path_reference(blocked, src, dst)
    bfs_s = time.perf_counter() - start
    return n_pairs / lookup_s, n_pairs / bfs_s


def rows(quick: bool) -> list[BenchRow]:
    """The gridworld rows of ``csweep bench``."""
    n_decisions, repeats = (1000, 3) if quick else (5000, 5)
    lookup_rate, bfs_rate = _path_step_rates(2000 if quick else 10000)
    out = [
        BenchRow(
            name="grid.path_step_per_s",
            value=lookup_rate,
            unit="paths/s",
            reference=bfs_rate,
            reference_name="pure-Python BFS per decision",
        )
    ]
    for agent in ("random", "coverage", "adt-greedy"):
        out.append(
            BenchRow(
                name=f"grid.decisions_per_s.{agent}",
                value=_decision_rate(agent, n_decisions, repeats),
                unit="decisions/s",
                reference=bfs_rate,
                reference_name="pure-Python BFS path step alone",
                target=RANDOM_DECISIONS_PER_S_TARGET if agent == "random" else None,
            )
        )
    world = make_gridworld("binomial", 1, 0)
    agent = make_agent("adt-greedy", world, seed=0)
    obs, info = world.reset(seed=0)
    agent.reset(obs, info)
    for cell in world.free_cells:
        world.path_table(int(cell))
    samples = []
    for _ in range(200 if quick else 1000):
        start = time.perf_counter()
        action = agent.act(obs, info)
        samples.append(time.perf_counter() - start)
        obs, reward, _, _, info = world.step(action)
        agent.observe(action, reward, obs, info)
    bfs_ms = 1000.0 / bfs_rate
    out.append(
        BenchRow(
            name="grid.adt_greedy.decision_ms",
            value=1000.0 * float(np.median(samples)),
            unit="ms",
            reference=bfs_ms,
            reference_name="one pure-Python BFS path step",
            target=ADT_GREEDY_DECISION_MS_TARGET,
            higher_is_better=False,
        )
    )
    return out
