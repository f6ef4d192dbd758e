"""Transformer eps-predictor with FiLM conditioning and one diffusion level per token."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F

from forge_tree.modules.keys import KeyedModule

__all__ = ["DiffusionHead", "DiffusionHeadConfig", "DiffusionHeadModule", "timestep_embedding"]


def timestep_embedding(t: torch.Tensor, dim: int, *, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding ``[..., dim]`` of integer (or real) levels ``t [...]``."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    )
    args = t.to(torch.float32).unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


@dataclass
class DiffusionHeadConfig:
    """Everything needed to rebuild a :class:`DiffusionHead`, as plain numbers.

    ``asdict(config)`` is what checkpoints store; :meth:`DiffusionHead.from_config` rebuilds the
    module from it.

    Examples:
        >>> from dataclasses import asdict
        >>> from forge_tree.modules.diffusion.transformer import DiffusionHead, DiffusionHeadConfig
        >>> config = DiffusionHeadConfig(context_dim=16, width=32, depth=1, num_heads=2)
        >>> head = DiffusionHead.from_config(asdict(config))
        >>> head.config == config
        True
    """

    context_dim: int
    action_dim: int = 8
    horizon: int = 64
    width: int = 128
    depth: int = 4
    num_heads: int = 4
    num_stages: int = 0
    mlp_ratio: float = 4.0
    dropout: float = 0.0

    @classmethod
    def from_dict(cls, config: Mapping[str, Any]) -> DiffusionHeadConfig:
        """Builds a config from a mapping, rejecting unknown fields by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ValueError(f"Unknown DiffusionHead config fields: {unknown}.")
        return cls(**dict(config))


