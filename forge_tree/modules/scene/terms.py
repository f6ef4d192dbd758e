"""The terms of a plan score, each written once: a name, where it enters, and its value per plan.

A :class:`~forge_tree.modules.scene.scorer.PlanScorer` weighs a list of them. Each term reads a
:class:`PlanEvaluation` (the plans' rollout against one scene graph, with the scorer's tolerances and
collision geometry) and returns one value per plan, ``[*S, *B]``. A term is a *cost* (lower is
better) unless it is a *reward*; it enters the guidance potential ``U`` (:attr:`ScoreTerm.in_potential`)
and the return ``R`` (:attr:`ScoreTerm.in_return`):

``U = sum_i w_i c_i`` over the costs in ``U``, and ``R = sum_j w_j r_j - sum_i w_i c_i`` over the
rewards and the costs in ``R``.

========================  ===========================================================  ========
term (name)               value                                                        enters
========================  ===========================================================  ========
``Satisfaction``          ``mean_r sat_r`` on the final state (1 without relations)    R, reward
``TerminalAnchor``        ``||tcp_L - g_final||^2`` (when ``final_goal`` is given)     U, R
``StageAnchor``           mean over stage ends of ``||tcp_i - G_i||^2``                U, R
``Reach``                 soft minimum over tokens of the TCP's squared distance to    U, R
                          each object an unmet relation needs moved and the plan
                          never grasps
``RelationViolation``     ``sum_r phi_r`` on the final state                           U
``Approach``              ``approach_violation`` of every ``inserted`` relation,       U, R
                          summed over the plan's tokens (a held bar that nears its
                          hole's face off the axis)
``Collision``             link capsules against object boxes and the table, plus the   U, R
                          TCP's clearance, summed over tokens
``Roughness``             second difference of the arm commands at segment             R
                          boundaries (every interior token without boundaries)
========================  ===========================================================  ========
"""
from __future__ import annotations

import math
from typing import ClassVar, Sequence

import torch
from torch import Tensor

from forge_tree.modules.scene.collision import capsule_box_penalty, capsule_table_distance, collision_penalty, safe_norm
from forge_tree.modules.scene.graph import SceneGraph, SceneState
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions
from forge_tree.modules.scene.predicates import satisfaction
from forge_tree.modules.scene.rollout import Capsules, PlanRollout, finger_gap

__all__ = [
    "Approach",
    "Collision",
    "PlanEvaluation",
    "Reach",
    "RelationViolation",
    "Roughness",
    "Satisfaction",
    "ScoreTerm",
    "StageAnchor",
    "TERMS",
    "TerminalAnchor",
    "collision_term",
]


class PlanEvaluation:
    """Plans ``[*S, *B, L, 8]`` rolled out against one scene graph: what every score term reads.

    Built by :meth:`~forge_tree.modules.scene.scorer.PlanScorer.evaluate`. The goal relations on
    the final state and the states after every token are computed once, on first use.

    Attributes:
        graph: the scene and its goal relations.
        tolerances: the relations' tolerances.
        collisions: the collision geometry.
        commands: the plans as given (the joint targets sent).
        joints: where the arm is at each token (the commands through the controller model).
        plan: the :class:`~forge_tree.modules.scene.rollout.PlanRollout` of ``joints``.
        capsules: the link capsules of ``joints``.
        boundaries, final_goal, stage_goal, stage_end: as in :meth:`PlanScorer.score_terms`.
    """

    def __init__(
        self,
        graph: SceneGraph,
        *,
        tolerances: PredicateOptions,
        collisions: CollisionOptions,
        commands: Tensor,
        joints: Tensor,
        plan: PlanRollout,
        capsules: Capsules,
        boundaries: Tensor | Sequence[int] | None = None,
        final_goal: Tensor | None = None,
        stage_goal: Tensor | None = None,
        stage_end: Tensor | None = None,
    ) -> None:
        if (stage_goal is None) != (stage_end is None):
            raise ValueError("stage anchoring needs both `stage_goal` [..., L, 3] and `stage_end` [..., L]")
        self.graph, self.tolerances, self.collisions = graph, tolerances, collisions
        self.commands, self.joints, self.plan, self.capsules = commands, joints, plan, capsules
        self.boundaries, self.final_goal, self.stage_goal, self.stage_end = boundaries, final_goal, stage_goal, stage_end
        self._final_violation: Tensor | None = None
        self._token_states: SceneState | None = None

    @property
    def final_violation(self) -> Tensor:
        """``[*S, *B, R]`` ``phi_r`` of every relation on the final state (computed once)."""
        if self._final_violation is None:
            self._final_violation = self.graph.violations(self.tolerances, self.plan.final)
        return self._final_violation

    @property
    def batch_size(self) -> torch.Size:
        """``[*S, *B]``, one entry per plan."""
        return self.plan.tcp_position.shape[:-2]

    def zeros(self) -> Tensor:
        """``[*S, *B]`` zeros in the plans' dtype and device."""
        return self.plan.tcp_position.new_zeros(self.batch_size)

    @property
    def token_states(self) -> SceneState:
        """The state after every token, ``[*S, *B, L]``, the finger gap as each token commands it."""
        if self._token_states is None:
            self._token_states = self.plan.states(finger_gap(self.joints[..., 7]))
        return self._token_states


