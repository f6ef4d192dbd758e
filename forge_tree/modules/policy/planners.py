"""The policy's planners by name: which replanning strategy a :class:`ForgeTreePolicy` plans with."""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import torch

from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaActionSpace
from forge_tree.modules.planning.partial_denoise import PartialDenoise
from forge_tree.modules.planning.replanners import (
    BestOfNReplanner,
    FullSequenceReplanner,
    SearchReplanner,
    StageReplanner,
)
from forge_tree.modules.policy.options import SamplingOptions, SearchOptions

__all__ = ["PLANNERS", "Replanner", "make_replanner", "matched_candidates"]

# "diffusion_policy": a fresh window each replan, plain DDIM over the whole window, no search, no guidance;
# "df": stage-aware partial denoising along predicted stage boundaries, greedy, optional guidance;
# "mctd": DF + MCTD over segment edits (guided and ranked by a scorer; without one, the
#         "no scene graph" ablation: a uniform prior and a smoothness / likelihood return);
# "best_of_n": N fresh Diffusion Policy samples, the scorer's (or the ranker's) return keeps one;
# "random_of_n": the same N samples, one kept uniformly at random (reads no scene)
PLANNERS = ("diffusion_policy", "df", "mctd", "best_of_n", "random_of_n")

Replanner = FullSequenceReplanner | StageReplanner | SearchReplanner | BestOfNReplanner


def matched_candidates(sampling: SamplingOptions, search: SearchOptions, horizon: int) -> int:
    """The ``N`` at which best-of-N spends the plan evaluations of one MCTD decision of ``search``'s grid.

    MCTD counts a batched call on ``B`` plans as ``B`` plan evaluations (``plan_nfe``). From a fresh
    window, a grid whose every edit covers the whole window (the shipped
    :data:`~forge_tree.modules.policy.options.WHOLE_WINDOW_GRID`) makes every root child terminal:
    one decision, at *any* budget, is the root's expansion, ``C = min(max_children, grid size)``
    children denoised together in ``ceil(n / s)`` calls (``s`` the grid's smallest stride), plus the
    one prediction its prior reads. Best-of-N spends ``ceil(n / sampling.stride)`` calls on ``N``
    plans, so ``N = round(C * ceil(n / s) / ceil(n / sampling.stride))``: 8 for the library's
    defaults (8 children, strides 4 and 4), one plan evaluation short of MCTD's 65.

    Args:
        sampling: the denoiser's options (``num_inference_steps``, best-of-N's ``stride``).
        search: MCTD's grid and ``max_children``.
        horizon: the plan window's length.

    Raises:
        ValueError: the grid has segment edits (MCTD's compute then depends on the tree it grows):
            give ``search.candidates``.

    Examples:
        >>> matched_candidates(SamplingOptions(), SearchOptions(), 64)
        8
        >>> matched_candidates(SamplingOptions(stride=8), SearchOptions(max_children=4), 16)  # 4 x 8 / 4
        8
    """
    grid = _grid(search.meta_actions, True)
    level = torch.full((horizon,), 1, dtype=torch.int64)  # any noisy level: which edits apply
    if isinstance(grid, MetaActionSpace):
        actions = grid.candidates(level, prefix_len=0, boundaries=[])
        static = grid.start_window < grid.start_step  # no start but the frontier, whatever the boundaries
    else:
        actions = [a for a in grid if a.start < horizon]
        static = True
    if not actions or not static or any(a.start != 0 or a.end < horizon for a in actions):
        raise ValueError(
            f"MCTD's grid {search.meta_actions!r} edits segments of the window, so its compute per decision "
            "depends on the tree it grows: give search.candidates (best-of-N's N) yourself."
        )
    children = len(actions) if search.max_children is None else min(search.max_children, len(actions))
    n = sampling.num_inference_steps
    mctd_calls = max(math.ceil(n / a.stride) for a in actions)
    return max(1, round(children * mctd_calls / math.ceil(n / sampling.stride)))


def make_replanner(
    name: str,
    head: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    schedule: CosineSchedule,
    *,
    sampling: SamplingOptions,
    search: SearchOptions,
    context_dim: int | None,
    scored: bool,
    horizon: int | None = None,
    ranked: bool = False,
) -> Replanner:
    """The replanning strategy ``name`` (one of :data:`PLANNERS`) over ``head``.

    Args:
        name: the planner.
        head: the eps-model.
        schedule: its noise schedule.

    Keyword Args:
        sampling: the denoiser's options.
        search: MCTD's options (``"mctd"``; ``"best_of_n"`` and ``"random_of_n"`` read its ``candidates``,
            or match MCTD's grid, :func:`matched_candidates`).
        context_dim: the context width the head expects (checked by the denoiser).
        scored: a scorer gives the planner its objectives (guidance, return, prior); without one,
            ``"mctd"`` searches scene-free (every guidance weight of its grid 0), ``"df"`` may not
            guide and ``"best_of_n"`` has nothing to rank by.
        horizon: the plan window's length (``"best_of_n"`` / ``"random_of_n"`` with ``candidates=None``).
        ranked: a return of its own ranks the candidates (a learned plan value), so ``"best_of_n"``
            needs no scorer. Defaults to ``False``.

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
    if name in ("best_of_n", "random_of_n"):
        if name == "best_of_n" and not (scored or ranked):
            raise ValueError("planner 'best_of_n' ranks its samples by a return: give a scorer or a plan value.")
        candidates = search.candidates
        if candidates is None:
            if horizon is None:
                raise ValueError(f"planner {name!r} matches MCTD's compute on a window: give a horizon or candidates.")
            candidates = matched_candidates(sampling, search, horizon)
        return BestOfNReplanner(
            denoiser(), candidates=candidates, stride=sampling.stride,
            select="best" if name == "best_of_n" else "random",
        )
    if name == "df" and sampling.guidance != 0 and not scored:
        raise ValueError("planner 'df' with guidance != 0 needs a scorer for the potential.")
    guided = denoiser(refine_steps=sampling.refine_steps, refine_rate=sampling.refine_rate, refine_mode="normalized")
    if name == "df":
        return StageReplanner(
            guided, stride=sampling.stride, guidance=sampling.guidance, temperature=sampling.temperature,
            segment_lengths=tuple(sampling.segment_lengths), boundary_level=sampling.boundary_level,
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