class _FiLMBlock(nn.Module):
    """Pre-norm Transformer block whose norms are modulated per token (adaLN-Zero, DiT-style)."""

    def __init__(self, width: int, num_heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))
        # scale, shift and gate for the attention and MLP branches; zero init makes every block
        # start as the identity.
        self.film = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.film[-1].weight)
        nn.init.zeros_(self.film[-1].bias)

    def forward(
        self, x: torch.Tensor, cond: torch.Tensor, attn_mask: torch.Tensor | None
    ) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.film(cond).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        b, n, w = h.shape
        q, k, v = self.qkv(h).view(b, n, 3, self.num_heads, w // self.num_heads).unbind(2)
        h = F.scaled_dot_product_attention(
            q.transpose(1, 2),
            k.transpose(1, 2),
            v.transpose(1, 2),
            attn_mask=attn_mask,
            dropout_p=self.dropout if self.training else 0.0,
        )
        x = x + gate1 * self.proj(h.transpose(1, 2).reshape(b, n, w))
        h = self.norm2(x) * (1 + scale2) + shift2
        return x + gate2 * self.mlp(h)


class DiffusionHead(nn.Module):
    """Transformer that predicts the noise of every token of a window, one level per token.

    Each token's conditioning vector is ``MLP(sinusoid(t[i])) + W_c c (+ E_stage[stage_id[i]])``;
    every block turns it into FiLM scale, shift and gate for its attention and MLP branches
    (adaLN-Zero), so tokens at different levels in the same window are denoised jointly.
    Attention is bidirectional over the window; padding tokens (``valid == False``) are masked
    out as keys, so their values never reach valid tokens.

    Keyword Args:
        action_dim (int, optional): token size. Defaults to ``8``.
        horizon (int, optional): maximal window length ``L`` (learned positions). Defaults to ``64``.
        context_dim (int): size of the context vector ``c``.
        width (int, optional): model width. Defaults to ``128``.
        depth (int, optional): number of blocks. Defaults to ``4``.
        num_heads (int, optional): attention heads. Defaults to ``4``.
        num_stages (int, optional): if ``> 0``, a learned stage embedding is added to the
            conditioning and ``stage_id`` is required. Defaults to ``0``.
        mlp_ratio (float, optional): MLP hidden size over width. Defaults to ``4.0``.
        dropout (float, optional): attention dropout. Defaults to ``0.0``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.diffusion.transformer import DiffusionHead
        >>> head = DiffusionHead(context_dim=16, width=32, depth=2, num_heads=2)
        >>> x_t = torch.randn(3, 64, 8)
        >>> t = torch.randint(0, 1001, (3, 64))
        >>> head(x_t, t, torch.randn(3, 16)).shape
        torch.Size([3, 64, 8])
    """

    def __init__(
        self,
        *,
        action_dim: int = 8,
        horizon: int = 64,
        context_dim: int,
        width: int = 128,
        depth: int = 4,
        num_heads: int = 4,
        num_stages: int = 0,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if width % num_heads:
            raise ValueError(f"width ({width}) must be divisible by num_heads ({num_heads}).")
        self.config = DiffusionHeadConfig(
            context_dim=context_dim,
            action_dim=action_dim,
            horizon=horizon,
            width=width,
            depth=depth,
            num_heads=num_heads,
            num_stages=num_stages,
            mlp_ratio=mlp_ratio,
            dropout=dropout,
        )
        self.input_proj = nn.Linear(action_dim, width)
        self.position = nn.Parameter(torch.randn(horizon, width) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.context_proj = nn.Linear(context_dim, width)
        self.stage_embedding = nn.Embedding(num_stages, width) if num_stages > 0 else None
        self.blocks = nn.ModuleList(
            _FiLMBlock(width, num_heads, mlp_ratio, dropout) for _ in range(depth)
        )
        self.final_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.final_film = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.output = nn.Linear(width, action_dim)

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | DiffusionHeadConfig) -> DiffusionHead:
        """Rebuilds a head from :attr:`config` or its plain-dict form (as stored in checkpoints)."""
        if not isinstance(config, DiffusionHeadConfig):
            config = DiffusionHeadConfig.from_dict(config)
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
            x_t (torch.Tensor): noisy tokens ``[B, L, action_dim]`` (normalized), ``L <= horizon``.
            timestep (torch.Tensor): per-token levels ``[B, L]`` (int64, 0 = clean).
            context (torch.Tensor): context ``[B, context_dim]``.
            stage_id (torch.Tensor, optional): ``[B, L]`` stage index, required iff
                ``num_stages > 0``; ids past ``num_stages - 1`` are clamped to the last stage.

        Keyword Args:
            valid (torch.Tensor, optional): ``[B, L]`` bool, False on padding; padding is masked
                as attention keys. Defaults to all valid.
        """
        length = x_t.shape[-2]
        if length > self.config.horizon:
            raise ValueError(
                f"window length {length} exceeds the head's horizon {self.config.horizon}."
            )
        h = self.input_proj(x_t) + self.position[:length]
        cond = self.time_mlp(timestep_embedding(timestep, self.config.width))
        cond = cond + self.context_proj(context).unsqueeze(-2)
        if self.stage_embedding is not None:
            if stage_id is None:
                raise ValueError("this head was built with num_stages > 0 and needs stage_id.")
            cond = cond + self.stage_embedding(stage_id.clamp(0, self.config.num_stages - 1))
        attn_mask = None
        if valid is not None:
            # a window with no valid token would give NaN attention; let it attend to everything
            keys = valid | ~valid.any(-1, keepdim=True)
            attn_mask = keys[:, None, None, :]
        for block in self.blocks:
            h = block(h, cond, attn_mask)
        shift, scale = self.final_film(cond).chunk(2, dim=-1)
        return self.output(self.final_norm(h) * (1 + scale) + shift)


class DiffusionHeadModule(KeyedModule):
    """TensorDict form of a :class:`DiffusionHead`: reads noisy tokens and levels, writes ``eps``.

    Keys are configurable with :meth:`set_keys`, as in TorchRL's losses. ``stage_id`` is read only
    when the head has a stage embedding, ``valid`` only when present in the input.

    Args:
        head (DiffusionHead): the eps-predictor.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.diffusion.transformer import DiffusionHead, DiffusionHeadModule
        >>> module = DiffusionHeadModule(DiffusionHead(context_dim=4, width=32, depth=1, num_heads=2))
        >>> td = TensorDict(
        ...     action_noisy=torch.randn(2, 64, 8),
        ...     timestep=torch.full((2, 64), 500),
        ...     context=torch.randn(2, 4),
        ...     batch_size=[2],
        ... )
        >>> module(td)["eps"].shape
        torch.Size([2, 64, 8])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action_noisy (NestedKey): noisy tokens. Defaults to ``"action_noisy"``.
            timestep (NestedKey): per-token levels. Defaults to ``"timestep"``.
            context (NestedKey): context vector. Defaults to ``"context"``.
            stage_id (NestedKey): per-token stage index. Defaults to ``"stage_id"``.
            valid (NestedKey): padding mask. Defaults to ``"valid"``.
            eps (NestedKey): output noise prediction. Defaults to ``"eps"``.
        """

        action_noisy: NestedKey = "action_noisy"
        timestep: NestedKey = "timestep"
        context: NestedKey = "context"
        stage_id: NestedKey = "stage_id"
        valid: NestedKey = "valid"
        eps: NestedKey = "eps"

    default_keys = _AcceptedKeys

    def __init__(self, head: DiffusionHead) -> None:
        super().__init__()
        self.head = head
        self.tensor_keys = self._AcceptedKeys()
        self._sync_keys()

    def _sync_keys(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.action_noisy, keys.timestep, keys.context]
        if self.head.stage_embedding is not None:
            self.in_keys.append(keys.stage_id)
        self.out_keys = [keys.eps]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        stage_id = tensordict.get(keys.stage_id) if self.head.stage_embedding is not None else None
        eps = self.head(
            tensordict.get(keys.action_noisy),
            tensordict.get(keys.timestep),
            tensordict.get(keys.context),
            stage_id,
            valid=tensordict.get(keys.valid, None),
        )
        tensordict.set(keys.eps, eps)
        return tensordict