class ScoreTerm:
    """One term of a plan score (module docstring). Subclasses set :attr:`name` and implement ``__call__``.

    Examples:
        >>> class Height(ScoreTerm):
        ...     '''The final TCP height: a cost that keeps plans low.'''
        ...     name = "height"
        ...     def __call__(self, evaluation):
        ...         return evaluation.plan.tcp_position[..., -1, 2]
        >>> Height().name, Height.in_potential, Height.reward
        ('height', True, False)
    """

    name: ClassVar[str]
    in_potential: ClassVar[bool] = True  # enters the guidance potential U
    in_return: ClassVar[bool] = True  # enters the return R
    reward: ClassVar[bool] = False  # higher is better: enters R with a plus sign (and never U)

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Satisfaction(ScoreTerm):
    """``mean_r sat_r`` on the final state, in ``(0, 1]`` (1 without relations); a reward of ``R``.

    Examples:
        >>> Satisfaction.reward, Satisfaction.in_potential
        (True, False)
    """

    name = "satisfaction"
    in_potential = False
    reward = True

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        violation = evaluation.final_violation
        if not violation.shape[-1]:
            return evaluation.plan.tcp_position.new_ones(evaluation.batch_size)
        return satisfaction(violation, evaluation.graph.gammas(evaluation.tolerances)).mean(-1)


class TerminalAnchor(ScoreTerm):
    """``||tcp_L - g_final||^2`` of the plan's last token (zero without a ``final_goal``)."""

    name = "terminal"

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        if evaluation.final_goal is None:
            return evaluation.zeros()
        return (evaluation.plan.tcp_position[..., -1, :] - evaluation.final_goal).square().sum(-1)


class StageAnchor(ScoreTerm):
    """Mean over the tokens where ``stage_end`` is True of ``||tcp_i - stage_goal_i||^2`` (zero without)."""

    name = "stage"

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        if evaluation.stage_goal is None:
            return evaluation.zeros()
        error = (evaluation.plan.tcp_position - evaluation.stage_goal).square().sum(-1)
        mask = evaluation.stage_end.to(error.dtype)
        return (error * mask).sum(-1) / mask.sum(-1).clamp_min(1.0)


class Reach(ScoreTerm):
    """The anchor that leads the TCP to what must be moved.

    For every object that is the subject of a relation still unmet at the end and that the plan
    never grasps, ``softmin_t ||tcp_t - p_o||^2``: a soft minimum over tokens at ``temperature``
    (m), whose mean (not sum) inside keeps it above the hard minimum.

    Keyword Args:
        temperature (float, optional): of the soft minimum (m). Defaults to ``0.01``.

    Examples:
        >>> Reach(temperature=0.02).temperature
        0.02
    """

    name = "reach"

    def __init__(self, *, temperature: float = 0.01) -> None:
        if not temperature > 0:
            raise ValueError(f"Reach.temperature must be > 0, got {temperature}")
        self.temperature = float(temperature)

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        graph, plan, violation = evaluation.graph, evaluation.plan, evaluation.final_violation
        batch = evaluation.batch_size
        needed = torch.zeros(*batch, len(graph.object_names), dtype=torch.bool, device=violation.device)
        for r, relation in enumerate(graph.relations):
            if relation.a in graph.object_names:
                needed[..., graph.index(relation.a)] |= violation[..., r].detach() > 0
        needed &= ~plan.held.any(-2)
        if not needed.any():
            return evaluation.zeros()
        distance = safe_norm(plan.tcp_position.unsqueeze(-2) - plan.object_position)  # [..., L, N]
        tau = self.temperature
        length = distance.shape[-2]
        softmin = -tau * (torch.logsumexp(-distance / tau, dim=-2) - math.log(length))
        return (softmin.square() * needed).sum(-1)

    def __repr__(self) -> str:
        return f"Reach(temperature={self.temperature})"


class RelationViolation(ScoreTerm):
    """``sum_r phi_r`` on the final state: the pull of guidance towards the goal (``U`` only)."""

    name = "relation"
    in_return = False

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        return evaluation.final_violation.sum(-1)


