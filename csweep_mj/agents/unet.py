"""A fully convolutional Q-network with skip connections (U-Net-like): beyond the paper.

The paper's encoder-decoder (``csweep_mj.agents.qnet``) squeezes the whole map through a
500-unit dense layer, so a cubicle's footprint means something different at every place it can
stand and every pose's placement must be learnt anew. This network has no dense layer: every
layer is a convolution, so it is translation-equivariant (a footprint means the same thing
anywhere), and skip connections carry each scale's features past the coarser ones, so a cell's
value can depend on what lies at that cell as well as on the whole map. Spatial Action Maps
(Wu et al., RSS 2020) trains this shape of network on the same goal-pixel action in simulation.

Layers (``UNetConfig.widths = (a, b, c, d)``), the input zero-padded at its bottom and right
to a multiple of 16 cells:

* ``down1``: 4x4 convolution, stride 2 (C -> a), then ``conv1``: 3x3 (a -> a); half size.
* ``down2``, ``conv2``: 3x3 stride 2 (a -> b), 3x3 (b -> b); a quarter.
* ``down3``, ``conv3``: 3x3 stride 2 (b -> c), 3x3 (c -> c); an eighth.
* ``down4``, ``conv4``: 3x3 stride 2 (c -> d), 3x3 (d -> d); a sixteenth.
* ``up3``, ``up2``, ``up1``: nearest upsampling by 2, the skip features of that size joined
  (channels concatenated), a 3x3 convolution (to c, b and a channels).
* ``out``: 4x4 transposed convolution, stride 2 (a -> 1, or 2 with the auxiliary head): back to
  the input's size, cropped to the grid. A stride-2 transposed convolution with a 4x4 kernel
  gives every cell of a 2x2 block its own weights, so one cell can stand out.

ReLU follows every layer but ``out``. The receptive field spans about 120 cells, the whole of a
75-cell house map (0.4 m cells). Channel 0 of ``out`` is ``Q(s, a)`` for every cell ``a``; with
``aux_head`` (beyond the paper, for training in a simulator) channel 1 predicts a map that the
trainer supervises directly (``auxiliary_gradient``), sharing every other layer with Q.

The network holds ``members`` parameter sets in one ``(K, P)`` tensor and evaluates them in one
call as grouped convolutions, with the interface of ``QNet`` (its conv backend): ``forward``,
``td_gradient``, ``members``, ``layout``. Weights are stored in torch's layouts (a convolution's
``(C_out, C_in, k, k)``, a transposed convolution's ``(C_in, C_out, k, k)``), each followed by
its bias, initialised uniform in ``+-1/sqrt(fan_in)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812 (the conventional name)
from torch import Tensor, nn

from csweep_mj.agents.qnet import (
    AdamStep,
    Backend,
    DoubleQTargets,
    ParamLayout,
    QNet,
    QNetConfig,
    QNetError,
)

UNET_KIND = "unet"
"""The ``kind`` a U-Net's layers carry in a policy file (the encoder-decoder has none)."""
_LEVELS = 4
_MULTIPLE = 2**_LEVELS


@dataclass(frozen=True)
class UNetConfig:
    """The U-Net's layers.

    Attributes:
        widths: channels at a half, a quarter, an eighth and a sixteenth of the grid's size
            (64,000 parameters on 3 channels; an update at batch 32 on a 75 x 75 grid takes
            about 0.2 s on two cores of the reference machine, where (16, 32, 32, 32) takes
            0.29 s).
        aux_head: a second output channel for an auxiliary target (beyond the paper).
        kind: ``"unet"`` (tells a policy file's layers from the encoder-decoder's).
    """

    widths: tuple[int, int, int, int] = (8, 16, 32, 32)
    aux_head: bool = False
    kind: str = UNET_KIND

    def __post_init__(self) -> None:
        if len(self.widths) != _LEVELS or any(int(w) < 1 for w in self.widths):
            raise QNetError(f"a U-Net needs {_LEVELS} positive widths, got {self.widths}")
        if self.kind != UNET_KIND:
            raise QNetError(f"not a U-Net's layers: kind {self.kind!r}")


UNET_PRESETS: dict[str, UNetConfig] = {
    "unet": UNetConfig(),
    "unet-aux": UNetConfig(aux_head=True),
}
"""Named U-Nets (``--network``): the default widths, without and with the auxiliary head."""


def _shapes(config: UNetConfig, in_channels: int) -> list[tuple[str, tuple[int, ...], int]]:
    a, b, c, d = (int(w) for w in config.widths)
    outputs = 2 if config.aux_head else 1
    convs = [
        ("down1", in_channels, a, 4),
        ("conv1", a, a, 3),
        ("down2", a, b, 3),
        ("conv2", b, b, 3),
        ("down3", b, c, 3),
        ("conv3", c, c, 3),
        ("down4", c, d, 3),
        ("conv4", d, d, 3),
        ("up3", d + c, c, 3),
        ("up2", c + b, b, 3),
        ("up1", b + a, a, 3),
    ]
    shapes: list[tuple[str, tuple[int, ...], int]] = []
    for name, cin, cout, k in convs:
        fan = cin * k * k
        shapes += [(f"{name}.weight", (cout, cin, k, k), fan), (f"{name}.bias", (cout,), fan)]
    fan = a * 2 * 2  # a stride-2 4x4 transposed convolution: 2x2 inputs feed each output
    shapes += [("out.weight", (a, outputs, 4, 4), fan), ("out.bias", (outputs,), fan)]
    return shapes


