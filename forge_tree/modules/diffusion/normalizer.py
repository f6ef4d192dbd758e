"""Per-dimension standardization with clipping, shared by datasets, checkpoints and policies."""
from __future__ import annotations

from typing import Mapping

import torch
from torch import nn

__all__ = ["Normalizer"]


class Normalizer(nn.Module):
    """Standardizes features to zero mean, unit variance and clips them to ``+-clip_sigma``.

    One object applies and inverts the transform, so the statistics a dataset was built with travel
    unchanged into the loss, the checkpoint and the policy. Dimensions with (near) zero spread are left
    centred but unscaled.

    Args:
        mean: per-dimension mean ``[D]``.
        std: per-dimension standard deviation ``[D]``.

    Keyword Args:
        clip_sigma: clip normalized values to this many standard deviations (``None``: no clipping).
        min_std: standard deviations below this are treated as 1.

    Examples:
        >>> import torch
        >>> x = torch.randn(100, 8) * 3 + 1
        >>> norm = Normalizer.from_data(x)
        >>> z = norm.normalize(x)
        >>> torch.allclose(norm.denormalize(z), x.clamp(*norm.bounds()), atol=1e-5)
        True
        >>> Normalizer.from_state_dict(norm.state_dict()).mean.shape
        torch.Size([8])
    """

    def __init__(
        self,
        mean: torch.Tensor,
        std: torch.Tensor,
        *,
        clip_sigma: float | None = 3.0,
        min_std: float = 1e-6,
    ) -> None:
        super().__init__()
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(-1)
        if mean.shape != std.shape:
            raise ValueError(f"mean {tuple(mean.shape)} and std {tuple(std.shape)} differ in shape")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise ValueError("Normalizer statistics contain NaN or inf")
        std = torch.where(std < min_std, torch.ones_like(std), std)
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)
        self.register_buffer(
            "clip_sigma", torch.tensor(float("nan") if clip_sigma is None else float(clip_sigma))
        )

    @classmethod
    def from_data(cls, data: torch.Tensor, *, clip_sigma: float | None = 3.0) -> "Normalizer":
        """Statistics over all leading dims of ``data [..., D]``."""
        flat = torch.as_tensor(data, dtype=torch.float32).reshape(-1, data.shape[-1])
        return cls(flat.mean(0), flat.std(0, unbiased=False), clip_sigma=clip_sigma)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, torch.Tensor]) -> "Normalizer":
        """Rebuild from :meth:`state_dict` (plain tensors, safe under ``weights_only=True``)."""
        clip = float(state["clip_sigma"])
        return cls(state["mean"], state["std"], clip_sigma=None if clip != clip else clip)

    @property
    def dim(self) -> int:
        return int(self.mean.numel())

    def _clip(self) -> float | None:
        c = float(self.clip_sigma)
        return None if c != c else c

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw-space bounds that normalized values are clipped to."""
        c = self._clip()
        if c is None:
            inf = torch.full_like(self.mean, float("inf"))
            return -inf, inf
        return self.mean - c * self.std, self.mean + c * self.std

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected features of size {self.dim} in the last dim, got shape {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / std``, clipped to ``+-clip_sigma``."""
        self._check(x)
        z = (x - self.mean.to(x)) / self.std.to(x)
        c = self._clip()
        return z if c is None else z.clamp(-c, c)

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        """``z * std + mean`` (differentiable)."""
        self._check(z)
        return z * self.std.to(z) + self.mean.to(z)

    forward = normalize
