"""What a replan optimizes: return, guidance potential, prior and fast reward, on normalized plans.

The planner (:class:`~forge_tree.modules.planning.mctd.MCTDPlanner`) sees normalized tokens; everything
geometric here de-normalizes them first. Two sets:

- :func:`scene_graph_objectives`: a :class:`~forge_tree.modules.scene.scorer.PlanScorer`'s return
  ``R`` (or another scorer's: the ranker) and potential ``U`` for guidance against the scene graph, a
  prior ``psi`` (segments whose last token is near a predicted stage boundary, TCP progress towards
  unmet relations) and a fast reward ``r_fast = psi -`` straight-line collision proxy;
- :func:`smoothness_objectives`: no scene, uniform prior, a return of plan smoothness and a
  likelihood proxy only (the "no scene graph" ablation);
- :func:`plan_value_return`: a return learned from play-outs,
  :class:`~forge_tree.modules.planning.plan_value.PlanValue`'s ``Q(context, plan)``, which replaces
  either set's ``R`` where a policy ranks by it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, NamedTuple, Sequence

import torch

from forge_tree.modules.planning.meta_actions import MetaAction

if TYPE_CHECKING:
    from forge_tree.modules.planning.mctd import ActionScoreFn, PlanState, RewardFn
    from forge_tree.modules.planning.partial_denoise import PotentialFn
    from forge_tree.modules.planning.plan_value import PlanValue
    from forge_tree.modules.scene.graph import SceneGraph
    from forge_tree.modules.scene.scorer import PlanScorer

__all__ = [
    "ObjectiveWeights",
    "PlanObjectives",
    "joint_roughness",
    "plan_value_return",
    "scene_graph_objectives",
    "smoothness_objectives",
]

Denormalize = Callable[[torch.Tensor], torch.Tensor]
BoundaryFn = Callable[[torch.Tensor], Sequence[int]]


@dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of the prior, fast reward and the scene-free return.

    Attributes:
        boundary_scale: tokens over which the prior's boundary term drops by 1.
        progress: prior weight of relation progress (per metre).
        collision: fast-reward weight of the straight-line collision proxy.
        smoothness: scene-free return weight of the joint roughness (rad^2).
        likelihood: scene-free return weight of ``mean(x0^2) / 2`` on normalized tokens.

    Examples:
        >>> from forge_tree.modules.planning.objectives import ObjectiveWeights
        >>> ObjectiveWeights(progress=5.0).boundary_scale
        4.0
    """

    boundary_scale: float = 4.0
    progress: float = 10.0
    collision: float = 10.0
    smoothness: float = 1.0
    likelihood: float = 0.1


class PlanObjectives(NamedTuple):
    """The callables one replan hands to the planner (``None``: not used).

    Attributes:
        reward_fn: ``R(x0_hat [B, L, D]) -> [B]`` (or ``(R, breakdown)``), higher is better.
        potential_fn: differentiable ``U(x0_hat [B, L, D]) -> [B]`` for guidance.
        prior_fn: ``psi(state, actions) -> [A]``.
        fast_reward_fn: ``r_fast(state, actions) -> [A]``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.objectives import smoothness_objectives
        >>> objectives = smoothness_objectives(lambda z: z)
        >>> objectives.reward_fn(torch.zeros(2, 16, 8)).tolist(), objectives.prior_fn is None
        ([-0.0, -0.0], True)
    """

    reward_fn: RewardFn
    potential_fn: PotentialFn | None = None
    prior_fn: ActionScoreFn | None = None
    fast_reward_fn: ActionScoreFn | None = None


def joint_roughness(joints: torch.Tensor) -> torch.Tensor:
    """Mean squared second difference of the arm joints over interior tokens, ``[..., L, 8] -> [...]``."""
    arm = joints[..., :7]
    if arm.shape[-2] < 3:
        return arm.new_zeros(arm.shape[:-2])
    return (arm[..., 2:, :] - 2 * arm[..., 1:-1, :] + arm[..., :-2, :]).square().sum(-1).mean(-1)


def smoothness_objectives(
    denormalize: Denormalize, *, weights: ObjectiveWeights | None = None
) -> PlanObjectives:
    """Scene-free objectives: ``R = -(w_s roughness(joints) + w_l mean(x0^2) / 2)``, uniform prior."""
    weights = weights or ObjectiveWeights()

    def reward_fn(x0_hat: torch.Tensor) -> torch.Tensor:
        roughness = joint_roughness(denormalize(x0_hat))
        likelihood = 0.5 * x0_hat.square().mean((-1, -2))
        return -(weights.smoothness * roughness + weights.likelihood * likelihood)

    return PlanObjectives(reward_fn=reward_fn)


