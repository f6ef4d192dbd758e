"""1-D convolutional UNet eps-predictor with FiLM conditioning and one diffusion level per token."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from forge_tree.modules.diffusion.transformer import timestep_embedding

__all__ = ["UNetHead", "UNetHeadConfig"]


@dataclass
class UNetHeadConfig:
    """Everything needed to rebuild a :class:`UNetHead`, as plain numbers.

    Examples:
        >>> from dataclasses import asdict
        >>> from forge_tree.modules.diffusion.unet import UNetHead, UNetHeadConfig
        >>> config = UNetHeadConfig(context_dim=16, horizon=16, widths=(16, 32))
        >>> UNetHead.from_config(asdict(config)).config == config
        True
    """

    context_dim: int
    action_dim: int = 8
    horizon: int = 16
    widths: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    groups: int = 8
    time_dim: int = 64
    num_stages: int = 0

    def __post_init__(self) -> None:
        self.widths = tuple(int(w) for w in self.widths)

    @classmethod
    def from_dict(cls, config: Mapping[str, Any]) -> UNetHeadConfig:
        """Builds a config from a mapping, rejecting unknown fields by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ValueError(f"Unknown UNetHead config fields: {unknown}.")
        return cls(**dict(config))


class _ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel_size: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, c_out),
            nn.Mish(),
        )


