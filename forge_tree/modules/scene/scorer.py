"""PlanScorer: a weighted list of score terms, and what they assume about the scene's dynamics.

The scene graph holds the scene and its goal; a scorer holds how plans are judged against it: the
terms and their weights (:mod:`forge_tree.modules.scene.terms`), the relations' tolerances, the
collision geometry, the rollout dynamics and the robot model. Ranking by another score is another
scorer over the same graph (:meth:`PlanScorer.replace`).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, NamedTuple, Sequence

import torch
from tensordict import TensorDict
from torch import Tensor

from forge_tree.modules.robot.kinematics import ArmGeometry, PandaKinematics
from forge_tree.modules.scene import rollout as R
from forge_tree.modules.scene.collision import capsule_box_penalty, collision_penalty, safe_norm
from forge_tree.modules.scene.graph import GRIPPER, SceneGraph, SceneState
from forge_tree.modules.scene.options import CollisionOptions, PredicateOptions, RolloutDynamics
from forge_tree.modules.scene.terms import TERMS, PlanEvaluation, ScoreTerm, collision_term

__all__ = ["DEFAULT_WEIGHTS", "PlanScorer", "WeightedTerm"]

# the weights of a scorer built without terms; a term of weight 0 is left out
DEFAULT_WEIGHTS: dict[str, float] = {
    "satisfaction": 1.0,
    "terminal": 1.0,
    "stage": 1.0,
    "reach": 1.0,
    "relation": 1.0,
    "approach": 0.0,
    "collision": 10.0,
    "roughness": 0.1,
}


class WeightedTerm(NamedTuple):
    """One entry of a :class:`PlanScorer`: a term and its weight."""

    term: ScoreTerm
    weight: float


class _PandaPerDtype:
    """One :class:`PandaKinematics` per dtype and device, built on first use (every default scorer shares it)."""

    def __init__(self) -> None:
        self._models: dict[tuple[torch.dtype, torch.device], torch.nn.Module] = {}

    def model(self, like: Tensor) -> torch.nn.Module:
        key = (like.dtype, like.device)
        if key not in self._models:
            self._models[key] = PandaKinematics(dtype=like.dtype).to(like.device)
        return self._models[key]

    def tcp_position(self, joints: Tensor) -> Tensor:
        return self.model(joints).tcp_position(joints)

    def tcp_pose(self, joints: Tensor) -> Tensor:
        return self.model(joints).tcp_pose(joints)

    def link_capsules(self, joints: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return self.model(joints).link_capsules(joints)

    def arm_geometry(self, joints: Tensor) -> ArmGeometry:
        return self.model(joints).arm_geometry(joints)


_SHARED_PANDA = _PandaPerDtype()


class PlanScorer:
    """Scores plans of joint tokens against a scene graph: the guidance potential, the return, the terms.

    A plan is joint tokens ``[*S, *B, L, 8]`` (de-normalized ``pd_joint_pos`` targets) for a graph of
    scene batch ``[*S]``. The arm joints first pass through the controller model
    (``dynamics.tracking_gain``), then forward kinematics and the attach model give the TCP path and
    where the objects go (:mod:`forge_tree.modules.scene.rollout`); every term but ``roughness`` (which
    judges the commands) sees where the arm will be. ``U = sum_i w_i c_i`` over the costs that enter
    the potential (lower is better) and ``R = sum_j w_j r_j - sum_i w_i c_i`` over the rewards and
    costs that enter the return (higher is better), each in list order.

    Args:
        terms (sequence of (ScoreTerm, float), optional): the weighted terms. Defaults to
            :data:`DEFAULT_WEIGHTS`' terms (:meth:`from_weights`).

    Keyword Args:
        tolerances (PredicateOptions, optional): the relations' tolerances (and the attach radius).
        collisions (CollisionOptions, optional): the collision geometry.
        dynamics (RolloutDynamics, optional): the controller lag and the drag.
        kinematics (KinematicsLike, optional): the robot model; default one
            :class:`~forge_tree.modules.robot.kinematics.PandaKinematics` per dtype and device, shared
            by every scorer made without one.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.scene.graph import Relation, SceneGraph
        >>> cube = TensorDict(position=torch.tensor([0.5, 0.0, 0.02]), orientation=torch.tensor([1.0, 0, 0, 0]),
        ...     half_size=torch.full((3,), 0.02))
        >>> scene = TensorDict(cube=cube, tcp_position=torch.tensor([0.4, 0.0, 0.3]),
        ...     tcp_orientation=torch.tensor([0.0, 1, 0, 0]), gripper_opening=torch.tensor([0.08]))
        >>> graph = SceneGraph.from_scene(scene, [Relation("grasped", "cube")])
        >>> scorer = PlanScorer.from_weights({"approach": 0.0, "collision": 50.0})
        >>> [term.name for term, _ in scorer.terms]
        ['satisfaction', 'terminal', 'stage', 'reach', 'relation', 'collision', 'roughness']
        >>> plans = torch.zeros(3, 16, 8)  # three plans of 16 tokens
        >>> scorer.potential(graph, plans).shape, scorer.plan_return(graph, plans).shape
        (torch.Size([3]), torch.Size([3]))
        >>> ranker = scorer.replace(dynamics=RolloutDynamics(tracking_gain=0.4))  # another score, same graph
        >>> ranker.tolerances == scorer.tolerances
        True
    """

    def __init__(
        self,
        terms: Sequence[tuple[ScoreTerm, float]] | None = None,
        *,
        tolerances: PredicateOptions | None = None,
        collisions: CollisionOptions | None = None,
        dynamics: RolloutDynamics | None = None,
        kinematics: R.KinematicsLike | None = None,
    ) -> None:
        if terms is None:
            terms = _terms_from_weights(DEFAULT_WEIGHTS)
        self.terms = tuple(WeightedTerm(term, float(weight)) for term, weight in terms)
        names = [t.term.name for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"a scorer lists each term once, got {names}")
        self.tolerances = tolerances or PredicateOptions()
        self.collisions = collisions or CollisionOptions()
        self.dynamics = dynamics or RolloutDynamics()
        self.kinematics = kinematics if kinematics is not None else _SHARED_PANDA

    @classmethod
    def from_weights(cls, weights: Mapping[str, float] | None = None, **options: Any) -> PlanScorer:
        """A scorer of the terms of :data:`~forge_tree.modules.scene.terms.TERMS` weighted by
        :data:`DEFAULT_WEIGHTS` updated with ``weights`` (terms of weight 0 left out); keyword
        arguments as for :class:`PlanScorer`.

        Raises:
            ValueError: ``weights`` names a term that does not exist.
        """
        merged = {**DEFAULT_WEIGHTS, **dict(weights or {})}
        return cls(_terms_from_weights(merged), **options)

    @property
    def weights(self) -> dict[str, float]:
        """``{term name: weight}`` of the scorer's terms."""
        return {t.term.name: t.weight for t in self.terms}

    def replace(
        self,
        *,
        weights: Mapping[str, float] | None = None,
        tolerances: PredicateOptions | Mapping[str, Any] | None = None,
        collisions: CollisionOptions | Mapping[str, Any] | None = None,
        dynamics: RolloutDynamics | Mapping[str, Any] | None = None,
    ) -> PlanScorer:
        """Another scorer: these weights (on top of this one's, built by name), tolerances, collision
        geometry or dynamics (a dataclass, or a mapping of the fields to change), the rest shared.

        Examples:
            >>> scorer = PlanScorer.from_weights({"approach": 10.0})
            >>> scorer.replace(tolerances={"near_radius": 0.01}).tolerances.near_radius
            0.01
            >>> scorer.replace(weights={"approach": 0.0}).weights.get("approach")
        """
        terms = self.terms
        if weights:
            existing = {t.term.name: t.term for t in self.terms}
            unknown = sorted(set(weights) - set(TERMS) - set(existing))
            if unknown:
                raise ValueError(f"unknown score term(s) {unknown}; the terms are {list(TERMS) + sorted(set(existing) - set(TERMS))}")
            merged = {**self.weights, **{name: float(w) for name, w in weights.items()}}
            # the built-in terms in their canonical order, then the scorer's own others
            order = [name for name in TERMS if name in merged] + [name for name in merged if name not in TERMS]
            terms = tuple(
                WeightedTerm(existing[name] if name in existing else TERMS[name](), merged[name])
                for name in order
                if merged[name] != 0
            )
        return PlanScorer(
            terms,
            tolerances=_replaced(self.tolerances, tolerances),
            collisions=_replaced(self.collisions, collisions),
            dynamics=_replaced(self.dynamics, dynamics),
            kinematics=self.kinematics,
        )

    def __repr__(self) -> str:
        terms = ", ".join(f"{t.term.name}={t.weight:g}" for t in self.terms)
        return f"PlanScorer({terms})"

    # -------------------------------------------------------------------------------- the rollout
    def tracked_joints(self, graph: SceneGraph, joints: Tensor) -> Tensor:
        """Where the arm will be at each token (:func:`~forge_tree.modules.scene.rollout.tracked_joints`)."""
        return R.tracked_joints(graph, joints, gain=self.dynamics.tracking_gain)

    def rollout(self, graph: SceneGraph, joints: Tensor) -> R.PlanRollout:
        """The plans' :class:`~forge_tree.modules.scene.rollout.PlanRollout`, after the controller model."""
        return R.rollout(
            graph, self.tracked_joints(graph, joints), kinematics=self.kinematics, tolerances=self.tolerances,
            dynamics=self.dynamics,
        )

    def held_objects(self, graph: SceneGraph, state: SceneState | None = None) -> Tensor:
        """``[..., N]`` the object the gripper holds in ``state`` (default: the scene's), under this
        scorer's tolerances and drag."""
        return R.held_objects(graph, self.tolerances, self.dynamics, state)

    def evaluate(
        self,
        graph: SceneGraph,
        joints: Tensor,
        *,
        boundaries: Tensor | Sequence[int] | None = None,
        final_goal: Tensor | None = None,
        stage_goal: Tensor | None = None,
        stage_end: Tensor | None = None,
    ) -> PlanEvaluation:
        """The :class:`~forge_tree.modules.scene.terms.PlanEvaluation` the terms read (keyword
        arguments as in :meth:`score_terms`)."""
        commands, joints = joints, self.tracked_joints(graph, joints)
        tcp, tcp_rotation, capsules = R.forward_kinematics(self.kinematics, joints)
        plan = R.rollout(
            graph, joints, kinematics=self.kinematics, tolerances=self.tolerances, dynamics=self.dynamics,
            tcp_position=tcp, tcp_rotation=tcp_rotation,
        )
        return PlanEvaluation(
            graph, tolerances=self.tolerances, collisions=self.collisions, commands=commands, joints=joints,
            plan=plan, capsules=capsules, boundaries=boundaries, final_goal=final_goal, stage_goal=stage_goal,
            stage_end=stage_end,
        )

    # ------------------------------------------------------------------------------------- scores
    def score_terms(
        self,
        graph: SceneGraph,
        joints: Tensor,
        *,
        boundaries: Tensor | Sequence[int] | None = None,
        final_goal: Tensor | None = None,
        stage_goal: Tensor | None = None,
        stage_end: Tensor | None = None,
    ) -> TensorDict:
        """Every term of the scorer, unweighted, ``{name: [*S, *B]}``, for plans ``joints [*S, *B, L, 8]``.

        Keyword Args:
            boundaries: ``[n]`` or ``[..., n]`` token indices of segment boundaries for the roughness.
            final_goal: ``[..., 3]`` TCP target of the last token.
            stage_goal: ``[..., L, 3]`` TCP targets, read where ``stage_end [..., L]`` is True.
        """
        evaluation = self.evaluate(
            graph, joints, boundaries=boundaries, final_goal=final_goal, stage_goal=stage_goal, stage_end=stage_end
        )
        return TensorDict({t.term.name: t.term(evaluation) for t in self.terms}, batch_size=evaluation.batch_size)

    def potential(
        self,
        graph: SceneGraph,
        joints: Tensor,
        *,
        final_goal: Tensor | None = None,
        stage_goal: Tensor | None = None,
        stage_end: Tensor | None = None,
    ) -> Tensor:
        """``U [*S, *B]``, differentiable (lower is better); keyword arguments as in :meth:`score_terms`."""
        evaluation = self.evaluate(graph, joints, final_goal=final_goal, stage_goal=stage_goal, stage_end=stage_end)
        total = None
        for term, weight in self.terms:
            if term.in_potential and not term.reward:
                value = weight * term(evaluation)
                total = value if total is None else total + value
        return evaluation.zeros() if total is None else total

    def plan_return(
        self,
        graph: SceneGraph,
        joints: Tensor,
        *,
        boundaries: Tensor | Sequence[int] | None = None,
        final_goal: Tensor | None = None,
        stage_goal: Tensor | None = None,
        stage_end: Tensor | None = None,
    ) -> Tensor:
        """``R [*S, *B]`` (higher is better); keyword arguments as in :meth:`score_terms`."""
        evaluation = self.evaluate(
            graph, joints, boundaries=boundaries, final_goal=final_goal, stage_goal=stage_goal, stage_end=stage_end
        )
        return _signed_sum(
            [(t.weight, t.term(evaluation)) for t in self.terms if t.term.in_return and t.term.reward],
            [(t.weight, t.term(evaluation)) for t in self.terms if t.term.in_return and not t.term.reward],
            evaluation,
        )

    def token_violations(self, graph: SceneGraph, joints: Tensor) -> Tensor:
        """``phi_r [*S, *B, L, R]`` of every goal relation at every token of plans ``joints [*S, *B, L, 8]``.

        Each token's state is the plan's TCP there, its gripper command as a finger gap and the objects
        where the attach model has them: where along a plan the goal is nearest.
        """
        plan = self.rollout(graph, joints)
        return graph.violations(self.tolerances, plan.states(R.finger_gap(joints[..., 7])))

    def collision_penalties(
        self, graph: SceneGraph, joints: Tensor, options: Sequence[CollisionOptions]
    ) -> list[Tensor]:
        """The ``collision`` term of plans ``joints [*S, *B, L, 8]`` under each of several collision options.

        One forward-kinematics pass and one attach rollout serve every entry of ``options``, so judging a
        configuration with and without margins costs little more than one of them (the evaluation does
        this at every step). Entry ``i`` equals this scorer's ``collision`` term with ``options[i]``;
        the joints are not passed through the controller model.
        """
        tcp, tcp_rotation, capsules = R.forward_kinematics(self.kinematics, joints)
        plan = R.rollout(
            graph, joints, kinematics=self.kinematics, tolerances=self.tolerances, dynamics=self.dynamics,
            tcp_position=tcp, tcp_rotation=tcp_rotation,
        )
        evaluation = PlanEvaluation(
            graph, tolerances=self.tolerances, collisions=self.collisions, commands=joints, joints=joints,
            plan=plan, capsules=capsules,
        )
        return [collision_term(evaluation, o) for o in options]

    # ----------------------------------------------------------------------- the search's heuristics
    def relation_progress(self, graph: SceneGraph, tcp_from: Tensor, tcp_to: Tensor) -> Tensor:
        """``r_fast`` piece: progress that moving the TCP ``tcp_from -> tcp_to`` makes on unmet relations.

        For a relation unmet in the current scene: if its subject moves with the TCP (the gripper, or the
        held object), the decrease of ``phi_r``; otherwise the decrease of the TCP's distance to the
        subject (reaching it). Summed over unmet relations, ``[*S, *B]`` (m; positive is progress).
        """
        ndim = tcp_from.dim() - 1
        unmet = graph.align(graph.violations(self.tolerances) > 0, ndim)
        if not graph.relations:
            return tcp_from.new_zeros(tcp_from.shape[:-1])
        held_now = self.held_objects(graph)
        state_from, state_to = _moved_state(graph, held_now, tcp_from), _moved_state(graph, held_now, tcp_to)
        moved = graph.violations(self.tolerances, state_from) - graph.violations(self.tolerances, state_to)
        held = graph.align(held_now, ndim)
        position = graph.align(graph.state().object_position, ndim)
        progress = []
        for r, relation in enumerate(graph.relations):
            if relation.a == GRIPPER or relation.a not in graph.object_names:
                progress.append(moved[..., r])
                continue
            index = graph.index(relation.a)
            reach = safe_norm(tcp_from - position[..., index, :]) - safe_norm(tcp_to - position[..., index, :])
            progress.append(torch.where(held[..., index], moved[..., r], reach))
        return (torch.stack(progress, dim=-1) * unmet).sum(-1)

    def straight_line_collision(self, graph: SceneGraph, tcp_from: Tensor, tcp_to: Tensor) -> Tensor:
        """``r_fast`` piece: penalty of the end effector swept straight from ``tcp_from`` to ``tcp_to``.

        A capsule of radius ``ee_radius`` around the segment against every object box inflated by
        ``object_margin`` (the held object, and objects named by a relation whose centre is within
        ``contact_radius`` of either end, are exempt), plus the end points against
        ``tcp_table_clearance``. ``[*S, *B]``.
        """
        options = self.collisions
        ndim = tcp_from.dim() - 1
        total = collision_penalty(torch.minimum(tcp_from[..., 2], tcp_to[..., 2]), options.tcp_table_clearance)
        if not graph.object_names:
            return total
        position = graph.align(graph.objects["position"], ndim)
        penalty = capsule_box_penalty(
            tcp_from.unsqueeze(-2),
            tcp_to.unsqueeze(-2),
            options.ee_radius,
            position,
            graph.align(graph.object_rotation, ndim),
            graph.align(graph.objects["half_size"], ndim),
            options.object_margin,
            iterations=options.iterations,
        )
        with torch.no_grad():
            exempt = graph.align(self.held_objects(graph), ndim)
            for tcp in (tcp_from, tcp_to):
                near = (position - tcp.unsqueeze(-2)).norm(dim=-1) < options.contact_radius
                exempt = exempt | (near & graph.related_objects)
        return total + (penalty * ~exempt).sum(-1)


