"""Deep R-learning off-policy from a fixed set of transitions (the paper's section V-C).

The paper trains its Gazebo policy "off-policy where data is gathered by having the robot
navigate through a human generated path": Algorithm 1 with lines 5-6 (acting and storing) left
out, every update drawing its batch (line 7) from the collected data ``D``. Lines 8-15 are
``r_learning_update``, unchanged. Every ``eval_interval_steps`` updates the greedy policy is
evaluated in the evaluation worlds (under physics in the house) for ``eval_duration_s`` each,
from seeded random starts; the best mean DPS's weights are written to the policy file, and
training stops after ``patience`` evaluations without a better one, or at ``max_steps``.

Online continuation (``online_steps``, the issue's option beyond the paper's protocol): once the
offline stopping rule ends the first phase, Algorithm 1 goes on *with* lines 5-6 for
``online_steps`` more steps: the greedy policy of the current weights drives the online worlds
epsilon-greedily (``epsilon_end``), one decision per update, the world reset every
``decisions_per_reset`` decisions to a seeded random start in the next online world (the data's
cubicle poses in turn), each new transition stored beside the data. Evaluations, the kept best
weights and the resume file go on as before; the resume file then also holds the transitions
driven so far (not the data's).

Exploration among the data's cells (``online_explore="data"``, beyond the paper): the online
phase's random actions, and its resets' starts, are drawn from the cells the data's transitions
chose (where the person drove the robot) instead of every free cell (``"free"``, Algorithm 1's
epsilon-greedy). In a house whose route covers one room, a uniform free cell lies in another
room three times in four.

Conservative penalty (``conservative_weight``, beyond the paper): every update adds CQL's
penalty to line 10's loss (``r_learning.conservative_gradient``), so the network does not rate
the cells the data never chose above those it did. Off-policy Q-learning from fixed data
bootstraps from its own overestimates of such cells, and its greedy policy then drives to them.

Resume: the whole training state (weights, target weights, Adam's moments, rho, the random
stream, the evaluation history) is written atomically to ``<policy>.resume`` after every
evaluation, with the data's SHA-256; the same command started again continues from there and
ends bit for bit where an unbroken run ends. The data itself is not copied: it is read again.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, astuple
from pathlib import Path
from typing import Any

import numpy as np
import torch

from csweep_mj.agents.checkpoint import (
    PolicyMetadata,
    atomic_torch_save,
    mark_policy_finished,
    save_policy,
    world_identity,
)
from csweep_mj.agents.curves import CurveLog
from csweep_mj.agents.dps_max import DpsMaxAgent
from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.progress import Progress, ProgressStats
from csweep_mj.agents.qnet import QNet
from csweep_mj.agents.r_learning import r_learning_update
from csweep_mj.agents.replay import ReplayBatch, ReplayBuffer, TensorBatch
from csweep_mj.agents.resume import read_resume_file
from csweep_mj.agents.trainer import (
    Evaluation,
    RLearningConfig,
    TrainResult,
    check_finite,
    policy_metadata,
)
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.files import exclusive_lock

ONLINE_EXPLORE: tuple[str, ...] = ("free", "data")
"""Where the online phase's random actions come from (``OfflineTrainer``'s ``online_explore``)."""
OFFLINE_RESUME_FORMAT = "csweep_mj.offline-r-learning-resume"
OFFLINE_RESUME_VERSION = 2
_DRAW_STREAM, _EVAL_STREAM, _EXPLORE_STREAM, _START_STREAM = 0x0FF1, 0xE7A, 0xE4B, 0x57A


def _eval_seed(seed: int, evaluation: int, world: int) -> int:
    return int(np.random.SeedSequence([seed, _EVAL_STREAM, evaluation, world]).generate_state(1)[0])


def _start_seed(seed: int, segment: int) -> int:
    return int(np.random.SeedSequence([seed, _START_STREAM, segment]).generate_state(1)[0])


class OfflineTrainer:
    """Trains one DPS-max policy from a replay buffer that stays fixed (module docstring).

    Args:
        config: the settings (the world is the evaluation worlds' first; the online protocol's
            exploration fields are not used).
        buffer: the transitions, drawn uniformly with replacement.
        eval_worlds: the worlds the greedy policy is evaluated in (e.g. one per cubicle pose).
        policy_path: the policy file to write.
        data_sha256: the data's hash, recorded in the resume file and the policy.
        data_details: how the data was made (recorded in the policy metadata).
        command: the exact command line.
        progress: where progress goes, or None.
        log_dir: TensorBoard's folder (None: none; the curve CSV is written beside the policy).
        online_worlds: the worlds driven in the online phase (needed when ``online_steps``).
        online_steps: steps of the online phase (0: none); ``buffer`` needs room for them
            (``ReplayBuffer.from_arrays``'s spare transitions and states).
        conservative_weight: the weight of CQL's penalty in every update (0: none, the paper's
            update).
        online_explore: where the online phase's random actions and starts are drawn from, one
            of ``ONLINE_EXPLORE``: "free" (every free cell, Algorithm 1's) or "data" (the cells
            the data's transitions chose; beyond the paper).
    """

    def __init__(
        self,
        config: RLearningConfig,
        buffer: ReplayBuffer,
        eval_worlds: Sequence[Any],
        policy_path: str | Path,
        *,
        data_sha256: str,
        data_details: dict[str, Any] | None = None,
        command: str = "",
        progress: Progress | None = None,
        log_dir: str | Path | None = None,
        online_worlds: Sequence[Any] = (),
        online_steps: int = 0,
        conservative_weight: float = 0.0,
        online_explore: str = "free",
    ) -> None:
        if len(buffer) == 0:
            raise RLearningError("the data holds no transition to learn from")
        if online_steps < 0 or (online_steps and not online_worlds):
            raise RLearningError("online steps must be >= 0 and need worlds to drive in")
        if not eval_worlds:
            raise RLearningError("offline training needs at least one evaluation world")
        if not conservative_weight >= 0:
            raise RLearningError(f"the conservative weight must be >= 0, got {conservative_weight}")
        if online_explore not in ONLINE_EXPLORE:
            choices = ", ".join(ONLINE_EXPLORE)
            raise RLearningError(f"unknown online exploration {online_explore!r} ({choices})")
        self.config = config
        self.buffer = buffer
        self.eval_worlds = list(eval_worlds)
        self.identity = world_identity(self.eval_worlds[0])
        fits = (self.identity.grid_shape, self.identity.channels)
        if fits != (buffer.grid_shape, buffer.channels):
            raise RLearningError(
                f"the data's states ({buffer.channels} x {buffer.grid_shape}) do not fit the "
                f"evaluation world ({self.identity.channels} x {self.identity.grid_shape})"
            )
        self.policy_path = Path(policy_path)
        self.resume_path = self.policy_path.with_name(self.policy_path.name + ".resume")
        self.data_sha256 = data_sha256
        self.data_details = data_details or {}
        self.command = command
        self.progress = progress
        self.curves = CurveLog(log_dir)
        self.device = torch.device(config.device)
        self.net = QNet(
            self.identity.grid_shape,
            self.identity.channels,
            None if config.network == "auto" else config.network,
            seeds=[config.seed],
            backend=None if config.backend == "auto" else config.backend,
            channels_last=config.channels_last,
            threads=config.threads,
        ).to(self.device)
        self.target = self.net.params.detach().clone()
        self.optimizer = torch.optim.Adam([self.net.params], lr=config.learning_rate, fused=True)
        self.rho = torch.zeros(1, device=self.device)
        self.rng = np.random.default_rng([config.seed, _DRAW_STREAM])
        self.step = 0
        self.evaluations: list[Evaluation] = []
        self.best_dps = -math.inf
        self.best_step = 0
        self.evals_since_best = 0
        self.resumed_from_step: int | None = None
        self.online_worlds = list(online_worlds)
        self.online_steps = online_steps
        self.conservative_weight = conservative_weight
        self.online_explore = online_explore
        self.explore_cells = buffer.action_cells() if online_explore == "data" else None
        """(H*W,) bool cells random online actions and starts are drawn from (None: any free)."""
        self.online_from_step: int | None = None
        """The step the online phase started at (None: still offline)."""
        self.explore_rng = np.random.default_rng([config.seed, _EXPLORE_STREAM])
        self._data_sizes = buffer.sizes
        self._online: tuple[Any, np.ndarray, dict[str, Any]] | None = None
        self._arrays = ReplayBatch.empty((1, config.batch_size), buffer.channels, buffer.grid_shape)

    # -- Algorithm 1 without acting ----------------------------------------------------------------

    def update(self) -> None:
        """One update: line 7 from the data, lines 8-15 (``r_learning_update``)."""
        self.buffer.sample(self.rng, self.config.batch_size, self._arrays.member(0))
        batch = TensorBatch.from_arrays(self._arrays, self.device)
        self.step += 1
        result = r_learning_update(
            self.net,
            self.target,
            self.optimizer,
            batch,
            self.rho,
            self.step,
            self.config,
            conservative_weight=self.conservative_weight,
        )
        self.rho = result.rho

    def online_step(self) -> None:
        """One online step: lines 5-6 in the current online world (a new segment every
        ``decisions_per_reset`` steps), then ``update``."""
        cfg = self.config
        assert self.online_from_step is not None
        done = self.step - self.online_from_step
        if done % cfg.decisions_per_reset == 0:
            segment = done // cfg.decisions_per_reset
            world = self.online_worlds[segment % len(self.online_worlds)]
            seed = _start_seed(cfg.seed, segment)
            obs, info = world.reset(seed=seed)
            if self.explore_cells is not None:  # again, from one of the data's cells
                options = {"start_cell": self._random_cell(info["action_mask"])}
                obs, info = world.reset(seed=seed, options=options)
            self.buffer.begin(obs, info["action_mask"])
            self._online = (world, obs, info)
        assert self._online is not None
        world, obs, info = self._online
        if self.explore_rng.random() < cfg.epsilon_end:
            action = self._random_cell(info["action_mask"])
        else:
            action = DpsMaxAgent(self.net, self.net.params.detach()).act(obs, info)
        obs, reward, _, _, info = world.step(action)
        self.buffer.add(
            action, reward, info["detections"], info["duration_s"], obs, info["action_mask"]
        )
        self._online = (world, obs, info)
        self.update()

    def _random_cell(self, free: np.ndarray) -> int:
        """A random online action or start, from the exploration stream: one of the free cells,
        or of those the data chose (``online_explore="data"``; any free cell where none of those
        is free)."""
        if self.explore_cells is not None and (free & self.explore_cells).any():
            free = free & self.explore_cells
        cells = np.flatnonzero(free)
        return int(cells[self.explore_rng.integers(cells.size)])

    def run(self) -> TrainResult:
        """Trains to the stopping rule (resuming a killed run first); returns how it ended.

        Raises:
            FileBusyError: another process is training the same policy.
        """
        with exclusive_lock(self.policy_path, "trained"):
            try:
                return self._run()
            finally:
                self.curves.close()

    def _run(self) -> TrainResult:
        cfg = self.config
        previous_threads = torch.get_num_threads()
        torch.set_num_threads(1 if self.net.backend_for(self.device) == "im2col" else cfg.threads)
        try:
            if self.resume_path.exists():
                self._load_resume()
            finished = self._finished()
            last = (time.perf_counter(), self.step)
            while not finished:
                next_eval = (self.step // cfg.eval_interval_steps + 1) * cfg.eval_interval_steps
                next_eval = min(next_eval, self._phase_end_step())  # a cap is an evaluation
                while self.step < next_eval:
                    if self.online_from_step is None:
                        self.update()
                    else:
                        self.online_step()
                    if self.step % cfg.report_every_steps == 0 and self.step < next_eval:
                        check_finite(self.net.params, self.rho, self.step)
                        last = self._report(last, evaluated=False)
                check_finite(self.net.params, self.rho, self.step)
                self._evaluate()
                finished = self._finished()
                if finished and self.online_from_step is None and self.online_steps > 0:
                    self.online_from_step, finished = self.step, False
                self._save_resume(finished)
                points = [astuple(e) for e in self.evaluations]  # after the resume state
                self.curves.evaluated(self.policy_path, points)
                last = self._report(last, evaluated=True)
            if self.policy_path.exists():  # after the last resume state: "finished" comes last
                mark_policy_finished(
                    self.policy_path,
                    [(e.step, e.dps, e.rho) for e in self.evaluations],
                    self.step,
                    self._stopped_early(),
                )
        finally:
            torch.set_num_threads(previous_threads)
        return TrainResult(
            policy_path=self.policy_path,
            best_dps=self.best_dps,
            best_step=self.best_step,
            steps=self.step,
            evaluations=tuple(self.evaluations),
            stopped_early=self._stopped_early(),
            resumed_from_step=self.resumed_from_step,
        )

    def _stopped_early(self) -> bool:
        """Whether the patience rule ended training (an online phase runs all its steps)."""
        return self.online_from_step is None and self.evals_since_best >= self.config.patience

    def _phase_end_step(self) -> int:
        """The step at which the current phase ends at the latest (its cap)."""
        if self.online_from_step is not None:
            return self.online_from_step + self.online_steps
        return self.config.max_steps

    def _finished(self) -> bool:
        if self.online_from_step is not None:
            return self.step >= self._phase_end_step()
        return self.evals_since_best >= self.config.patience or self.step >= self.config.max_steps

    def greedy_dps(self, evaluation: int) -> float:
        """Mean DPS of the greedy policy over the evaluation worlds (seeded per evaluation)."""
        params = self.net.params.detach()
        agent = DpsMaxAgent(self.net, params)
        scores = []
        for w, world in enumerate(self.eval_worlds):
            seed = _eval_seed(self.config.seed, evaluation, w)
            measure = evaluate(world, agent, seed=seed, steps_s=self.config.eval_duration_s)
            scores.append(measure.dps)
        return float(np.mean(scores))

    def _evaluate(self) -> None:
        dps = self.greedy_dps(len(self.evaluations))
        rho = float(self.rho[0])
        self.evaluations.append(Evaluation(step=self.step, dps=dps, rho=rho))
        if dps > self.best_dps:
            self.best_dps, self.best_step, self.evals_since_best = dps, self.step, 0
            save_policy(self.policy_path, self.net.params.detach()[0], self._metadata(dps, rho))
        else:
            self.evals_since_best += 1

    def _metadata(self, dps: float, rho: float) -> PolicyMetadata:
        details = {
            **self.config.world.details(self.eval_worlds[0]),
            "training": "offline" if self.online_from_step is None else "offline, then online",
            "online_from_step": self.online_from_step,
            "data_sha256": self.data_sha256,
            "data": self.data_details,
            "transitions": len(self.buffer),
            "conservative_weight": self.conservative_weight,
            "online_explore": self.online_explore,
        }
        return policy_metadata(
            self.config, self.identity, self.net, self.step, dps, rho, self.command, details
        )

    def _report(self, last: tuple[float, int], evaluated: bool) -> tuple[float, int]:
        now = time.perf_counter()
        if self.progress is not None:
            rate = (self.step - last[1]) / max(now - last[0], 1e-9)
            self.progress.report(
                ProgressStats(
                    steps=self.step,
                    steps_per_s=rate,
                    training=1,
                    last_dps=(self.evaluations[-1].dps if self.evaluations else math.nan,),
                    rho=(float(self.rho[0]),),
                    evaluated=evaluated,
                )
            )
        return now, self.step

    # -- resume after a kill ----------------------------------------------------------------------

    def _config_json(self) -> str:
        settings = {
            **asdict(self.config),
            "online_steps": self.online_steps,
            "conservative_weight": self.conservative_weight,
            "online_explore": self.online_explore,
        }
        return json.dumps(settings, sort_keys=True, default=str)

    def _save_resume(self, finished: bool) -> None:
        adam = self.optimizer.state.get(self.net.params)
        atomic_torch_save(
            {
                "format": OFFLINE_RESUME_FORMAT,
                "format_version": OFFLINE_RESUME_VERSION,
                "config": self._config_json(),
                "data_sha256": self.data_sha256,
                "policy_path": str(self.policy_path),
                "step": self.step,
                "params": self.net.params.detach().cpu().clone(),
                "target": self.target.cpu().clone(),
                "rho": self.rho.cpu().clone(),
                "rng": json.dumps(self.rng.bit_generator.state),
                "adam_step": None if not adam else float(adam["step"]),
                "exp_avg": None if not adam else adam["exp_avg"].cpu().clone(),
                "exp_avg_sq": None if not adam else adam["exp_avg_sq"].cpu().clone(),
                "evaluations": torch.tensor(
                    [[e.step, e.dps, e.rho] for e in self.evaluations], dtype=torch.float64
                ).reshape(-1, 3),
                "best_dps": self.best_dps,
                "best_step": self.best_step,
                "evals_since_best": self.evals_since_best,
                "finished": finished,
                "online_from_step": self.online_from_step,
                "explore_rng": json.dumps(self.explore_rng.bit_generator.state),
                "online_data": None
                if self.online_from_step is None
                else self.buffer.suffix_state(self._data_sizes),
            },
            self.resume_path,
        )

    def _load_resume(self) -> None:
        path = self.resume_path
        state = read_resume_file(path, OFFLINE_RESUME_FORMAT, OFFLINE_RESUME_VERSION)
        try:
            same_data = state["data_sha256"] == self.data_sha256
            if state["config"] != self._config_json() or not same_data:
                raise RLearningError(
                    f"resume state {path} was written by another training command or from other "
                    "data; rerun that command or delete the file to start over"
                )
            self.step = int(state["step"])
            with torch.no_grad():
                self.net.params.copy_(state["params"].to(self.device))
            self.target = state["target"].to(self.device)
            self.rho = state["rho"].to(self.device)
            self.rng.bit_generator.state = json.loads(state["rng"])
            if state["adam_step"] is not None:
                self.optimizer.state[self.net.params] = {
                    "step": torch.tensor(state["adam_step"], dtype=torch.float32),
                    "exp_avg": state["exp_avg"].to(self.device),
                    "exp_avg_sq": state["exp_avg_sq"].to(self.device),
                }
            self.evaluations = [
                Evaluation(step=int(s), dps=float(d), rho=float(r))
                for s, d, r in state["evaluations"].tolist()
            ]
            self.best_dps = float(state["best_dps"])
            self.best_step = int(state["best_step"])
            self.evals_since_best = int(state["evals_since_best"])
            self.online_from_step = state["online_from_step"]
            self.explore_rng.bit_generator.state = json.loads(state["explore_rng"])
            if state["online_data"] is not None:
                self.buffer.load_suffix_state(state["online_data"])
        except (KeyError, TypeError, ValueError) as exc:
            raise RLearningError(
                f"resume state {path} is incomplete ({type(exc).__name__}: {exc}); delete it to "
                "start over"
            ) from None
        self.resumed_from_step = self.step