class _ResidualBlock(nn.Module):
    """Two conv blocks; the second one's input is FiLM-modulated by the per-token conditioning."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.first = _ConvBlock(c_in, c_out, kernel_size, groups)
        self.second = _ConvBlock(c_out, c_out, kernel_size, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # x [B, C, L'], cond [B, L', cond_dim]
        scale, shift = self.film(cond).transpose(1, 2).chunk(2, dim=1)
        h = self.first(x) * (1 + scale) + shift
        return self.second(h) + self.skip(x)


def _pool(cond: torch.Tensor, length: int) -> torch.Tensor:
    """Per-token conditioning ``[B, L, C]`` averaged down to ``length`` tokens (``[B, 1, C]``: shared by all)."""
    if cond.shape[1] in (1, length):
        return cond
    return F.adaptive_avg_pool1d(cond.transpose(1, 2), length).transpose(1, 2)


class UNetHead(nn.Module):
    """1-D conditional UNet that predicts the noise of every token of a window, one level per token.

    The shape of Diffusion Policy's CNN backbone (Chi et al.; ManiSkill's baseline): residual conv
    blocks (GroupNorm, Mish) at ``len(widths)`` resolutions, halving the length between them, skip
    connections, FiLM on every block. The conditioning is per token,
    ``[time_mlp(sinusoid(t[i])), c (, E_stage[stage_id[i]])]``, averaged over the tokens a coarser
    resolution merges; with one level for the whole window it is Diffusion Policy's global FiLM, with
    a level per token it serves Diffusion Forcing. Padding (``valid == False``) is zeroed at the
    input, so its noisy values never reach valid tokens through the convolutions.

    Keyword Args:
        context_dim (int): size of the context vector ``c``.
        action_dim (int, optional): token size. Defaults to ``8``.
        horizon (int, optional): window length ``L``; a multiple of ``2 ** (len(widths) - 1)``.
            Defaults to ``16``.
        widths (sequence of int, optional): channels per resolution. Defaults to ``(64, 128, 256)``.
        kernel_size (int, optional): odd convolution width. Defaults to ``5``.
        groups (int, optional): GroupNorm groups (divides every width). Defaults to ``8``.
        time_dim (int, optional): size of the level embedding. Defaults to ``64``.
        num_stages (int, optional): if ``> 0``, a learned stage embedding joins the conditioning and
            ``stage_id`` is required. Defaults to ``0``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.diffusion.unet import UNetHead
        >>> head = UNetHead(context_dim=10, horizon=16, widths=(16, 32))
        >>> x_t, t = torch.randn(3, 16, 8), torch.randint(0, 1001, (3, 16))
        >>> head(x_t, t, torch.randn(3, 10)).shape
        torch.Size([3, 16, 8])
    """

    def __init__(
        self,
        *,
        context_dim: int,
        action_dim: int = 8,
        horizon: int = 16,
        widths: Sequence[int] = (64, 128, 256),
        kernel_size: int = 5,
        groups: int = 8,
        time_dim: int = 64,
        num_stages: int = 0,
    ) -> None:
        super().__init__()
        self.config = UNetHeadConfig(
            context_dim=context_dim, action_dim=action_dim, horizon=horizon, widths=tuple(widths),
            kernel_size=kernel_size, groups=groups, time_dim=time_dim, num_stages=num_stages,
        )
        widths = self.config.widths
        if not widths:
            raise ValueError("widths must name at least one resolution.")
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}.")
        bad = [w for w in widths if w % groups]
        if bad:
            raise ValueError(f"every width must be divisible by groups={groups}; {bad} are not.")
        factor = 2 ** (len(widths) - 1)
        if horizon % factor:
            raise ValueError(
                f"horizon {horizon} must be a multiple of {factor} for {len(widths)} resolutions (widths={widths})."
            )
        self.time_mlp = nn.Sequential(
            nn.Linear(time_dim, 4 * time_dim), nn.Mish(), nn.Linear(4 * time_dim, time_dim)
        )
        self.stage_embedding = nn.Embedding(num_stages, time_dim) if num_stages > 0 else None
        cond_dim = time_dim + context_dim + (time_dim if num_stages > 0 else 0)

        def block(c_in: int, c_out: int) -> _ResidualBlock:
            return _ResidualBlock(c_in, c_out, cond_dim, kernel_size, groups)

        channels = [action_dim, *widths]
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(channels[:-1], channels[1:])):
            last = i == len(widths) - 1
            self.down.append(nn.ModuleList([
                block(c_in, c_out),
                block(c_out, c_out),
                nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
            ]))
        self.mid = nn.ModuleList([block(widths[-1], widths[-1]), block(widths[-1], widths[-1])])
        self.up = nn.ModuleList()
        for c_out, c_skip in zip(reversed(widths[:-1]), reversed(widths[1:])):
            self.up.append(nn.ModuleList([
                block(2 * c_skip, c_out),
                block(c_out, c_out),
                nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(
            _ConvBlock(widths[0], widths[0], kernel_size, groups), nn.Conv1d(widths[0], action_dim, 1)
        )

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | UNetHeadConfig) -> UNetHead:
        """Rebuilds a head from :attr:`config` or its plain-dict form (as stored in checkpoints)."""
        if not isinstance(config, UNetHeadConfig):
            config = UNetHeadConfig.from_dict(config)
        return cls(**asdict(config))

    def forward(
        self,
        x_t: torch.Tensor,
        timestep: torch.Tensor,
        context: torch.Tensor,
        stage_id: torch.Tensor | None = None,
        *,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicts the noise ``eps [B, L, action_dim]``.

        Args:
            x_t (torch.Tensor): noisy tokens ``[B, L, action_dim]`` (normalized), ``L == horizon``.
            timestep (torch.Tensor): per-token levels ``[B, L]`` (int64, 0 = clean).
            context (torch.Tensor): context ``[B, context_dim]``.
            stage_id (torch.Tensor, optional): ``[B, L]`` stage index, required iff
                ``num_stages > 0``; ids past ``num_stages - 1`` are clamped to the last stage.

        Keyword Args:
            valid (torch.Tensor, optional): ``[B, L]`` bool, False on padding. Defaults to all valid.
        """
        length = x_t.shape[-2]
        if length != self.config.horizon:
            raise ValueError(f"UNetHead plans windows of exactly {self.config.horizon} tokens, got {length}.")
        if self.stage_embedding is None and bool((timestep == timestep[:, :1]).all()):
            timestep = timestep[:, :1]  # one level per window: the conditioning is the same for every token
        cond = [self.time_mlp(timestep_embedding(timestep, self.config.time_dim)),
                context.unsqueeze(-2).expand(*timestep.shape, context.shape[-1])]
        if self.stage_embedding is not None:
            if stage_id is None:
                raise ValueError("this head was built with num_stages > 0 and needs stage_id.")
            cond.append(self.stage_embedding(stage_id.clamp(0, self.config.num_stages - 1)))
        cond = torch.cat(cond, dim=-1)
        if valid is not None:
            x_t = x_t * valid.unsqueeze(-1).to(x_t.dtype)
        h = x_t.transpose(1, 2)
        skips = []
        for first, second, downsample in self.down:
            c = _pool(cond, h.shape[-1])
            h = second(first(h, c), c)
            skips.append(h)
            h = downsample(h)
        c = _pool(cond, h.shape[-1])
        for mid in self.mid:
            h = mid(h, c)
        for first, second, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            c = _pool(cond, h.shape[-1])
            h = upsample(second(first(h, c), c))
        return self.final(h).transpose(1, 2)