class UNetQNet(nn.Module):
    """``members`` independent U-Net Q-networks evaluated in one call (module docstring).

    Args:
        grid_shape: (H, W) of the grid (one action per cell).
        in_channels: observation channels.
        config: the layers (the defaults when None).
        seeds: one initialisation seed per member.
        threads: accepted for ``QNet``'s interface; torch's thread count applies.

    Raises:
        QNetError: no seeds, or an empty grid.
    """

    def __init__(
        self,
        grid_shape: tuple[int, int],
        in_channels: int,
        config: UNetConfig | None = None,
        seeds: Sequence[int] = (0,),
        threads: int | None = None,
    ) -> None:
        super().__init__()
        if len(seeds) < 1:
            raise QNetError("a network needs at least one member")
        if min(grid_shape) < 1 or in_channels < 1:
            raise QNetError(f"cannot build a U-Net for {in_channels} x {grid_shape}")
        self.grid_shape = (int(grid_shape[0]), int(grid_shape[1]))
        self.in_channels = int(in_channels)
        self.config = config if config is not None else UNetConfig()
        self.layout = ParamLayout(_shapes(self.config, self.in_channels))
        self.threads = threads
        self.params = nn.Parameter(torch.stack([self.layout.initial(int(s)) for s in seeds]))

    @property
    def members(self) -> int:
        """Number of parameter sets K."""
        return int(self.params.shape[0])

    @property
    def n_cells(self) -> int:
        """H * W, the number of actions."""
        return self.grid_shape[0] * self.grid_shape[1]

    def backend_for(self, device: torch.device) -> str:
        """Always torch's convolutions (``"conv"``)."""
        return "conv"

    def forward(
        self,
        obs: Tensor,
        params: Tensor | Sequence[Tensor] | None = None,
        meanwhile: Callable[[], None] | None = None,
    ) -> Tensor:
        """Q-values of every cell, as ``QNet.forward`` (``(G, N, C, H, W)`` in, member ``m``
        seeing group ``m % G``; ``(K, N, H*W)`` out)."""
        return self.outputs(obs, params, meanwhile)[:, :, 0]

    def outputs(
        self,
        obs: Tensor,
        params: Tensor | Sequence[Tensor] | None = None,
        meanwhile: Callable[[], None] | None = None,
    ) -> Tensor:
        """Every output channel: ``(K, N, outputs, H*W)`` (Q first, then the auxiliary map)."""
        parts = [self.params] if params is None else [params] if torch.is_tensor(params) else params
        for part in parts:
            self._check_params(part)
        joined = parts[0] if len(parts) == 1 else torch.cat(list(parts))
        self._check_groups(obs, int(joined.shape[0]))
        out = self._forward(obs, joined)
        if meanwhile is not None:
            meanwhile()
        return out

    def td_gradient(
        self,
        obs: Tensor,
        actions: Tensor,
        targets: Tensor | DoubleQTargets,
        meanwhile: Callable[[], None] | None = None,
        adam: AdamStep | None = None,
        auxiliary: AuxiliaryTargets | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """A training update's pass on the mean squared TD error, as ``QNet.td_gradient``.

        With ``auxiliary`` the auxiliary head's loss joins the TD loss in the same pass.

        Raises:
            QNetError: inputs of the wrong shape, an action outside the grid, an Adam step (a
                compiled pass's only), or an auxiliary target without the head.
        """
        if adam is not None:
            raise QNetError("an Adam step inside the TD pass needs the im2col backend")
        if auxiliary is not None and not self.config.aux_head:
            raise QNetError("an auxiliary target needs the network's auxiliary head")
        self._check_groups(obs, self.members)
        shape = (self.members, obs.shape[1])
        if isinstance(targets, DoubleQTargets):
            targets = targets.evaluate()
        if tuple(actions.shape) != shape or tuple(targets.shape) != shape:
            raise QNetError(
                f"actions {tuple(actions.shape)} and targets {tuple(targets.shape)} for a batch "
                f"of {shape}"
            )
        actions = actions.to(torch.int64)
        if bool(((actions < 0) | (actions >= self.n_cells)).any()):
            raise QNetError(f"an action is not a cell of the {self.n_cells}-cell grid")
        with torch.enable_grad():
            out = self._forward(obs, self.params)
            q = out[:, :, 0]
            taken = actions.unsqueeze(-1)
            td = targets.detach() - q.gather(-1, taken).squeeze(-1)
            loss = td.square().mean(dim=1).sum()
            if auxiliary is not None:
                loss = loss + auxiliary.loss(out[:, :, 1])
            (grad,) = torch.autograd.grad(loss, self.params)
        if meanwhile is not None:
            meanwhile()
        return q.detach(), td.detach(), grad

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

    def _forward(self, obs: Tensor, params: Tensor) -> Tensor:
        groups, n, channels, height, width = obs.shape
        k = int(params.shape[0])
        p = self.layout.split(params)
        h = obs.transpose(0, 1).reshape(n, groups * channels, height, width)
        if k > groups:
            h = h.repeat(1, k // groups, 1, 1)
        pad_h, pad_w = (-height) % _MULTIPLE, (-width) % _MULTIPLE
        last = torch.channels_last  # faster convolutions on a CPU
        h = F.pad(h, (0, pad_w, 0, pad_h)).contiguous(memory_format=last)

        def conv(x: Tensor, name: str, stride: int = 1) -> Tensor:
            weight = p[f"{name}.weight"]
            weight = weight.reshape(-1, *weight.shape[2:]).contiguous(memory_format=last)
            size = weight.shape[-1]
            padding = 1 if size == 3 or stride == 2 else 0
            return F.relu(
                F.conv2d(x, weight, p[f"{name}.bias"].reshape(-1), stride, padding, groups=k)
            )

        def join(coarse: Tensor, skip: Tensor) -> Tensor:
            up = F.interpolate(coarse, scale_factor=2, mode="nearest")
            side = up.shape[-2:]
            if k == 1:
                return torch.cat([up, skip], dim=1)
            return torch.cat(
                [up.reshape(n, k, -1, *side), skip.reshape(n, k, -1, *side)], dim=2
            ).reshape(n, -1, *side).contiguous(memory_format=last)

        s1 = conv(conv(h, "down1", 2), "conv1")
        s2 = conv(conv(s1, "down2", 2), "conv2")
        s3 = conv(conv(s2, "down3", 2), "conv3")
        s4 = conv(conv(s3, "down4", 2), "conv4")
        y = conv(join(s4, s3), "up3")
        y = conv(join(y, s2), "up2")
        y = conv(join(y, s1), "up1")
        weight = p["out.weight"]
        outputs = weight.shape[2]
        q = F.conv_transpose2d(
            y,
            weight.reshape(-1, *weight.shape[2:]).contiguous(memory_format=last),
            p["out.bias"].reshape(-1),
            stride=2,
            padding=1,
            groups=k,
        )
        q = q[:, :, :height, :width].reshape(n, k, outputs, height * width)
        return q.transpose(0, 1)


@dataclass(frozen=True)
class AuxiliaryTargets:
    """A batch's targets for the auxiliary head (beyond the paper).

    The loss is ``weight * mean over the free cells of (head - target)^2``, per member, summed
    over the members (as the TD loss).

    Attributes:
        maps: ``(K, N, H*W)`` the targets.
        free: ``(K, N, H*W)`` bool the cells that count (the free cells of each state).
        weight: the loss's weight against the TD loss.
    """

    maps: Tensor
    free: Tensor
    weight: float

    def loss(self, head: Tensor) -> Tensor:
        """The weighted loss of the head's ``(K, N, H*W)`` output."""
        mask = self.free.to(head.dtype)
        squared = (head - self.maps).square() * mask
        per_member = squared.sum(dim=(1, 2)) / mask.sum(dim=(1, 2)).clamp(min=1.0)
        return self.weight * per_member.sum()


def unet_from_dict(raw: dict[str, object]) -> UNetConfig:
    """A ``UNetConfig`` from ``dataclasses.asdict`` of one.

    Raises:
        QNetError: missing or impossible layers.
    """
    try:
        widths = tuple(int(w) for w in raw["widths"])  # type: ignore[attr-defined]
        return UNetConfig(widths=widths, aux_head=bool(raw.get("aux_head", False)))  # type: ignore[arg-type]
    except (TypeError, KeyError, ValueError) as exc:
        raise QNetError(f"malformed U-Net layers ({exc})") from None


def make_network(
    grid_shape: tuple[int, int],
    in_channels: int,
    config: QNetConfig | UNetConfig | str | None,
    seeds: Sequence[int] = (0,),
    backend: Backend | None = None,
    channels_last: bool = True,
    threads: int | None = None,
) -> QNet | UNetQNet:
    """The Q-network of ``config``: a U-Net for a ``UNetConfig`` or a ``UNET_PRESETS`` name,
    else the paper's encoder-decoder (``QNet``: a ``QNetConfig``, a ``qnet.PRESETS`` name, or
    None for the grid's preset).

    Raises:
        QNetError: an unknown preset, or a grid too small for the layers.
    """
    if isinstance(config, str) and config in UNET_PRESETS:
        config = UNET_PRESETS[config]
    if isinstance(config, UNetConfig):
        return UNetQNet(grid_shape, in_channels, config, seeds=seeds, threads=threads)
    return QNet(
        grid_shape,
        in_channels,
        config,
        seeds=seeds,
        backend=backend,
        channels_last=channels_last,
        threads=threads,
    )
