"""The option groups of :class:`~forge_tree.modules.policy.policy.ForgeTreePolicy`, as frozen dataclasses.

Three groups, one concern each: :class:`ExecutionOptions` (the receding horizon), :class:`SamplingOptions`
(how plans are denoised) and :class:`SearchOptions` (MCTD's budget, grid and heuristics, and the N of
its equal-compute baselines best-of-N and random-of-N). Their
defaults are the settings measured best on this project's tasks (``docs/results.md``); the
evaluation recipe takes them from here (``recipes/evaluate.py``), and each task's file under
``recipes/config/task/`` changes only what that task chose differently.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionSpace
from forge_tree.modules.planning.objectives import ObjectiveWeights

__all__ = ["ExecutionOptions", "SamplingOptions", "SearchOptions", "WHOLE_WINDOW_GRID"]

# Whole-window edits from the plan's frontier: the full-sequence heads the tasks plan with never saw a
# window part clean and part noisy, and segment-wise sampling cost them success (docs/results.md).
WHOLE_WINDOW_GRID: dict[str, Any] = {
    "lengths": (64,),
    "start_window": 0,
    "strides": (4,),
    "guidance": (0.0, 1.0),
    "temperatures": (1.0, 0.75, 0.5, 0.25),
}


@dataclass(frozen=True)
class ExecutionOptions:
    """The receding horizon: how much of each plan runs before the next replan, and what it starts from.

    Attributes:
        n_exec: tokens executed between replans (execution rules may run a plan longer). 32 beat 8
            and 16 on StackCube's tuning seeds.
        horizon: plan window length ``L``; ``None``: the head's ``horizon``.
        warm_start_level: the level the kept tokens of the last plan are re-noised to at a replan
            (``T``: a fresh window). On PickCube's tuning seeds a whole-window MCTD sample succeeded
            8 of 20 times from fresh windows, 2 of 20 warm-started at 600.

    Examples:
        >>> ExecutionOptions(n_exec=8).warm_start_level
        1000
    """

    n_exec: int = 32
    horizon: int | None = None
    warm_start_level: int = 1000

    def __post_init__(self) -> None:
        if int(self.n_exec) < 1:
            raise ValueError(f"n_exec must be >= 1 token, got {self.n_exec}.")
        if self.horizon is not None and int(self.horizon) < 1:
            raise ValueError(f"horizon must be >= 1 token, got {self.horizon}.")
        if int(self.warm_start_level) < 0:
            raise ValueError(f"warm_start_level must be >= 0, got {self.warm_start_level}.")


@dataclass(frozen=True)
class SamplingOptions:
    """How plans are denoised: the DDIM grid, its noise, and the refinement of guided plans.

    Attributes:
        num_inference_steps: the base denoising grid.
        stride: grid jump of the Diffusion Policy's sampler, of ``"df"`` and of the greedy completion
            after a search (MCTD's strides are its grid's).
        eta: DDIM stochasticity of every planner (1: as stochastic as DDPM). The Diffusion Policy at
            eta 1 solved 31 of 100 StackCube episodes, 17 at eta 0.
        refine_steps: gradient steps on the potential of each guided plan segment after its last
            denoising step, each moving the largest token entry by ``refine_rate`` times the guidance
            weight (:class:`~forge_tree.modules.planning.partial_denoise.PartialDenoise`'s
            ``"normalized"`` refinement); ``0``: none.
        refine_rate: their step, in standardized token units.
        guidance: ``"df"``'s guidance weight (needs a scorer).
        temperature: scale of the stochastic term of ``"df"`` and of the completion.
        segment_lengths: ``(min, max)`` segment of ``"df"`` and of the completion.
        boundary_level: ``"df"``'s coarse pass: the window is first denoised to this level and its stage
            boundaries read there (:class:`~forge_tree.modules.planning.replanners.StageReplanner`);
            ``None``: from the clean prediction at the window's own levels, which at ``T`` is noise. On StackCube's stage-aligned ``pd_ee_delta_pos`` head 250 took ``"df"``
            from 0 to 76 of 100 episodes (docs/results.md).

    Examples:
        >>> SamplingOptions(refine_steps=15).refine_rate
        0.02
    """

    num_inference_steps: int = 32
    stride: int = 4
    eta: float = 1.0
    refine_steps: int = 0
    refine_rate: float = 0.02
    guidance: float = 0.0
    temperature: float = 1.0
    segment_lengths: tuple[int, int] = (8, 16)
    boundary_level: int | None = 250

    def __post_init__(self) -> None:
        if int(self.refine_steps) < 0:
            raise ValueError(f"refine_steps must be >= 0, got {self.refine_steps}.")


@dataclass(frozen=True)
class SearchOptions:
    """MCTD: the budget, the meta-action grid and the heuristics that order its children; best-of-N's N.

    Attributes:
        num_simulations: the budget, simulations per decision (``>= 1``).
        meta_actions: the grid: a :class:`~forge_tree.modules.planning.meta_actions.MetaActionSpace`,
            a mapping of its keyword arguments (what a config gives) or a fixed sequence of
            :class:`~forge_tree.modules.planning.meta_actions.MetaAction`. Defaults to
            :data:`WHOLE_WINDOW_GRID`. Without a scorer there is no potential to guide with: every
            guidance weight of a grid is then 0 (as many children, none guided).
        max_children: children kept per expansion (by ``r_fast``).
        c_puct: P-UCT exploration constant.
        max_time_s: wall-clock cap per search (results then depend on timing).
        max_decisions: searches per replan; ``None``: until the executed tokens are clean.
        heuristics: weights of the prior, the fast reward and the scene-free return
            (:class:`~forge_tree.modules.planning.objectives.ObjectiveWeights`).
        candidates: ``N`` of ``"best_of_n"`` and ``"random_of_n"`` (MCTD ignores it); ``None``: the N
            whose plan evaluations match one MCTD decision of this grid
            (:func:`~forge_tree.modules.policy.planners.matched_candidates`: 8 for the defaults).

    Examples:
        >>> SearchOptions(num_simulations=4).max_children
        8
    """

    num_simulations: int = 16
    meta_actions: MetaActionSpace | Mapping[str, Any] | Sequence[MetaAction] | None = field(
        default_factory=lambda: dict(WHOLE_WINDOW_GRID)
    )
    max_children: int | None = 8
    c_puct: float = 1.0
    max_time_s: float | None = None
    max_decisions: int | None = None
    heuristics: ObjectiveWeights = field(default_factory=ObjectiveWeights)
    candidates: int | None = None

    def __post_init__(self) -> None:
        if int(self.num_simulations) < 1:
            raise ValueError(f"num_simulations (the search budget) must be >= 1, got {self.num_simulations}.")
        if self.candidates is not None and int(self.candidates) < 1:
            raise ValueError(f"candidates (best-of-N's N) must be >= 1, got {self.candidates}.")
        if isinstance(self.heuristics, Mapping):
            try:
                object.__setattr__(self, "heuristics", ObjectiveWeights(**self.heuristics))
            except TypeError as err:
                raise ValueError(f"heuristics {dict(self.heuristics)} are not ObjectiveWeights fields: {err}") from None


def options_from(cls: type, value: Any) -> Any:
    """``value`` as a ``cls`` option group: itself, ``cls()`` for ``None``, or ``cls(**mapping)``.

    Examples:
        >>> options_from(ExecutionOptions, {"n_exec": 8}).n_exec
        8
    """
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        values = dict(value)
        if "segment_lengths" in values and values["segment_lengths"] is not None:
            values["segment_lengths"] = tuple(values["segment_lengths"])
        try:
            return cls(**values)
        except TypeError as err:
            raise ValueError(f"{dict(value)} are not {cls.__name__} options: {err}") from None
    raise TypeError(f"expected {cls.__name__}, a mapping of its fields or None, got {type(value).__name__}")
