"""Training benchmarks: DPS-max training steps per second, Q-network forward and backward times.

One training step is one environment decision plus one batch update (Algorithm 1, one pass of
lines 5-15), on the 20x20 periodic gridworld with the paper's batch of 32. Every figure is taken
at its own best thread count (every count from 1 to the machine's cores is tried, in the same
run, and the row names the one that won), the references as well as ours: a reference at its
worst setting would flatter the ratio. References, measured in the same process:

* the same work through the plain network: the conv backend (torch's convolutions) in the
  default contiguous memory format, one model per instance;
* for the batched group, one instance trained alone (the ratio is the speed-up of batching);
* for channels-last, the same conv backend in contiguous memory.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from tempfile import TemporaryDirectory

import torch

from csweep_mj.agents.qnet import QNet
from csweep_mj.agents.trainer import GroupTrainer, RLearningConfig
from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.core.gridworld import GridWorldSpec

THREAD_COUNTS = tuple(range(1, (os.cpu_count() or 1) + 1))
"""The thread counts each figure is measured at; it is reported at its best."""
SINGLE_STEPS_PER_S_TARGET = 250.0
GROUP_SIZE = 8
GROUP_STEPS_PER_S_TARGET = 3 * SINGLE_STEPS_PER_S_TARGET
HOUSE_FORWARD_MS_TARGET = 5.0
PLAIN = {"backend": "conv", "channels_last": False}
PLAIN_NAME = "conv backend (torch convolutions), contiguous memory"


def _config(instance: int, **overrides: object) -> RLearningConfig:
    """Training settings for timing: updates start after one batch, a small buffer."""
    base = RLearningConfig(
        world=GridWorldSpec(events="periodic", bound=1, instance=instance),
        seed=instance,
        buffer_size=5_000,
        learning_starts=32,
    )
    return replace(base, **overrides)


def _trainer(tmp: str, members: int, **overrides: object) -> GroupTrainer:
    """A group of ``members`` instances in steady state: updates running, path tables built."""
    configs = [_config(i, **overrides) for i in range(members)]
    trainer = GroupTrainer(configs, [Path(tmp) / f"p{i}.pt" for i in range(members)])
    for inst in trainer.instances:
        # A long run has built every start cell's path table by now.
        for cell in inst.world.free_cells:
            inst.world.path_table(int(cell))
    trainer.train_steps(configs[0].learning_starts + 10)  # updates run from here on
    return trainer


def _training_steps_per_s(members: int, steps: int, repeats: int, **overrides: object) -> float:
    """Training steps per second, summed over ``members`` instances trained as one group."""
    with TemporaryDirectory() as tmp:
        trainer = _trainer(tmp, members, **overrides)
        with trainer.cpu_threads():
            return steps * members / median_seconds(lambda: trainer.train_steps(steps), repeats)


def _forward_ms(net: QNet, batch: int, repeats: int) -> float:
    obs = torch.rand(1, batch, net.in_channels, *net.grid_shape)

    def run() -> None:
        with torch.no_grad():
            net(obs)

    return 1e3 * median_seconds(run, repeats, warmup=3)


def _forward_backward_ms(net: QNet, batch: int, repeats: int) -> float:
    obs = torch.rand(1, batch, net.in_channels, *net.grid_shape)
    actions = torch.randint(0, net.n_cells, (1, batch, 1))

    def run() -> None:
        loss = net(obs).gather(2, actions).square().mean()
        net.params.grad = None
        loss.backward()

    return 1e3 * median_seconds(run, repeats, warmup=3)


def _best(measure: Callable[[], float], higher_is_better: bool) -> tuple[float, int]:
    """``measure()`` at every count of ``THREAD_COUNTS`` torch threads: (the best figure, its
    thread count)."""
    figures = {}
    for threads in THREAD_COUNTS:
        torch.set_num_threads(threads)
        figures[threads] = measure()
    best = (max if higher_is_better else min)(figures, key=figures.__getitem__)
    return figures[best], best


def rows(quick: bool) -> list[BenchRow]:
    """The training rows of ``csweep bench``: every figure at its best thread count."""
    steps, group_steps, repeats = (40, 10, 3) if quick else (100, 25, 5)
    previous_threads = torch.get_num_threads()
    grid = {
        "im2col": QNet((20, 20), 3, backend="im2col"),
        "channels_last": QNet((20, 20), 3, backend="conv"),
        "plain": QNet((20, 20), 3, **PLAIN),
    }
    house = {"auto": QNet((300, 300), 3), "plain": QNet((300, 300), 3, **PLAIN)}
    best: dict[str, tuple[float, int]] = {}
    try:
        for name, settings in (("single", {}), ("plain_single", PLAIN)):
            best[name] = _best(
                lambda s=settings: _training_steps_per_s(
                    1, steps, repeats, threads=torch.get_num_threads(), **s
                ),
                higher_is_better=True,
            )
        best["group"] = _best(
            lambda: _training_steps_per_s(
                GROUP_SIZE, group_steps, repeats, threads=torch.get_num_threads()
            ),
            higher_is_better=True,
        )
        for key, net in grid.items():
            best[f"forward.{key}"] = _best(
                lambda n=net: _forward_ms(n, 1, repeats * 10), higher_is_better=False
            )
            best[f"train.{key}"] = _best(
                lambda n=net: _forward_backward_ms(n, 32, repeats * 4), higher_is_better=False
            )
        for key, net in house.items():
            best[f"house.{key}"] = _best(
                lambda n=net: _forward_ms(n, 1, repeats * 4), higher_is_better=False
            )
    finally:
        torch.set_num_threads(previous_threads)

    def value(key: str) -> float:
        return best[key][0]

    def threaded(key: str, unit: str) -> str:
        return f"{unit} ({best[key][1]} thr)"

    def at(key: str, name: str) -> str:
        return f"{name}, at its best thread count ({best[key][1]})"

    single, plain_single, group = value("single"), value("plain_single"), value("group")
    forward_grid = {k: value(f"forward.{k}") for k in grid}
    train_grid = {k: value(f"train.{k}") for k in grid}
    forward_house = {k: value(f"house.{k}") for k in house}
    return [
        BenchRow(
            name="training.steps_per_s.one_instance",
            value=single,
            unit=threaded("single", "steps/s"),
            reference=plain_single,
            reference_name=at("plain_single", PLAIN_NAME),
            target=SINGLE_STEPS_PER_S_TARGET,
        ),
        BenchRow(
            name=f"training.steps_per_s.{GROUP_SIZE}_instances_batched",
            value=group,
            unit=threaded("group", "steps/s (sum)"),
            reference=single,
            reference_name=at("single", "one instance trained alone"),
            target=GROUP_STEPS_PER_S_TARGET,
        ),
        BenchRow(
            name="qnet.forward_ms.grid20_batch1",
            value=forward_grid["im2col"],
            unit=threaded("forward.im2col", "ms"),
            reference=forward_grid["plain"],
            reference_name=at("forward.plain", PLAIN_NAME),
            higher_is_better=False,
        ),
        BenchRow(
            name="qnet.forward_backward_ms.grid20_batch32",
            value=train_grid["im2col"],
            unit=threaded("train.im2col", "ms"),
            reference=train_grid["plain"],
            reference_name=at("train.plain", PLAIN_NAME),
            higher_is_better=False,
        ),
        BenchRow(
            name="qnet.forward_backward_ms.grid20_batch32.channels_last",
            value=train_grid["channels_last"],
            unit=threaded("train.channels_last", "ms"),
            reference=train_grid["plain"],
            reference_name=at("train.plain", "the same torch convolutions in contiguous memory"),
            higher_is_better=False,
        ),
        BenchRow(
            name="qnet.forward_ms.house300_batch1",
            value=forward_house["auto"],
            unit=threaded("house.auto", "ms"),
            reference=forward_house["plain"],
            reference_name=at("house.plain", PLAIN_NAME),
            target=HOUSE_FORWARD_MS_TARGET,
            higher_is_better=False,
        ),
    ]
