"""Training benchmarks: DPS-max training steps per second, Q-network forward and backward times.

One training step is one environment decision plus one batch update (Algorithm 1, one pass of
lines 5-15), on the 20x20 periodic gridworld with the paper's batch of 32. Every figure is taken
with ``TORCH_THREADS`` torch threads. References, measured in the same process:

* the same work through the plain network: the conv backend (torch's convolutions) in the
  default contiguous memory format, one model per instance;
* for the batched group, one instance trained alone (the ratio is the speed-up of batching);
* for channels-last, the same conv backend in contiguous memory.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from tempfile import TemporaryDirectory

import torch

from csweep_mj.agents.qnet import QNet
from csweep_mj.agents.trainer import GroupTrainer, RLearningConfig
from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.core.gridworld import GridWorldSpec

TORCH_THREADS = 2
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
        threads=TORCH_THREADS,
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


def rows(quick: bool) -> list[BenchRow]:
    """The training rows of ``csweep bench``."""
    steps, group_steps, repeats = (40, 10, 3) if quick else (100, 25, 5)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(TORCH_THREADS)
    try:
        single = _training_steps_per_s(1, steps, repeats)
        plain_single = _training_steps_per_s(1, steps, repeats, **PLAIN)
        group = _training_steps_per_s(GROUP_SIZE, group_steps, repeats)
        grid = {
            "im2col": QNet((20, 20), 3, backend="im2col"),
            "channels_last": QNet((20, 20), 3, backend="conv"),
            "plain": QNet((20, 20), 3, **PLAIN),
        }
        house = {"auto": QNet((300, 300), 3), "plain": QNet((300, 300), 3, **PLAIN)}
        forward_grid = {k: _forward_ms(net, 1, repeats * 10) for k, net in grid.items()}
        train_grid = {k: _forward_backward_ms(net, 32, repeats * 4) for k, net in grid.items()}
        forward_house = {k: _forward_ms(net, 1, repeats * 4) for k, net in house.items()}
    finally:
        torch.set_num_threads(previous_threads)
    return [
        BenchRow(
            name="training.steps_per_s.one_instance",
            value=single,
            unit="steps/s",
            reference=plain_single,
            reference_name=PLAIN_NAME,
            target=SINGLE_STEPS_PER_S_TARGET,
        ),
        BenchRow(
            name=f"training.steps_per_s.{GROUP_SIZE}_instances_batched",
            value=group,
            unit="steps/s (sum)",
            reference=single,
            reference_name="one instance trained alone",
            target=GROUP_STEPS_PER_S_TARGET,
        ),
        BenchRow(
            name="qnet.forward_ms.grid20_batch1",
            value=forward_grid["im2col"],
            unit="ms",
            reference=forward_grid["plain"],
            reference_name=PLAIN_NAME,
            higher_is_better=False,
        ),
        BenchRow(
            name="qnet.forward_backward_ms.grid20_batch32",
            value=train_grid["im2col"],
            unit="ms",
            reference=train_grid["plain"],
            reference_name=PLAIN_NAME,
            higher_is_better=False,
        ),
        BenchRow(
            name="qnet.forward_backward_ms.grid20_batch32.channels_last",
            value=train_grid["channels_last"],
            unit="ms",
            reference=train_grid["plain"],
            reference_name="the same torch convolutions in contiguous memory",
            higher_is_better=False,
        ),
        BenchRow(
            name="qnet.forward_ms.house300_batch1",
            value=forward_house["auto"],
            unit="ms",
            reference=forward_house["plain"],
            reference_name=PLAIN_NAME,
            target=HOUSE_FORWARD_MS_TARGET,
            higher_is_better=False,
        ),
    ]
