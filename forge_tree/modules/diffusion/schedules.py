"""Variance-preserving cosine noise schedule with per-token diffusion levels."""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["CosineSchedule"]


class CosineSchedule(nn.Module):
    """Variance-preserving cosine schedule (Nichol & Dhariwal, 2021) over levels ``0..T``.

    ``alphas_cumprod[t]`` is the signal fraction ``abar_t`` at level ``t``; level 0 is the clean
    token (``abar_0 == 1``) and level ``T`` is (almost) pure noise. Every operation takes a level
    tensor ``t`` of shape ``[..., L]`` (int64, one level per token) that broadcasts over the token
    feature dimension of ``x`` (``[..., L, D]``), so tokens of one window can sit at different
    levels, as Diffusion Forcing needs.

    Coefficients are computed in float64 and cast to the dtype of ``x``. The table is a
    non-persistent buffer: it moves with ``.to(device)`` but is not saved, since ``T`` rebuilds it.

    Args:
        num_timesteps (int, optional): number of diffusion levels ``T``. Defaults to ``1000``.

    Keyword Args:
        s (float, optional): the cosine schedule's offset. Defaults to ``0.008``.
        max_beta (float, optional): upper clip of the per-level ``beta``, which keeps
            ``abar_T > 0`` so ``x0`` stays recoverable. Defaults to ``0.999``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.diffusion.schedules import CosineSchedule
        >>> schedule = CosineSchedule()
        >>> x0 = torch.randn(2, 16, 8)
        >>> t = torch.randint(0, 1001, (2, 16))
        >>> noise = torch.randn_like(x0)
        >>> x_t = schedule.q_sample(x0, t, noise)
        >>> torch.allclose(schedule.predict_x0(x_t, t, noise)[t < 900], x0[t < 900], atol=1e-4)
        True
        >>> t_to = (t - 100).clamp_min(0)
        >>> schedule.ddim_step(x_t, noise, t, t_to).shape
        torch.Size([2, 16, 8])
    """

    alphas_cumprod: torch.Tensor

    def __init__(
        self, num_timesteps: int = 1000, *, s: float = 0.008, max_beta: float = 0.999
    ) -> None:
        super().__init__()
        if num_timesteps < 1:
            raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}.")
        self.num_timesteps = int(num_timesteps)
        steps = torch.arange(num_timesteps + 1, dtype=torch.float64) / num_timesteps
        f = torch.cos((steps + s) / (1 + s) * math.pi / 2) ** 2
        abar = f / f[0]
        betas = (1 - abar[1:] / abar[:-1]).clamp(0.0, max_beta)
        alphas_cumprod = torch.cat(
            [torch.ones(1, dtype=torch.float64), torch.cumprod(1 - betas, 0)]
        )
        self.register_buffer("alphas_cumprod", alphas_cumprod, persistent=False)

    def extra_repr(self) -> str:
        return f"num_timesteps={self.num_timesteps}"

    def _check_levels(self, t: torch.Tensor) -> None:
        if t.dtype.is_floating_point or t.dtype == torch.bool:
            raise TypeError(f"diffusion levels must be an integer tensor, got {t.dtype}.")
        # The range check syncs, so it runs on CPU only; out-of-range indices assert on accelerators.
        if t.device.type == "cpu" and t.numel() and not torch.compiler.is_compiling():
            lo, hi = int(t.min()), int(t.max())
            if lo < 0 or hi > self.num_timesteps:
                raise ValueError(
                    f"diffusion levels must lie in [0, {self.num_timesteps}], got [{lo}, {hi}]."
                )

    def abar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """``abar_t`` gathered for levels ``t [..., L]`` as ``[..., L, 1]`` in ``like``'s dtype."""
        self._check_levels(t)
        return self.alphas_cumprod[t].unsqueeze(-1).to(like.dtype)

    def _sqrt_coefs(self, t: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._check_levels(t)
        a = self.alphas_cumprod[t].unsqueeze(-1)
        return a.sqrt().to(like.dtype), (1 - a).sqrt().to(like.dtype)

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Noises clean tokens to levels ``t``: ``sqrt(abar) x0 + sqrt(1 - abar) noise``."""
        sqrt_a, sqrt_1ma = self._sqrt_coefs(t, x0)
        return sqrt_a * x0 + sqrt_1ma * noise

    def predict_x0(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        eps: torch.Tensor,
        *,
        clip_x0: float | None = None,
    ) -> torch.Tensor:
        """Clean-token estimate from a noise prediction: ``(x_t - sqrt(1 - abar) eps) / sqrt(abar)``.

        Args:
            x_t (torch.Tensor): noisy tokens ``[..., L, D]``.
            t (torch.Tensor): levels ``[..., L]``.
            eps (torch.Tensor): predicted noise, same shape as ``x_t``.

        Keyword Args:
            clip_x0 (float, optional): if given, the estimate is clamped to ``[-clip_x0, clip_x0]``
                (tokens are standardized and clipped to 3 sigma, so 3 is the natural bound).
                Defaults to ``None`` (no clamp).
        """
        sqrt_a, sqrt_1ma = self._sqrt_coefs(t, x_t)
        x0 = (x_t - sqrt_1ma * eps) / sqrt_a
        if clip_x0 is not None:
            x0 = x0.clamp(-clip_x0, clip_x0)
        return x0

    def predict_eps(self, x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """Noise implied by a clean-token estimate: ``(x_t - sqrt(abar) x0) / sqrt(1 - abar)``.

        Undefined at ``t == 0`` (no noise there); those tokens come back as zeros.
        """
        sqrt_a, sqrt_1ma = self._sqrt_coefs(t, x_t)
        eps = (x_t - sqrt_a * x0) / sqrt_1ma.clamp_min(torch.finfo(x_t.dtype).tiny)
        return torch.where(sqrt_1ma > 0, eps, torch.zeros_like(eps))

    def _check_direction(self, t_from: torch.Tensor, t_to: torch.Tensor) -> None:
        if t_to.device.type != "cpu" or torch.compiler.is_compiling():
            return
        if bool((t_to > t_from).any()):
            raise ValueError("t_to must be <= t_from for every token (a step only denoises).")

    def _noise_like(self, x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)

    def ddim_step(
        self,
        x_t: torch.Tensor,
        eps: torch.Tensor,
        t_from: torch.Tensor,
        t_to: torch.Tensor,
        *,
        eta: float = 0.0,
        temperature: float = 1.0,
        generator: torch.Generator | None = None,
        clip_x0: float | None = 3.0,
    ) -> torch.Tensor:
        """One DDIM step per token from level ``t_from`` to level ``t_to <= t_from``.

        ``x_s = sqrt(abar_s) x0_hat + sqrt(1 - abar_s - sigma^2) eps_hat + temperature sigma z`` with
        ``sigma = eta sqrt((1 - abar_s) / (1 - abar_t)) sqrt(1 - abar_t / abar_s)`` (Song et al.,
        2021). ``eta = 0`` is the deterministic sampler, ``eta = 1`` matches DDPM's posterior
        variance; ``temperature`` scales only the stochastic term, so it has no effect at
        ``eta = 0``. When ``clip_x0`` clamps ``x0_hat``, ``eps_hat`` is recomputed from the clamped
        estimate so the step stays on the line through ``x_t`` and ``x0_hat``.

        Tokens with ``t_from == t_to`` are returned bit-identical (``torch.where`` on ``x_t``),
        which is what keeps an executed prefix and tokens outside a segment untouched.

        Args:
            x_t (torch.Tensor): tokens ``[..., L, D]`` at levels ``t_from``.
            eps (torch.Tensor): predicted noise, same shape.
            t_from (torch.Tensor): current levels ``[..., L]`` (int64).
            t_to (torch.Tensor): target levels ``[..., L]`` (int64), ``<= t_from``.

        Keyword Args:
            eta (float, optional): stochasticity. Defaults to ``0.0``.
            temperature (float, optional): scale of the fresh noise. Defaults to ``1.0``.
            generator (torch.Generator, optional): source of the fresh noise.
            clip_x0 (float, optional): clamp of ``x0_hat``; ``None`` disables it. Defaults to ``3.0``.
        """
        self._check_direction(t_from, t_to)
        x0 = self.predict_x0(x_t, t_from, eps, clip_x0=clip_x0)
        if clip_x0 is not None:
            eps = self.predict_eps(x_t, t_from, x0)
        a_t = self.abar(t_from, x_t)
        a_s = self.abar(t_to, x_t)
        if eta > 0:
            tiny = torch.finfo(x_t.dtype).tiny
            var = (1 - a_s) / (1 - a_t).clamp_min(tiny) * (1 - a_t / a_s)
            sigma = eta * var.clamp_min(0).sqrt()
        else:
            sigma = torch.zeros_like(a_s)
        direction = (1 - a_s - sigma**2).clamp_min(0).sqrt()
        x_s = a_s.sqrt() * x0 + direction * eps
        if eta > 0 and temperature != 0:
            x_s = x_s + temperature * sigma * self._noise_like(x_t, generator)
        return torch.where((t_from == t_to).unsqueeze(-1), x_t, x_s)

    def renoise_step(
        self,
        x_t: torch.Tensor,
        eps: torch.Tensor,
        t_from: torch.Tensor,
        t_to: torch.Tensor,
        *,
        temperature: float = 1.0,
        generator: torch.Generator | None = None,
        clip_x0: float | None = 3.0,
    ) -> torch.Tensor:
        """The paper's update (Alg. 1): predict ``x0_hat``, then re-noise it to ``t_to`` afresh.

        ``x_s = q_sample(x0_hat, t_to, temperature * z)`` with fresh ``z ~ N(0, I)``; tokens with
        ``t_from == t_to`` are returned bit-identical, tokens reaching ``t_to == 0`` get ``x0_hat``.
        Arguments as in :meth:`ddim_step`.
        """
        self._check_direction(t_from, t_to)
        x0 = self.predict_x0(x_t, t_from, eps, clip_x0=clip_x0)
        noise = self._noise_like(x_t, generator)
        if temperature != 1.0:
            noise = noise * temperature
        x_s = self.q_sample(x0, t_to, noise)
        return torch.where((t_from == t_to).unsqueeze(-1), x_t, x_s)