def plan_value_return(value: PlanValue, context: torch.Tensor) -> RewardFn:
    """``R(x0_hat [B, L, D]) = Q(context, x0_hat)``: the logits of success a fitted plan value gives the plans.

    One replan's ``context [d_c]`` (or ``[1, d_c]``) scores every candidate; the plans are the
    normalized tokens the value was fitted on. No gradient is taken (a return ranks, it does not
    guide); the returns are float64, as the other returns.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_value import PlanValue
        >>> reward_fn = plan_value_return(PlanValue(3, 4, 2), torch.zeros(3))
        >>> reward_fn(torch.zeros(5, 4, 2)).dtype, reward_fn(torch.zeros(5, 4, 2)).shape
        (torch.float64, torch.Size([5]))
    """
    parameter = next(value.parameters())
    context = context.reshape(1, -1).to(parameter)

    def reward_fn(x0_hat: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return value(context, x0_hat.to(parameter)).double()

    return reward_fn


def _boundary_distance(
    last: torch.Tensor, start: torch.Tensor, boundaries: Sequence[int], horizon: int
) -> torch.Tensor:
    """Per action, tokens from its last token to the nearest boundary at or after its start."""
    ahead = torch.tensor(list(boundaries) + [horizon - 1], dtype=torch.float64)
    distance = (last.unsqueeze(-1).to(torch.float64) - ahead).abs()
    reachable = ahead >= start.unsqueeze(-1)
    return torch.where(reachable, distance, torch.full_like(distance, float("inf"))).amin(-1)


class _SegmentScorer:
    """``psi`` and ``r_fast`` of segment edits from a node's decoded plan (cached per node)."""

    def __init__(
        self,
        graph: SceneGraph,
        scorer: PlanScorer,
        denormalize: Denormalize,
        boundaries_fn: BoundaryFn,
        weights: ObjectiveWeights,
    ) -> None:
        self.graph, self.scorer, self.weights = graph, scorer, weights
        self.denormalize, self.boundaries_fn = denormalize, boundaries_fn
        self._plan: torch.Tensor | None = None  # a strong reference, so identity stays meaningful
        self._actions: tuple[MetaAction, ...] = ()
        self._value: tuple[torch.Tensor, torch.Tensor] | None = None

    def __call__(self, state: PlanState, actions: Sequence[MetaAction]) -> tuple[torch.Tensor, torch.Tensor]:
        # the planner asks for the prior and the fast reward of the same node back to back
        if state.x0_hat is self._plan and tuple(actions) == self._actions and self._value is not None:
            return self._value
        x0_hat = state.x0_hat
        horizon = x0_hat.shape[-2]
        tcp = self.scorer.kinematics.tcp_position(self.denormalize(x0_hat))  # [L, 3]
        start = torch.tensor([a.start for a in actions], device=tcp.device)
        last = torch.tensor([min(a.end, horizon) - 1 for a in actions], device=tcp.device)
        here = self.graph.gripper["position"].to(tcp).expand(len(actions), 3)
        tcp_from = torch.where((start > 0).unsqueeze(-1), tcp[(start - 1).clamp_min(0)], here)
        tcp_to = tcp[last]
        distance = _boundary_distance(last.cpu(), start.cpu(), self.boundaries_fn(x0_hat), horizon)
        progress = self.scorer.relation_progress(self.graph, tcp_from, tcp_to).to("cpu", torch.float64)
        collision = self.scorer.straight_line_collision(self.graph, tcp_from, tcp_to).to("cpu", torch.float64)
        psi = -distance / self.weights.boundary_scale + self.weights.progress * progress
        self._plan, self._actions = x0_hat, tuple(actions)
        self._value = (psi, psi - self.weights.collision * collision)
        return self._value


def scene_graph_objectives(
    graph: SceneGraph,
    scorer: PlanScorer,
    denormalize: Denormalize,
    boundaries_fn: BoundaryFn,
    *,
    weights: ObjectiveWeights | None = None,
    breakdown: bool = False,
    ranker: PlanScorer | None = None,
) -> PlanObjectives:
    """Objectives from a scene graph: ``R``, ``U``, boundary/progress prior, collision-aware fast reward.

    Args:
        graph (SceneGraph): the current scene with its goal relations.
        scorer (PlanScorer): its potential ``U`` guides and refines the plans, its return ranks them
            (unless ``ranker`` is given), its tolerances and collision geometry give the prior.
        denormalize (callable): normalized tokens -> joint targets (``action_normalizer.denormalize``).
        boundaries_fn (callable): ``x0_hat [L, D] -> stage-boundary token indices``.

    Keyword Args:
        weights (ObjectiveWeights, optional): prior and fast-reward weights.
        breakdown (bool, optional): return ``(R, score_terms)`` for decision traces. Defaults to ``False``.
        ranker (PlanScorer, optional): another scorer over the same graph whose return ranks the
            plans (``R``) while ``scorer`` guides them. ``None``: ``scorer``. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.planning.objectives import scene_graph_objectives
        >>> from forge_tree.modules.scene.graph import Relation, SceneGraph
        >>> from forge_tree.modules.scene.scorer import PlanScorer
        >>> cube = TensorDict(position=torch.tensor([0.1, 0.0, 0.02]),
        ...     orientation=torch.tensor([1.0, 0, 0, 0]), half_size=torch.full((3,), 0.02))
        >>> scene = TensorDict(cube=cube, tcp_position=torch.tensor([0.0, 0.0, 0.2]),
        ...     tcp_orientation=torch.tensor([0.0, 1, 0, 0]), gripper_opening=torch.tensor([0.08]))
        >>> graph = SceneGraph.from_scene(scene, [Relation("grasped", "cube")])
        >>> objectives = scene_graph_objectives(graph, PlanScorer(), lambda z: z, lambda x0: [7])
        >>> objectives.reward_fn(torch.zeros(3, 16, 8)).shape
        torch.Size([3])
    """
    weights = weights or ObjectiveWeights()
    heuristics = _SegmentScorer(graph, scorer, denormalize, boundaries_fn, weights)
    ranking = scorer if ranker is None else ranker

    def reward_fn(x0_hat: torch.Tensor):
        joints = denormalize(x0_hat)
        ret = ranking.plan_return(graph, joints)
        return (ret, ranking.score_terms(graph, joints)) if breakdown else ret

    return PlanObjectives(
        reward_fn=reward_fn,
        potential_fn=lambda x0_hat: scorer.potential(graph, denormalize(x0_hat)),
        prior_fn=lambda state, actions: heuristics(state, actions)[0],
        fast_reward_fn=lambda state, actions: heuristics(state, actions)[1],
    )
