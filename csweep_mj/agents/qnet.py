"""The Q-network of DPS-max: a convolutional encoder-decoder giving one Q-value per grid cell.

Architecture (paper section IV-D, Figure 2). The encoder is a convolution, a max-pool, two more
convolutions and a fully connected layer; the decoder mirrors it: a fully connected layer back to
the encoder's last feature map, transposed convolutions in place of the convolutions and nearest
upsampling in place of the max-pool, ending in one channel: ``Q(s, a)`` for every cell ``a``.
ReLU follows every layer but the last. Each transposed convolution restores exactly the size its
convolution took in, so any grid shape works.

Presets (``PRESETS``):

* ``paper``: the paper's layers for its 300x300 house costmap: 32x5x5 stride-3 conv, 2x2
  max-pool, two 16x4x4 stride-2 convs, 500 units (300 -> 99 -> 49 -> 23 -> 10 cells per side).
* ``grid20``: the scaled variant for the 20x20 gridworld. The paper's layers cannot run there (a
  20-cell side is 6 cells after the first conv and 3 after the pool, too small for a 4x4 kernel),
  so the first conv takes the paper's other kernel, 4x4 stride 2, with padding 1, and the two
  later convs shrink to 3x3 with padding 1: a 16x4x4 stride-2 conv, 2x2 max-pool, a 16x3x3
  stride-2 conv and a 16x3x3 stride-1 conv, 128 units (20 -> 10 -> 5 -> 3 -> 3 cells per side).
  The first conv's kernel must be twice its stride: nearest upsampling repeats every feature
  over 2x2 cells and a stride-2 transposed convolution with a 3x3 kernel then gives rows 0 and
  2 (and columns 0 and 2) of every 4x4 block the same value, so no single cell could stand out
  (``tests/test_qnet.py`` fits a one-cell peak to show the 4x4 kernel can). The first layer has
  16 channels instead of 32 and the fully connected layer 128 units instead of 500 because the
  whole bottleneck holds 144 values (the paper's holds 1,600): wider layers only cost time, and
  training speed on a CPU decides how many instances can be trained (``csweep bench``).

``preset_for_grid`` picks ``paper`` for grids of at least 100 cells a side and ``grid20`` below.

Obstacle cells are never actions: ``masked_max`` and ``masked_argmax`` take the free-cell mask.

Implementation. The network holds ``members`` independent parameter sets in one ``(K, P)``
tensor and evaluates all K in one call (K instances trained at once, or a network and its target
network on the same inputs): every layer is a batched matrix product or a grouped convolution
over the members. Two backends compute the same function from the same parameters:

* ``"im2col"`` (CPU, grids up to 300x300 cells): the whole forward and backward pass is compiled
  (``_qnet_kernels.c``), one call each. Activations are channels-last maps; a convolution
  multiplies its patches by its ``(k*k*C_in, C_out)`` weight (the first layer reads them
  straight from the zero-padded observation, the others gather them), a transposed convolution
  multiplies first and sums the overlapping products into its output cells. One gather-sum
  loop, driven by tables built once per network, does every data movement and its gradient;
  one register-blocked product kernel (AVX2/FMA where the CPU has it) every matrix product.
  The first layer goes channel by channel and takes two shortcuts that give the same values:
  a sample whose obstacle grid equals the previous sample's copies its sums, and a channel
  with few non-zero cells (the robot's one-hot cell) adds only their products. The work is
  split into tasks of one member and 16 to 64 of its samples (the split depends on the numbers
  of members and samples only) on ``threads`` threads, and each task's gradient is summed in
  task order, so the result does not depend on the thread count.
  The pass enters autograd as one node (gradients for the parameters only). A training
  update's TD pass (``td_gradient``) runs forward, the TD errors, their loss gradient and
  backward in each task, and can take the Adam step too (``AdamStep``, torch's rounding).
  A pass starts on its threads but the calling one, which runs ``meanwhile`` (other work, such
  as stepping the worlds) and then joins them. ``csweep bench`` measures it against torch's
  convolutions.
* ``"conv"`` (CUDA, and grids beyond 300x300 on a CPU): grouped ``conv2d``, ``max_pool2d`` and
  ``conv_transpose2d`` in channels-last memory; the last, one-channel transposed convolution is
  a product and ``F.fold`` (torch's ``conv_transpose2d`` is several times slower there).

Parameter layout of one member (``ParamLayout``): convolution weights ``(k, k, C_in, C_out)``,
transposed-convolution weights ``(C_in, k, k, C_out)``, fully connected weights ``(in, out)``
with the encoder's feature map flattened cell-major, channel-minor; each weight followed by its
bias. Initialisation: uniform in ``+-1/sqrt(fan_in)`` (PyTorch's default for its layers).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the conventional name)
from torch import Tensor, nn

from csweep_mj.extensions import NO_EXT_VARIABLE, compiled

_qnet_kernels: Any = compiled("csweep_mj.agents._qnet_kernels")
"""The compiled im2col kernels (``_qnet_kernels.c``), or None where they are not built or
``CSWEEP_NO_EXT=1``: then every network runs the conv backend (torch's convolutions), whose
Q-values and gradients agree with im2col's to float rounding, and ``masked_argmax`` runs in torch
(the same rule)."""

Backend = Literal["im2col", "conv"]
BACKENDS: tuple[str, ...] = ("im2col", "conv")


class QNetError(ValueError):
    """A network that cannot be built or evaluated (grid too small, wrong input shape, ...)."""


@dataclass(frozen=True)
class AdamStep:
    """Step ``t`` of Adam on a network's ``(K, P)`` parameters, taken inside its TD pass.

    The update and rounding of ``torch.optim.Adam(fused=True)`` on a CPU, without weight
    decay, amsgrad or maximize (the same bits; ``tests/test_qnet.py`` checks them).

    Attributes:
        exp_avg: ``(K, P)`` first moments, updated in place.
        exp_avg_sq: ``(K, P)`` second moments, updated in place.
        lr: step size.
        beta1: first-moment decay.
        beta2: second-moment decay.
        eps: denominator term.
        t: the step's number, 1 for the first.
    """

    exp_avg: Tensor
    exp_avg_sq: Tensor
    lr: float
    beta1: float
    beta2: float
    eps: float
    t: int


@dataclass(frozen=True)
class DoubleQTargets:
    """TD targets whose bootstrap term a TD pass takes itself (``QNet.td_gradient``).

    ``y = offset + Q(s', b; theta^-)`` with ``b = masked_argmax(Q(s', .; theta), free')``: the
    double-DQN target. The compiled backend finds ``b`` and ``y`` inside its pass, on its
    threads; elsewhere ``evaluate`` does (the same values).

    Attributes:
        offset: ``(K, N)`` the target's other terms (R-learning: ``r - rho``).
        q_next_online: ``(K, N, H*W)`` ``Q(s', .; theta)``, which picks ``b``.
        q_next_target: ``(K, N, H*W)`` ``Q(s', .; theta^-)``, which values it.
        next_free: ``(K, N, H*W)`` bool free cells of ``s'``.
    """

    offset: Tensor
    q_next_online: Tensor
    q_next_target: Tensor
    next_free: Tensor

    def evaluate(self) -> Tensor:
        """The ``(K, N)`` targets."""
        best = masked_argmax(self.q_next_online, self.next_free)
        return self.offset + self.q_next_target.gather(-1, best.unsqueeze(-1)).squeeze(-1)


@dataclass(frozen=True)
class ConvSpec:
    """One encoder convolution (the decoder mirrors it with a transposed convolution).

    Attributes:
        out_channels: feature channels it produces.
        kernel: square kernel side in cells.
        stride: step between kernel positions in cells.
        padding: zero cells added on every side.
    """

    out_channels: int
    kernel: int
    stride: int
    padding: int = 0


@dataclass(frozen=True)
class QNetConfig:
    """The layers of the encoder; the decoder is their mirror image.

    Attributes:
        conv1: the first convolution (on the input channels).
        pool: kernel side and stride of the max-pool after ``conv1``.
        conv2: the second convolution.
        conv3: the third convolution (its feature map is the bottleneck).
        fc_units: units of the fully connected layer between encoder and decoder.
    """

    conv1: ConvSpec
    pool: int
    conv2: ConvSpec
    conv3: ConvSpec
    fc_units: int


PAPER_CONFIG = QNetConfig(
    conv1=ConvSpec(32, 5, 3),
    pool=2,
    conv2=ConvSpec(16, 4, 2),
    conv3=ConvSpec(16, 4, 2),
    fc_units=500,
)
"""The paper's layers (Figure 2), sized for its 300x300 costmap."""

GRID20_CONFIG = QNetConfig(
    conv1=ConvSpec(16, 4, 2, 1),
    pool=2,
    conv2=ConvSpec(16, 3, 2, 1),
    conv3=ConvSpec(16, 3, 1, 1),
    fc_units=128,
)
"""The scaled variant for the 20x20 gridworld (see the module docstring for the choice)."""

PRESETS: dict[str, QNetConfig] = {"paper": PAPER_CONFIG, "grid20": GRID20_CONFIG}
PAPER_MIN_SIDE_CELLS = 100
"""Smallest grid side for which ``preset_for_grid`` picks the paper's layers."""
IM2COL_MAX_CELLS = 300 * 300
"""Largest grid the im2col backend is chosen for on a CPU: the largest measured. Updates per
second at batch 32 on route data, best of 1 or 2 threads, im2col against conv
(``eval/qnet_backends.py``, 2026-12-20): 91 against 49 at 62x62 and 22 against 17 at 120x120
(the empty-room and house data shipped that day, 12 cubicle poses), 3.4 against 2.5 at 300x300 (the
house at 0.1 m, 4 poses)."""


def preset_for_grid(grid_shape: tuple[int, int]) -> str:
    """The preset name for a grid: ``paper`` from 100 cells a side, else ``grid20``."""
    return "paper" if min(grid_shape) >= PAPER_MIN_SIDE_CELLS else "grid20"


def resolve_config(config: QNetConfig | str | None, grid_shape: tuple[int, int]) -> QNetConfig:
    """A config from a config, a preset name, or None (the grid's preset).

    Raises:
        QNetError: an unknown preset name.
    """
    if config is None:
        return PRESETS[preset_for_grid(grid_shape)]
    if isinstance(config, str):
        if config not in PRESETS:
            raise QNetError(f"unknown network preset {config!r} (choose {', '.join(PRESETS)})")
        return PRESETS[config]
    return config


def _conv_out(size: int, kernel: int, stride: int, padding: int) -> int:
    return (size + 2 * padding - kernel) // stride + 1


@dataclass(frozen=True)
class Geometry:
    """Feature-map sides through the encoder for one grid shape.

    Attributes:
        sides: ``(H, W)`` of the input, after conv1, after the pool, after conv2, after conv3.
        channels: input channels, then the channels after conv1 (and pool), conv2, conv3.
    """

    sides: tuple[tuple[int, int], ...]
    channels: tuple[int, ...]

    @property
    def bottleneck_size(self) -> int:
        """Values in the encoder's last feature map (the fully connected layer's input)."""
        height, width = self.sides[4]
        return height * width * self.channels[3]


def geometry(config: QNetConfig, grid_shape: tuple[int, int], in_channels: int) -> Geometry:
    """The feature-map sides of ``config`` on ``grid_shape``.

    Raises:
        QNetError: a layer would get an empty feature map (the grid is too small for the layers).
    """
    if in_channels < 1:
        raise QNetError(f"need at least one input channel, got {in_channels}")
    sides: list[tuple[int, int]] = [(int(grid_shape[0]), int(grid_shape[1]))]
    steps = (
        ("conv1", config.conv1.kernel, config.conv1.stride, config.conv1.padding),
        ("pool", config.pool, config.pool, 0),
        ("conv2", config.conv2.kernel, config.conv2.stride, config.conv2.padding),
        ("conv3", config.conv3.kernel, config.conv3.stride, config.conv3.padding),
    )
    for name, kernel, stride, padding in steps:
        height, width = sides[-1]
        side = (
            _conv_out(height, kernel, stride, padding),
            _conv_out(width, kernel, stride, padding),
        )
        if min(side) < 1:
            raise QNetError(
                f"grid {grid_shape[0]}x{grid_shape[1]} is too small for the network: "
                f"{name} gets a {sides[-1][0]}x{sides[-1][1]} map"
            )
        sides.append(side)
    channels = (
        in_channels,
        config.conv1.out_channels,
        config.conv2.out_channels,
        config.conv3.out_channels,
    )
    return Geometry(sides=tuple(sides), channels=channels)


@dataclass(frozen=True)
class ParamSlot:
    """Where one weight or bias lives in a member's flat parameter vector.

    Attributes:
        name: e.g. ``"conv1.weight"``.
        shape: the tensor's shape.
        offset: index of its first value.
        fan_in: inputs feeding one output (sets the initialisation range).
    """

    name: str
    shape: tuple[int, ...]
    offset: int
    fan_in: int

    @property
    def size(self) -> int:
        """Number of values."""
        return math.prod(self.shape)


MAX_PARAMETERS = 50_000_000
"""The most parameters a network may have (200 MiB a member, before Adam's two moments); the
project's networks have 62,000 to 274,000, and a layer size beyond it is a typo or a damaged
file that would take the machine's memory."""


class ParamLayout:
    """The flat parameter vector of one member: its weights and biases one after the other.

    Args:
        shapes: ``(name, shape, fan_in)`` of every weight and bias, in order.
    """

    def __init__(self, shapes: Sequence[tuple[str, tuple[int, ...], int]]) -> None:
        slots: list[ParamSlot] = []
        offset = 0
        for name, shape, fan in shapes:
            slots.append(ParamSlot(name=name, shape=shape, offset=offset, fan_in=fan))
            offset += math.prod(shape)
        self.slots: tuple[ParamSlot, ...] = tuple(slots)
        self.size = offset
        if self.size > MAX_PARAMETERS:
            raise QNetError(
                f"layers of {self.size:,} parameters are over the budget of {MAX_PARAMETERS:,} "
                f"({MAX_PARAMETERS * 4 / 2**20:,.0f} MiB a member)"
            )

    @classmethod
    def encoder_decoder(cls, config: QNetConfig, geo: Geometry) -> ParamLayout:
        """The layout of the encoder-decoder ``config`` on ``geo`` (module docstring)."""
        c_in, c1, c2, c3 = geo.channels
        flat = geo.bottleneck_size
        specs = (config.conv1, config.conv2, config.conv3)
        shapes: list[tuple[str, tuple[int, ...], int]] = []
        for i, (spec, cin, cout) in enumerate(
            zip(specs, (c_in, c1, c2), (c1, c2, c3), strict=True), start=1
        ):
            fan = spec.kernel * spec.kernel * cin
            shapes += [
                (f"conv{i}.weight", (spec.kernel, spec.kernel, cin, cout), fan),
                (f"conv{i}.bias", (cout,), fan),
            ]
        shapes += [
            ("fc1.weight", (flat, config.fc_units), flat),
            ("fc1.bias", (config.fc_units,), flat),
            ("fc2.weight", (config.fc_units, flat), config.fc_units),
            ("fc2.bias", (flat,), config.fc_units),
        ]
        for i, spec, cin, cout in (
            (3, config.conv3, c3, c2),
            (2, config.conv2, c2, c1),
            (1, config.conv1, c1, 1),
        ):
            # Inputs feeding one output of a transposed convolution: ceil(k / s)^2 cells.
            fan = math.ceil(spec.kernel / spec.stride) ** 2 * cin
            shapes += [
                (f"deconv{i}.weight", (cin, spec.kernel, spec.kernel, cout), fan),
                (f"deconv{i}.bias", (cout,), fan),
            ]
        return cls(shapes)

    def split(self, params: Tensor) -> dict[str, Tensor]:
        """Name -> ``(K, *shape)`` view of every parameter in ``(K, P)`` ``params``.

        One ``split`` call: its backward is one concatenation (slicing each view separately
        would make autograd allocate and add a full-size zero gradient per view).
        """
        parts = torch.split(params, [slot.size for slot in self.slots], dim=1)
        return {
            slot.name: part.view(-1, *slot.shape)
            for slot, part in zip(self.slots, parts, strict=True)
        }

    def initial(self, seed: int) -> Tensor:
        """``(P,)`` float32 initial parameters of one member, drawn from ``seed``."""
        generator = torch.Generator().manual_seed(seed)
        out = torch.empty(self.size)
        for slot in self.slots:
            bound = 1.0 / math.sqrt(slot.fan_in)
            out[slot.offset : slot.offset + slot.size].uniform_(-bound, bound, generator=generator)
        return out


def _nearest_sources(size_in: int, size_out: int) -> Tensor:
    """Source row of every output row of nearest upsampling, as ``F.interpolate`` picks it.

    ``floor(dst * scale)`` with ``scale = in / out`` in float32, torch's own formula, so that
    both backends upsample alike for every size.
    """
    scale = torch.tensor(size_in / size_out, dtype=torch.float32)
    rows = (torch.arange(size_out, dtype=torch.float32) * scale).floor().long()
    return rows.clamp(max=size_in - 1)


class QNet(nn.Module):
    """``members`` independent encoder-decoder Q-networks evaluated in one call.

    Args:
        grid_shape: (H, W) of the grid (one action per cell).
        in_channels: observation channels (3, or more with extra knowledge such as the person).
        config: the layers, a preset name, or None for ``preset_for_grid(grid_shape)``.
        seeds: one initialisation seed per member (``len(seeds)`` members).
        backend: ``"im2col"``, ``"conv"``, or None: im2col for grids of at most
            ``IM2COL_MAX_CELLS`` cells on a CPU where the kernels are built, conv otherwise
            (decided at each call from the input's device).
        channels_last: with the conv backend, run the convolutions in channels-last memory
            (faster on a CPU, ``csweep bench`` measures it).
        threads: CPU threads of the im2col backend's compiled passes (None: torch's
            ``torch.get_num_threads()`` at each call). Results do not depend on it.

    Raises:
        QNetError: an unknown backend, no seeds, or a grid too small for the layers.
    """

    def __init__(
        self,
        grid_shape: tuple[int, int],
        in_channels: int,
        config: QNetConfig | str | None = None,
        seeds: Sequence[int] = (0,),
        backend: Backend | None = None,
        channels_last: bool = True,
        threads: int | None = None,
    ) -> None:
        super().__init__()
        if backend is not None and backend not in BACKENDS:
            raise QNetError(f"unknown backend {backend!r} (choose {', '.join(BACKENDS)})")
        if backend == "im2col" and _qnet_kernels is None:
            raise QNetError(
                "the im2col backend needs the compiled kernels, which are not built here (or "
                f"{NO_EXT_VARIABLE}=1): use the conv backend"
            )
        if len(seeds) < 1:
            raise QNetError("a network needs at least one member")
        self.grid_shape = (int(grid_shape[0]), int(grid_shape[1]))
        self.in_channels = int(in_channels)
        self.config = resolve_config(config, self.grid_shape)
        self.geo = geometry(self.config, self.grid_shape, self.in_channels)
        self.layout = ParamLayout.encoder_decoder(self.config, self.geo)
        self.backend: Backend | None = backend
        self.channels_last = channels_last
        self.threads = threads
        self.params = nn.Parameter(torch.stack([self.layout.initial(int(s)) for s in seeds]))
        self._plan = (  # the compiled engine, where it is built (only im2col uses it)
            _Im2colPlan(self.config, self.geo, self.layout) if _qnet_kernels is not None else None
        )

    @property
    def members(self) -> int:
        """Number of parameter sets K."""
        return int(self.params.shape[0])

    @property
    def n_cells(self) -> int:
        """H * W, the number of actions."""
        return self.grid_shape[0] * self.grid_shape[1]

    def backend_for(self, device: torch.device) -> Backend:
        """The backend a call on ``device`` uses (see the constructor's ``backend``)."""
        if self.backend is not None:
            return self.backend
        small = self.n_cells <= IM2COL_MAX_CELLS
        built = _qnet_kernels is not None
        return "im2col" if device.type == "cpu" and small and built else "conv"

    def forward(
        self,
        obs: Tensor,
        params: Tensor | Sequence[Tensor] | None = None,
        meanwhile: Callable[[], None] | None = None,
    ) -> Tensor:
        """Q-values of every cell.

        Args:
            obs: ``(G, N, C, H, W)`` float32 observations, N per group; member ``m`` of the K
                members sees group ``m % G`` (K must be a multiple of G: ``G = K`` gives every
                member its own inputs, ``G = 1`` one set of inputs to all, and ``G = K / 2``
                the same inputs to a network and its target network stacked after it).
            params: ``(K, P)`` parameters (default: this network's own, ``self.params``), or
                several ``(K_i, P)`` tensors whose members are taken in order (a network and its
                target network without concatenating them).
            meanwhile: a function to run while the pass runs (it must not use this network):
                the compiled backend's threads but this one start the pass, and this one
                joins them after ``meanwhile``; elsewhere it runs after the pass is queued.

        Returns:
            ``(K, N, H*W)`` Q-values (obstacle cells included: mask them when choosing).

        Raises:
            QNetError: ``obs`` or ``params`` of the wrong shape.
        """
        parts = [self.params] if params is None else [params] if torch.is_tensor(params) else params
        for part in parts:
            self._check_params(part)
        members = sum(int(part.shape[0]) for part in parts)
        self._check_groups(obs, members)
        compiled = self.backend_for(obs.device) == "im2col"
        if compiled and not (torch.is_grad_enabled() and any(p.requires_grad for p in parts)):
            with torch.no_grad():
                q, _ = self._plan.forward(
                    [p.detach() for p in parts],
                    obs.contiguous(),
                    False,
                    self._threads(),
                    meanwhile,
                )
            return q
        joined = parts[0] if len(parts) == 1 else torch.cat(list(parts))
        if compiled:
            if obs.requires_grad:
                raise QNetError("the im2col backend differentiates the parameters only")
            q = _Im2colFunction.apply(joined, obs.contiguous(), self._plan, self._threads())
        else:
            q = self._forward_conv(obs, joined)
        if meanwhile is not None:
            meanwhile()
        return q

    def td_gradient(
        self,
        obs: Tensor,
        actions: Tensor,
        targets: Tensor | DoubleQTargets,
        meanwhile: Callable[[], None] | None = None,
        adam: AdamStep | None = None,
        auxiliary: Any = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """A training update's forward and backward pass on the mean squared TD error.

        Member k's loss is ``mean_j (y_kj - Q_k(s_kj, a_kj))^2``; the gradient is that of the
        sum of the members' losses with respect to ``self.params`` (each member's own loss).
        On the im2col backend the pass runs on its threads but this one, which runs
        ``meanwhile`` (work independent of the network, e.g. stepping the worlds) and then
        joins them; the conv backend runs ``meanwhile`` after queueing its work.

        Args:
            obs: ``(G, N, C, H, W)`` states, as for ``forward``.
            actions: ``(K, N)`` int64 cells ``a_kj``.
            targets: ``(K, N)`` targets ``y_kj`` (no gradient flows into them), or the
                double-DQN targets for the pass to finish.
            meanwhile: a function to run while the pass runs (it must not use this network).
            adam: an Adam step to take on ``self.params`` from the gradient, in the pass
                (each member's once its gradient is complete; im2col backend only).
            auxiliary: must be None: this network has no auxiliary head (``unet``'s has).

        Returns:
            ``Q(s, .)`` ``(K, N, H*W)``, the TD errors ``Delta = y - Q(s, a)`` ``(K, N)`` and
            the ``(K, P)`` gradient, all without gradient.

        Raises:
            QNetError: inputs of the wrong shape, an action outside the grid, a next state
                without a free cell, or an Adam step with moments of another shape or on the
                conv backend.
        """
        if auxiliary is not None:
            raise QNetError("an auxiliary target needs a network with an auxiliary head")
        self._check_params(self.params)
        self._check_groups(obs, self.members)
        shape = (self.members, obs.shape[1])
        given = targets.offset if isinstance(targets, DoubleQTargets) else targets
        if tuple(actions.shape) != shape or tuple(given.shape) != shape:
            raise QNetError(
                f"actions {tuple(actions.shape)} and targets {tuple(given.shape)} for a batch "
                f"of {shape}"
            )
        if isinstance(targets, DoubleQTargets):
            values = (targets.q_next_online, targets.q_next_target, targets.next_free)
            if any(tuple(v.shape) != (*shape, self.n_cells) for v in values):
                raise QNetError(
                    f"next-state values and mask of shapes {[tuple(v.shape) for v in values]} "
                    f"for a batch of {shape} on {self.n_cells} cells"
                )
        actions = actions.to(torch.int64).contiguous()
        compiled = self.backend_for(obs.device) == "im2col"
        if not compiled:
            # (The compiled pass checks its actions and masks itself, as it starts.)
            if bool(((actions < 0) | (actions >= self.n_cells)).any()):
                raise QNetError(f"an action is not a cell of the {self.n_cells}-cell grid")
            if isinstance(targets, DoubleQTargets):
                targets = targets.evaluate()
        if not isinstance(targets, DoubleQTargets):
            targets = targets.detach().contiguous()
        if adam is not None:
            if not compiled:
                raise QNetError("an Adam step inside the TD pass needs the im2col backend")
            for moment in (adam.exp_avg, adam.exp_avg_sq):
                if moment.shape != self.params.shape:
                    raise QNetError(
                        f"Adam moments of shape {tuple(moment.shape)} for parameters of shape "
                        f"{tuple(self.params.shape)}"
                    )
        if compiled:
            return self._plan.td_gradient(
                self.params.detach(),
                obs.contiguous(),
                actions,
                targets,
                self._threads(),
                meanwhile,
                adam,
            )
        with torch.enable_grad():
            q = self._forward_conv(obs, self.params)
            taken = actions.unsqueeze(-1)
            td = targets - q.gather(-1, taken).squeeze(-1)
            # d/dQ(s_j, a_j) of the mean squared error is -2 Delta_j / N; no other Q-value
            # enters the loss.
            grad_q = torch.zeros_like(q).scatter_(
                -1, taken, (td.detach() * (-2.0 / max(td.shape[1], 1))).unsqueeze(-1)
            )
            (grad,) = torch.autograd.grad(q, self.params, grad_q)
        if meanwhile is not None:
            meanwhile()
        return q.detach(), td.detach(), grad

    # -- im2col backend ------------------------------------------------------------------------

    def _check_params(self, params: Tensor) -> None:
        if params.dim() != 2 or params.shape[1] != self.layout.size:
            raise QNetError(
                f"parameters of shape {tuple(params.shape)} do not fit the network "
                f"(want (K, {self.layout.size}))"
            )

    def _check_groups(self, obs: Tensor, members: int) -> None:
        expected = (self.in_channels, *self.grid_shape)
        if obs.dim() != 5 or tuple(obs.shape[2:]) != expected or members % obs.shape[0]:
            raise QNetError(
                f"observations of shape {tuple(obs.shape)} do not fit the network with "
                f"{members} members (want (G, N, {expected[0]}, {expected[1]}, "
                f"{expected[2]}) with G dividing {members})"
            )

    def _threads(self) -> int:
        return torch.get_num_threads() if self.threads is None else self.threads

    @staticmethod
    def _fully_connected(flat: Tensor, p: dict[str, Tensor]) -> Tensor:
        """The two fully connected layers on ``(K, N, bottleneck)`` features (conv backend)."""
        h = F.relu(torch.baddbmm(p["fc1.bias"][:, None], flat, p["fc1.weight"]))
        return F.relu(torch.baddbmm(p["fc2.bias"][:, None], h, p["fc2.weight"]))

    # -- conv backend --------------------------------------------------------------------------

    def _forward_conv(self, obs: Tensor, params: Tensor) -> Tensor:
        groups, n, channels, height, width = obs.shape
        members = params.shape[0]
        cfg = self.config
        sides = self.geo.sides
        p = self.layout.split(params)
        memory = torch.channels_last if self.channels_last else torch.contiguous_format
        h = obs.transpose(0, 1).reshape(n, groups * channels, height, width)
        if members > groups:
            h = h.repeat(1, members // groups, 1, 1)
        h = h.contiguous(memory_format=memory)
        for i, spec in enumerate((cfg.conv1, cfg.conv2, cfg.conv3), start=1):
            weight = p[f"conv{i}.weight"].permute(0, 4, 3, 1, 2)
            weight = weight.reshape(-1, *weight.shape[2:]).contiguous(memory_format=memory)
            h = F.relu(
                F.conv2d(
                    h,
                    weight,
                    p[f"conv{i}.bias"].reshape(-1),
                    stride=spec.stride,
                    padding=spec.padding,
                    groups=members,
                )
            )
            if i == 1:
                h = F.max_pool2d(h, cfg.pool)
        c3 = self.geo.channels[3]
        h4, w4 = sides[4]
        flat = h.reshape(n, members, c3, h4, w4).permute(1, 0, 3, 4, 2)
        flat = flat.reshape(members, n, self.geo.bottleneck_size)
        h = self._fully_connected(flat, p)
        h = h.view(members, n, h4, w4, c3).permute(1, 0, 4, 2, 3).reshape(n, members * c3, h4, w4)
        h = h.contiguous(memory_format=memory)
        for i, spec, side_in, side_out in (
            (3, cfg.conv3, sides[4], sides[3]),
            (2, cfg.conv2, sides[3], sides[2]),
        ):
            weight = p[f"deconv{i}.weight"].permute(0, 1, 4, 2, 3)
            weight = weight.reshape(-1, *weight.shape[2:]).contiguous(memory_format=memory)
            output_padding = tuple(
                o - ((s - 1) * spec.stride - 2 * spec.padding + spec.kernel)
                for s, o in zip(side_in, side_out, strict=True)
            )
            h = F.relu(
                F.conv_transpose2d(
                    h,
                    weight,
                    p[f"deconv{i}.bias"].reshape(-1),
                    stride=spec.stride,
                    padding=spec.padding,
                    output_padding=output_padding,
                    groups=members,
                )
            )
        h = h.reshape(n, members, self.geo.channels[1], *sides[2])
        q = _deconv_fold(
            h, cfg.conv1, sides[0], p["deconv1.weight"], p["deconv1.bias"], upsample_to=sides[1]
        )
        return q.reshape(n, members, height * width).transpose(0, 1)


def _deconv_fold(
    h: Tensor,
    spec: ConvSpec,
    side_out: tuple[int, int],
    weight: Tensor,
    bias: Tensor,
    upsample_to: tuple[int, int] | None = None,
) -> Tensor:
    """Transposed convolution of NCHW features: a batched product, then ``F.fold`` (col2im).

    The conv backend's last layer (one output channel, where torch's own ``conv_transpose2d``
    is several times slower on a CPU).
    With ``upsample_to`` the input is first upsampled (nearest) to that side; the product is
    taken before upsampling, which gives the same columns for fewer cells.

    Args:
        h: ``(N, K, C_in, H_in, W_in)`` features of K members.
        spec: the mirrored convolution.
        side_out: (H_out, W_out), the convolution's input side.
        weight: ``(K, C_in, k, k, C_out)``.
        bias: ``(K, C_out)``.
        upsample_to: side to upsample the input to first, or None.

    Returns:
        ``(N, K, C_out, H_out, W_out)``.
    """
    n, members, c_in, height, width = h.shape
    k, c_out = spec.kernel, weight.shape[-1]
    # (K, C_out * k * k, C_in): fold wants its columns channel-major, then kernel row, column.
    w = weight.permute(0, 4, 2, 3, 1).reshape(members, c_out * k * k, c_in)
    cols = torch.matmul(w, h.reshape(n, members, c_in, height * width))
    cols = cols.reshape(n, members * c_out * k * k, height, width)
    if upsample_to is not None:
        cols = F.interpolate(cols, size=upsample_to, mode="nearest")
    out = F.fold(
        cols.reshape(n, members * c_out * k * k, cols.shape[2] * cols.shape[3]),
        side_out,
        k,
        padding=spec.padding,
        stride=spec.stride,
    )
    return out.view(n, members, c_out, *side_out) + bias[None, :, :, None, None]


def _check(t: Tensor, dtype: torch.dtype = torch.float32) -> int:
    """``t``'s data address, once it is a contiguous CPU tensor of ``dtype`` (kernel inputs)."""
    if t.device.type != "cpu" or t.dtype != dtype or not t.is_contiguous():
        raise QNetError(
            f"the im2col backend runs on contiguous CPU {dtype} tensors, got {t.dtype} on "
            f"{t.device} (use the conv backend elsewhere)"
        )
    return t.data_ptr()


def _padded_table(keys: np.ndarray, values: np.ndarray, n_keys: int) -> Tensor:
    """``(n_keys, width)`` int32: the values of every key in increasing order, padded with -1."""
    order = np.lexsort((values, keys))
    keys, values = keys[order], values[order]
    counts = np.bincount(keys, minlength=n_keys)
    starts = np.cumsum(counts) - counts
    table = np.full((n_keys, max(1, int(counts.max(initial=0)))), -1, dtype=np.int32)
    table[keys, np.arange(keys.size) - starts[keys]] = values
    return torch.from_numpy(table)


class _Patches:
    """The patch geometry of one convolution, as tables for the compiled ``gather_rows``.

    Patches are ``(B, patch rows, C)``: for every cell of the patch grid, its ``k*k`` taps in
    (row, column) order. For a plain convolution the patch grid is the convolution's output;
    with ``side_src`` it is a coarser grid and output row ``y`` (column ``x``) belongs to patch
    row ``nearest_sources(side_src, side_out)[y]``: the last transposed convolution, whose
    products are taken before nearest upsampling.

    Tables (``(rows, width)`` int32, each row a list of source rows padded with -1):
    ``gather`` lists the map cell of every patch row (the patches, and a transposed
    convolution's gradient), ``scatter`` the patch rows reading every map cell (a transposed
    convolution, and a convolution's gradient).

    Args:
        channels: channels C of the map.
        side_in: (H, W) of the convolution's input map.
        spec: the convolution.
        side_out: (H_out, W_out) of its output.
        side_src: side of the patch grid when it is not ``side_out``.
    """

    def __init__(
        self,
        channels: int,
        side_in: tuple[int, int],
        spec: ConvSpec,
        side_out: tuple[int, int],
        side_src: tuple[int, int] | None = None,
    ) -> None:
        k = spec.kernel
        if side_src is None:
            side_src, rows, cols = side_out, np.arange(side_out[0]), np.arange(side_out[1])
        else:
            rows = _nearest_sources(side_src[0], side_out[0]).numpy()
            cols = _nearest_sources(side_src[1], side_out[1]).numpy()
        oy, ox, ky, kx = np.meshgrid(
            np.arange(side_out[0]),
            np.arange(side_out[1]),
            np.arange(k),
            np.arange(k),
            indexing="ij",
        )
        iy = oy * spec.stride - spec.padding + ky
        ix = ox * spec.stride - spec.padding + kx
        on_map = (iy >= 0) & (iy < side_in[0]) & (ix >= 0) & (ix < side_in[1])
        patch_row = (((rows[oy] * side_src[1] + cols[ox]) * k + ky) * k + kx)[on_map]
        cell = (iy * side_in[1] + ix)[on_map]
        map_cells = side_in[0] * side_in[1]
        patch_rows = side_src[0] * side_src[1] * k * k
        self.tables = {
            "gather": _padded_table(patch_row, cell, patch_rows),
            "scatter": _padded_table(cell, patch_row, map_cells),
        }

    def table(self, name: str) -> tuple[int, int]:
        """Address and width of table ``name`` (kept alive by this object)."""
        table = self.tables[name]
        return _check(table, torch.int32), table.shape[1]


class _Im2colPlan:
    """The im2col backend: the compiled forward and backward pass of the K members.

    Activations are channels-last maps. A convolution gathers its patches and multiplies them
    by its ``(k*k*C_in, C_out)`` weight; a transposed convolution multiplies first and adds the
    products onto its output cells (the mirrored convolution's tables the other way round).
    The first layer is max-pooled before its ReLU (``max(relu(z)) = relu(max(z))``), and the
    last transposed convolution multiplies the pooled features before the nearest upsampling,
    a quarter of the products. The backward pass runs the same loops in reverse. Both run in
    ``_qnet_kernels.c``, with the same result for any number of threads.
    """

    def __init__(self, config: QNetConfig, geo: Geometry, layout: ParamLayout) -> None:
        sides, channels = geo.sides, geo.channels
        conv2 = _Patches(channels[1], sides[2], config.conv2, sides[3])
        conv3 = _Patches(channels[2], sides[3], config.conv3, sides[4])
        # The last transposed convolution: one output channel, products on the pooled cells.
        deconv1 = _Patches(1, sides[0], config.conv1, sides[1], side_src=sides[2])
        self._patches = (conv2, conv3, deconv1)
        self.n_cells = sides[0][0] * sides[0][1]
        self.n_params = layout.size
        dims = (
            *channels,
            config.fc_units,
            *(h * w for h, w in sides),
            *sides[1],
            config.pool,
            *(spec.kernel**2 for spec in (config.conv1, config.conv2, config.conv3)),
            layout.size,
            *sides[0],
            config.conv1.kernel,
            config.conv1.stride,
            config.conv1.padding,
        )
        offsets = {slot.name: slot.offset for slot in layout.slots}
        tables = (
            conv2.table("gather"),
            conv2.table("scatter"),
            conv3.table("gather"),
            conv3.table("scatter"),
            deconv1.table("gather"),
            deconv1.table("scatter"),
        )
        self._net = _qnet_kernels.net_new(
            dims,
            tuple(offsets[name] for name in _ENGINE_SLOTS),
            tuple(value for table in tables for value in table),
        )
        # Buffers kept from pass to pass: a training step would otherwise map and fault in
        # megabytes of fresh memory several times.
        self._lock = threading.Lock()
        self._job_thread: int | None = None
        self._workspace = torch.empty(0)
        self._grad_q = torch.empty(0)
        self._spare_activations: Tensor | None = None

    def _member_addresses(self, params: Sequence[Tensor]) -> tuple[int, ...]:
        """The address of every member's parameters in ``params`` (each ``(K_i, P)``)."""
        row_bytes = self.n_params * 4
        bases = [(_check(part), part.shape[0]) for part in params]
        return tuple(base + m * row_bytes for base, members in bases for m in range(members))

    def _run(
        self,
        kernel: Callable[..., Any],
        *args: Any,
        sizes: tuple[int, int, int],
        meanwhile: Callable[[], None] | None = None,
    ) -> None:
        """Runs a compiled pass with this plan's workspace (one pass at a time).

        The pass's other threads start at once; ``meanwhile`` (if any) runs on this thread,
        which then joins them on the tasks left.
        """
        if self._job_thread == threading.get_ident():
            # From a pass's ``meanwhile``: it would wait for the lock that pass holds.
            raise QNetError("the network cannot run a pass while its own pass runs")
        with self._lock:
            floats = _qnet_kernels.workspace_floats(self._net, *sizes)
            if self._workspace.numel() < floats:
                self._workspace = torch.empty(floats)
            try:
                job = kernel(self._net, self._workspace.data_ptr(), *args)
            except ValueError as error:  # inputs the pass refused as it started
                raise QNetError(str(error)) from None
            self._job_thread = threading.get_ident()
            try:
                if meanwhile is not None:
                    meanwhile()
            finally:
                self._job_thread = None
                _qnet_kernels.finish(job)

    def _activations(self, floats: int) -> Tensor:
        """A buffer for a forward pass's saved activations (the last consumed one if it fits)."""
        spare, self._spare_activations = self._spare_activations, None
        return spare if spare is not None and spare.numel() == floats else torch.empty(floats)

    def forward(
        self,
        params: Sequence[Tensor],
        obs: Tensor,
        keep: bool,
        threads: int,
        meanwhile: Callable[[], None] | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """``(K, N, H*W)`` Q-values, and the activations for ``backward`` when ``keep``.

        Args:
            params: ``(K_i, P)`` parameter tensors, their members taken in order.
            obs: ``(G, N, C, H, W)`` contiguous observations.
            keep: save the activations (the backward pass needs them).
            threads: threads of the compiled pass.
            meanwhile: work for this thread while the pass runs, or None.
        """
        addresses = self._member_addresses(params)
        members = len(addresses)
        groups, n = obs.shape[:2]
        q = torch.empty(members, n, self.n_cells)
        saved = None
        if keep:
            saved = self._activations(members * _qnet_kernels.saved_floats(self._net, n))
        self._run(
            _qnet_kernels.forward,
            addresses,
            _check(obs),
            q.data_ptr(),
            0 if saved is None else saved.data_ptr(),
            groups,
            n,
            threads,
            sizes=(members, n, threads),
            meanwhile=meanwhile,
        )
        return q, saved

    def backward(self, params: Tensor, saved: Tensor, grad_q: Tensor, threads: int) -> Tensor:
        """``(K, P)`` gradient of ``params`` given the ``(K, N, H*W)`` gradient ``grad_q``.

        Consumes ``saved``: it becomes the buffer of the next forward pass that saves (do not
        run backward on it again).
        """
        members, n = grad_q.shape[:2]
        grad = torch.empty(members, self.n_params)
        self._run(
            _qnet_kernels.backward,
            self._member_addresses([params]),
            _check(saved),
            _check(grad_q.contiguous()),
            grad.data_ptr(),
            n,
            threads,
            sizes=(members, n, threads),
        )
        self._spare_activations = saved
        return grad

    def td_gradient(
        self,
        params: Tensor,
        obs: Tensor,
        actions: Tensor,
        targets: Tensor | DoubleQTargets,
        threads: int,
        meanwhile: Callable[[], None] | None,
        adam: AdamStep | None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """A TD pass: ``QNet.td_gradient`` on this backend, ``meanwhile`` run while it runs.

        Args:
            params: ``(K, P)`` parameters.
            obs: ``(G, N, C, H, W)`` contiguous observations.
            actions: ``(K, N)`` int64 contiguous actions.
            targets: ``(K, N)`` float32 contiguous targets, or the double-DQN targets for the
                pass to finish (its values' rows may be ``(K, N, H*W)`` views, such as a row
                range of a larger batch, each row contiguous).
            threads: threads of the compiled pass.
            meanwhile: work for this thread while the others start the pass, or None.
            adam: the Adam step to take on ``params`` (in place), or None.
        """
        members, n = actions.shape
        q = torch.empty(members, n, self.n_cells)
        td = torch.empty(members, n)
        if self._grad_q.numel() != members * n * self.n_cells:
            self._grad_q = torch.empty(members * n * self.n_cells)
        grad_q = self._grad_q
        grad = torch.empty(members, self.n_params)
        saved = self._activations(members * _qnet_kernels.saved_floats(self._net, n))
        targets_argument, _read = self._targets_argument(targets)  # alive until it finishes
        self._run(
            _qnet_kernels.td,
            self._member_addresses([params]),
            _check(obs),
            _check(actions, torch.int64),
            targets_argument,
            q.data_ptr(),
            td.data_ptr(),
            grad_q.data_ptr(),
            saved.data_ptr(),
            grad.data_ptr(),
            obs.shape[0],
            n,
            threads,
            None
            if adam is None
            else (
                _check(adam.exp_avg),
                _check(adam.exp_avg_sq),
                adam.lr,
                adam.beta1,
                adam.beta2,
                adam.eps,
                adam.t,
            ),
            sizes=(members, n, threads),
            meanwhile=meanwhile,
        )
        self._spare_activations = saved
        return q, td, grad

    def _targets_argument(
        self, targets: Tensor | DoubleQTargets
    ) -> tuple[int | tuple[int, ...], list[Tensor]]:
        """The compiled TD pass's targets (their address, or what it needs to compute them),
        and the tensors it reads (to keep alive until the pass finishes)."""
        if not isinstance(targets, DoubleQTargets):
            return _check(targets), [targets]
        online, target = targets.q_next_online, targets.q_next_target
        # Member k's row j at k * stride(0) + j * n_cells floats: rows of a larger batch do.
        online, target = (
            v if v.stride(2) == 1 and v.stride(1) == self.n_cells else v.contiguous()
            for v in (online, target)
        )
        offset, free = targets.offset.detach().contiguous(), targets.next_free.contiguous()
        for values in (online, target):
            if values.device.type != "cpu" or values.dtype != torch.float32:
                _check(values)  # refuses them
        argument = (
            _check(offset),
            online.data_ptr(),
            online.stride(0),
            target.data_ptr(),
            target.stride(0),
            _check(free, torch.bool),
        )
        return argument, [offset, online, target, free]


_ENGINE_SLOTS = (
    "conv1.weight",
    "conv1.bias",
    "conv2.weight",
    "conv2.bias",
    "conv3.weight",
    "conv3.bias",
    "fc1.weight",
    "fc1.bias",
    "fc2.weight",
    "fc2.bias",
    "deconv3.weight",
    "deconv3.bias",
    "deconv2.weight",
    "deconv2.bias",
    "deconv1.weight",
    "deconv1.bias",
)
"""The parameter slots in the order ``_qnet_kernels.net_new`` takes their offsets."""


class _Im2colFunction(torch.autograd.Function):
    """The im2col backend as one autograd node (gradients for the parameters only)."""

    @staticmethod
    def forward(ctx: Any, params: Tensor, obs: Tensor, plan: _Im2colPlan, threads: int) -> Tensor:
        q, saved = plan.forward([params.detach()], obs, True, threads)
        # Saved through autograd, so that changing the parameters before backward is an error.
        ctx.save_for_backward(params)
        ctx.plan, ctx.activations, ctx.threads = plan, saved, threads
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor, None, None, None]:
        if ctx.activations is None:
            raise QNetError("the im2col backend's backward runs once per forward pass")
        (params,) = ctx.saved_tensors
        grad = ctx.plan.backward(params.detach(), ctx.activations, grad_q, ctx.threads)
        ctx.activations = None
        return grad, None, None, None


_NO_FREE_CELL = "a free-cell mask has no free cell"


def masked_argmax(q: Tensor, free: Tensor) -> Tensor:
    """Index of the highest Q-value among free cells; never an obstacle cell.

    A NaN counts as lowest; ties go to the first cell, and when every free cell is ``-inf`` (or
    NaN) the first free cell wins. One compiled pass for CPU float32 values, torch operations
    elsewhere (the same rule).

    Args:
        q: ``(..., n_cells)`` Q-values, e.g. ``(B, H*W)``.
        free: bool mask of the free cells, ``(..., n_cells)`` or broadcastable such as
            ``(H*W,)``.

    Returns:
        ``(...)`` int64 cell indices.

    Raises:
        QNetError: a mask that is not bool, of the wrong length, or without any free cell.
    """
    if free.dtype != torch.bool:
        raise QNetError(f"the free-cell mask must be bool, got {free.dtype}")
    if free.shape[-1] != q.shape[-1]:
        raise QNetError(f"mask of {free.shape[-1]} cells for Q-values of {q.shape[-1]} cells")
    mask = free.expand_as(q)
    on_cpu = q.device.type == "cpu" and free.device.type == "cpu"
    if on_cpu and q.dtype == torch.float32 and _qnet_kernels is not None:
        values, mask = q.contiguous(), mask.contiguous()
        best = torch.empty(q.shape[:-1], dtype=torch.int64)
        cells = q.shape[-1]
        if not _qnet_kernels.masked_argmax(
            values.data_ptr(), mask.data_ptr(), best.data_ptr(), best.numel(), cells
        ):
            raise QNetError(_NO_FREE_CELL)
        return best
    if not bool(mask.any(dim=-1).all()):
        raise QNetError(_NO_FREE_CELL)
    scores = torch.where(
        mask, torch.nan_to_num(q, nan=-math.inf, posinf=math.inf, neginf=-math.inf), -math.inf
    )
    best = scores.argmax(dim=-1)
    first_free = mask.to(torch.uint8).argmax(dim=-1)
    best_is_free = mask.gather(-1, best.unsqueeze(-1)).squeeze(-1)
    return torch.where(best_is_free, best, first_free)


def masked_max(q: Tensor, free: Tensor) -> Tensor:
    """The Q-value at ``masked_argmax(q, free)``: the highest Q-value among free cells."""
    return q.gather(-1, masked_argmax(q, free).unsqueeze(-1)).squeeze(-1)