def _checked(weights: Mapping[str, float]) -> dict[str, float]:
    unknown = sorted(set(weights) - set(TERMS))
    if unknown:
        raise ValueError(f"unknown score term(s) {unknown}; the terms are {list(TERMS)}")
    return {name: float(weights[name]) for name in TERMS if name in weights}


def _terms_from_weights(weights: Mapping[str, float]) -> list[WeightedTerm]:
    return [WeightedTerm(TERMS[name](), w) for name, w in _checked(weights).items() if w != 0]


def _replaced(options: Any, changes: Any) -> Any:
    if changes is None:
        return options
    if isinstance(changes, Mapping):
        known = {f.name for f in dataclasses.fields(options)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"{type(options).__name__} has no option(s) {unknown}; it has {sorted(known)}")
        return dataclasses.replace(options, **changes)
    return changes


def _signed_sum(
    rewards: list[tuple[float, Tensor]], costs: list[tuple[float, Tensor]], evaluation: PlanEvaluation
) -> Tensor:
    """``sum w r - sum w c``, the rewards first, then each cost subtracted in order."""
    total = None
    for weight, value in rewards:
        total = weight * value if total is None else total + weight * value
    for weight, value in costs:
        total = -(weight * value) if total is None else total - weight * value
    return evaluation.zeros() if total is None else total


def _moved_state(graph: SceneGraph, held: Tensor, tcp: Tensor) -> SceneState:
    ndim = tcp.dim() - 1
    now = graph.state()
    held = graph.align(held, ndim).unsqueeze(-1)
    shift = (tcp - graph.align(now.tcp_position, ndim)).unsqueeze(-2)
    position = graph.align(now.object_position, ndim) + held * shift
    opening = graph.align(now.gripper_opening, ndim).expand(tcp.shape[:-1])
    return SceneState(position, tcp, opening)
