"""Partial denoising of one segment of a plan window: the MCTD planner's expansion operator."""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import torch
from torch import nn

from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionBatch
from forge_tree.modules.diffusion.schedules import CosineSchedule

__all__ = ["DenoiseRequest", "PartialDenoise", "PartialDenoiseOutput", "denoising_grid", "segment_mask"]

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
        t (torch.Tensor): new levels ``[B, L]``; 0 (or the meta-action's ``to_level``) on the segment,
            unchanged elsewhere.
        x0_hat (torch.Tensor): full-window clean prediction ``[B, L, D]`` for scoring: the new
            tokens where ``t == 0``, elsewhere the network's prediction at the candidate's last step.
        nfe (int): batched network calls spent (each evaluates all ``B`` candidates).
        steps (torch.Tensor): ``[B]`` number of those calls in which each candidate moved.
        plan_nfe (int): network evaluations counted per plan: ``nfe * B``, the compute of ``nfe``
            calls on one plan each.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> sampler = PartialDenoise(lambda x, t, c: torch.zeros_like(x))
        >>> out = sampler(torch.randn(16, 8), torch.full((16,), 1000), torch.zeros(1), [MetaAction(0, 4, 8)])
        >>> out.x0_hat.shape, out.nfe, out.plan_nfe
        (torch.Size([1, 16, 8]), 4, 4)
    """

    x: torch.Tensor
    t: torch.Tensor
    x0_hat: torch.Tensor
    nfe: int
    steps: torch.Tensor
    plan_nfe: int = 0


class DenoiseRequest(NamedTuple):
    """One problem of a batched :meth:`PartialDenoise.denoise_batch` call: the arguments of
    :meth:`PartialDenoise.forward` (see there).

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.partial_denoise import DenoiseRequest
        >>> request = DenoiseRequest(torch.zeros(16, 8), torch.full((16,), 1000), torch.zeros(2), [MetaAction(0, 4, 8)])
        >>> request.prefix_len, request.generator
        (0, None)
    """

    x: torch.Tensor
    t: torch.Tensor
    context: torch.Tensor
    actions: MetaActionBatch | Sequence[MetaAction]
    prefix_len: int | torch.Tensor = 0
    potential_fn: PotentialFn | None = None
    generator: torch.Generator | None = None


class _Prepared(NamedTuple):
    x: torch.Tensor
    t: torch.Tensor
    context: torch.Tensor
    actions: MetaActionBatch
    prefix_len: int | torch.Tensor
    potential_fn: PotentialFn | None
    generator: torch.Generator | None


class PartialDenoise(nn.Module):
    """Jumpy, guided DDIM on one segment per candidate, all candidates in one network call per step.

    Each of ``B`` candidates carries a meta-action ``(k, m, s, w, tau)``. Its segment
    ``S = [k, k + m)`` (minus the executed prefix) is denoised from each token's current level to
    0 along a base grid of ``num_inference_steps + 1`` levels ``g_j = floor(j T / n)`` (see
    :func:`denoising_grid`), jumping ``s`` grid points per step: a token at level ``t`` with
    ``j(t) = min{j : g_j >= t}`` moves to ``g_{max(j(t) - s, 0)}``. A segment at level ``T``
    therefore spends ``ceil(n / s)`` network evaluations (16, 8 and 4 for ``s = 2, 4, 8`` with
    ``n = 32``), in general ``ceil(j(t_max) / s)`` - about ``ceil(t_max / (s * T / n))``.
    A meta-action's ``to_level`` stops its segment there instead (the jump that would pass it
    lands on it), and its tokens at or below that level stay.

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

    def segment_levels(self, t: torch.Tensor, segment: torch.Tensor, actions: MetaActionBatch) -> torch.Tensor:
        """Levels ``[B, L]`` after one step: segment tokens above their candidate's ``to_level`` jump
        ``stride`` grid points, never below ``to_level``; every other token keeps its level."""
        floor = actions.to_level.unsqueeze(-1)
        lowered = self.next_levels(t, actions.stride).maximum(floor)
        return torch.where(segment & (t > floor), lowered, t)

    def num_steps(
        self,
        t: torch.Tensor,
        actions: MetaActionBatch | Sequence[MetaAction],
        *,
        prefix_len: int | torch.Tensor = 0,
    ) -> torch.Tensor:
        """Network evaluations ``[B]`` each candidate needs to bring its segment to its ``to_level`` (0 by default)."""
        actions = self._as_batch(actions, t.device)
        t = t.expand(actions.num_candidates, -1) if t.dim() == 1 else t
        mask = segment_mask(actions.start, actions.length, t.shape[-1], prefix_len=prefix_len)
        j = torch.searchsorted(self.grid, t.contiguous())
        # the highest grid point at or below to_level: the jump that passes it lands on to_level
        j_floor = torch.searchsorted(self.grid, actions.to_level.contiguous(), right=True).unsqueeze(-1) - 1
        stride = actions.stride.unsqueeze(-1)
        steps = torch.div(j - j_floor + stride - 1, stride, rounding_mode="floor")
        mask = mask & (t > actions.to_level.unsqueeze(-1))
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
        request = DenoiseRequest(x, t, context, actions, prefix_len, potential_fn, generator)
        return self.denoise_batch([request])[0]

    def _prepare(self, request: DenoiseRequest) -> _Prepared:
        x, t, context, actions, prefix_len, potential_fn, generator = request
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
        return _Prepared(x, t, context, actions, prefix_len, potential_fn, generator)

    def predict_batch(
        self, plans: Sequence[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
    ) -> list[torch.Tensor]:
        """Clean predictions ``[L, D]`` of plans ``(x [L, D], t [L], context [d_c])``, in one network call.

        Clean tokens (``t == 0``) are returned as they are; one network row per plan.

        Examples:
            >>> import torch
            >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
            >>> sampler = PartialDenoise(lambda x, t, c: torch.zeros_like(x))
            >>> t = torch.tensor([0, 1000])
            >>> [p[:, 0].tolist() for p in sampler.predict_batch([(torch.ones(2, 1), t, torch.zeros(1))] * 2)]
            [[1.0, 3.0], [1.0, 3.0]]

        (The noisy token's estimate is clipped to ``clip_x0``.)
        """
        x = torch.stack([p[0] for p in plans])
        t = torch.stack([p[1] for p in plans])
        context = torch.stack([p[2].reshape(-1) for p in plans])
        with torch.no_grad():
            eps = self.eps_fn(x, t, context)
        x0_hat = self.schedule.predict_x0(x, t, eps, clip_x0=self.clip_x0)
        return list(torch.where((t == 0).unsqueeze(-1), x, x0_hat).unbind(0))

    def denoise_batch(self, requests: Sequence[DenoiseRequest]) -> list[PartialDenoiseOutput]:
        """Several independent problems (e.g. one per env) in one network call per denoising step.

        Each request is what :meth:`forward` takes; its output is what :meth:`forward` returns for
        it alone: its own generator draws its noise (in the same order, of the same shapes), its own
        potential guides and refines its candidates, its ``nfe`` counts the calls it needed, and a
        request whose segments are clean drops out of the later calls. Only the network sees the
        candidates of every request at once (so a head that is not bit-for-bit batch-invariant
        may differ in the last bits from separate calls).

        Examples:
            >>> import torch
            >>> from forge_tree.modules.planning.meta_actions import MetaAction
            >>> from forge_tree.modules.planning.partial_denoise import DenoiseRequest, PartialDenoise
            >>> calls = []
            >>> sampler = PartialDenoise(lambda x, t, c: calls.append(len(x)) or torch.zeros_like(x))
            >>> x, t = torch.randn(16, 8), torch.full((16,), 1000)
            >>> outs = sampler.denoise_batch([
            ...     DenoiseRequest(x, t, torch.zeros(1), [MetaAction(0, 16, 8)] * 3, generator=torch.Generator()),
            ...     DenoiseRequest(x, t, torch.zeros(1), [MetaAction(0, 16, 16)], generator=torch.Generator()),
            ... ])
            >>> [o.nfe for o in outs], [o.plan_nfe for o in outs], calls  # the second is done after 2 calls
            ([4, 2], [12, 2], [4, 4, 3, 3])
        """
        if not requests:
            return []
        problems = [self._prepare(r) for r in requests]
        shapes = {tuple(p.x.shape[1:]) for p in problems}
        if len(shapes) > 1:
            raise ValueError(f"denoise_batch: the requests' plans must share one shape [L, D], got {sorted(shapes)}.")
        sizes = [p.x.shape[0] for p in problems]
        bounds = [0]
        for size in sizes:
            bounds.append(bounds[-1] + size)
        if len(problems) == 1:
            (problem,) = problems
            x, t, context, actions, prefix_len = problem[:5]
        else:
            x = torch.cat([p.x for p in problems])
            t = torch.cat([p.t for p in problems])
            context = torch.cat([p.context for p in problems])
            actions = MetaActionBatch(*(torch.cat(fields) for fields in zip(*(p.actions for p in problems))))
            prefix_len = torch.cat([
                torch.as_tensor(p.prefix_len, device=x.device).reshape(-1).expand(size)
                for p, size in zip(problems, sizes)
            ])
        horizon = x.shape[1]
        segment = segment_mask(actions.start, actions.length, horizon, prefix_len=prefix_len)
        stochastic = self.update == "renoise" or self.eta > 0
        guided = [p.potential_fn is not None and bool((p.actions.guidance != 0).any()) for p in problems]
        groups = [_temperature_groups(p.actions.temperature) if stochastic else [(1.0, None)] for p in problems]
        slices = [slice(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:])]

        steps = torch.zeros(x.shape[0], dtype=torch.int64, device=x.device)
        nfe = [0] * len(problems)
        live = list(range(len(problems)))  # the problems still denoising (all, on the first call)
        x0_hat = None
        while True:
            t_to = self.segment_levels(t, segment, actions)
            moving = t_to != t
            active = moving.any(-1)
            if len(problems) == 1:
                moves = [bool(active.any())]
            else:
                moves = torch.stack([active[s].any() for s in slices]).tolist()
            if x0_hat is not None:
                live = [i for i in live if moves[i]]
                if not live:
                    break
            rows = None
            if len(live) < len(problems):
                rows = torch.cat([torch.arange(bounds[i], bounds[i + 1], device=x.device) for i in live])
            with torch.no_grad():
                eps_all = self.eps_fn(x, t, context) if rows is None else self.eps_fn(x[rows], t[rows], context[rows])
            for i in live:
                nfe[i] += 1
            x_in = x if rows is None else x[rows]
            t_in = t if rows is None else t[rows]
            x0_pred = self.schedule.predict_x0(x_in, t_in, eps_all, clip_x0=self.clip_x0)
            if x0_hat is None:
                x0_hat = x0_pred
            elif rows is None:
                x0_hat = torch.where(active.view(-1, 1, 1), x0_pred, x0_hat)
            else:
                x0_hat = x0_hat.index_copy(0, rows, torch.where(active[rows].view(-1, 1, 1), x0_pred, x0_hat[rows]))
            stepping = [i for i in live if moves[i]]
            if not stepping:
                break
            offsets, at = {}, 0
            for i in live:
                offsets[i] = slice(at, at + sizes[i])
                at += sizes[i]
            x_new = x if len(problems) == 1 else x.clone()
            for i in stepping:
                here, mine = slices[i], offsets[i]
                x_i, t_i, eps = x[here], t[here], eps_all[mine]
                if guided[i]:
                    eps = eps + self.guidance_eps(x_i, t_i, eps, problems[i].actions.guidance, problems[i].potential_fn)
                stepped = self._grouped_step(x_i, eps, t_i, t_to[here], groups[i], problems[i].generator)
                if len(problems) == 1:
                    x_new = stepped
                else:
                    x_new[here] = stepped
            x = torch.where(moving.unsqueeze(-1), x_new, x)
            t = t_to
            steps += active.to(steps.dtype)
        if self.refine_steps:
            for i, problem in enumerate(problems):
                if guided[i]:
                    here = slices[i]
                    clean = segment[here] & (t[here] == 0)
                    refined = self.refine(x[here], clean, problem.actions.guidance, problem.potential_fn)
                    x = refined if len(problems) == 1 else torch.cat([x[: here.start], refined, x[here.stop :]])
        x0_hat = torch.where((t == 0).unsqueeze(-1), x, x0_hat)
        return [
            PartialDenoiseOutput(
                x=x[s], t=t[s], x0_hat=x0_hat[s], nfe=nfe[i], steps=steps[s], plan_nfe=nfe[i] * sizes[i]
            )
            for i, s in enumerate(slices)
        ]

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
