"""How one env's plan window is re-planned: the policy's planners.

Every strategy takes the window at a replan (token 0 = the current step) and returns it with the
first ``n_exec`` tokens (those the policy executes next) clean:

- :class:`FullSequenceReplanner` (``"diffusion_policy"``): a fresh window, DDIM over all tokens
  from ``T`` to 0 at its sampler's ``eta``; no search, no guidance;
- :class:`StageReplanner` (``"df"``): Diffusion-Forcing partial denoising, one segment at a time
  from the first noisy token to the next predicted stage boundary; greedy, one candidate,
  optional guidance;
- :class:`SearchReplanner` (``"mctd"``, with a scorer or without one): MCTD decisions (each commits
  the best root child of one search) until the executed tokens are clean.
"""
from __future__ import annotations

import logging
from typing import Callable, NamedTuple, Sequence

import torch
from torch import nn

from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaAction, next_boundary, plan_frontier
from forge_tree.modules.planning.objectives import PlanObjectives
from forge_tree.modules.planning.plan_window import PlanWindow
from forge_tree.modules.planning.partial_denoise import PartialDenoise

__all__ = [
    "FullSequenceReplanner",
    "ReplanResult",
    "SearchReplanner",
    "StageReplanner",
    "predict_clean",
]

logger = logging.getLogger(__name__)

BoundaryFn = Callable[[torch.Tensor], Sequence[int]]


class ReplanResult(NamedTuple):
    """Outcome of one replan of one env.

    Attributes:
        window (PlanWindow): the new window, first ``n_exec`` tokens clean, ``pointer == 0``.
        nfe (int): network evaluations spent (each may batch many candidates).
        decisions (int): segment edits committed.
        fallback (bool): the planner found no candidate and the current plan was kept.
        trace (list of dict): one entry per decision (filled when asked for).

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import PlanWindow
        >>> from forge_tree.modules.planning.replanners import ReplanResult
        >>> window = PlanWindow(torch.zeros(8, 8), torch.zeros(8, dtype=torch.long))
        >>> ReplanResult(window, nfe=4, decisions=1, fallback=False, trace=[]).nfe
        4
    """

    window: PlanWindow
    nfe: int
    decisions: int
    fallback: bool
    trace: list[dict]


def predict_clean(denoiser: PartialDenoise, window: PlanWindow, context: torch.Tensor) -> torch.Tensor:
    """One network evaluation: the window's clean prediction ``[L, D]`` (clean tokens kept)."""
    with torch.no_grad():
        eps = denoiser.eps_fn(window.x.unsqueeze(0), window.t.unsqueeze(0), context.unsqueeze(0))[0]
    x0_hat = denoiser.schedule.predict_x0(window.x, window.t, eps, clip_x0=denoiser.clip_x0)
    return torch.where((window.t == 0).unsqueeze(-1), window.x, x0_hat)


