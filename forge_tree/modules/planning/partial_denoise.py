"""Partial denoising of one segment of a plan window: the MCTD planner's expansion operator."""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import torch
from torch import nn

from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionBatch
from forge_tree.modules.diffusion.schedules import CosineSchedule

__all__ = ["PartialDenoise", "PartialDenoiseOutput", "denoising_grid", "segment_mask"]

EpsFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
PotentialFn = Callable[[torch.Tensor], torch.Tensor]


def denoising_grid(num_timesteps: int, num_inference_steps: int) -> torch.Tensor:
    """Base grid of levels ``g_j = floor(j * T / n)``, ``j = 0..n``, as int64 ``[n + 1]``.

    ``g_0 = 0`` and ``g_n = T``; the base stride is ``T / n`` levels (31.25 for the defaults).
    """
    if not 1 <= num_inference_steps <= num_timesteps:
        raise ValueError(
            f"num_inference_steps must lie in [1, {num_timesteps}], got {num_inference_steps}."
        )
    return torch.arange(num_inference_steps + 1, dtype=torch.int64) * num_timesteps // num_inference_steps


def segment_mask(
    start: torch.Tensor,
    length: torch.Tensor,
    horizon: int,
    *,
    prefix_len: int | torch.Tensor = 0,
) -> torch.Tensor:
    """The segment operator ``S_{k,m}``: ``[B, L]`` bool, True on tokens ``[k, k + m)``.

    Tokens before ``prefix_len`` (the executed prefix) and past the window are never selected.

    Args:
        start (torch.Tensor): segment starts ``k`` ``[B]``.
        length (torch.Tensor): segment lengths ``m`` ``[B]``.
        horizon (int): window length ``L``.

    Keyword Args:
        prefix_len (int or torch.Tensor, optional): executed prefix length (or ``[B]``).
    """
    index = torch.arange(horizon, device=start.device)
    lo = torch.maximum(start, torch.as_tensor(prefix_len, device=start.device))
    return (index >= lo.unsqueeze(-1)) & (index < (start + length).unsqueeze(-1))


class PartialDenoiseOutput(NamedTuple):
    """Result of :class:`PartialDenoise` for ``B`` candidates.

    Attributes:
        x (torch.Tensor): new tokens ``[B, L, D]``; bit-identical to the input off the segment.
        t (torch.Tensor): new levels ``[B, L]``; 0 on the segment, unchanged elsewhere.
        x0_hat (torch.Tensor): full-window clean prediction ``[B, L, D]`` for scoring: the new
            tokens where ``t == 0``, elsewhere the network's prediction at the candidate's last step.
        nfe (int): batched network calls spent (each evaluates all ``B`` candidates).
        steps (torch.Tensor): ``[B]`` number of those calls in which each candidate moved.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> sampler = PartialDenoise(lambda x, t, c: torch.zeros_like(x))
        >>> out = sampler(torch.randn(16, 8), torch.full((16,), 1000), torch.zeros(1), [MetaAction(0, 4, 8)])
        >>> out.x0_hat.shape, out.nfe
        (torch.Size([1, 16, 8]), 4)
    """

    x: torch.Tensor
    t: torch.Tensor
    x0_hat: torch.Tensor
    nfe: int
    steps: torch.Tensor