class Approach(ScoreTerm):
    """:func:`~forge_tree.modules.scene.predicates.approach_violation` of every ``inserted`` relation,
    summed over the plan's tokens (m): a held bar that nears its hole's face off the axis, where a
    plan can still line it up (``PredicateOptions.approach_standoff`` before the face). Zero without
    an ``inserted`` relation."""

    name = "approach"

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        if not evaluation.final_violation.shape[-1]:
            return evaluation.zeros()
        return evaluation.graph.approach_violation(evaluation.tolerances, evaluation.token_states).sum(-1)


class Collision(ScoreTerm):
    """Link capsules against object boxes and the table, and the TCP's clearance, summed over tokens (m^2).

    ``relu(r_EE + r_o - gap)^2`` per link and object (open objects never; held objects, and objects a
    goal relation names within ``contact_radius`` of the TCP, exempt on that token), plus the table
    (:class:`~forge_tree.modules.scene.options.CollisionOptions`).
    """

    name = "collision"

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        return collision_term(evaluation, evaluation.collisions)


class Roughness(ScoreTerm):
    """Mean of ``||q_{k+1} - 2 q_k + q_{k-1}||^2`` over the arm commands at the segment boundaries
    ``k`` (every interior token when no boundaries are given); ``R`` only. It judges the commands,
    not the lagged arm."""

    name = "roughness"
    in_potential = False

    def __call__(self, evaluation: PlanEvaluation) -> Tensor:
        arm = evaluation.commands[..., :7]
        length = arm.shape[-2]
        if length < 3:
            return arm.new_zeros(arm.shape[:-2])
        second = (arm[..., 2:, :] - 2.0 * arm[..., 1:-1, :] + arm[..., :-2, :]).square().sum(-1)  # token k+1
        if evaluation.boundaries is None:
            return second.mean(-1)
        index = torch.as_tensor(evaluation.boundaries, dtype=torch.long, device=arm.device)
        index = index.expand(*second.shape[:-1], index.shape[-1])
        valid = (index >= 1) & (index <= length - 2)
        values = second.gather(-1, (index - 1).clamp(0, length - 3))
        return (values * valid).sum(-1) / valid.sum(-1).clamp_min(1)


# every term, by name, in the order a scorer built from weights lists them
TERMS: dict[str, type[ScoreTerm]] = {
    term.name: term
    for term in (Satisfaction, TerminalAnchor, StageAnchor, Reach, RelationViolation, Approach, Collision, Roughness)
}


def collision_term(evaluation: PlanEvaluation, options: CollisionOptions) -> Tensor:
    """The :class:`Collision` term of ``evaluation`` under collision ``options`` (any, not only its own)."""
    graph, joints, plan = evaluation.graph, evaluation.joints, evaluation.plan
    ndim = joints.dim() - 2
    start, end, radius = evaluation.capsules
    num_links = start.shape[-2]
    margin = options.link_margin + options.object_margin
    total = plan.tcp_position.new_zeros(plan.tcp_position.shape[:-2])

    links = _link_indices(options.object_capsules, range(1, num_links))
    if links and graph.object_names:
        if plan.object_rotation is None:
            rotation = graph.align(graph.object_rotation, ndim)[..., None, None, :, :, :]
        else:  # objects the plan has turned and let go keep the turn
            rotation = plan.object_rotation.unsqueeze(-4)
        half_size = graph.align(graph.objects["half_size"], ndim)[..., None, None, :, :]
        penalty = capsule_box_penalty(
            start[..., links, :].unsqueeze(-2),
            end[..., links, :].unsqueeze(-2),
            radius[links].unsqueeze(-1),
            plan.object_position.unsqueeze(-3),
            rotation,
            half_size,
            margin,
            iterations=options.iterations,
        )  # [..., L, links, N]
        with torch.no_grad():
            to_tcp = (plan.object_position - plan.tcp_position.unsqueeze(-2)).norm(dim=-1)
            near_tcp = to_tcp < options.contact_radius
            open_objects = graph.object_mask(options.open_objects)
            checked = ~((near_tcp & graph.related_objects) | plan.held | open_objects)
        total = total + (penalty * checked.unsqueeze(-2)).sum((-1, -2, -3))

    links = _link_indices(options.table_capsules, range(1, num_links))
    if links:
        gap = capsule_table_distance(start[..., links, :], end[..., links, :], radius[links])
        total = total + collision_penalty(gap, margin).sum((-1, -2))
    tcp_height = plan.tcp_position[..., 2]
    return total + collision_penalty(tcp_height, options.tcp_table_clearance).sum(-1)


def _link_indices(selected: Sequence[int] | None, default: range) -> list[int]:
    return list(default) if selected is None else list(selected)
