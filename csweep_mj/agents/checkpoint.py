"""DPS-max policy files: the Q-network's weights and a metadata block saying what they fit.

One file per policy, written by ``torch.save`` (loaded with ``weights_only=True``: plain tensors,
numbers and strings, nothing executable)::

    {"format": "csweep_mj.dps-max-policy", "format_version": 1,
     "metadata": "<JSON of PolicyMetadata>", "params": (P,) float32 tensor}

The metadata names the world the policy was trained in (kind, map hash, grid shape, observation
channels, uncertainty rate alpha; for the house also the costmap's cell size and the floor's
extent), how (reward mode, network layers, training steps, the
evaluation DPS of the kept weights, rho) and by what (package version, the exact command).
``check_fits`` refuses a world the policy does not fit: another grid shape, other channels,
another map or another alpha would silently mis-evaluate.

A world is identified by ``world_identity``: the gridworld directly; any other world through
the attributes ``world_kind``, ``map_sha256`` and ``alpha_per_s`` (and, for a metric world,
``resolution_m`` and ``floor_extent_m``) besides the ``SweepWorld`` interface.
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from csweep_mj.agents.qnet import ConvSpec, QNet, QNetConfig, QNetError
from csweep_mj.agents.r_learning import REWARD_MODES
from csweep_mj.agents.unet import UNET_KIND, UNetConfig, UNetQNet, make_network, unet_from_dict
from csweep_mj.core.files import atomic_write
from csweep_mj.core.gridworld import GridBase

FORMAT = "csweep_mj.dps-max-policy"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a readable policy checkpoint."""


class CheckpointMismatchError(ValueError):
    """A policy loaded into a world it was not trained for."""


@dataclass(frozen=True)
class WorldIdentity:
    """What a policy must agree with to be evaluated in a world.

    Attributes:
        world_kind: ``"grid"`` (the gridworld) or another world's name (e.g. ``"house"``).
        map_sha256: hash of the map the world was built from.
        grid_shape: (H, W) of the action grid.
        channels: observation channels.
        alpha_per_s: rate of the uncertainty channel ``exp(-alpha * t_d)``.
        resolution_m: cell size of a metric world (the house's costmap), None for the gridworld.
        floor_extent_m: ``(x_min, x_max, y_min, y_max)`` of a metric world's floor, or None.
    """

    world_kind: str
    map_sha256: str
    grid_shape: tuple[int, int]
    channels: int
    alpha_per_s: float
    resolution_m: float | None = None
    floor_extent_m: tuple[float, float, float, float] | None = None


def world_identity(world: Any) -> WorldIdentity:
    """The identity of ``world`` (see the module docstring for what a world must expose).

    Raises:
        CheckpointMismatchError: the world does not say what map and alpha it uses.
    """
    if isinstance(world, GridBase):  # one robot or a team: the same grid
        kind, sha, alpha = "grid", world.grid_map.sha256, world.config.alpha_per_s
    else:
        try:
            kind, sha, alpha = world.world_kind, world.map_sha256, world.alpha_per_s
        except AttributeError as exc:
            raise CheckpointMismatchError(
                f"cannot tell whether a policy fits a {type(world).__name__}: it has no {exc.name}"
            ) from None
    height, width = world.grid_shape
    resolution = getattr(world, "resolution_m", None)
    extent = getattr(world, "floor_extent_m", None)
    return WorldIdentity(
        world_kind=str(kind),
        map_sha256=str(sha),
        grid_shape=(int(height), int(width)),
        channels=int(world.observation_space.shape[0]),
        alpha_per_s=float(alpha),
        resolution_m=None if resolution is None else float(resolution),
        floor_extent_m=None if extent is None else tuple(float(v) for v in extent),
    )


MAX_ABS_WEIGHT = 1e4
"""The largest weight a policy file may hold: trained weights stay far below it (the shipped
policies' largest is 2.2), while a larger one overflows the Q-values to infinity or NaN."""


