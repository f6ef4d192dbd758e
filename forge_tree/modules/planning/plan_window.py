"""One env's receding-horizon plan window: fresh start, shift with warm start, predicted stage boundaries."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from forge_tree.modules.diffusion.schedules import CosineSchedule

__all__ = ["PlanWindow", "fresh_window", "offset_window", "predicted_boundaries", "shift_window"]


@dataclass
class PlanWindow:
    """The plan of one env: ``L`` normalized tokens at per-token levels, token 0 = the replan step.

    Attributes:
        x (torch.Tensor): tokens ``[L, D]`` (normalized).
        t (torch.Tensor): levels ``[L]`` (int64, 0 = clean).
        x0_hat (torch.Tensor or None): the latest clean prediction ``[L, D]``; ``None`` when the
            window changed since the last network call (it is then predicted again).
        pointer (int): tokens executed since the window was planned.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import PlanWindow
        >>> window = PlanWindow(torch.zeros(16, 8), torch.zeros(16, dtype=torch.long))
        >>> window.committed_clean(8), window.horizon
        (True, 16)
    """

    x: torch.Tensor
    t: torch.Tensor
    x0_hat: torch.Tensor | None = None
    pointer: int = 0

    @property
    def horizon(self) -> int:
        return int(self.t.shape[0])

    def committed_clean(self, n_exec: int) -> bool:
        """True when the first ``n_exec`` tokens (those to execute) are clean."""
        return not bool((self.t[:n_exec] > 0).any())

    def clean_estimate(self) -> torch.Tensor:
        """Clean tokens where ``t == 0``, the clean prediction elsewhere (the tokens where none exists)."""
        if self.x0_hat is None:
            return self.x
        return torch.where((self.t == 0).unsqueeze(-1), self.x, self.x0_hat)


def fresh_window(
    horizon: int,
    action_dim: int,
    num_timesteps: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> PlanWindow:
    """An episode-start window: every token ``N(0, I)`` at level ``T``.

    Examples:
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> window = fresh_window(64, 8, 1000)
        >>> window.x.shape, int(window.t.min())
        (torch.Size([64, 8]), 1000)
    """
    x = torch.randn(horizon, action_dim, generator=generator, device=device, dtype=dtype)
    t = torch.full((horizon,), num_timesteps, dtype=torch.int64, device=device)
    return PlanWindow(x, t)


def shift_window(
    window: PlanWindow,
    n_exec: int,
    schedule: CosineSchedule,
    *,
    level: int,
    generator: torch.Generator | None = None,
) -> PlanWindow:
    """The next window after ``n_exec`` executed tokens, warm-started from ``window``.

    Token ``i`` of the new window is token ``n_exec + i`` of the old one for ``i < L - n_exec``:
    its clean estimate (:meth:`PlanWindow.clean_estimate`) re-noised to ``level`` with
    ``schedule.q_sample``; a token whose old level is above ``level`` keeps its ``x`` and ``t``
    (re-noising a cruder estimate to a lower level would invent information). The last ``n_exec``
    tokens are fresh ``N(0, I)`` at level ``T``. ``level = 0`` carries the old clean estimates
    over unchanged.

    Args:
        window (PlanWindow): the executed window.
        n_exec (int): tokens executed from it.
        schedule (CosineSchedule): noise schedule (``T`` and ``q_sample``).

    Keyword Args:
        level (int): warm-start level in ``[0, T]``.
        generator (torch.Generator, optional): source of the noise.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import PlanWindow, shift_window
        >>> from forge_tree.modules.diffusion.schedules import CosineSchedule
        >>> old = PlanWindow(torch.ones(16, 8), torch.zeros(16, dtype=torch.long))
        >>> new = shift_window(old, 4, CosineSchedule(), level=600)
        >>> new.t.tolist() == [600] * 12 + [1000] * 4
        True
    """
    horizon = window.horizon
    if not 0 < n_exec <= horizon:
        raise ValueError(f"n_exec must lie in [1, {horizon}], got {n_exec}.")
    if not 0 <= level <= schedule.num_timesteps:
        raise ValueError(f"warm-start level must lie in [0, {schedule.num_timesteps}], got {level}.")
    x, t = window.x, window.t
    noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    kept = horizon - n_exec
    source = window.clean_estimate()[n_exec:]
    old_x, old_t = x[n_exec:], t[n_exec:]
    warm_t = torch.full_like(old_t, level)
    warm_x = schedule.q_sample(source, warm_t, noise[:kept]) if level > 0 else source
    keep = (old_t > level).unsqueeze(-1)
    new_x = torch.cat([torch.where(keep, old_x, warm_x), noise[kept:]])
    new_t = torch.cat([torch.maximum(old_t, warm_t), torch.full_like(t[kept:], schedule.num_timesteps)])
    return PlanWindow(new_x, new_t)


def offset_window(window: PlanWindow, offset: torch.Tensor, schedule: CosineSchedule) -> PlanWindow:
    """The same plan with every clean token moved by ``offset [D]`` (normalized units).

    Used when relative tokens change their reference (the joint positions they are relative to):
    a token at level ``t`` is ``sqrt(abar_t) x0 + sqrt(1 - abar_t) eps``, so moving ``x0`` by
    ``offset`` moves it by ``sqrt(abar_t) * offset``, and its noise is left as it was. Clean
    tokens (and ``x0_hat``) move by ``offset`` exactly.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import PlanWindow, offset_window
        >>> from forge_tree.modules.diffusion.schedules import CosineSchedule
        >>> window = PlanWindow(torch.zeros(4, 2), torch.tensor([0, 0, 500, 1000]))
        >>> moved = offset_window(window, torch.tensor([1.0, -1.0]), CosineSchedule())
        >>> moved.x[:2].tolist(), bool(moved.x[3].abs().max() < 0.05)
        ([[1.0, -1.0], [1.0, -1.0]], True)
    """
    offset = torch.as_tensor(offset, dtype=window.x.dtype, device=window.x.device)
    x = window.x + schedule.abar(window.t, window.x).sqrt() * offset
    x0_hat = None if window.x0_hat is None else window.x0_hat + offset
    return PlanWindow(x, window.t.clone(), x0_hat, window.pointer)


def predicted_boundaries(gripper: torch.Tensor, *, threshold: float = 0.0) -> list[int]:
    """Stage boundaries of a decoded plan: the last token before each gripper open/close switch.

    A token's gripper is closed when its de-normalized target is below ``threshold`` (the env's
    ``pd_joint_pos`` gripper action: -1 closed, 1 open). Boundaries follow the ``stage_end``
    convention (the last token of a stage): a switch between tokens ``i`` and ``i + 1`` gives
    boundary ``i``. A switch before token 0 ends a stage outside the window and gives none.

    Args:
        gripper (torch.Tensor): de-normalized gripper targets ``[L]``.

    Keyword Args:
        threshold (float, optional): closed below this. Defaults to ``0.0``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import predicted_boundaries
        >>> predicted_boundaries(torch.tensor([1.0, 1.0, -1.0, -1.0, 1.0]))
        [1, 3]
    """
    closed = gripper < threshold
    switch = closed[1:] != closed[:-1]
    return switch.nonzero().flatten().tolist()
