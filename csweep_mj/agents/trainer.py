"""Training DPS-max policies by Deep R-learning (Algorithm 1's loop; training protocol of V-A).

``GroupTrainer`` trains K instances in lockstep in one K-member network (one batched network
call per step for all of them, independent parameters, optimiser moments, rho and data). Each
step is Algorithm 1's lines 5-15 (``csweep_mj.agents.r_learning`` says where each line lives):
line 7's batch is drawn, the members act epsilon-greedily and their transitions are stored
(lines 5-6), and the update rule runs on the batch, one thing at a time
(``r_learning_update``) or with the network's passes overlapping the worlds' steps
(``csweep_mj.agents.overlap``, ``RLearningConfig.overlap``), with the same results bit for bit.

The batch of step ``t`` is drawn just before ``(s_t, a_t, ...)`` is stored (it is drawn from
``D`` of step ``t - 1``; the new transition can be drawn from step ``t + 1`` on): the overlap
layer then evaluates line 5's current states and line 8's next states in one network call.

Training protocol (V-A): each run starts at a random free cell, runs ``decisions_per_reset``
(50) epsilon-greedy decisions and is reset to a random cell; every ``eval_interval_steps``
(20,000) the greedy policy is evaluated from a random start for ``eval_duration_s`` simulated
seconds, the best weights so far are written to the policy file, and training stops once DPS
has not improved for ``patience`` (10) evaluations. The whole training state is written
atomically at every evaluation to ``<policy>.resume`` (``csweep_mj.agents.resume``); a killed
run started again with the same arguments continues from there and ends bit for bit where an
unbroken run ends.

Any world: the trainer builds its worlds with ``RLearningConfig.world`` (a ``WorldFactory``:
``make``, and ``details`` for the policy metadata) and uses only the world interface of
``csweep_mj.core.world`` (its own steps: ``free_cells``, ``reset`` with a ``start_cell`` option,
``step``, ``info["action_mask"]``; the evaluations' runs, ``csweep_mj.core.evaluation``) and
``world_identity``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import astuple, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from csweep_mj import __version__
from csweep_mj.agents import own_transitions
from csweep_mj.agents.checkpoint import (
    PolicyMetadata,
    WorldIdentity,
    mark_policy_finished,
    network_to_dict,
    save_policy,
    world_identity,
)
from csweep_mj.agents.curves import CurveLog
from csweep_mj.agents.dps_max import DpsMaxAgent
from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.overlap import overlapped_steps
from csweep_mj.agents.progress import Progress, ProgressStats
from csweep_mj.agents.qnet import BACKENDS, QNet, masked_argmax
from csweep_mj.agents.r_learning import REWARD_MODES, r_learning_update, resolve_rho_rule
from csweep_mj.agents.replay import REPLAY_DTYPES, ReplayBatch, ReplayBuffer, TensorBatch
from csweep_mj.agents.resume import (
    InstanceState,
    LearnerState,
    ResumeState,
    load_resume_state,
    save_resume_state,
)
from csweep_mj.agents.unet import make_network
from csweep_mj.agents.warm_start import initial_state
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.files import exclusive_lock
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.core.world import WorldFactory

# Independent random streams of one instance, keyed by its seed and one of these tags.
_TRAIN_STREAM, _SEGMENT_STREAM, _EVAL_STREAM = 0x7A1, 0x5E6, 0xE7A

TEAM_TRANSITIONS: tuple[str, ...] = ("joint", "own")
"""What a team's stored transition spans (``RLearningConfig.team_transitions``)."""