@dataclass(frozen=True)
class PolicyMetadata:
    """Everything a policy file says about its weights.

    Attributes:
        world: the world it was trained in (``check_fits`` compares it).
        world_details: how that world was built (events, bound, instance, map name, ...).
        network: the Q-network layers (``QNetConfig`` as a dict).
        reward_mode: ``"telescoping"`` or ``"smdp-rate"``.
        training_steps: training steps done when these weights were kept.
        eval_dps: the evaluation DPS that made them the best so far.
        rho: the average-reward estimate at that point.
        package_version: csweep_mj version that trained it.
        command: the exact command line that trained it.
        finished: whether its training ended (False while a training may still replace it;
            written last, after the training's resume state, so that a killed training's
            policy is never taken for a finished one). Files without the field are finished.
        history: the whole training, written with ``finished``: ``evaluations`` (``[step,
            dps, rho]`` of every greedy evaluation, for the evaluation curve and rho against the
            true DPS), ``steps`` done and ``stopped_early`` (the stopping rule, not the cap,
            ended it); None before, and in files trained before it was recorded.
    """

    world: WorldIdentity
    network: dict[str, Any]
    reward_mode: str
    training_steps: int
    eval_dps: float
    rho: float
    package_version: str
    command: str
    world_details: dict[str, Any] = field(default_factory=dict)
    finished: bool = True
    history: dict[str, Any] | None = None

    def to_json(self) -> str:
        """The metadata as one JSON object."""
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyMetadata:
        """Parses ``to_json`` output.

        Raises:
            CheckpointError: malformed or incomplete metadata.
        """
        try:
            raw = json.loads(text)
            world = dict(raw.pop("world"))
            world["grid_shape"] = tuple(world["grid_shape"])
            if world.get("floor_extent_m") is not None:
                world["floor_extent_m"] = tuple(world["floor_extent_m"])
            metadata = cls(world=WorldIdentity(**world), **raw)
        except (TypeError, KeyError, ValueError, AttributeError) as exc:
            raise CheckpointError(f"malformed policy metadata ({exc})") from None
        if metadata.reward_mode not in REWARD_MODES:
            raise CheckpointError(
                f"policy metadata names an unknown reward mode {metadata.reward_mode!r} "
                f"({', '.join(REWARD_MODES)})"
            )
        return metadata


def network_to_dict(config: QNetConfig | UNetConfig) -> dict[str, Any]:
    """A network's layers as plain JSON-ready values."""
    return asdict(config)


def network_from_dict(raw: dict[str, Any]) -> QNetConfig | UNetConfig:
    """Inverse of ``network_to_dict`` (a U-Net's layers name their ``kind``).

    Raises:
        CheckpointError: missing or malformed layers.
    """
    if raw.get("kind") == UNET_KIND:
        try:
            return unet_from_dict(raw)
        except QNetError as exc:
            raise CheckpointError(f"policy metadata has impossible network layers: {exc}") from None
    try:
        config = QNetConfig(
            conv1=ConvSpec(**raw["conv1"]),
            pool=int(raw["pool"]),
            conv2=ConvSpec(**raw["conv2"]),
            conv3=ConvSpec(**raw["conv3"]),
            fc_units=int(raw["fc_units"]),
        )
    except (TypeError, KeyError, ValueError) as exc:
        raise CheckpointError(f"malformed network layers in policy metadata ({exc})") from None
    bad = [f"{k}={v}" for k, v in (("pool", config.pool), ("fc_units", config.fc_units)) if v < 1]
    for name in ("conv1", "conv2", "conv3"):
        spec = getattr(config, name)
        bad += [
            f"{name}.{k}={getattr(spec, k)}"
            for k in ("out_channels", "kernel", "stride", "padding")
            if getattr(spec, k) < (0 if k == "padding" else 1)
        ]
    if bad:
        raise CheckpointError(f"policy metadata has impossible network layers: {', '.join(bad)}")
    return config


