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

* ``"im2col"`` (CPU, grids up to 64x64 cells): activations are kept channels-last as
  ``(K, N * cells, channels)``; a convolution gathers its patches and multiplies them by its
  ``(k*k*C_in, C_out)`` weight; a transposed convolution multiplies first and sums the
  overlapping products into its output cells. The data movement is compiled
  (``_qnet_kernels.c``): one gather-sum loop for the patches, the overlap sums, the upsampling
  and their gradients, driven by tables built once per network, and a max-pool loop; the
  matrix products are torch's. The backward pass is written out by hand
  (``_Im2colPlan.backward``) and enters autograd as one node, so a training step builds no
  graph of small operations. On the 20x20 grid a forward and backward pass costs about 0.58
  of torch's convolutions on this CPU (``csweep bench``), whose per-call cost dominates there.
* ``"conv"`` (CUDA, and large grids on a CPU): grouped ``conv2d``, ``max_pool2d`` and
  ``conv_transpose2d`` in channels-last memory; the last, one-channel transposed convolution is
  a product and ``F.fold`` (torch's ``conv_transpose2d`` is several times slower there).

Parameter layout of one member (``ParamLayout``): convolution weights ``(k, k, C_in, C_out)``,
transposed-convolution weights ``(C_in, k, k, C_out)``, fully connected weights ``(in, out)``
with the encoder's feature map flattened cell-major, channel-minor; each weight followed by its
bias. Initialisation: uniform in ``+-1/sqrt(fan_in)`` (PyTorch's default for its layers).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the conventional name)
from torch import Tensor, nn

from csweep_mj.agents import _qnet_kernels

Backend = Literal["im2col", "conv"]
BACKENDS: tuple[str, ...] = ("im2col", "conv")


class QNetError(ValueError):
    """A network that cannot be built or evaluated (grid too small, wrong input shape, ...)."""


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
IM2COL_MAX_CELLS = 64 * 64
"""Largest grid the im2col backend is chosen for on a CPU (its gathers grow with the map; at
300x300 the conv backend's first layer is several times faster)."""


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


class ParamLayout:
    """The flat parameter vector of one member (see the module docstring for the shapes).

    Args:
        config: the layers.
        geo: their feature-map sides on the grid.
    """

    def __init__(self, config: QNetConfig, geo: Geometry) -> None:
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
        slots: list[ParamSlot] = []
        offset = 0
        for name, shape, fan in shapes:
            slots.append(ParamSlot(name=name, shape=shape, offset=offset, fan_in=fan))
            offset += math.prod(shape)
        self.slots: tuple[ParamSlot, ...] = tuple(slots)
        self.size = offset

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
            ``IM2COL_MAX_CELLS`` cells on a CPU, conv otherwise (decided at each call from the
            input's device).
        channels_last: with the conv backend, run the convolutions in channels-last memory
            (faster on a CPU, ``csweep bench`` measures it).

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
    ) -> None:
        super().__init__()
        if backend is not None and backend not in BACKENDS:
            raise QNetError(f"unknown backend {backend!r} (choose {', '.join(BACKENDS)})")
        if len(seeds) < 1:
            raise QNetError("a network needs at least one member")
        self.grid_shape = (int(grid_shape[0]), int(grid_shape[1]))
        self.in_channels = int(in_channels)
        self.config = resolve_config(config, self.grid_shape)
        self.geo = geometry(self.config, self.grid_shape, self.in_channels)
        self.layout = ParamLayout(self.config, self.geo)
        self.backend: Backend | None = backend
        self.channels_last = channels_last
        self.params = nn.Parameter(torch.stack([self.layout.initial(int(s)) for s in seeds]))
        self._plan = _Im2colPlan(self.config, self.geo, self.layout)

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
        return "im2col" if device.type == "cpu" and small else "conv"

    def forward(self, obs: Tensor, params: Tensor | None = None) -> Tensor:
        """Q-values of every cell.

        Args:
            obs: ``(G, N, C, H, W)`` float32 observations, N per group; member ``m`` of the K
                members sees group ``m % G`` (K must be a multiple of G: ``G = K`` gives every
                member its own inputs, ``G = 1`` one set of inputs to all, and ``G = K / 2``
                the same inputs to a network and its target network stacked after it; the
                first layer's patches are then gathered once per group).
            params: ``(K, P)`` parameters (default: this network's own, ``self.params``).

        Returns:
            ``(K, N, H*W)`` Q-values (obstacle cells included: mask them when choosing).

        Raises:
            QNetError: ``obs`` or ``params`` of the wrong shape.
        """
        params = self.params if params is None else params
        if params.dim() != 2 or params.shape[1] != self.layout.size:
            raise QNetError(
                f"parameters of shape {tuple(params.shape)} do not fit the network "
                f"(want (K, {self.layout.size}))"
            )
        expected = (self.in_channels, *self.grid_shape)
        if obs.dim() != 5 or tuple(obs.shape[2:]) != expected or params.shape[0] % obs.shape[0]:
            raise QNetError(
                f"observations of shape {tuple(obs.shape)} do not fit the network with "
                f"{params.shape[0]} members (want (G, N, {expected[0]}, {expected[1]}, "
                f"{expected[2]}) with G dividing {params.shape[0]})"
            )
        if self.backend_for(obs.device) == "im2col":
            return self._forward_im2col(obs, params)
        return self._forward_conv(obs, params)

    # -- im2col backend ------------------------------------------------------------------------

    def _forward_im2col(self, obs: Tensor, params: Tensor) -> Tensor:
        obs = obs.contiguous()
        if torch.is_grad_enabled() and params.requires_grad:
            if obs.requires_grad:
                raise QNetError("the im2col backend differentiates the parameters only")
            return _Im2colFunction.apply(params, obs, self._plan)
        with torch.no_grad():
            q, _ = self._plan.forward(params.detach(), obs, keep=False)
        return q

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
        flat = h.reshape(n, members, c3, h4, w4).permute(1, 0, 3, 4, 2).reshape(members, n, -1)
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
        h = h.reshape(n, members, -1, *sides[2])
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
        cols.reshape(n, members * c_out * k * k, -1),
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
    """The patch geometry of one convolution, as tables for the compiled ``gather_sum``.

    Patches are ``(B, patch rows, C)``: for every cell of the patch grid, its ``k*k`` taps in
    (row, column) order. For a plain convolution the patch grid is the convolution's output;
    with ``side_src`` it is a coarser grid and output row ``y`` (column ``x``) belongs to patch
    row ``nearest_sources(side_src, side_out)[y]``: the last transposed convolution, whose
    products are taken before nearest upsampling.

    Args:
        channels: channels C of the map.
        side_in: (H, W) of the convolution's input map.
        spec: the convolution.
        side_out: (H_out, W_out) of its output.
        side_src: side of the patch grid when it is not ``side_out``.
        planar: also build the table that reads planar (C, H*W) maps (``im2col_planar``).
    """

    def __init__(
        self,
        channels: int,
        side_in: tuple[int, int],
        spec: ConvSpec,
        side_out: tuple[int, int],
        side_src: tuple[int, int] | None = None,
        planar: bool = False,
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
        self.channels = channels
        self.map_cells = side_in[0] * side_in[1]
        self.patch_rows = side_src[0] * side_src[1] * k * k
        # Patches from maps, maps from patches, and (if asked) patches from planar maps.
        self._tables = [
            _padded_table(patch_row, cell, self.patch_rows),
            _padded_table(cell, patch_row, self.map_cells),
        ]
        if planar:
            channel = np.arange(channels)
            self._tables.append(
                _padded_table(
                    (patch_row[:, None] * channels + channel).reshape(-1),
                    (channel * self.map_cells + cell[:, None]).reshape(-1),
                    self.patch_rows * channels,
                )
            )
        self._gather, self._scatter, *self._planar = (
            (_check(table, torch.int32), table.shape[1]) for table in self._tables
        )

    def im2col(self, maps: Tensor) -> Tensor:
        """``(B, patch rows, C)`` patches of ``(B, cells, C)`` channels-last maps."""
        return _gather_sum(self._gather, maps, (maps.shape[0], self.patch_rows, self.channels))

    def im2col_planar(self, maps: Tensor) -> Tensor:
        """``(B, patch rows, C)`` patches of ``(B, C, cells)`` planar maps (observations)."""
        if not self._planar:
            raise QNetError("these patches were built without the planar table")
        batch = maps.shape[0]
        flat = maps.view(batch, -1, 1)
        return _gather_sum(self._planar[0], flat, (batch, self.patch_rows * self.channels, 1)).view(
            batch, self.patch_rows, self.channels
        )

    def col2im(
        self, patches: Tensor, bias: Tensor | None = None, per_bias: int = 1, relu: bool = False
    ) -> Tensor:
        """``(B, cells, C)`` maps: each cell the sum of the patch entries that read it.

        Args:
            patches: ``(B, patch rows, C)``.
            bias: ``(B / per_bias, C)`` added to every cell of batch ``b``'s map from row
                ``b // per_bias`` (None: no bias).
            per_bias: maps per bias row.
            relu: apply a ReLU to the result.
        """
        shape = (patches.shape[0], self.map_cells, self.channels)
        return _gather_sum(self._scatter, patches, shape, bias, per_bias, relu)


def _gather_sum(
    table: tuple[int, int],
    src: Tensor,
    shape: tuple[int, int, int],
    bias: Tensor | None = None,
    per_bias: int = 1,
    relu: bool = False,
) -> Tensor:
    """``(B, rows, C)``: row ``j`` of map ``b`` is the bias plus the ``src`` rows ``table[j]``.

    Args:
        table: address and width of a ``_padded_table``.
        src: ``(B, src rows, C)`` contiguous float32.
        shape: ``(B, rows, C)`` of the result.
        bias: ``(B / per_bias, C)`` contiguous float32, or None.
        per_bias: maps per bias row.
        relu: apply a ReLU to the result.
    """
    out = torch.empty(shape)
    _qnet_kernels.gather_sum(
        out.data_ptr(),
        _check(src),
        table[0],
        0 if bias is None else _check(bias),
        shape[0],
        shape[1],
        table[1],
        shape[2],
        src.shape[1],
        per_bias,
        int(relu),
    )
    return out


def _relu_grad(grad: Tensor, activation: Tensor) -> Tensor:
    """The gradient through a ReLU, from its output ``activation``."""
    return torch.ops.aten.threshold_backward(grad, activation, 0.0)


class _Im2colPlan:
    """The im2col backend: forward pass and hand-written backward pass of the K members.

    Activations are channels-last ``(K, N * cells, C)``. A convolution gathers its patches
    (``_Patches.im2col``) and multiplies them by its ``(k*k*C_in, C_out)`` weight; a transposed
    convolution multiplies first and adds the products onto its output cells
    (``_Patches.col2im`` with the mirrored convolution's geometry). The first layer is
    max-pooled before its ReLU (``max(relu(z)) = relu(max(z))``), and the last transposed
    convolution multiplies the pooled features before the nearest upsampling, a quarter of the
    products. The backward pass runs the same loops the other way round (the gradient of a
    gather is the matching scatter); only matrix products and reductions are torch calls, and no
    autograd graph is built inside.
    """

    def __init__(self, config: QNetConfig, geo: Geometry, layout: ParamLayout) -> None:
        self.config, self.geo, self.layout = config, geo, layout
        sides, channels = geo.sides, geo.channels
        self.cells = tuple(h * w for h, w in sides)
        self.conv1 = _Patches(channels[0], sides[0], config.conv1, sides[1], planar=True)
        self.conv2 = _Patches(channels[1], sides[2], config.conv2, sides[3])
        self.conv3 = _Patches(channels[2], sides[3], config.conv3, sides[4])
        # A transposed convolution has its mirror's geometry (and writes the mirror's input
        # channels), except the last one: one output channel, products on the pooled cells.
        self.deconv3, self.deconv2 = self.conv3, self.conv2
        self.deconv1 = _Patches(1, sides[0], config.conv1, sides[1], side_src=sides[2])

    def forward(self, params: Tensor, obs: Tensor, keep: bool) -> tuple[Tensor, dict | None]:
        """``(K, N, H*W)`` Q-values, and the activations for ``backward`` when ``keep``."""
        groups, n, channels = obs.shape[:3]
        members = params.shape[0]
        c1, c2, c3 = self.geo.channels[1:]
        n0, n1, n2, n3, n4 = self.cells
        p = self.layout.split(params)
        # conv1 (patches gathered once per group), max-pool, ReLU.
        patches1 = self.conv1.im2col_planar(obs.view(groups * n, channels, n0))
        patches1 = patches1.view(groups, n * n1, -1)
        weight1 = p["conv1.weight"].reshape(members, -1, c1)
        z1 = torch.empty(members, n * n1, c1)
        for r in range(0, members, groups):
            torch.baddbmm(
                p["conv1.bias"][r : r + groups, None],
                patches1,
                weight1[r : r + groups],
                out=z1[r : r + groups],
            )
        h1 = torch.empty(members, n * n2, c1)
        argmax1 = torch.empty(members, n * n2, c1, dtype=torch.int32)
        _qnet_kernels.maxpool_forward(
            _check(h1),
            _check(argmax1, torch.int32),
            _check(z1),
            members * n,
            *self.geo.sides[1],
            c1,
            self.config.pool,
        )
        h1.relu_()
        # conv2, conv3.
        patches2 = self.conv2.im2col(h1.view(members * n, n2, c1)).view(members, n * n3, -1)
        h2 = torch.baddbmm(
            p["conv2.bias"][:, None], patches2, p["conv2.weight"].reshape(members, -1, c2)
        ).relu_()
        patches3 = self.conv3.im2col(h2.view(members * n, n3, c2)).view(members, n * n4, -1)
        h3 = torch.baddbmm(
            p["conv3.bias"][:, None], patches3, p["conv3.weight"].reshape(members, -1, c3)
        ).relu_()
        # The fully connected layers.
        flat = h3.view(members, n, n4 * c3)
        f1 = torch.baddbmm(p["fc1.bias"][:, None], flat, p["fc1.weight"]).relu_()
        f2 = torch.baddbmm(p["fc2.bias"][:, None], f1, p["fc2.weight"]).relu_()
        # The transposed convolutions: products, then added onto the bias.
        h6 = self._deconv(self.deconv3, f2.view(members, n * n4, c3), p, 3, n, relu=True)
        h7 = self._deconv(self.deconv2, h6, p, 2, n, relu=True)
        q = self._deconv(self.deconv1, h7, p, 1, n, relu=False).view(members, n, n0)
        if not keep:
            return q, None
        saved = {
            "p": p,
            "groups": groups,
            "n": n,
            "patches1": patches1,
            "argmax1": argmax1,
            "h1": h1,
            "patches2": patches2,
            "h2": h2,
            "patches3": patches3,
            "h3": h3,
            "f1": f1,
            "f2": f2,
            "h6": h6,
            "h7": h7,
        }
        return q, saved

    @staticmethod
    def _deconv(
        patches: _Patches, h: Tensor, p: dict[str, Tensor], i: int, n: int, relu: bool
    ) -> Tensor:
        """Transposed convolution ``i`` (and a ReLU if ``relu``) of ``(K, N * cells_in, C_in)``."""
        members, _, c_in = h.shape
        products = torch.bmm(h, p[f"deconv{i}.weight"].reshape(members, c_in, -1))
        out = patches.col2im(
            products.view(members * n, patches.patch_rows, patches.channels),
            bias=p[f"deconv{i}.bias"].contiguous(),
            per_bias=n,
            relu=relu,
        )
        return out.view(members, n * patches.map_cells, patches.channels)

    def backward(self, saved: dict, grad_q: Tensor) -> Tensor:
        """``(K, P)`` gradient of the parameters given ``(K, N, H*W)`` ``grad_q``."""
        p, groups, n = saved["p"], saved["groups"], saved["n"]
        members = grad_q.shape[0]
        c1, c3 = self.geo.channels[1], self.geo.channels[3]
        n0, n1, n2, n4 = self.cells[0], self.cells[1], self.cells[2], self.cells[4]
        grads: dict[str, Tensor] = {}
        # The transposed convolutions (the last one without a ReLU).
        grad_h7 = self._deconv_backward(
            self.deconv1, grads, p, 1, saved["h7"], grad_q.contiguous().view(members, n * n0, 1)
        )
        grad_h6 = self._deconv_backward(
            self.deconv2, grads, p, 2, saved["h6"], _relu_grad(grad_h7, saved["h7"])
        )
        f2 = saved["f2"]
        grad_f2 = self._deconv_backward(
            self.deconv3,
            grads,
            p,
            3,
            f2.view(members, n * n4, c3),
            _relu_grad(grad_h6, saved["h6"]),
        )
        # The fully connected layers.
        f1, h3 = saved["f1"], saved["h3"]
        grad_z = _relu_grad(grad_f2.view(members, n, -1), f2)
        grads["fc2.bias"] = grad_z.sum(dim=1)
        grads["fc2.weight"] = torch.bmm(f1.mT, grad_z)
        grad_z = _relu_grad(torch.bmm(grad_z, p["fc2.weight"].mT), f1)
        grads["fc1.bias"] = grad_z.sum(dim=1)
        grads["fc1.weight"] = torch.bmm(h3.view(members, n, -1).mT, grad_z)
        grad_h3 = torch.bmm(grad_z, p["fc1.weight"].mT).view(members, n * n4, c3)
        # conv3, conv2.
        grad_h2 = self._conv_backward(self.conv3, grads, p, 3, saved["patches3"], h3, grad_h3, n)
        grad_h1 = self._conv_backward(
            self.conv2, grads, p, 2, saved["patches2"], saved["h2"], grad_h2, n
        )
        # conv1: ReLU, max-pool, product (its input needs no gradient).
        grad_pooled = _relu_grad(grad_h1, saved["h1"])
        grad_z1 = torch.empty(members, n * n1, c1)
        _qnet_kernels.maxpool_backward(
            _check(grad_z1),
            _check(grad_pooled),
            _check(saved["argmax1"], torch.int32),
            members * n,
            n1 * c1,
            n2 * c1,
        )
        grads["conv1.bias"] = grad_z1.sum(dim=1)
        patches1 = saved["patches1"]
        grads["conv1.weight"] = torch.cat(
            [torch.bmm(patches1.mT, grad_z1[r : r + groups]) for r in range(0, members, groups)]
        )
        return torch.cat(
            [grads[slot.name].reshape(members, -1) for slot in self.layout.slots], dim=1
        )

    @staticmethod
    def _deconv_backward(
        patches: _Patches,
        grads: dict[str, Tensor],
        p: dict[str, Tensor],
        i: int,
        h_in: Tensor,
        grad_z: Tensor,
    ) -> Tensor:
        """Gradients of transposed convolution ``i``; returns its input's gradient.

        Args:
            patches: its patch geometry.
            grads: where the weight and bias gradients go.
            p: the parameters.
            i: which transposed convolution.
            h_in: its ``(K, N * cells_in, C_in)`` input.
            grad_z: ``(K, N * cells_out, C_out)`` gradient of its output (before any ReLU).
        """
        members, rows, c_in = h_in.shape
        grads[f"deconv{i}.bias"] = grad_z.sum(dim=1)
        batch = grad_z.shape[1] // patches.map_cells * members
        grad_products = patches.im2col(grad_z.view(batch, patches.map_cells, -1))
        grad_products = grad_products.view(members, rows, -1)
        grads[f"deconv{i}.weight"] = torch.bmm(h_in.mT, grad_products)
        weight = p[f"deconv{i}.weight"].reshape(members, c_in, -1)
        return torch.bmm(grad_products, weight.mT)

    @staticmethod
    def _conv_backward(
        patches: _Patches,
        grads: dict[str, Tensor],
        p: dict[str, Tensor],
        i: int,
        inputs: Tensor,
        h_out: Tensor,
        grad_out: Tensor,
        n: int,
    ) -> Tensor:
        """Gradients of convolution ``i`` and its ReLU; returns its input's gradient.

        Args:
            patches: its patch geometry.
            grads: where the weight and bias gradients go.
            p: the parameters.
            i: which convolution.
            inputs: its ``(K, N * cells_out, k*k*C_in)`` gathered patches.
            h_out: its ``(K, N * cells_out, C_out)`` output (after the ReLU).
            grad_out: the gradient of ``h_out``.
            n: samples per member.
        """
        members, _, c_out = h_out.shape
        grad_z = _relu_grad(grad_out, h_out)
        grads[f"conv{i}.bias"] = grad_z.sum(dim=1)
        grads[f"conv{i}.weight"] = torch.bmm(inputs.mT, grad_z)
        weight = p[f"conv{i}.weight"].reshape(members, -1, c_out)
        grad_patches = torch.bmm(grad_z, weight.mT)
        grad_in = patches.col2im(grad_patches.view(members * n, patches.patch_rows, -1))
        return grad_in.view(members, n * patches.map_cells, patches.channels)


class _Im2colFunction(torch.autograd.Function):
    """The im2col backend as one autograd node (gradients for the parameters only)."""

    @staticmethod
    def forward(ctx: Any, params: Tensor, obs: Tensor, plan: _Im2colPlan) -> Tensor:
        q, saved = plan.forward(params.detach(), obs, keep=True)
        ctx.plan, ctx.saved = plan, saved
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: Tensor) -> tuple[Tensor, None, None]:
        grad = ctx.plan.backward(ctx.saved, grad_q)
        ctx.saved = None
        return grad, None, None


def _free_mask(free: Tensor, q: Tensor) -> Tensor:
    if free.dtype != torch.bool:
        raise QNetError(f"the free-cell mask must be bool, got {free.dtype}")
    if free.shape[-1] != q.shape[-1]:
        raise QNetError(f"mask of {free.shape[-1]} cells for Q-values of {q.shape[-1]} cells")
    mask = free.expand_as(q)
    if not bool(mask.any(dim=-1).all()):
        raise QNetError("a free-cell mask has no free cell")
    return mask


def masked_argmax(q: Tensor, free: Tensor) -> Tensor:
    """Index of the highest Q-value among free cells; never an obstacle cell.

    A NaN counts as lowest; when every free cell is ``-inf`` (or NaN) the first free cell wins.

    Args:
        q: ``(..., n_cells)`` Q-values, e.g. ``(B, H*W)``.
        free: bool mask of the free cells, ``(..., n_cells)`` or broadcastable such as
            ``(H*W,)``.

    Returns:
        ``(...)`` int64 cell indices.

    Raises:
        QNetError: a mask that is not bool, of the wrong length, or without any free cell.
    """
    mask = _free_mask(free, q)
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