class FullSequenceReplanner(nn.Module):
    """Diffusion Policy: every replan samples a fresh window with DDIM from ``T`` to 0.

    Spends ``ceil(num_inference_steps / stride)`` network evaluations per replan. With the
    denoiser's ``eta == 0`` (the usual baseline) the sample is a deterministic function of the
    initial noise; ``eta > 0`` draws fresh noise at every step, as DF and MCTD's sampler does.

    Args:
        denoiser (PartialDenoise): the sampler (any ``eta``).

    Keyword Args:
        stride (int, optional): jump on the denoising grid. Defaults to ``1``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import FullSequenceReplanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), num_inference_steps=8, eta=0.0)
        >>> out = FullSequenceReplanner(denoiser).replan(fresh_window(16, 8, 1000), torch.zeros(1), n_exec=4)
        >>> out.nfe, out.window.committed_clean(16)
        (8, True)
    """

    warm_start = False
    uses_scene = False

    def __init__(self, denoiser: PartialDenoise, *, stride: int = 1) -> None:
        super().__init__()
        self.denoiser = denoiser
        self.stride = int(stride)

    def replan(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> ReplanResult:
        action = MetaAction(0, window.horizon, self.stride)
        out = self.denoiser(window.x, window.t, context, [action], generator=generator)
        planned = PlanWindow(out.x[0], out.t[0], out.x0_hat[0])
        entries = [{**action.as_dict(), "nfe": out.nfe}] if trace else []
        return ReplanResult(planned, out.nfe, 1, False, entries)


class StageReplanner(nn.Module):
    """Diffusion Forcing without search: denoise segment by segment along predicted stage boundaries.

    Each decision denoises ``[f, b + 1)`` from its levels to 0, ``f`` the first noisy token and
    ``b`` the next predicted stage boundary (see
    :func:`~forge_tree.modules.planning.plan_window.predicted_boundaries`) of the latest clean prediction,
    the length clipped to ``segment_lengths``; decisions repeat until the first ``n_exec`` tokens
    are clean.

    Args:
        denoiser (PartialDenoise): the segment operator.

    Keyword Args:
        stride (int, optional): jump on the denoising grid. Defaults to ``2``.
        guidance (float, optional): guidance weight on the potential (needs one). Defaults to ``0.0``.
        temperature (float, optional): scale of the sampler's stochastic term. Defaults to ``1.0``.
        segment_lengths (tuple of int, optional): ``(min, max)`` segment length. Defaults to ``(8, 16)``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import StageReplanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), num_inference_steps=8)
        >>> replanner = StageReplanner(denoiser, stride=2, segment_lengths=(4, 4))
        >>> out = replanner.replan(fresh_window(16, 8, 1000), torch.zeros(1), boundaries_fn=lambda x0: [], n_exec=8)
        >>> out.decisions, out.nfe, out.window.t.tolist()[:9]  # 1 prediction + 2 segments x 4 steps
        (2, 9, [0, 0, 0, 0, 0, 0, 0, 0, 1000])
    """

    warm_start = True

    def __init__(
        self,
        denoiser: PartialDenoise,
        *,
        stride: int = 2,
        guidance: float = 0.0,
        temperature: float = 1.0,
        segment_lengths: tuple[int, int] = (8, 16),
    ) -> None:
        low, high = (int(v) for v in segment_lengths)
        if not 1 <= low <= high:
            raise ValueError(f"segment_lengths must be (min, max) with 1 <= min <= max, got {segment_lengths}.")
        MetaAction(0, low, stride, guidance, temperature)  # validates the values
        super().__init__()
        self.denoiser = denoiser
        self.stride = int(stride)
        self.guidance = float(guidance)
        self.temperature = float(temperature)
        self.segment_lengths = (low, high)

    @property
    def uses_scene(self) -> bool:
        return self.guidance != 0

    def segment(self, window: PlanWindow, boundaries: Sequence[int]) -> MetaAction | None:
        """The next segment edit of ``window``; ``None`` when every token is clean."""
        frontier = plan_frontier(window.t, 0)
        if frontier is None:
            return None
        low, high = self.segment_lengths
        end = next_boundary(boundaries, frontier, window.horizon) + 1
        length = min(max(end - frontier, low), high)
        return MetaAction(frontier, length, self.stride, self.guidance, self.temperature)

    def replan(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> ReplanResult:
        potential_fn = objectives.potential_fn if objectives is not None and self.guidance != 0 else None
        if self.guidance != 0 and potential_fn is None:
            raise ValueError("StageReplanner: guidance != 0 needs objectives with a potential_fn.")
        nfe, decisions, entries = 0, 0, []
        while not window.committed_clean(n_exec):
            if window.x0_hat is None:
                window = PlanWindow(window.x, window.t, predict_clean(self.denoiser, window, context))
                nfe += 1
            boundaries = list(boundaries_fn(window.x0_hat)) if boundaries_fn is not None else []
            action = self.segment(window, boundaries)
            out = self.denoiser(
                window.x, window.t, context, [action], potential_fn=potential_fn, generator=generator
            )
            window = PlanWindow(out.x[0], out.t[0], out.x0_hat[0])
            nfe += out.nfe
            decisions += 1
            if trace:
                entries.append({**action.as_dict(), "boundaries": boundaries, "nfe": out.nfe})
        return ReplanResult(window, nfe, decisions, False, entries)


class SearchReplanner(nn.Module):
    """MCTD decisions until the executed tokens are clean.

    A decision is one :meth:`MCTDPlanner.plan` search from the current window; its best root child
    becomes the window. When the planner finds no candidate (it then logs a warning and returns the
    current plan), or after ``max_decisions``, the plan is kept and the executed tokens still
    noisy are finished by the greedy ``completion`` strategy.

    Args:
        planner (MCTDPlanner): the search.
        completion (StageReplanner): finishes what the search leaves noisy in the executed tokens.

    Keyword Args:
        max_decisions (int, optional): searches per replan. Defaults to ``None`` (no cap).
        uses_scene (bool, optional): whether the objectives come from a scene graph. Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.mctd import MCTDPlanner
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.objectives import smoothness_objectives
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import SearchReplanner, StageReplanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), num_inference_steps=8)
        >>> planner = MCTDPlanner(denoiser, meta_actions=[MetaAction(0, 8, 4)], num_simulations=2)
        >>> replanner = SearchReplanner(planner, StageReplanner(denoiser), uses_scene=False)
        >>> out = replanner.replan(fresh_window(16, 8, 1000), torch.zeros(1), smoothness_objectives(lambda z: z),
        ...     n_exec=8)
        >>> out.decisions, out.fallback, out.window.committed_clean(8)
        (1, False, True)
    """

    warm_start = True

    def __init__(
        self,
        planner: MCTDPlanner,
        completion: StageReplanner,
        *,
        max_decisions: int | None = None,
        uses_scene: bool = True,
    ) -> None:
        if max_decisions is not None and max_decisions < 1:
            raise ValueError(f"max_decisions must be >= 1, got {max_decisions}.")
        super().__init__()
        self.planner = planner
        self.completion = completion
        self.max_decisions = max_decisions
        self.uses_scene = uses_scene

    def replan(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> ReplanResult:
        if objectives is None:
            raise ValueError("SearchReplanner needs objectives (at least a reward_fn).")
        boundaries = (lambda state: list(boundaries_fn(state.x0_hat))) if boundaries_fn is not None else None
        nfe, decisions, fallback, entries = 0, 0, False, []
        while not window.committed_clean(n_exec):
            if self.max_decisions is not None and decisions >= self.max_decisions:
                break
            out = self.planner.plan(
                window.x,
                window.t,
                context,
                reward_fn=objectives.reward_fn,
                boundaries=boundaries,
                fast_reward_fn=objectives.fast_reward_fn,
                prior_fn=objectives.prior_fn,
                potential_fn=objectives.potential_fn,
                x0_hat=window.x0_hat,
                generator=generator,
                trace=trace,
            )
            nfe += out.nfe
            if out.fallback:
                fallback = True
                window = PlanWindow(window.x, window.t, out.x0_hat)
                break
            window = PlanWindow(out.x, out.t, out.x0_hat)
            decisions += 1
            if trace:
                entries.append(
                    {"action": out.action.as_dict(), "return": out.ret, "nfe": out.nfe,
                     "simulations": out.num_simulations, "children": out.trace}
                )
        if not window.committed_clean(n_exec):
            if fallback:
                logger.warning(
                    "SearchReplanner: the planner found no candidate; keeping the current plan and "
                    "finishing its executed tokens greedily."
                )
            else:
                logger.debug("SearchReplanner: %d decisions (the cap); finishing executed tokens greedily.", decisions)
            done = self.completion.replan(
                window, context, objectives, boundaries_fn, n_exec=n_exec, generator=generator, trace=trace
            )
            window, nfe = done.window, nfe + done.nfe
            decisions += done.decisions
            entries += [{"completion": entry} for entry in done.trace]
        return ReplanResult(window, nfe, decisions, fallback, entries)