@dataclass(frozen=True)
class Policy:
    """A loaded policy file.

    Attributes:
        metadata: its metadata block.
        params: ``(P,)`` float32 Q-network parameters.
    """

    metadata: PolicyMetadata
    params: Tensor

    def network(self, device: str | torch.device = "cpu") -> QNet | UNetQNet:
        """A one-member Q-network holding these weights, on ``device``.

        Raises:
            CheckpointError: the weights do not fit the layers the metadata names.
        """
        world = self.metadata.world
        try:
            layers = network_from_dict(self.metadata.network)
            net = make_network(world.grid_shape, world.channels, layers)
        except QNetError as exc:
            raise CheckpointError(f"policy network cannot be built: {exc}") from None
        if self.params.shape != (net.layout.size,):
            raise CheckpointError(
                f"policy holds {tuple(self.params.shape)} parameters, its layers need "
                f"({net.layout.size},)"
            )
        with torch.no_grad():
            net.params.copy_(self.params[None])
        net.requires_grad_(False)
        return net.to(device)


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` of ``obj`` written atomically (``atomic_write``), its folder made first.

    The archive is built in memory and then written with plain writes: torch's own writer takes
    a short write (a full disk) for a bug of its own and raises a ``RuntimeError``, where a plain
    write raises the ``OSError`` that says what happened.
    """
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    archive = io.BytesIO()
    torch.save(obj, archive)
    atomic_write(path, lambda handle: handle.write(archive.getbuffer()))


def save_policy(path: str | Path, params: Tensor, metadata: PolicyMetadata) -> None:
    """Writes a policy file atomically.

    Args:
        path: destination.
        params: ``(P,)`` Q-network parameters (copied to the CPU).
        metadata: the metadata block.
    """
    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "metadata": metadata.to_json(),
        "params": params.detach().to("cpu", torch.float32).contiguous().clone(),
    }
    atomic_torch_save(record, path)


def mark_policy_finished(
    path: str | Path,
    evaluations: Sequence[tuple[int, float, float]],
    steps: int,
    stopped_early: bool,
) -> None:
    """Rewrites the policy file at ``path`` (atomically) as finished, with its training's
    history; idempotent.

    Args:
        path: the policy file.
        evaluations: ``(step, dps, rho)`` of every evaluation of the training, in order.
        steps: training steps done.
        stopped_early: whether the stopping rule (not the step cap) ended the training.

    Raises:
        CheckpointError: ``path`` is not a readable policy file.
    """
    policy = load_policy(path)
    if not policy.metadata.finished:
        history = {
            "evaluations": [[int(s), float(d), float(r)] for s, d, r in evaluations],
            "steps": int(steps),
            "stopped_early": bool(stopped_early),
        }
        metadata = replace(policy.metadata, finished=True, history=history)
        save_policy(path, policy.params, metadata)


def load_policy(path: str | Path) -> Policy:
    """Reads a policy file.

    Raises:
        CheckpointError: the file is missing, unreadable, or not a policy of this format.
    """
    path = Path(path)
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"policy file {path} does not exist") from None
    except Exception as exc:  # torch raises many types for a corrupt or foreign file
        raise CheckpointError(f"policy file {path} cannot be read ({type(exc).__name__})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a DPS-max policy file")
    if record.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has policy format version {record.get('format_version')}, "
            f"this csweep_mj reads version {FORMAT_VERSION}"
        )
    params = record.get("params")
    if not isinstance(params, Tensor) or params.dim() != 1:
        raise CheckpointError(f"{path} holds no parameter vector")
    if not bool(torch.isfinite(params).all()):
        bad = int((~torch.isfinite(params)).sum())
        raise CheckpointError(f"{path} has {bad} weights that are NaN or infinite")
    if bool((params.abs() > MAX_ABS_WEIGHT).any()):
        largest = float(params.abs().max())
        raise CheckpointError(
            f"{path} has weights beyond +-{MAX_ABS_WEIGHT:g} (largest {largest:g}): not trained "
            "weights"
        )
    return Policy(metadata=PolicyMetadata.from_json(str(record.get("metadata"))), params=params)


def check_fits(metadata: PolicyMetadata, world: Any) -> None:
    """Refuses a world the policy was not trained for.

    Raises:
        CheckpointMismatchError: another world kind, grid shape, channel count, map, cell size,
            floor extent or alpha.
    """
    have = world_identity(world)
    want = metadata.world
    problems = []
    if have.world_kind != want.world_kind:
        problems.append(f"world {have.world_kind}, trained in {want.world_kind}")
    if have.grid_shape != want.grid_shape:
        problems.append(
            f"grid {have.grid_shape[0]}x{have.grid_shape[1]}, "
            f"trained on {want.grid_shape[0]}x{want.grid_shape[1]}"
        )
    if have.channels != want.channels:
        problems.append(f"{have.channels} observation channels, trained with {want.channels}")
    if have.map_sha256 != want.map_sha256:
        problems.append(
            f"map {have.map_sha256[:12]}, trained on map {want.map_sha256[:12]}"
            f" ({metadata.world_details.get('map', 'unknown')})"
        )
    if have.resolution_m != want.resolution_m:
        problems.append(
            f"cells of {have.resolution_m} m, trained on cells of {want.resolution_m} m"
        )
    if have.floor_extent_m != want.floor_extent_m:
        problems.append(f"floor {have.floor_extent_m} m, trained on floor {want.floor_extent_m} m")
    if have.alpha_per_s != want.alpha_per_s:
        problems.append(f"alpha {have.alpha_per_s:g}/s, trained with {want.alpha_per_s:g}/s")
    if problems:
        raise CheckpointMismatchError("policy does not fit this world: " + "; ".join(problems))