class PartialDenoise(nn.Module):
    """Jumpy, guided DDIM on one segment per candidate, all candidates in one network call per step.

    Each of ``B`` candidates carries a meta-action ``(k, m, s, w, tau)``. Its segment
    ``S = [k, k + m)`` (minus the executed prefix) is denoised from each token's current level to
    0 along a base grid of ``num_inference_steps + 1`` levels ``g_j = floor(j T / n)`` (see
    :func:`denoising_grid`), jumping ``s`` grid points per step: a token at level ``t`` with
    ``j(t) = min{j : g_j >= t}`` moves to ``g_{max(j(t) - s, 0)}``. A segment at level ``T``
    therefore spends ``ceil(n / s)`` network evaluations (16, 8 and 4 for ``s = 2, 4, 8`` with
    ``n = 32``), in general ``ceil(j(t_max) / s)`` - about ``ceil(t_max / (s * T / n))``.

    Every step evaluates the eps-model once on the whole batch (all windows, all tokens at their
    current levels); candidates whose grid is already exhausted hold their level, and their
    tokens pass through unchanged. Tokens off the segment keep ``x`` and ``t`` exactly
    (``torch.equal``).

    Guidance (``w != 0`` and a potential given) replaces the noise prediction by
    ``eps + w * sqrt(1 - abar_t) / sqrt(abar_t) * grad_{x0_hat} U(x0_hat)``, with ``x0_hat``
    computed from the detached ``eps`` so the gradient flows through the potential only. Since
    ``x0_hat`` decreases by ``sqrt(1 - abar) / sqrt(abar)`` per unit of ``eps``, this moves
    ``x0_hat`` by ``-w (1 - abar) / abar * grad U``: it lowers ``U``. (The paper's minus sign
    would raise it.)

    Args:
        eps_fn (callable): ``eps_fn(x_t [B, L, D], t [B, L], context [B, d_c]) -> eps``, e.g. a
            :class:`~forge_tree.modules.diffusion.transformer.DiffusionHead` or an analytic model.
        schedule (CosineSchedule, optional): noise schedule. Defaults to ``CosineSchedule()``.

    Keyword Args:
        num_inference_steps (int, optional): number ``n`` of base grid intervals. Defaults to ``32``.
        eta (float, optional): DDIM stochasticity; ``tau`` scales the fresh noise, so it has no
            effect at ``eta = 0``. Defaults to ``1.0`` (search needs stochastic children).
        update (str, optional): ``"ddim"`` (proper DDIM) or ``"renoise"`` (the paper's Alg. 1:
            predict ``x0`` then re-noise it, with ``tau`` scaling the new noise).
            Defaults to ``"ddim"``.
        clip_x0 (float, optional): clamp of every ``x0`` estimate (tokens are standardized and
            clipped to 3 sigma); keeps extreme guidance in bounds. ``None`` disables it.
            Defaults to ``3.0``.
        context_dim (int, optional): expected context width; read from ``eps_fn.config`` or
            ``eps_fn.context_dim`` when not given. ``None`` skips the check.
        refine_steps (int, optional): gradient steps on the clean segment of every guided
            candidate after its last denoising step (see below). Defaults to ``0``.
        refine_rate (float, optional): step size ``eta_r`` of those steps. Defaults to ``0.1``.
        refine_dims (int, optional): only the first ``refine_dims`` entries of a token are refined
            (the arm joints; the gripper keeps its sampled command). ``None``: all. Defaults to ``7``.
        refine_max_step (float, optional): the most any entry of a plan may move in one refinement
            step (standardized units); a larger step is scaled down as a whole, keeping its
            direction. A potential summed over many tokens (the ``Approach`` score term)
            otherwise takes steps of whole standard deviations and throws the plan off (PegInsertionSide,
            docs/results.md); capped, it still raised the approach term there, which
            ``refine_mode="normalized"`` lowers. ``None``: unbounded. Only for
            ``refine_mode="smoothed"``. Defaults to ``None``.
        refine_mode (str, optional): ``"smoothed"`` (below) or ``"normalized"``: steps
            ``x <- x - eta_r grad U / max |grad U|`` along the plain gradient, whose largest entry
            moves by exactly ``eta_r`` whatever the potential's scale (``w`` only selects the
            candidates). Defaults to ``"smoothed"``.

    Guidance scales with ``(1 - abar) / abar``, so it vanishes over the last denoising steps, and
    a weight large enough to move a plan by centimetres early on overshoots. Refinement takes
    ``refine_steps`` steps ``x <- x - eta_r w P grad_x U(x)`` on the clean segment (``w`` the
    candidate's guidance weight), with the smoothing preconditioner ``P_ij = min(i, j) / n`` over
    the segment's ``n`` tokens counted from 1 (the inverse of first differences with the token
    before the segment held): a pull on the last token moves the segment along a linear ramp
    from the token it starts after, not the last token alone (CHOMP's covariant step). Tokens
    off the segment stay bit-identical.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> sampler = PartialDenoise(lambda x, t, c: torch.zeros_like(x), context_dim=4)
        >>> x = torch.randn(64, 8)
        >>> t = torch.full((64,), 1000)
        >>> t[:8] = 0
        >>> actions = [MetaAction(8, 16, 2), MetaAction(20, 8, 8, temperature=0.5)]
        >>> out = sampler(x, t, torch.zeros(4), actions, prefix_len=8)
        >>> out.nfe, out.steps.tolist(), out.t[1, 20:28].tolist() == [0] * 8
        (16, [16, 4], True)
    """

    grid: torch.Tensor

    def __init__(
        self,
        eps_fn: EpsFn,
        schedule: CosineSchedule | None = None,
        *,
        num_inference_steps: int = 32,
        eta: float = 1.0,
        update: str = "ddim",
        clip_x0: float | None = 3.0,
        context_dim: int | None = None,
        refine_steps: int = 0,
        refine_rate: float = 0.1,
        refine_dims: int | None = 7,
        refine_max_step: float | None = None,
        refine_mode: str = "smoothed",
    ) -> None:
        super().__init__()
        if update not in ("ddim", "renoise"):
            raise ValueError(f"update must be 'ddim' or 'renoise', got {update!r}.")
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}.")
        if refine_steps < 0 or refine_rate < 0:
            raise ValueError(f"refine_steps and refine_rate must be >= 0, got {refine_steps} and {refine_rate}.")
        if refine_dims is not None and refine_dims < 1:
            raise ValueError(f"refine_dims must be >= 1 or None, got {refine_dims}.")
        if refine_max_step is not None and refine_max_step <= 0:
            raise ValueError(f"refine_max_step must be > 0 or None, got {refine_max_step}.")
        if refine_mode not in ("smoothed", "normalized"):
            raise ValueError(f"refine_mode must be 'smoothed' or 'normalized', got {refine_mode!r}.")
        if refine_mode == "normalized" and refine_max_step is not None:
            raise ValueError("refine_max_step bounds smoothed steps; normalized steps are refine_rate long already.")
        self.refine_mode = refine_mode
        self.refine_steps = int(refine_steps)
        self.refine_rate = float(refine_rate)
        self.refine_dims = refine_dims
        self.refine_max_step = None if refine_max_step is None else float(refine_max_step)
        self.eps_fn = eps_fn
        self.schedule = schedule if schedule is not None else CosineSchedule()
        self.num_inference_steps = int(num_inference_steps)
        self.eta = float(eta)
        self.update = update
        self.clip_x0 = clip_x0
        if context_dim is None:
            config = getattr(eps_fn, "config", None)
            context_dim = getattr(config, "context_dim", getattr(eps_fn, "context_dim", None))
        self.context_dim = context_dim
        self.register_buffer(
            "grid", denoising_grid(self.schedule.num_timesteps, self.num_inference_steps), persistent=False
        )

    def extra_repr(self) -> str:
        refine = (
            f", refine_steps={self.refine_steps}, refine_rate={self.refine_rate}, refine_mode={self.refine_mode!r}, "
            f"refine_max_step={self.refine_max_step}"
            if self.refine_steps
            else ""
        )
        return (
            f"num_inference_steps={self.num_inference_steps}, eta={self.eta}, update={self.update!r}, "
            f"clip_x0={self.clip_x0}, context_dim={self.context_dim}{refine}"
        )

    @property
    def base_stride(self) -> float:
        """Levels between two base grid points, ``T / n``."""
        return self.schedule.num_timesteps / self.num_inference_steps

    def next_levels(self, t: torch.Tensor, stride: torch.Tensor) -> torch.Tensor:
        """Level each token reaches in one jump of ``stride [B]`` grid points (0 stays 0)."""
        j = torch.searchsorted(self.grid, t.contiguous())
        return self.grid[(j - stride.unsqueeze(-1)).clamp_min(0)]

    def num_steps(
        self,
        t: torch.Tensor,
        actions: MetaActionBatch | Sequence[MetaAction],
        *,
        prefix_len: int | torch.Tensor = 0,
    ) -> torch.Tensor:
        """Network evaluations ``[B]`` each candidate needs to bring its segment to level 0."""
        actions = self._as_batch(actions, t.device)
        t = t.expand(actions.num_candidates, -1) if t.dim() == 1 else t
        mask = segment_mask(actions.start, actions.length, t.shape[-1], prefix_len=prefix_len)
        j = torch.searchsorted(self.grid, t.contiguous())
        stride = actions.stride.unsqueeze(-1)
        steps = torch.div(j + stride - 1, stride, rounding_mode="floor")
        return torch.where(mask, steps, torch.zeros_like(steps)).amax(-1)

    @staticmethod
    def _as_batch(actions: MetaActionBatch | Sequence[MetaAction], device: torch.device) -> MetaActionBatch:
        if isinstance(actions, MetaActionBatch):
            return MetaActionBatch(*(a.to(device) for a in actions))
        return MetaActionBatch.from_actions(actions, device=device)

    def _check_inputs(
        self, x: torch.Tensor, t: torch.Tensor, context: torch.Tensor, prefix_len: int | torch.Tensor
    ) -> None:
        if x.dim() != 3 or t.shape != x.shape[:2]:
            raise ValueError(
                "plan x must be [B, L, D] (or [L, D]) with levels t [B, L], "
                f"got {tuple(x.shape)} and {tuple(t.shape)}."
            )
        if t.dtype.is_floating_point or t.dtype == torch.bool:
            raise TypeError(f"plan levels t must be an integer tensor, got {t.dtype}.")
        if context.dim() != 2 or context.shape[0] != x.shape[0]:
            raise ValueError(
                f"context must be [B, d_c] (or [d_c]) for B={x.shape[0]}, got {tuple(context.shape)}."
            )
        if self.context_dim is not None and context.shape[-1] != self.context_dim:
            raise ValueError(
                f"context has width {context.shape[-1]}, expected context_dim={self.context_dim}."
            )
        if torch.isnan(x).any():
            raise ValueError("plan x contains NaN.")
        if torch.isnan(context).any():
            raise ValueError("context contains NaN.")
        prefix = torch.as_tensor(prefix_len, device=t.device)
        if (prefix < 0).any() or (prefix > t.shape[-1]).any():
            raise ValueError(f"prefix_len must lie in [0, {t.shape[-1]}], got {prefix_len}.")
        in_prefix = torch.arange(t.shape[-1], device=t.device) < prefix.reshape(-1, 1)
        if (t.masked_fill(~in_prefix, 0) != 0).any():
            raise ValueError("the executed prefix (tokens before prefix_len) must be clean, t == 0.")

    def guidance_eps(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        eps: torch.Tensor,
        weight: torch.Tensor,
        potential_fn: PotentialFn,
    ) -> torch.Tensor:
        """The guidance term ``w * sqrt(1 - abar_t) / sqrt(abar_t) * grad_{x0_hat} U(x0_hat)``.

        ``x0_hat`` comes from ``eps.detach()``, so no gradient reaches the network.

        Every argument is batched over candidates; ``weight`` is ``[B]``. The potential and its
        gradient are computed for the candidates with ``weight != 0`` only.
        """
        guided = (weight != 0).nonzero().squeeze(-1)
        grad = torch.zeros_like(x)
        if guided.numel():
            x0_hat = self.schedule.predict_x0(
                x[guided], t[guided], eps[guided].detach(), clip_x0=self.clip_x0
            ).detach()
            with torch.enable_grad():
                x0_hat.requires_grad_(True)
                potential = potential_fn(x0_hat)
                (grad_guided,) = torch.autograd.grad(potential.sum(), x0_hat)
            grad = grad.index_copy(0, guided, grad_guided.to(x.dtype))
        abar = self.schedule.abar(t, x)
        return weight.view(-1, 1, 1).to(x.dtype) * ((1 - abar) / abar).sqrt() * grad

    def refine(
        self, x: torch.Tensor, segment: torch.Tensor, weight: torch.Tensor, potential_fn: PotentialFn
    ) -> torch.Tensor:
        """``refine_steps`` steps on ``segment [B, L]``: ``x <- x - eta_r w P grad U`` (``"smoothed"``)
        or ``x <- x - eta_r grad U / max |grad U|`` (``"normalized"``).

        Candidates with ``weight [B] == 0`` and tokens off ``segment`` are returned as they are.
        """
        guided = (weight != 0).nonzero().squeeze(-1)
        if not guided.numel():
            return x
        in_segment = segment[guided].unsqueeze(-1).to(x.dtype)
        mask = in_segment
        if self.refine_dims is not None:
            mask = mask * (torch.arange(x.shape[-1], device=x.device) < self.refine_dims).to(x.dtype)
        count = in_segment.sum(-2, keepdim=True).clamp_min(1)
        scale = self.refine_rate * weight[guided].view(-1, 1, 1).to(x.dtype) / count
        plans = x[guided]
        for _ in range(self.refine_steps):
            with torch.enable_grad():
                leaf = plans.detach().requires_grad_(True)
                (grad,) = torch.autograd.grad(potential_fn(leaf).sum(), leaf)
            grad = grad.to(x.dtype) * mask
            if self.refine_mode == "normalized":
                largest = grad.abs().amax(dim=(-2, -1), keepdim=True)
                step = self.refine_rate * grad / torch.where(largest > 0, largest, torch.ones_like(largest))
            else:
                # P grad with P_ij = min(i, j): sum over k <= i of the gradient from token k on
                tail = grad.flip(-2).cumsum(-2).flip(-2) * in_segment
                step = scale * tail.cumsum(-2) * mask
            if self.refine_max_step is not None:
                largest = step.abs().amax(dim=(-2, -1), keepdim=True)
                step = step * (self.refine_max_step / largest.clamp_min(self.refine_max_step))
            plans = plans - step
            if self.clip_x0 is not None:
                plans = torch.where(mask.bool(), plans.clamp(-self.clip_x0, self.clip_x0), plans)
        return x.index_copy(0, guided, plans)

    def _step(
        self,
        x: torch.Tensor,
        eps: torch.Tensor,
        t: torch.Tensor,
        t_to: torch.Tensor,
        temperature: float,
        generator: torch.Generator | None,
    ) -> torch.Tensor:
        if self.update == "ddim":
            return self.schedule.ddim_step(
                x, eps, t, t_to,
                eta=self.eta, temperature=temperature, generator=generator, clip_x0=self.clip_x0,
            )
        return self.schedule.renoise_step(
            x, eps, t, t_to, temperature=temperature, generator=generator, clip_x0=self.clip_x0
        )

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        context: torch.Tensor,
        actions: MetaActionBatch | Sequence[MetaAction],
        *,
        prefix_len: int | torch.Tensor = 0,
        potential_fn: PotentialFn | None = None,
        generator: torch.Generator | None = None,
    ) -> PartialDenoiseOutput:
        """Applies one meta-action per candidate.

        Args:
            x (torch.Tensor): plans ``[B, L, D]`` (normalized), or one plan ``[L, D]`` shared by
                all candidates.
            t (torch.Tensor): levels ``[B, L]`` or ``[L]`` (int64).
            context (torch.Tensor): ``[B, d_c]``, or ``[d_c]`` / ``[1, d_c]`` shared.
            actions (MetaActionBatch or sequence of MetaAction): ``B`` meta-actions.

        Keyword Args:
            prefix_len (int or torch.Tensor, optional): executed prefix length; those tokens must
                be clean and are never touched. Defaults to ``0``.
            potential_fn (callable, optional): differentiable ``U(x0_hat [B, L, D]) -> [B]`` for
                guidance; without it the weights ``w`` are ignored.
            generator (torch.Generator, optional): source of the sampler's noise.

        Returns:
            a :class:`PartialDenoiseOutput`.
        """
        actions = self._as_batch(actions, x.device)
        batch = actions.num_candidates
        if x.dim() == 2:
            x, t = x.expand(batch, -1, -1), t.expand(batch, -1)
        if context.dim() == 1:
            context = context.unsqueeze(0)
        if context.dim() == 2 and context.shape[0] == 1 and x.dim() == 3:
            context = context.expand(x.shape[0], -1)
        self._check_inputs(x, t, context, prefix_len)
        if x.shape[0] != batch:
            raise ValueError(f"got {x.shape[0]} plans for {batch} meta-actions.")

        horizon = x.shape[1]
        segment = segment_mask(actions.start, actions.length, horizon, prefix_len=prefix_len)
        guided = potential_fn is not None and bool((actions.guidance != 0).any())
        stochastic = self.update == "renoise" or self.eta > 0
        groups = _temperature_groups(actions.temperature) if stochastic else [(1.0, None)]

        steps = torch.zeros(batch, dtype=torch.int64, device=x.device)
        x0_hat = None
        nfe = 0
        while True:
            t_to = torch.where(segment, self.next_levels(t, actions.stride), t)
            moving = t_to != t
            active = moving.any(-1)
            if x0_hat is not None and not bool(active.any()):
                break
            with torch.no_grad():
                eps = self.eps_fn(x, t, context)
            nfe += 1
            x0_pred = self.schedule.predict_x0(x, t, eps, clip_x0=self.clip_x0)
            x0_hat = x0_pred if x0_hat is None else torch.where(active.view(-1, 1, 1), x0_pred, x0_hat)
            if not bool(active.any()):
                break
            if guided:
                eps = eps + self.guidance_eps(x, t, eps, actions.guidance, potential_fn)
            x_new = self._grouped_step(x, eps, t, t_to, groups, generator)
            x = torch.where(moving.unsqueeze(-1), x_new, x)
            t = t_to
            steps += active.to(steps.dtype)
        if guided and self.refine_steps:
            x = self.refine(x, segment & (t == 0), actions.guidance, potential_fn)
        x0_hat = torch.where((t == 0).unsqueeze(-1), x, x0_hat)
        return PartialDenoiseOutput(x=x, t=t, x0_hat=x0_hat, nfe=nfe, steps=steps)

    def _grouped_step(
        self,
        x: torch.Tensor,
        eps: torch.Tensor,
        t: torch.Tensor,
        t_to: torch.Tensor,
        groups: list[tuple[float, torch.Tensor | None]],
        generator: torch.Generator | None,
    ) -> torch.Tensor:
        # the schedule takes one temperature per call, so candidates are stepped per distinct tau
        if len(groups) == 1 and groups[0][1] is None:
            return self._step(x, eps, t, t_to, groups[0][0], generator)
        x_new = x.clone()
        for temperature, index in groups:
            x_new[index] = self._step(x[index], eps[index], t[index], t_to[index], temperature, generator)
        return x_new


def _temperature_groups(temperature: torch.Tensor) -> list[tuple[float, torch.Tensor | None]]:
    values = temperature.tolist()
    distinct = sorted(set(values))
    if len(distinct) == 1:
        return [(distinct[0], None)]
    return [
        (tau, torch.tensor([i for i, v in enumerate(values) if v == tau], device=temperature.device))
        for tau in distinct
    ]
