"""Build an eps-predictor by kind from its plain config (what checkpoints and configs store)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any, Mapping

from torch import nn

from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.diffusion.unet import UNetHead

__all__ = ["HEAD_KINDS", "build_head", "head_config"]

HEAD_KINDS: dict[str, type[nn.Module]] = {"transformer": DiffusionHead, "unet": UNetHead}
"""The eps-predictors by name: ``"transformer"`` (:class:`DiffusionHead`) and ``"unet"`` (:class:`UNetHead`)."""


def build_head(config: Mapping[str, Any]) -> nn.Module:
    """A head from ``{"kind": ..., **its config fields}``; without ``kind``, a transformer.

    Examples:
        >>> from forge_tree.modules.diffusion.heads import build_head, head_config
        >>> head = build_head({"kind": "unet", "context_dim": 4, "horizon": 8, "widths": [16, 32]})
        >>> type(head).__name__, head_config(head)["kind"]
        ('UNetHead', 'unet')
    """
    config = dict(config)
    kind = config.pop("kind", "transformer")
    if kind not in HEAD_KINDS:
        raise ValueError(f"unknown head kind {kind!r}; choose one of {sorted(HEAD_KINDS)}.")
    return HEAD_KINDS[kind].from_config(config)


def head_config(head: nn.Module) -> dict[str, Any]:
    """The plain config :func:`build_head` rebuilds ``head`` from."""
    for kind, cls in HEAD_KINDS.items():
        if isinstance(head, cls):
            return {"kind": kind, **asdict(head.config)}
    raise TypeError(f"{type(head).__name__} is not one of the head kinds {sorted(HEAD_KINDS)}.")