# -- configuration --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RLearningConfig:
    """Every setting of Deep R-learning and its training protocol.

    Attributes:
        world: the world to train in (a ``WorldFactory``; the gridworld's by default).
        network: Q-network preset: "auto" (chosen by grid shape, ``qnet.preset_for_grid``),
            "paper" or "grid20" (the paper's encoder-decoder, ``qnet``), or, beyond the paper,
            "unet" or "unet-aux" (the fully convolutional network of ``unet``).
        backend: Q-network backend, "im2col", "conv" or "auto" (by grid size and device, see
            ``qnet.QNet``); speed only, the function computed is the same.
        channels_last: channels-last memory in the conv backend (speed only).
        reward: "telescoping" (the paper's reward) or "smdp-rate" (``d - rho * tau`` target).
        learning_rate: Adam step size for theta; the paper gives none, 1e-4 is the common Adam
            step for DQN-style targets (the tiny-map tests use 1e-3 to learn in seconds).
        batch_size: transitions per update (32, DQN's batch).
        buffer_size: transitions kept (50,000: about 1,000 resets' worth, 80 MB at 20x20).
        learning_starts: transitions collected before the first update (1,000, 20 resets: a
            batch drawn from a handful of transitions would repeat them).
        delta: line 12's closeness to greedy ``|Q(s,a) - max Q(s,.)| < delta``, in Q units;
            0.01 is a tenth of a typical per-decision reward (DPS 0.05-0.2), so rho averages
            nearly greedy transitions only.
        rho_rule: what lines 11-12 average: "auto" (the reward mode's own: Algorithm 1's TD
            errors for telescoping, the observed rate for smdp-rate), "td-error" or "observed"
            (beyond the paper for telescoping: rho tracks the near-greedy mean reward; see
            ``r_learning``), or "differential" (beyond the paper, either reward: every entry's
            TD error, Differential Q-learning's rule for off-policy data).
        rho_step: line 14's step size alpha (the paper's 0.0001).
        target_sync_steps: tau, steps between ``theta^- = theta`` (line 15); 1,000 updates is
            DQN's order and short against the 20,000-step evaluation period.
        epsilon_start: exploration probability at step 0 (1: the first runs are random).
        epsilon_end: exploration probability after the decay (it stays there); 0.1 as in DQN.
        epsilon_decay_steps: steps of the linear decay from start to end (0: always end);
            50,000, an eighth of the paper's typical 400,000-step run.
        decisions_per_reset: epsilon-greedy decisions between resets to a random cell (paper: 50).
        eval_interval_steps: training steps between greedy evaluations (paper: 20,000).
        eval_duration_s: simulated seconds of one evaluation run (a random start each time);
            2,000 s spans the 10-50 s event periods dozens of times.
        eval_same_starts: beyond the paper: every evaluation runs from the same seeds (the same
            starts and event draws), so that two evaluations differ by the weights alone, not
            by the draw (False: a new seed each time, the paper's random starts).
        patience: evaluations without a DPS improvement before stopping (paper: 10).
        max_steps: cap on training steps: training ends there, with a last evaluation at it (a
            multiple of ``decisions_per_reset``; the paper's runs stopped near 400,000).
        seed: seed of everything random in training (initial weights, exploration, resets).
        device: torch device ("cpu", "cuda", "cuda:1", ...).
        threads: CPU threads (the network's compiled passes, or torch's, see
            ``GroupTrainer.cpu_threads``); 2 for the two cores of the reference machine, 1 when
            other work shares the cores (a busy core stalls every two-thread pass). With the
            compiled passes the run does not depend on it, bit for bit.
        overlap: run the network's passes while the worlds step (``csweep_mj.agents.overlap``),
            as they take most of a step's time; False runs one thing at a time
            (``r_learning_update``), with the same results bit for bit.
        replay_dtype: storage type of the replay buffer's uncertainty values ("float16" halves
            the memory at a rounding of 2^-11).
        report_every_steps: steps between progress reports (500: a few a second at most).
        branches: beyond the paper, for a world that can branch (``snapshot``/``restore``,
            the house model): before each decision, this many other goals, drawn uniformly
            among the valid cells, are driven from the same state and put back, and their real
            outcomes stored as transitions too (0: Algorithm 1's one transition per step).
        branch_near_sources: beyond the paper, with ``branches`` in a world with
            ``event_rate_map`` (the house): the share of each step's branch goals drawn among
            the valid cells where events are seen instead of among all valid cells (0: none).
            The simulator knows where the sources are; this uses it in training only, to give
            the cells that matter real outcomes from many states (a policy never sees it).
        aux_weight: beyond the paper, for a network with an auxiliary head ("unet-aux") in a
            world with ``event_rate_map`` (the house): the weight of that head's loss on each
            state's rate map in line 10's pass (``r_learning``; 0: none). 1 makes its mean
            squared error on maps in [0, 1] about as large as the early TD losses.
        init_policy: beyond the paper: a policy file the network and rho start from instead of
            seeded weights ("": none); a world channel the policy lacks starts at zero weight
            (``csweep_mj.agents.warm_start``: a team trained from the single-robot policy).
        team_transitions: in a team world, what a stored transition spans: "joint" (Algorithm
            1's, one team decision to the next, whoever takes it) or, beyond the paper, "own"
            (each robot's decision to its own next, with the detections credited to it; the
            smdp-rate reward, no branches; ``csweep_mj.agents.own_transitions``).
    """

    world: WorldFactory = field(default_factory=GridWorldSpec)
    network: str = "auto"
    backend: str = "auto"
    channels_last: bool = True
    reward: str = "telescoping"
    learning_rate: float = 1e-4
    batch_size: int = 32
    buffer_size: int = 50_000
    learning_starts: int = 1_000
    delta: float = 0.01
    rho_rule: str = "auto"
    rho_step: float = 1e-4
    target_sync_steps: int = 1_000
    epsilon_start: float = 1.0
    epsilon_end: float = 0.1
    epsilon_decay_steps: int = 50_000
    decisions_per_reset: int = 50
    eval_interval_steps: int = 20_000
    eval_duration_s: float = 2_000.0
    eval_same_starts: bool = False
    patience: int = 10
    max_steps: int = 2_000_000
    seed: int = 0
    device: str = "cpu"
    threads: int = 2
    overlap: bool = True
    replay_dtype: str = "float32"
    report_every_steps: int = 500
    branches: int = 0
    branch_near_sources: float = 0.0
    aux_weight: float = 0.0
    init_policy: str = ""
    team_transitions: str = "joint"

    def __post_init__(self) -> None:
        if self.reward not in REWARD_MODES:
            raise RLearningError(
                f"unknown reward mode {self.reward!r} (choose {', '.join(REWARD_MODES)})"
            )
        resolve_rho_rule(self.reward, self.rho_rule)
        if self.backend not in ("auto", *BACKENDS):
            raise RLearningError(
                f"unknown network backend {self.backend!r} (choose auto, {', '.join(BACKENDS)})"
            )
        try:
            device = torch.device(self.device)
        except RuntimeError:
            raise RLearningError(f"unknown torch device {self.device!r}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise RLearningError(f"device {self.device!r}: no CUDA device is available")
        if self.replay_dtype not in REPLAY_DTYPES:
            raise RLearningError(
                f"unknown replay dtype {self.replay_dtype!r} (choose {', '.join(REPLAY_DTYPES)})"
            )
        positive = (
            "batch_size",
            "buffer_size",
            "target_sync_steps",
            "decisions_per_reset",
            "eval_interval_steps",
            "patience",
            "max_steps",
            "threads",
            "report_every_steps",
        )
        if self.branches < 0:
            raise RLearningError(f"branches must be >= 0, got {self.branches}")
        if not 0.0 <= self.branch_near_sources <= 1.0:
            raise RLearningError(
                f"branch_near_sources must lie in [0, 1], got {self.branch_near_sources}"
            )
        if self.branch_near_sources > 0 and self.branches == 0:
            raise RLearningError("branch_near_sources needs branches")
        if self.team_transitions not in TEAM_TRANSITIONS:
            raise RLearningError(
                f"unknown team transitions {self.team_transitions!r} (choose "
                f"{', '.join(TEAM_TRANSITIONS)})"
            )
        if self.team_transitions == "own" and (self.reward != "smdp-rate" or self.branches):
            raise RLearningError(
                "a robot's own transitions need the smdp-rate reward and no branches"
            )
        if not self.aux_weight >= 0:
            raise RLearningError(f"aux_weight must be >= 0, got {self.aux_weight}")
        if self.aux_weight > 0 and self.network != "unet-aux":
            raise RLearningError("an auxiliary loss needs the network with its head, unet-aux")
        for name in positive:
            if getattr(self, name) < 1:
                raise RLearningError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("learning_rate", "rho_step", "delta", "eval_duration_s"):
            if not getattr(self, name) > 0:
                raise RLearningError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("epsilon_start", "epsilon_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise RLearningError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.learning_starts < self.batch_size:
            raise RLearningError(
                f"learning_starts ({self.learning_starts}) must be at least the batch size "
                f"({self.batch_size})"
            )
        if self.epsilon_decay_steps < 0:
            raise RLearningError(
                f"epsilon_decay_steps must be >= 0, got {self.epsilon_decay_steps}"
            )
        for name in ("eval_interval_steps", "max_steps"):
            if getattr(self, name) % self.decisions_per_reset:
                raise RLearningError(
                    f"{name} ({getattr(self, name)}) must be a multiple of decisions_per_reset "
                    f"({self.decisions_per_reset}) so that the training state is saved between "
                    "runs"
                )

    def epsilon(self, step: int) -> float:
        """Exploration probability at training step ``step`` (linear decay, then constant)."""
        if step >= self.epsilon_decay_steps:
            return self.epsilon_end
        fraction = step / self.epsilon_decay_steps
        return self.epsilon_start + fraction * (self.epsilon_end - self.epsilon_start)

    def shared_part(self) -> RLearningConfig:
        """The config without its per-instance fields (world None, seed 0): equal in a group."""
        return replace(self, world=None, seed=0)


def check_finite(params: Tensor, rho: Tensor, step: int) -> None:
    """Stops a training whose weights or rho have left the finite numbers.

    Args:
        params: (K, P) the members' weights.
        rho: (K,) their average-reward estimates.
        step: the training step reached, for the message.

    Raises:
        RLearningError: some weight or rho is NaN or infinite.
    """
    finite = torch.isfinite(params.detach().flatten(1)).all(dim=1) & torch.isfinite(rho)
    if not bool(finite.all()):
        raise RLearningError(
            f"training diverged by step {step:,}: weights or rho are NaN or infinite (a lower "
            "--learning-rate may help); the policy file keeps its last finite evaluation and "
            "is not marked finished"
        )


def _derive_seed(seed: int, stream: int, index: int) -> int:
    """A 32-bit seed for item ``index`` of random stream ``stream`` of ``seed``."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


# -- training -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Evaluation:
    """One greedy evaluation during training.

    Attributes:
        step: training steps done.
        dps: detections per second of the evaluation run.
        rho: rho at that point.
    """

    step: int
    dps: float
    rho: float


@dataclass(frozen=True)
class TrainResult:
    """How a training ended.

    Attributes:
        policy_path: the policy file (the best evaluation's weights).
        best_dps: the best evaluation DPS.
        best_step: training steps when the best weights were taken.
        steps: training steps done.
        evaluations: every evaluation, in order.
        stopped_early: DPS stopped improving (else ``max_steps`` was reached).
        resumed_from_step: the step a resume state restarted the run from (None: fresh run).
    """

    policy_path: Path
    best_dps: float
    best_step: int
    steps: int
    evaluations: tuple[Evaluation, ...]
    stopped_early: bool
    resumed_from_step: int | None


class _Instance:
    """One policy being trained: its worlds, replay buffer, random stream and bookkeeping."""

    def __init__(self, config: RLearningConfig, policy_path: Path) -> None:
        self.config = config
        self.policy_path = policy_path
        self.world = config.world.make()
        self.eval_worlds = config.world.make_eval_worlds()
        self.identity = world_identity(self.world)
        if config.branches and not hasattr(self.world, "snapshot"):
            raise RLearningError(f"a {type(self.world).__name__} cannot branch (no snapshot)")
        self.rng = np.random.default_rng([config.seed, _TRAIN_STREAM])
        n_robots = getattr(self.world, "n_robots", 1)
        own = config.team_transitions == "own"
        if own and n_robots < 2:
            raise RLearningError("a robot's own transitions need a team (2 robots or more)")
        resets = config.buffer_size // ((1 + config.branches) * config.decisions_per_reset)
        self.buffer = ReplayBuffer(
            config.buffer_size,
            self.identity.grid_shape,
            self.identity.channels,
            obs_capacity=(
                own_transitions.obs_capacity(
                    config.buffer_size, config.decisions_per_reset, n_robots
                )
                if own
                else config.buffer_size + resets + 2
            ),
            dtype=REPLAY_DTYPES[config.replay_dtype],
            rate_maps=config.aux_weight > 0,
        )
        self.own = own_transitions.OwnTransitions(self.buffer) if own else None
        uses_rates = config.aux_weight > 0 or config.branch_near_sources > 0
        if uses_rates and not hasattr(self.world, "event_rate_map"):
            raise RLearningError(f"a {type(self.world).__name__} has no event_rate_map")
        self.free_cells = np.asarray(self.world.free_cells)
        self.segments = 0
        self.segment_step = 0
        self.obs: np.ndarray = np.zeros(0)
        self.info: dict[str, Any] = {}
        self.evaluations: list[Evaluation] = []
        self.best_dps = -math.inf
        self.best_step = 0
        self.evals_since_best = 0
        self.finished = False
        self.stopped_early = False
        self.steps = 0

    def begin_segment(self) -> None:
        """Resets the world to a random free cell (a new run of ``decisions_per_reset``); a
        world whose layout changes at each reset draws its start itself (``core.world``)."""
        seed = _derive_seed(self.config.seed, _SEGMENT_STREAM, self.segments)
        if getattr(self.world, "draws_own_start", False):
            self.obs, self.info = self.world.reset(seed=seed)
        else:
            start = int(self.free_cells[self.rng.integers(self.free_cells.size)])
            self.obs, self.info = self.world.reset(seed=seed, options={"start_cell": start})
        if self.own is not None:
            self.own.begin(self.obs, self.info, self.rate_map())
        else:
            self.buffer.begin(self.obs, self.info["action_mask"], self.rate_map())
        self.segments += 1
        self.segment_step = 0

    def act_and_store(self, greedy_action: int, epsilon: float) -> None:
        """Line 5 (epsilon-greedy around ``greedy_action``) and line 6, after the branches
        (``RLearningConfig.branches``) where there are any."""
        if self.config.branches:
            self.branch(self.config.branches)
        if self.rng.random() < epsilon:
            valid = np.flatnonzero(self.info["action_mask"])
            action = int(valid[self.rng.integers(valid.size)])
        else:
            action = greedy_action
        if self.own is not None:
            self.own.decided(action)
        obs, reward, _, _, info = self.world.step(action)
        if self.own is not None:
            self.own.stepped(obs, info, self.rate_map())
        else:
            self.store(self.buffer.add, action, reward, obs, info)
        self.obs, self.info = obs, info
        self.segment_step += 1
        if self.segment_step == self.config.decisions_per_reset:
            self.segment_step = 0

    def branch(self, n_goals: int) -> None:
        """Drives ``n_goals`` valid goals from the current state, each put back afterwards, and
        stores their outcomes as transitions from that state: uniformly drawn, but for the share
        ``branch_near_sources`` of them drawn among the valid cells where events are seen
        (``event_rate_map``)."""
        valid = np.flatnonzero(self.info["action_mask"])
        n_near = round(n_goals * self.config.branch_near_sources)
        goals = valid[self.rng.integers(valid.size, size=n_goals - n_near)]
        if n_near:
            near = valid[self.world.event_rate_map()[valid] > 0]
            if near.size:
                goals = np.concatenate([goals, near[self.rng.integers(near.size, size=n_near)]])
        state = self.world.snapshot()
        for goal in goals:
            obs, reward, _, _, info = self.world.step(int(goal))
            self.store(self.buffer.add_branch, int(goal), reward, obs, info)
            self.world.restore(state)

    def store(
        self,
        add: Callable[..., None],
        action: int,
        reward: float,
        obs: np.ndarray,
        info: dict[str, Any],
    ) -> None:
        """Stores a step's outcome with ``add`` (the buffer's ``add`` or ``add_branch``)."""
        add(
            action,
            reward,
            info["detections"],
            info["duration_s"],
            obs,
            info["action_mask"],
            self.rate_map(),
        )

    def rate_map(self) -> np.ndarray | None:
        """The world's rate map now where the training has an auxiliary loss, else None."""
        return self.world.event_rate_map() if self.config.aux_weight > 0 else None

    def world_details(self) -> dict[str, Any]:
        """How the world was built (for the policy metadata)."""
        return self.config.world.details(self.world)

    def result(self, resumed_from_step: int | None) -> TrainResult:
        """The instance's outcome so far."""
        return TrainResult(
            policy_path=self.policy_path,
            best_dps=self.best_dps,
            best_step=self.best_step,
            steps=self.steps,
            evaluations=tuple(self.evaluations),
            stopped_early=self.stopped_early,
            resumed_from_step=resumed_from_step,
        )


@dataclass(frozen=True)
class StepStart:
    """The start of a training step: the members' current states and line 7's batch.

    Attributes:
        free_now: (K, H*W) bool free cells of the members' current states.
        inputs: (K, 1 + B, C, H, W) the current states, then the batch's next states (line 5's
            and line 8's network inputs, one tensor on the trainer's device); (K, 1, C, H, W)
            before learning starts.
        batch: line 7's transitions (their next states a view of ``inputs[:, 1:]``), or None
            before learning starts.
    """

    free_now: Tensor
    inputs: Tensor
    batch: TensorBatch | None


def policy_metadata(
    config: RLearningConfig,
    identity: WorldIdentity,
    net: QNet,
    step: int,
    dps: float,
    rho: float,
    command: str,
    world_details: dict[str, Any],
) -> PolicyMetadata:
    """What a policy file written at ``step`` says about its weights (any trainer's); it is
    unfinished until the trainer marks it (``mark_policy_finished``) after its last resume state."""
    return PolicyMetadata(
        world=identity,
        network=network_to_dict(net.config),
        reward_mode=config.reward,
        training_steps=step,
        eval_dps=dps,
        rho=rho,
        package_version=__version__,
        command=command,
        world_details=world_details,
        finished=False,
    )


class GroupTrainer:
    """Trains K instances in lockstep, their K networks evaluated as one ``QNet`` call.

    The instances may differ in world and seed only; every other setting is shared.

    Args:
        configs: one config per instance.
        policy_paths: one policy file per instance (the resume state goes beside the first).
        command: the exact command line, recorded in the policy files.
        progress: where progress goes (None: nowhere).
        log_dir: TensorBoard's folder (None: none); every policy's curve CSV is written beside
            it either way (``curves.CurveLog``).

    Raises:
        RLearningError: mismatched settings, worlds of different shapes, or repeated paths.
    """

    def __init__(
        self,
        configs: Sequence[RLearningConfig],
        policy_paths: Sequence[str | Path],
        command: str = "",
        progress: Progress | None = None,
        log_dir: str | Path | None = None,
    ) -> None:
        if not configs or len(configs) != len(policy_paths):
            raise RLearningError(
                f"need one policy path per config, got {len(configs)} configs and "
                f"{len(policy_paths)} paths"
            )
        paths = [Path(p) for p in policy_paths]
        if len({p.resolve() for p in paths}) != len(paths):
            raise RLearningError("every instance needs its own policy path")
        shared = configs[0].shared_part()
        for config in configs[1:]:
            if config.shared_part() != shared:
                raise RLearningError("instances trained together may differ only in world and seed")
        self.config = configs[0]
        self.command = command
        self.progress = progress
        self.curves = CurveLog(log_dir)
        self.device = torch.device(self.config.device)
        self.instances = [_Instance(c, p) for c, p in zip(configs, paths, strict=True)]
        identity = self.instances[0].identity
        for inst in self.instances[1:]:
            if (inst.identity.grid_shape, inst.identity.channels) != (
                identity.grid_shape,
                identity.channels,
            ):
                raise RLearningError("instances trained together need the same grid and channels")
        self.grid_shape, self.channels = identity.grid_shape, identity.channels
        self.net = self._make_net(seeds=[c.seed for c in configs])
        self.rho = torch.zeros(len(configs), device=self.device)
        if self.config.init_policy:
            params, rho = initial_state(self.config.init_policy, self.net, self.instances[0].world)
            with torch.no_grad():
                self.net.params.copy_(params.to(self.device).expand_as(self.net.params))
            self.rho.fill_(rho)
        self.target = self.net.params.detach().clone()
        self.optimizer = self._new_optimizer()
        self.members = list(self.instances)
        self.step = 0
        self.resume_path = paths[0].with_name(paths[0].name + ".resume")
        self.resumed_from_step: int | None = None

    def _make_net(self, seeds: Sequence[int] = (), params: Tensor | None = None) -> QNet:
        """The group's network: initialised from ``seeds``, or holding ``params`` (K, P)."""
        cfg = self.config
        net = make_network(
            self.grid_shape,
            self.channels,
            None if cfg.network == "auto" else cfg.network,
            seeds=seeds if params is None else [0] * params.shape[0],
            backend=None if cfg.backend == "auto" else cfg.backend,
            channels_last=cfg.channels_last,
            threads=cfg.threads,
        ).to(self.device)
        if params is not None:
            with torch.no_grad():
                net.params.copy_(params)
        return net

    @contextmanager
    def cpu_threads(self) -> Iterator[None]:
        """Torch's CPU threads while training: ``config.threads``, restored afterwards.

        Where the network runs its compiled backend (which takes ``config.threads`` threads
        itself), torch gets one: its remaining operations are too small to share out, and its
        idle threads would spin on the cores the network's threads need.
        """
        previous = torch.get_num_threads()
        compiled = self.net.backend_for(self.device) == "im2col"
        torch.set_num_threads(1 if compiled else self.config.threads)
        try:
            yield
        finally:
            torch.set_num_threads(previous)

    def _new_optimizer(self) -> torch.optim.Adam:
        # The fused kernel: one pass over the parameters (several times faster on a CPU).
        return torch.optim.Adam([self.net.params], lr=self.config.learning_rate, fused=True)

    def _set_adam_state(self, step: Tensor, exp_avg: Tensor, exp_avg_sq: Tensor) -> None:
        """Gives the optimiser the step count and (K, P) moments of a run so far."""
        self.optimizer.state[self.net.params] = {
            "step": step,
            "exp_avg": exp_avg,
            "exp_avg_sq": exp_avg_sq,
        }

    # -- training steps -------------------------------------------------------------------------

    def train_steps(self, n_steps: int) -> None:
        """Runs ``n_steps`` training steps of every training instance (no evaluation)."""
        if n_steps <= 0:
            return
        if self.config.overlap:
            overlapped_steps(self, n_steps)
        else:
            for _ in range(n_steps):
                self._step()
        for inst in self.members:
            inst.steps = self.step
        check_finite(self.net.params, self.rho, self.step)

    def _step(self) -> None:
        """One training step, one thing at a time: line 7's draw, lines 5-6, lines 8-15."""
        start = self.begin_step()  # line 7 comes first: see the module docstring
        with torch.no_grad():
            q_now = self.net(start.inputs[:, :1])[:, 0]
        self.act(q_now, start.free_now)  # lines 5-6
        if start.batch is not None:
            update = r_learning_update(  # lines 8-15
                self.net,
                self.target,
                self.optimizer,
                start.batch,
                self.rho,
                self.step,
                self.config,
            )
            self.rho = update.rho

    def begin_step(self) -> StepStart:
        """The start of a step: new runs where due, then line 7's batch once learning."""
        cfg = self.config
        members = self.members
        for inst in members:
            if inst.segment_step == 0:
                inst.begin_segment()
        free_now = torch.from_numpy(np.stack([inst.info["action_mask"] for inst in members]))
        if len(members[0].buffer) < cfg.learning_starts:
            obs_now = torch.from_numpy(np.stack([inst.obs for inst in members]))
            return StepStart(free_now, obs_now[:, None].to(self.device), None)
        # Decoded straight into the network's inputs: row k holds member k's current state
        # (for line 5), then the next states of its batch (for line 8).
        lead = (len(members), cfg.batch_size)
        inputs = np.empty((lead[0], lead[1] + 1, self.channels, *self.grid_shape), np.float32)
        arrays = ReplayBatch.empty(
            lead, self.channels, self.grid_shape, inputs[:, 1:], rate_maps=cfg.aux_weight > 0
        )
        for k, inst in enumerate(members):
            inputs[k, 0] = inst.obs
            inst.buffer.sample(inst.rng, cfg.batch_size, arrays.member(k))
        network_inputs = torch.from_numpy(inputs).to(self.device)
        batch = TensorBatch.from_arrays(arrays, self.device, {"next_obs": network_inputs[:, 1:]})
        return StepStart(free_now, network_inputs, batch)

    def act(self, q_now: Tensor, free_now: Tensor) -> None:
        """Lines 5-6 of the next training step ``t`` for every member (``self.step`` becomes t).

        Args:
            q_now: (K, H*W) ``Q(s_t, .; theta)`` of the members' current states.
            free_now: (K, H*W) bool their free cells.
        """
        epsilon = self.config.epsilon(self.step)
        self.step += 1
        greedy = masked_argmax(q_now, free_now.to(self.device)).tolist()
        for inst, action in zip(self.members, greedy, strict=True):
            inst.act_and_store(action, epsilon)

    # -- the whole protocol ---------------------------------------------------------------------

    def run(self) -> list[TrainResult]:
        """Trains until every instance stopped (or resumes a killed run first).

        Returns:
            One result per instance, in the order given.

        Raises:
            FileBusyError: another process is training one of the policies.
        """
        cfg = self.config
        with ExitStack() as locks, self.cpu_threads():
            for inst in self.instances:  # a second training of one of them fails here
                locks.enter_context(exclusive_lock(inst.policy_path, "trained"))
            locks.callback(self.curves.close)
            if self.resume_path.exists():
                self._load_resume_state()
            last_time, last_step = time.perf_counter(), self.step
            while self.members:
                next_eval = (self.step // cfg.eval_interval_steps + 1) * cfg.eval_interval_steps
                next_eval = min(next_eval, cfg.max_steps)  # the cap is the last evaluation
                while self.step < next_eval:
                    chunk = min(
                        cfg.report_every_steps - self.step % cfg.report_every_steps,
                        next_eval - self.step,
                    )
                    self.train_steps(chunk)
                    if self.step < next_eval:
                        last_time, last_step = self._report(last_time, last_step, False)
                self._evaluate()
                self._save_resume_state()
                for inst in self.members:  # after the resume state: never ahead of what resumes
                    points = [astuple(e) for e in inst.evaluations]
                    self.curves.evaluated(inst.policy_path, points)
                last_time, last_step = self._report(last_time, last_step, True)
                self._drop_finished()
            for inst in self.instances:  # after the last resume state: "finished" comes last
                if inst.policy_path.exists():
                    history = [(e.step, e.dps, e.rho) for e in inst.evaluations]
                    mark_policy_finished(inst.policy_path, history, inst.steps, inst.stopped_early)
            self.resume_path.unlink(missing_ok=True)
        return [inst.result(self.resumed_from_step) for inst in self.instances]

    def _report(self, last_time: float, last_step: int, evaluated: bool) -> tuple[float, int]:
        now = time.perf_counter()
        if self.progress is not None:
            members = self.members
            rate = (self.step - last_step) * len(members) / max(now - last_time, 1e-9)
            self.progress.report(
                ProgressStats(
                    steps=self.step,
                    steps_per_s=rate,
                    training=len(members),
                    last_dps=tuple(
                        inst.evaluations[-1].dps if inst.evaluations else math.nan
                        for inst in members
                    ),
                    rho=tuple(float(self.rho[k]) for k in range(len(self.members))),
                    evaluated=evaluated,
                )
            )
        return now, self.step

    def _evaluate(self) -> None:
        cfg = self.config
        for k, inst in enumerate(self.members):
            params = self.net.params.detach()[k : k + 1]
            agent = DpsMaxAgent(self.net, params)
            index = 0 if cfg.eval_same_starts else len(inst.evaluations)
            seed = _derive_seed(inst.config.seed, _EVAL_STREAM, index)
            dps = float(
                np.mean(
                    [
                        evaluate(world, agent, seed=seed, steps_s=cfg.eval_duration_s).dps
                        for world in inst.eval_worlds
                    ]
                )
            )
            rho = float(self.rho[k])
            inst.evaluations.append(Evaluation(step=self.step, dps=dps, rho=rho))
            if dps > inst.best_dps:
                inst.best_dps, inst.best_step, inst.evals_since_best = dps, self.step, 0
                save_policy(inst.policy_path, params[0], self._metadata(inst, dps, rho))
            else:
                inst.evals_since_best += 1
            if inst.evals_since_best >= cfg.patience:
                inst.finished, inst.stopped_early = True, True
            elif self.step >= cfg.max_steps:
                inst.finished = True

    def _metadata(self, inst: _Instance, dps: float, rho: float) -> PolicyMetadata:
        return policy_metadata(
            self.config,
            inst.identity,
            self.net,
            self.step,
            dps,
            rho,
            self.command,
            inst.world_details(),
        )

    def _drop_finished(self) -> None:
        keep = [k for k, inst in enumerate(self.members) if not inst.finished]
        if len(keep) == len(self.members):
            return
        self.members = [self.members[k] for k in keep]
        if not keep:
            return
        rows = torch.tensor(keep, device=self.device)
        old_state = self.optimizer.state.get(self.net.params)
        self.net = self._make_net(params=self.net.params.detach()[rows])
        self.target = self.target[rows].clone()
        self.rho = self.rho[rows].clone()
        self.optimizer = self._new_optimizer()
        if old_state:
            self._set_adam_state(
                old_state["step"].clone(),
                old_state["exp_avg"][rows].clone(),
                old_state["exp_avg_sq"][rows].clone(),
            )

    # -- resume after a kill --------------------------------------------------------------------

    def _save_resume_state(self) -> None:
        adam = self.optimizer.state.get(self.net.params)
        member_row = {id(inst): k for k, inst in enumerate(self.members)}
        states = []
        for inst in self.instances:
            k = member_row.get(id(inst))
            learner = None
            if k is not None and not inst.finished:
                learner = LearnerState(
                    segments=inst.segments,
                    rng=inst.rng.bit_generator.state,
                    buffer=inst.buffer.state_dict(),
                    params=self.net.params.detach()[k].cpu().clone(),
                    target=self.target[k].cpu().clone(),
                    rho=float(self.rho[k]),
                    exp_avg=None if not adam else adam["exp_avg"][k].cpu().clone(),
                    exp_avg_sq=None if not adam else adam["exp_avg_sq"][k].cpu().clone(),
                )
            states.append(
                InstanceState(
                    finished=inst.finished,
                    stopped_early=inst.stopped_early,
                    steps=inst.steps,
                    evaluations=tuple((e.step, e.dps, e.rho) for e in inst.evaluations),
                    best_dps=inst.best_dps,
                    best_step=inst.best_step,
                    evals_since_best=inst.evals_since_best,
                    learner=learner,
                )
            )
        state = ResumeState(
            step=self.step,
            adam_step=None if not adam else float(adam["step"]),
            instances=tuple(states),
        )
        save_resume_state(self.resume_path, *self._resume_key(), state)

    def _load_resume_state(self) -> None:
        state = load_resume_state(self.resume_path, *self._resume_key())
        self.step = state.step
        self.resumed_from_step = self.step
        for inst, saved in zip(self.instances, state.instances, strict=True):
            inst.finished = saved.finished
            inst.stopped_early = saved.stopped_early
            inst.steps = saved.steps
            inst.evaluations = [Evaluation(*e) for e in saved.evaluations]
            inst.best_dps = saved.best_dps
            inst.best_step = saved.best_step
            inst.evals_since_best = saved.evals_since_best
        self.members = [inst for inst in self.instances if not inst.finished]
        if not self.members:
            return
        live = [saved.learner for saved in state.instances if saved.learner is not None]
        for inst, learner in zip(self.members, live, strict=True):
            inst.segments = learner.segments
            inst.segment_step = 0
            inst.rng.bit_generator.state = learner.rng
            inst.buffer.load_state_dict(learner.buffer)
        self.net = self._make_net(params=torch.stack([s.params for s in live]).to(self.device))
        self.target = torch.stack([s.target for s in live]).to(self.device)
        self.rho = torch.tensor([s.rho for s in live], device=self.device)
        self.optimizer = self._new_optimizer()
        if state.adam_step is not None:
            self._set_adam_state(
                torch.tensor(state.adam_step, dtype=torch.float32, device=self.device),
                torch.stack([s.exp_avg for s in live]).to(self.device),
                torch.stack([s.exp_avg_sq for s in live]).to(self.device),
            )

    def _resume_key(self) -> tuple[list[Path], list[RLearningConfig]]:
        """The policy paths and configs a resume file is written for."""
        return [inst.policy_path for inst in self.instances], [
            inst.config for inst in self.instances
        ]


def train_many(
    configs: Sequence[RLearningConfig],
    policy_paths: Sequence[str | Path],
    command: str = "",
    progress: Progress | None = None,
    log_dir: str | Path | None = None,
) -> list[TrainResult]:
    """Trains several instances together in one batched network (see ``GroupTrainer``)."""
    trainer = GroupTrainer(configs, policy_paths, command, progress, log_dir)
    return trainer.run()


def train(
    config: RLearningConfig,
    out_path: str | Path,
    command: str = "",
    progress: Progress | None = None,
    log_dir: str | Path | None = None,
) -> TrainResult:
    """Trains one DPS-max policy by the protocol of the module docstring.

    Args:
        config: the settings.
        out_path: the policy file to write (the best evaluation's weights).
        command: the exact command line, recorded in the policy file.
        progress: where progress goes (``ConsoleProgress()`` for a terminal; None: nowhere).
        log_dir: TensorBoard's folder (None: none; the curve CSV is written beside the policy).

    Returns:
        How training ended.
    """
    return train_many([config], [out_path], command, progress, log_dir)[0]
