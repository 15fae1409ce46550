"""The resume file of a training run: its whole state, written at every evaluation.

The trainer writes the state of its group (weights, target weights, optimiser moments, rho,
replay buffers, random streams, evaluation history) atomically to ``<first policy>.resume`` at
every evaluation; a killed run started again with the same arguments continues from there and
ends bit for bit where an unbroken run ends. The file is ``torch.save`` of plain tensors,
numbers and strings (loaded with ``weights_only=True``)::

    {"format": "csweep_mj.r-learning-resume", "format_version": 1, "step": int,
     "adam_step": float or None, "instances": [record, ...]}

with one record per instance, in the order given to the trainer: ``policy_path``, ``config``
(the trainer config as ``json.dumps(asdict(config), sort_keys=True)``, its world factory
included), ``finished``, ``stopped_early``, ``steps``, ``evaluations`` ((N, 3) float64: step,
DPS, rho), ``best_dps``, ``best_step`` and ``evals_since_best``; an instance still training
adds ``segments``, ``rng`` (its generator's state as JSON), ``buffer``
(``ReplayBuffer.state_dict``), ``params``, ``target``, ``rho``, ``exp_avg`` and ``exp_avg_sq``
(its rows of the group's tensors; the moments None before the first optimiser step).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import MISSING, asdict, dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from csweep_mj.agents.checkpoint import atomic_torch_save
from csweep_mj.agents.errors import RLearningError

RESUME_FORMAT = "csweep_mj.r-learning-resume"
RESUME_FORMAT_VERSION = 1


@dataclass(frozen=True)
class LearnerState:
    """The learning state of an instance still training (its rows of the group's tensors).

    Attributes:
        segments: runs started so far (resets to a random cell).
        rng: its random generator's ``bit_generator.state``.
        buffer: its ``ReplayBuffer.state_dict()``.
        params: (P,) network parameters theta.
        target: (P,) target parameters theta^-.
        rho: the average-reward estimate.
        exp_avg: (P,) Adam's first moments, None before the first step.
        exp_avg_sq: (P,) Adam's second moments, None before the first step.
    """

    segments: int
    rng: dict[str, Any]
    buffer: dict[str, Any]
    params: Tensor
    target: Tensor
    rho: float
    exp_avg: Tensor | None
    exp_avg_sq: Tensor | None


@dataclass(frozen=True)
class InstanceState:
    """One instance's part of the state.

    Attributes:
        finished: it stopped training.
        stopped_early: DPS stopped improving.
        steps: training steps done.
        evaluations: ``(step, dps, rho)`` of every evaluation, in order.
        best_dps: the best evaluation DPS.
        best_step: training steps when the best weights were taken.
        evals_since_best: evaluations since the best one.
        learner: the learning state, None once finished.
    """

    finished: bool
    stopped_early: bool
    steps: int
    evaluations: tuple[tuple[int, float, float], ...]
    best_dps: float
    best_step: int
    evals_since_best: int
    learner: LearnerState | None


@dataclass(frozen=True)
class ResumeState:
    """A training group's whole state.

    Attributes:
        step: training steps done by the group.
        adam_step: the optimiser's step count (None before the first step).
        instances: every instance, in the order given to the trainer.
    """

    step: int
    adam_step: float | None
    instances: tuple[InstanceState, ...]


def config_text(config: Any) -> str:
    """A trainer config (a dataclass) as the resume file records it."""
    return json.dumps(asdict(config), sort_keys=True)


def same_config(recorded: str, config: Any) -> bool:
    """Whether ``config_text`` output ``recorded`` was written for ``config``: a setting the
    record lacks (added to the trainer, or to a settings dataclass inside it such as the
    world's recipe, after it was written) must be at its default."""
    return _same_settings(json.loads(recorded), json.loads(config_text(config)), config)


def _same_settings(was: dict[str, Any], now: dict[str, Any], config: Any) -> bool:
    """``same_config`` on the JSON of one dataclass ``config`` and of its nested ones."""
    for f in fields(config):
        value = getattr(config, f.name)
        if f.name not in was:
            if f.default is MISSING or now[f.name] != json.loads(json.dumps(f.default)):
                return False
        elif is_dataclass(value):
            if not isinstance(was[f.name], dict) or not _same_settings(
                was[f.name], now[f.name], value
            ):
                return False
        elif was[f.name] != now[f.name]:
            return False
    return set(was) <= set(now)


def save_resume_state(
    path: Path, policy_paths: Sequence[Path], configs: Sequence[Any], state: ResumeState
) -> None:
    """Writes ``state`` atomically to ``path`` (see the module docstring).

    Args:
        path: the resume file.
        policy_paths: each instance's policy file.
        configs: each instance's trainer config.
        state: the state.
    """
    records = []
    for policy_path, config, inst in zip(policy_paths, configs, state.instances, strict=True):
        record: dict[str, Any] = {
            "policy_path": str(policy_path),
            "config": config_text(config),
            "finished": inst.finished,
            "stopped_early": inst.stopped_early,
            "steps": inst.steps,
            "evaluations": torch.tensor(
                [list(e) for e in inst.evaluations], dtype=torch.float64
            ).reshape(-1, 3),
            "best_dps": inst.best_dps,
            "best_step": inst.best_step,
            "evals_since_best": inst.evals_since_best,
        }
        learner = inst.learner
        if learner is not None:
            record.update(
                {
                    "segments": learner.segments,
                    "rng": json.dumps(learner.rng),
                    "buffer": learner.buffer,
                    "params": learner.params,
                    "target": learner.target,
                    "rho": learner.rho,
                    "exp_avg": learner.exp_avg,
                    "exp_avg_sq": learner.exp_avg_sq,
                }
            )
        records.append(record)
    atomic_torch_save(
        {
            "format": RESUME_FORMAT,
            "format_version": RESUME_FORMAT_VERSION,
            "step": state.step,
            "adam_step": state.adam_step,
            "instances": records,
        },
        path,
    )


def read_resume_file(path: Path, format_name: str, version: int) -> dict[str, Any]:
    """The record of a resume file of format ``format_name``, version ``version``.

    Raises:
        RLearningError: the file cannot be read, or is of another format or version.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a corrupt file: torch raises many types
        raise RLearningError(
            f"resume state {path} cannot be read ({type(exc).__name__}); delete it to start over"
        ) from None
    if (
        not isinstance(state, dict)
        or state.get("format") != format_name
        or state.get("format_version") != version
    ):
        raise RLearningError(f"{path} is not a resume state of this version; delete it")
    return state


def load_resume_state(
    path: Path, policy_paths: Sequence[Path], configs: Sequence[Any]
) -> ResumeState:
    """Reads the state that ``save_resume_state`` wrote for these instances.

    Args:
        path: the resume file.
        policy_paths: each instance's policy file.
        configs: each instance's trainer config.

    Raises:
        RLearningError: the file cannot be read, is of another format, or was written for
            other policy files or configs.
    """
    state = read_resume_file(path, RESUME_FORMAT, RESUME_FORMAT_VERSION)
    try:
        records = state["instances"]
        if len(records) != len(policy_paths) or any(
            r["policy_path"] != str(policy_path) or not same_config(r["config"], config)
            for r, policy_path, config in zip(records, policy_paths, configs, strict=False)
        ):
            raise RLearningError(
                f"resume state {path} was written by another training command; rerun that "
                "command or delete the file to start over"
            )
        return ResumeState(
            step=int(state["step"]),
            adam_step=state["adam_step"],
            instances=tuple(_instance_state(record) for record in records),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise RLearningError(
            f"resume state {path} is incomplete ({type(exc).__name__}: {exc}); delete it to "
            "start over"
        ) from None


def _instance_state(record: dict[str, Any]) -> InstanceState:
    finished = bool(record["finished"])
    learner = None
    if not finished:
        learner = LearnerState(
            segments=int(record["segments"]),
            rng=json.loads(record["rng"]),
            buffer=record["buffer"],
            params=record["params"],
            target=record["target"],
            rho=record["rho"],
            exp_avg=record["exp_avg"],
            exp_avg_sq=record["exp_avg_sq"],
        )
    return InstanceState(
        finished=finished,
        stopped_early=bool(record["stopped_early"]),
        steps=int(record["steps"]),
        evaluations=tuple(
            (int(s), float(d), float(r)) for s, d, r in record["evaluations"].tolist()
        ),
        best_dps=float(record["best_dps"]),
        best_step=int(record["best_step"]),
        evals_since_best=int(record["evals_since_best"]),
        learner=learner,
    )
