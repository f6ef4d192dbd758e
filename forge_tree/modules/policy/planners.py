"""The policy's planners by name: which replanning strategy a :class:`ForgeTreePolicy` plans with."""
from __future__ import annotations

from typing import Any, Callable, Mapping

import torch

from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaActionSpace
from forge_tree.modules.planning.partial_denoise import PartialDenoise
from forge_tree.modules.planning.replanners import FullSequenceReplanner, SearchReplanner, StageReplanner
from forge_tree.modules.policy.options import SamplingOptions, SearchOptions

__all__ = ["PLANNERS", "Replanner", "make_replanner"]

# "diffusion_policy": a fresh window each replan, plain DDIM over the whole window, no search, no guidance;
# "df": stage-aware partial denoising along predicted stage boundaries, greedy, optional guidance;
# "mctd": DF + MCTD over segment edits (guided and ranked by a scorer; without one, the
#         "no scene graph" ablation: a uniform prior and a smoothness / likelihood return)
PLANNERS = ("diffusion_policy", "df", "mctd")

Replanner = FullSequenceReplanner | StageReplanner | SearchReplanner


def make_replanner(
    name: str,
    head: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    schedule: CosineSchedule,
    *,
    sampling: SamplingOptions,
    search: SearchOptions,
    context_dim: int | None,
    scored: bool,
) -> Replanner:
    """The replanning strategy ``name`` (one of :data:`PLANNERS`) over ``head``.

    Args:
        name: the planner.
        head: the eps-model.
        schedule: its noise schedule.

    Keyword Args:
        sampling: the denoiser's options.
        search: MCTD's options (``"mctd"`` only).
        context_dim: the context width the head expects (checked by the denoiser).
        scored: a scorer gives the planner its objectives (guidance, return, prior); without one,
            ``"mctd"`` searches scene-free (every guidance weight of its grid 0) and ``"df"`` may not
            guide.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.diffusion.schedules import CosineSchedule
        >>> zero = lambda x, t, c: torch.zeros_like(x)
        >>> search = make_replanner("mctd", zero, CosineSchedule(), sampling=SamplingOptions(), search=SearchOptions(),
        ...                         context_dim=None, scored=False)
        >>> search.planner.meta_actions.guidance, search.uses_scene
        ((0.0, 0.0), False)
    """
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {list(PLANNERS)} (or pass a replanner).")

    def denoiser(**refine: Any) -> PartialDenoise:
        return PartialDenoise(
            head, schedule, num_inference_steps=sampling.num_inference_steps, eta=sampling.eta,
            context_dim=context_dim, **refine,
        )

    if name == "diffusion_policy":
        return FullSequenceReplanner(denoiser(), stride=sampling.stride)
    if name == "df" and sampling.guidance != 0 and not scored:
        raise ValueError("planner 'df' with guidance != 0 needs a scorer for the potential.")
    guided = denoiser(refine_steps=sampling.refine_steps, refine_rate=sampling.refine_rate, refine_mode="normalized")
    if name == "df":
        return StageReplanner(
            guided, stride=sampling.stride, guidance=sampling.guidance, temperature=sampling.temperature,
            segment_lengths=tuple(sampling.segment_lengths),
        )
    planner = MCTDPlanner(
        guided, meta_actions=_grid(search.meta_actions, scored), num_simulations=search.num_simulations,
        max_children=search.max_children, c_puct=search.c_puct, max_time_s=search.max_time_s,
    )
    completion = StageReplanner(
        guided, stride=sampling.stride, temperature=sampling.temperature, segment_lengths=tuple(sampling.segment_lengths)
    )
    return SearchReplanner(planner, completion, max_decisions=search.max_decisions, uses_scene=scored)


def _grid(meta_actions: Any, scored: bool) -> Any:
    """The search's grid; without a scorer, every guidance weight 0 (as many children, none guided)."""
    if meta_actions is None:
        meta_actions = MetaActionSpace()
    if isinstance(meta_actions, Mapping):
        grid = dict(meta_actions)
        if not scored and "guidance" in grid:
            grid["guidance"] = [0.0] * len(grid["guidance"])
        try:
            meta_actions = MetaActionSpace(**grid)
        except TypeError as err:
            raise ValueError(f"meta_actions {grid} are not MetaActionSpace options: {err}") from None
        if not scored and "guidance" not in grid:
            meta_actions = _unguided(meta_actions)
        return meta_actions
    if isinstance(meta_actions, MetaActionSpace):
        return meta_actions if scored else _unguided(meta_actions)
    actions = list(meta_actions)
    if not scored and any(a.guidance != 0 for a in actions):
        raise ValueError("a search without a scorer has no potential to guide with; give meta-actions of guidance 0.")
    return actions


def _unguided(space: MetaActionSpace) -> MetaActionSpace:
    return MetaActionSpace(
        lengths=space.lengths, strides=space.strides, guidance=[0.0] * len(space.guidance),
        temperatures=space.temperatures, start_window=space.start_window, start_step=space.start_step,
        include_frontier=space.include_frontier,
    )
