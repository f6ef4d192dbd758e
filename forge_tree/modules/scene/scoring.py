"""Scoring candidate plans against a scene graph: the potential ``U``, the return ``R`` and ``r_fast``.

A plan is joint tokens ``[*S, *B, L, 8]`` (de-normalized ``pd_joint_pos`` targets). Forward kinematics
gives the TCP path and the link capsules; the attach model (:mod:`forge_tree.modules.scene.attach`) gives the
object positions per token, so relations are judged on the plan's final state. With
``PredicateOptions.tracking_gain < 1`` the arm joints are first passed through the controller's lag
(:func:`tracked_joints`): the rollout, the collisions and every term but ``roughness`` (which judges
the commands) see where the arm will be, not where it is sent.

Unweighted terms (:func:`score_terms`), each ``[*S, *B]``:

- ``terminal``: ``||tcp_L - g_final||^2`` (when ``final_goal`` is given);
- ``stage``: mean over stage ends of ``||tcp_i - G_i||^2`` (when ``stage_goal``/``stage_end`` are given);
- ``reach``: for every object that is the subject of a relation still unmet at the end and that the
  plan never grasps, ``softmin_t ||tcp_t - p_o||^2`` (soft minimum over tokens, temperature
  ``reach_temperature`` in metres): the anchor that leads the TCP to what must be moved;
- ``relation``: ``sum_r phi_r`` on the final state;
- ``path``: ``mean_t sum_r phi_r`` over the states after each token (computed only where
  ``weights.path != 0``; zero otherwise);
- ``wall``: ``sum_t phi_wall`` of every ``inserted`` relation over the states after each token, a
  held bar swept through the wall around its hole (computed only where ``weights.wall != 0``);
- ``approach``: ``sum_t phi_approach`` likewise, a held bar that nears its hole's face off the axis
  (computed only where ``weights.approach != 0``);
- ``retreat``: ``sum_t s(d_{t-1}) [d_{t-1} - d_t]_+`` of every ``inserted`` relation, with ``d_t``
  the bar's :func:`~forge_tree.modules.scene.predicates.insertion_depth` after token ``t`` and ``s`` a
  gradient-free 2 mm ramp from the face in: how far a plan pulls an entered bar back out (computed
  only where ``weights.retreat != 0``);
- ``overlap``: ``sum_t sum_{i<j} min_k [e_i^k + e_j^k - |p_i^k - p_j^k|]_+`` over pairs of objects
  (but ``CollisionOptions.open_objects``), with ``e`` the half extents of their world-aligned
  bounding boxes: objects the plan moves into one another, a held cube dragged across the top
  of the one it goes on or pressed into it (computed only where ``weights.overlap != 0``);
- ``settle``: ``sum_t sum_o released_{t,o} sum_{s=t-w+1}^{t} ||p_{s,o} - p_{s-1,o}||`` with ``w``
  ``settle_tokens`` and ``released_{t,o}`` an object held after token ``t - 1`` and not after
  ``t``: how far what a plan lets go moved just before it let go (computed only where
  ``weights.settle != 0``);
- ``satisfaction``: ``mean_r sat_r`` on the final state, in ``(0, 1]`` (1 without relations);
- ``collision``: ``sum`` over tokens, links and objects (but ``CollisionOptions.open_objects``) of
  ``relu(r_EE + r_o - gap)^2``, plus the table (links and the TCP point), see
  :class:`~forge_tree.modules.scene.options.CollisionOptions`;
- ``roughness``: mean of ``||q_{k+1} - 2 q_k + q_{k-1}||^2`` over the arm joints at the segment
  boundaries ``k`` (all interior tokens when no boundaries are given).

``U = w_terminal terminal + w_stage stage + w_reach reach + w_relation relation + w_path path + w_wall wall
+ w_approach approach + w_retreat retreat + w_overlap overlap + w_settle settle + w_collision collision``
(lower is better) and ``R = w_satisfaction satisfaction - (w_terminal terminal + w_stage stage + w_reach
reach) - w_wall wall - w_approach approach - w_retreat retreat - w_overlap overlap - w_settle settle -
w_collision collision - w_roughness roughness`` (higher is better).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple, Sequence

import torch
from tensordict import TensorDict
from torch import Tensor
from torch.nn import functional as F

from forge_tree.modules.scene.attach import attach_rollout, gripper_closed
from forge_tree.modules.scene.collision import (
    capsule_box_penalty,
    capsule_table_distance,
    collision_penalty,
    safe_norm,
)
from forge_tree.modules.scene.graph import GRIPPER, SceneState

if TYPE_CHECKING:
    from forge_tree.modules.scene.graph import SceneGraph
    from forge_tree.modules.scene.options import CollisionOptions

__all__ = [
    "PlanRollout",
    "collision_penalties",
    "observed_gripper_command",
    "plan_return",
    "potential",
    "relation_progress",
    "rollout",
    "score_terms",
    "straight_line_collision",
    "token_violations",
]

_OPEN_GAP = 0.08  # finger gap (m) of the open Panda gripper, which the command +1 asks for
_CLOSING_GAP = 0.07  # a measured gap below this: the gripper is closing or closed


class PlanRollout(NamedTuple):
    """Geometry of plans under the attach model.

    Attributes:
        tcp_position: ``[..., L, 3]``.
        closed: ``[..., L]`` bool gripper state.
        object_position: ``[..., L, N, 3]``.
        held: ``[..., L, N]`` bool.
        final: the :class:`~forge_tree.modules.scene.graph.SceneState` after the last token.
        tcp_rotation: ``[..., L, 3, 3]``, where the attach model turns held objects.
        object_rotation: ``[..., L, N, 3, 3]``, likewise.
    """

    tcp_position: Tensor
    closed: Tensor
    object_position: Tensor
    held: Tensor
    final: SceneState
    tcp_rotation: Tensor | None = None
    object_rotation: Tensor | None = None

    def states(self, gripper_opening: Tensor) -> SceneState:
        """The :class:`SceneState` after every token, ``[..., L]``, with the given finger gaps."""
        return SceneState(
            self.object_position, self.tcp_position, gripper_opening, self.object_rotation, self.tcp_rotation
        )


class _Capsules(NamedTuple):
    start: Tensor
    end: Tensor
    radius: Tensor


def _forward_kinematics(graph: SceneGraph, joints: Tensor) -> tuple[Tensor, Tensor | None, _Capsules]:
    """TCP path, its rotations and link capsules, in one FK pass where the model has ``arm_geometry``."""
    kinematics = graph.kinematics
    if hasattr(kinematics, "arm_geometry"):
        geometry = kinematics.arm_geometry(joints)
        capsules = _Capsules(geometry.capsule_start, geometry.capsule_end, geometry.capsule_radius)
        return geometry.tcp_position, geometry.tcp_rotation, capsules
    tcp, rotation = _tcp_path(graph, joints)
    return tcp, rotation, _Capsules(*kinematics.link_capsules(joints))


def _tcp_path(graph: SceneGraph, joints: Tensor) -> tuple[Tensor, Tensor | None]:
    """TCP positions and (where the robot model has ``tcp_pose``) rotations of plan tokens."""
    kinematics = graph.kinematics
    if hasattr(kinematics, "tcp_pose"):
        pose = kinematics.tcp_pose(joints)
        return pose[..., :3, 3], pose[..., :3, :3]
    return kinematics.tcp_position(joints), None


def observed_gripper_command(graph: SceneGraph) -> Tensor:
    """``[*S]`` the gripper command (-1 closed, +1 open) that leaves the observed gripper as it is.

    Closed where :func:`rollout` counts the gripper closed before a plan's first token: an object is
    held, or the measured gap is under 7 cm. A token that pairs the observed arm joints with this
    command judges the configuration as it is, a held object still held (a finger *position* in
    the command's place would read as open, and drop it).
    """
    now = graph.state()
    closed = graph.held_objects().any(-1) | (now.gripper_opening < _CLOSING_GAP)
    return torch.where(closed, -1.0, 1.0).to(now.gripper_opening)


def rollout(
    graph: SceneGraph,
    joints: Tensor,
    *,
    tcp_position: Tensor | None = None,
    tcp_rotation: Tensor | None = None,
) -> PlanRollout:
    """Forward kinematics plus the attach model for plans ``joints [*S, *B, L, 8]``.

    With ``graph.predicate_options.attach_rotation`` (and a robot model that gives the TCP's
    orientation) held objects turn with the plan's wrist.

    Keyword Args:
        tcp_position: ``[*S, *B, L, 3]`` TCP path of ``joints`` when the caller has it already.
        tcp_rotation: ``[*S, *B, L, 3, 3]`` its rotations, likewise (with ``tcp_position``).
    """
    if joints.shape[-1] < 8:
        raise ValueError(
            f"plans need 8 entries per token (7 joints + gripper), got shape {tuple(joints.shape)}"
        )
    ndim = joints.dim() - 2
    tcp = tcp_position
    if tcp is None:
        tcp, tcp_rotation = _tcp_path(graph, joints)
    if not graph.predicate_options.attach_rotation:
        tcp_rotation = None
    gripper = joints[..., 7]
    closed = gripper_closed(gripper, threshold=graph.closed_threshold)
    now = graph.state()
    held = graph.held_objects()
    was_closed = held.any(-1) | (now.gripper_opening < _CLOSING_GAP)
    attached = attach_rollout(
        tcp,
        closed,
        graph.align(now.object_position, ndim),
        grasp_radius=graph.predicate_options.grasp_radius,
        grasp_axis=graph.align(graph.grasp_axis, ndim),
        held=graph.align(held, ndim),
        tcp_start=graph.align(now.tcp_position, ndim),
        was_closed=graph.align(was_closed, ndim),
        tcp_rotation=tcp_rotation,
        object_rotation=None if tcp_rotation is None else graph.align(graph.object_rotation, ndim),
        tcp_rotation_start=None if tcp_rotation is None else graph.align(graph.tcp_rotation, ndim),
        drag_radius=graph.predicate_options.drag_radius,
        drag_height=graph.predicate_options.drag_height,
    )
    opening = _finger_gap(gripper)
    final = SceneState(
        attached.object_position[..., -1, :, :],
        tcp[..., -1, :],
        opening[..., -1],
        None if attached.object_rotation is None else attached.object_rotation[..., -1, :, :, :],
        None if tcp_rotation is None else tcp_rotation[..., -1, :, :],
    )
    return PlanRollout(
        tcp, closed, attached.object_position, attached.held, final, tcp_rotation, attached.object_rotation
    )


def tracked_joints(graph: SceneGraph, joints: Tensor) -> Tensor:
    """Where the arm will be at each token of plans ``joints [*S, *B, L, 8]``, by the controller model.

    ``q_t = q_{t-1} + g (a_t - q_{t-1})`` for the 7 arm joints, with ``g`` the graph's
    ``PredicateOptions.tracking_gain`` and ``q_{-1}`` the scene's observed ``arm_joints``; the
    gripper command is kept. Linear in the plan (a lower-triangular filter over tokens), so
    gradients pass. ``g = 1`` returns ``joints`` itself.

    Raises:
        KeyError: ``g < 1`` and the scene has no ``arm_joints`` to start from.
    """
    gain = float(graph.predicate_options.tracking_gain)
    if gain == 1.0:
        return joints
    if "arm_joints" not in graph.gripper.keys():
        raise KeyError(
            f"tracking_gain={gain} starts the arm at the scene's observed joints, but the scene has no "
            "'arm_joints' entry (ManiSkillEnv writes it; recorded scenes from before session 14 lack it)"
        )
    length = joints.shape[-2]
    steps = torch.arange(length, device=joints.device, dtype=joints.dtype)
    lag = (steps[:, None] - steps[None, :]).clamp(min=0)
    kernel = gain * (1.0 - gain) ** lag * (steps[:, None] >= steps[None, :])  # [L, L]: a_s into q_t
    start_weight = (1.0 - gain) ** (steps + 1)  # [L]: q_{-1} into q_t
    start = graph.align(graph.gripper["arm_joints"].to(joints.dtype), joints.dim() - 2).unsqueeze(-2)
    arm = kernel @ joints[..., :7] + start_weight[:, None] * start
    return torch.cat([arm, joints[..., 7:]], dim=-1)


def token_violations(graph: SceneGraph, joints: Tensor) -> Tensor:
    """``phi_r [*S, *B, L, R]`` of every goal relation at every token of plans ``joints [*S, *B, L, 8]``.

    Each token's state is the plan's TCP there, its gripper command as a finger gap and the objects
    where the attach model (:func:`rollout`) has them: where along a plan the goal is nearest.
    """
    plan = rollout(graph, tracked_joints(graph, joints))
    return graph.violations(plan.states(_finger_gap(joints[..., 7])))


def _finger_gap(gripper: Tensor) -> Tensor:
    """The finger gap (m) a gripper command in ``[-1, 1]`` asks for."""
    return _OPEN_GAP * (gripper.clamp(-1.0, 1.0) + 1.0) / 2.0


def _subject_indices(graph: SceneGraph) -> list[int | None]:
    return [graph.index(r.a) if r.a in graph.object_names else None for r in graph.relations]


def _reach(graph: SceneGraph, plan: PlanRollout, violation: Tensor) -> Tensor:
    batch = plan.tcp_position.shape[:-2]
    needed = torch.zeros(*batch, len(graph.object_names), dtype=torch.bool, device=violation.device)
    for r, index in enumerate(_subject_indices(graph)):
        if index is not None:
            needed[..., index] |= violation[..., r].detach() > 0
    needed &= ~plan.held.any(-2)
    if not needed.any():
        return plan.tcp_position.new_zeros(batch)
    distance = safe_norm(plan.tcp_position.unsqueeze(-2) - plan.object_position)  # [..., L, N]
    tau = graph.weights.reach_temperature
    length = distance.shape[-2]
    # Soft minimum over tokens; the mean (not the sum) inside keeps it above the hard minimum.
    softmin = -tau * (torch.logsumexp(-distance / tau, dim=-2) - math.log(length))
    return (softmin.square() * needed).sum(-1)


def _anchoring(
    plan: PlanRollout, final_goal: Tensor | None, stage_goal: Tensor | None, stage_end: Tensor | None
) -> tuple[Tensor, Tensor]:
    zeros = plan.tcp_position.new_zeros(plan.tcp_position.shape[:-2])
    terminal = zeros
    if final_goal is not None:
        terminal = (plan.tcp_position[..., -1, :] - final_goal).square().sum(-1)
    stage = zeros
    if (stage_goal is None) != (stage_end is None):
        raise ValueError("stage anchoring needs both `stage_goal` [..., L, 3] and `stage_end` [..., L]")
    if stage_goal is not None:
        error = (plan.tcp_position - stage_goal).square().sum(-1)
        mask = stage_end.to(error.dtype)
        stage = (error * mask).sum(-1) / mask.sum(-1).clamp_min(1.0)
    return terminal, stage


def _link_indices(selected: Sequence[int] | None, default: range) -> list[int]:
    return list(default) if selected is None else list(selected)


def _collision(
    graph: SceneGraph,
    joints: Tensor,
    plan: PlanRollout,
    capsules: _Capsules,
    options: CollisionOptions | None = None,
) -> Tensor:
    options = options or graph.collision_options
    ndim = joints.dim() - 2
    start, end, radius = capsules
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
            checked = ~((near_tcp & graph.related_objects) | plan.held | graph.open_objects)
        total = total + (penalty * checked.unsqueeze(-2)).sum((-1, -2, -3))

    links = _link_indices(options.table_capsules, range(1, num_links))
    if links:
        gap = capsule_table_distance(start[..., links, :], end[..., links, :], radius[links])
        total = total + collision_penalty(gap, margin).sum((-1, -2))
    tcp_height = plan.tcp_position[..., 2]
    return total + collision_penalty(tcp_height, options.tcp_table_clearance).sum(-1)


def collision_penalties(
    graph: SceneGraph, joints: Tensor, options: Sequence[CollisionOptions]
) -> list[Tensor]:
    """The ``collision`` term of plans ``joints [*S, *B, L, 8]`` under each of several collision options.

    One forward-kinematics pass and one attach rollout serve every entry of ``options``, so judging a
    configuration with and without margins costs little more than one of them (the evaluation does
    this at every step). Entry ``i`` equals ``score_terms(...)["collision"]`` of ``graph`` built with
    ``options[i]``.

    Examples:
        >>> import dataclasses
        >>> from tensordict import TensorDict
        >>> from forge_tree.modules.robot.kinematics import PandaKinematics
        >>> from forge_tree.modules.scene.graph import SceneGraph
        >>> from forge_tree.modules.scene.options import CollisionOptions
        >>> cube = TensorDict(position=torch.tensor([0.0, 0.0, 0.02]), orientation=torch.tensor([1.0, 0, 0, 0]),
        ...     half_size=torch.full((3,), 0.02))
        >>> scene = TensorDict(cube=cube, tcp_position=torch.tensor([0.0, 0.0, 0.3]),
        ...     tcp_orientation=torch.tensor([0.0, 1, 0, 0]), gripper_opening=torch.tensor([0.08]))
        >>> graph = SceneGraph.from_scene(scene, [], kinematics=PandaKinematics())
        >>> low = torch.tensor([[0.0, 1.2, 0.0, -1.2, 0.0, 2.4, 0.79, 1.0]])  # the hand near the table
        >>> loose = CollisionOptions()
        >>> touching = dataclasses.replace(loose, link_margin=0.0, object_margin=0.0)
        >>> with_margins, without = collision_penalties(graph, low, [loose, touching])
        >>> bool(with_margins >= without)
        True
    """
    tcp, tcp_rotation, capsules = _forward_kinematics(graph, joints)
    plan = rollout(graph, joints, tcp_position=tcp, tcp_rotation=tcp_rotation)
    return [_collision(graph, joints, plan, capsules, o) for o in options]


def _roughness(joints: Tensor, boundaries: Tensor | Sequence[int] | None) -> Tensor:
    arm = joints[..., :7]
    length = arm.shape[-2]
    if length < 3:
        return arm.new_zeros(arm.shape[:-2])
    second = (arm[..., 2:, :] - 2.0 * arm[..., 1:-1, :] + arm[..., :-2, :]).square().sum(-1)  # token k+1
    if boundaries is None:
        return second.mean(-1)
    index = torch.as_tensor(boundaries, dtype=torch.long, device=arm.device)
    index = index.expand(*second.shape[:-1], index.shape[-1])
    valid = (index >= 1) & (index <= length - 2)
    values = second.gather(-1, (index - 1).clamp(0, length - 3))
    return (values * valid).sum(-1) / valid.sum(-1).clamp_min(1)


def _retreat(depth: Tensor, ramp: float = 0.002) -> Tensor:
    """``[...]`` depth lost from token to token by entered bars, ``depth [..., L, K]`` (m)."""
    previous, following = depth[..., :-1, :], depth[..., 1:, :]
    entered = (previous / ramp).clamp(0.0, 1.0).detach()
    return (entered * torch.relu(previous - following)).sum((-2, -1))


def _overlap(graph: SceneGraph, plan: PlanRollout) -> Tensor:
    """``[...]`` summed overlap of the objects' world-aligned boxes over tokens and pairs (m)."""
    ndim = plan.tcp_position.dim() - 2
    rotation = graph.align(graph.object_rotation, ndim).unsqueeze(-4)  # [..., 1, N, 3, 3]
    if plan.object_rotation is not None:
        rotation = plan.object_rotation
    half_size = graph.align(graph.objects["half_size"], ndim).unsqueeze(-3)  # [..., 1, N, 3]
    extent = (rotation.abs() @ half_size.unsqueeze(-1)).squeeze(-1)  # [..., L, N, 3]
    position = plan.object_position
    gap = (position.unsqueeze(-2) - position.unsqueeze(-3)).abs()  # [..., L, N, N, 3]
    overlap = torch.relu(extent.unsqueeze(-2) + extent.unsqueeze(-3) - gap).amin(-1)
    n = len(graph.object_names)
    pairs = torch.ones(n, n, dtype=torch.bool, device=overlap.device).triu(1)
    solid = ~graph.open_objects.to(overlap.device)
    pairs &= solid.unsqueeze(-1) & solid.unsqueeze(-2)
    return (overlap * pairs).sum((-1, -2, -3))


def _settle(graph: SceneGraph, plan: PlanRollout) -> Tensor:
    """``[...]`` how far each released object moved over the window before its release (m)."""
    ndim = plan.held.dim() - 2
    held = graph.align(graph.held_objects(), ndim).unsqueeze(-2)  # [..., 1, N]
    before = torch.cat([held.expand_as(plan.held[..., :1, :]), plan.held[..., :-1, :]], dim=-2)
    released = (before & ~plan.held).to(plan.object_position.dtype)  # [..., L, N]
    start = graph.align(graph.objects["position"], ndim).unsqueeze(-3)  # [..., 1, N, 3]
    path = torch.cat([start.expand_as(plan.object_position[..., :1, :, :]), plan.object_position], dim=-3)
    step = safe_norm(path[..., 1:, :, :] - path[..., :-1, :, :])  # [..., L, N]: moved during token t
    total = torch.cumsum(step, dim=-2)
    earlier = F.pad(total, (0, 0, int(graph.weights.settle_tokens), 0))[..., : total.shape[-2], :]
    moved = total - earlier  # over tokens t - w + 1 .. t
    return (released * moved).sum((-1, -2))


def score_terms(
    graph: SceneGraph,
    joints: Tensor,
    *,
    final_goal: Tensor | None = None,
    stage_goal: Tensor | None = None,
    stage_end: Tensor | None = None,
    boundaries: Tensor | Sequence[int] | None = None,
) -> TensorDict:
    """Unweighted terms of ``U`` and ``R`` (module docstring) for plans ``joints [*S, *B, L, 8]``.

    Keyword Args:
        final_goal: ``[..., 3]`` TCP target of the last token.
        stage_goal: ``[..., L, 3]`` TCP targets, read where ``stage_end [..., L]`` is True.
        boundaries: ``[n]`` or ``[..., n]`` token indices of segment boundaries for the roughness.

    Returns:
        A TensorDict of batch ``[*S, *B]`` with ``terminal``, ``stage``, ``reach``, ``relation``,
        ``path``, ``wall``, ``approach``, ``retreat``, ``overlap``, ``settle``, ``satisfaction``,
        ``collision`` and ``roughness`` (``path``, ``wall``, ``approach``, ``retreat``, ``overlap`` and
        ``settle`` are zero, not computed, where their weight is).
    """
    commands, joints = joints, tracked_joints(graph, joints)
    tcp, tcp_rotation, capsules = _forward_kinematics(graph, joints)
    plan = rollout(graph, joints, tcp_position=tcp, tcp_rotation=tcp_rotation)
    violation = graph.violations(plan.final)
    batch = plan.tcp_position.shape[:-2]
    if violation.shape[-1]:
        satisfied = graph.satisfaction(plan.final).mean(-1)
    else:
        satisfied = plan.tcp_position.new_ones(batch)
    terminal, stage = _anchoring(plan, final_goal, stage_goal, stage_end)
    path = plan.tcp_position.new_zeros(batch)
    wall = plan.tcp_position.new_zeros(batch)
    approach = plan.tcp_position.new_zeros(batch)
    retreat = plan.tcp_position.new_zeros(batch)
    w = graph.weights
    if violation.shape[-1] and (w.path != 0 or w.wall != 0 or w.approach != 0 or w.retreat != 0):
        states = plan.states(_finger_gap(joints[..., 7]))
        if w.path != 0:
            path = graph.violations(states).sum(-1).mean(-1)
        if w.wall != 0:
            wall = graph.wall_violation(states).sum(-1)
        if w.approach != 0:
            approach = graph.approach_violation(states).sum(-1)
        if w.retreat != 0:
            retreat = _retreat(graph.insertion_depth(states))
    overlap = _overlap(graph, plan) if w.overlap != 0 else plan.tcp_position.new_zeros(batch)
    settle = _settle(graph, plan) if w.settle != 0 else plan.tcp_position.new_zeros(batch)
    return TensorDict(
        {
            "terminal": terminal,
            "stage": stage,
            "reach": _reach(graph, plan, violation),
            "relation": violation.sum(-1),
            "path": path,
            "wall": wall,
            "approach": approach,
            "retreat": retreat,
            "overlap": overlap,
            "settle": settle,
            "satisfaction": satisfied,
            "collision": _collision(graph, joints, plan, capsules),
            "roughness": _roughness(commands, boundaries),
        },
        batch_size=batch,
    )


def potential(
    graph: SceneGraph,
    joints: Tensor,
    *,
    final_goal: Tensor | None = None,
    stage_goal: Tensor | None = None,
    stage_end: Tensor | None = None,
) -> Tensor:
    """``U [*S, *B]`` (lower is better); keyword arguments as in :func:`score_terms`."""
    terms = score_terms(graph, joints, final_goal=final_goal, stage_goal=stage_goal, stage_end=stage_end)
    w = graph.weights
    return (
        w.terminal * terms["terminal"]
        + w.stage * terms["stage"]
        + w.reach * terms["reach"]
        + w.relation * terms["relation"]
        + w.path * terms["path"]
        + w.wall * terms["wall"]
        + w.approach * terms["approach"]
        + w.retreat * terms["retreat"]
        + w.overlap * terms["overlap"]
        + w.settle * terms["settle"]
        + w.collision * terms["collision"]
    )


def plan_return(
    graph: SceneGraph,
    joints: Tensor,
    *,
    final_goal: Tensor | None = None,
    stage_goal: Tensor | None = None,
    stage_end: Tensor | None = None,
    boundaries: Tensor | Sequence[int] | None = None,
) -> Tensor:
    """``R [*S, *B]`` (higher is better); keyword arguments as in :func:`score_terms`."""
    terms = score_terms(
        graph,
        joints,
        final_goal=final_goal,
        stage_goal=stage_goal,
        stage_end=stage_end,
        boundaries=boundaries,
    )
    w = graph.weights
    anchoring = w.terminal * terms["terminal"] + w.stage * terms["stage"] + w.reach * terms["reach"]
    return (
        w.satisfaction * terms["satisfaction"]
        - anchoring
        - w.wall * terms["wall"]
        - w.approach * terms["approach"]
        - w.retreat * terms["retreat"]
        - w.overlap * terms["overlap"]
        - w.settle * terms["settle"]
        - w.collision * terms["collision"]
        - w.roughness * terms["roughness"]
    )


def _moved_state(graph: SceneGraph, tcp: Tensor) -> SceneState:
    ndim = tcp.dim() - 1
    now = graph.state()
    held = graph.align(graph.held_objects(), ndim).unsqueeze(-1)
    shift = (tcp - graph.align(now.tcp_position, ndim)).unsqueeze(-2)
    position = graph.align(now.object_position, ndim) + held * shift
    opening = graph.align(now.gripper_opening, ndim).expand(tcp.shape[:-1])
    return SceneState(position, tcp, opening)


def relation_progress(graph: SceneGraph, tcp_from: Tensor, tcp_to: Tensor) -> Tensor:
    """``r_fast`` piece: progress that moving the TCP ``tcp_from -> tcp_to`` makes on unmet relations.

    For a relation unmet in the current scene: if its subject moves with the TCP (the gripper, or the
    held object), the decrease of ``phi_r``; otherwise the decrease of the TCP's distance to the
    subject (reaching it). Summed over unmet relations, ``[*S, *B]`` (m; positive is progress).
    """
    ndim = tcp_from.dim() - 1
    unmet = graph.align(graph.violations() > 0, ndim)
    if not graph.relations:
        return tcp_from.new_zeros(tcp_from.shape[:-1])
    state_from, state_to = _moved_state(graph, tcp_from), _moved_state(graph, tcp_to)
    moved = graph.violations(state_from) - graph.violations(state_to)
    held = graph.align(graph.held_objects(), ndim)
    position = graph.align(graph.state().object_position, ndim)
    progress = []
    for r, (relation, index) in enumerate(zip(graph.relations, _subject_indices(graph))):
        if relation.a == GRIPPER:
            progress.append(moved[..., r])
            continue
        reach = safe_norm(tcp_from - position[..., index, :]) - safe_norm(tcp_to - position[..., index, :])
        progress.append(torch.where(held[..., index], moved[..., r], reach))
    return (torch.stack(progress, dim=-1) * unmet).sum(-1)


def straight_line_collision(graph: SceneGraph, tcp_from: Tensor, tcp_to: Tensor) -> Tensor:
    """``r_fast`` piece: penalty of the end effector swept straight from ``tcp_from`` to ``tcp_to``.

    A capsule of radius ``ee_radius`` around the segment against every object box inflated by
    ``object_margin`` (the held object, and objects named by a relation whose centre is within
    ``contact_radius`` of either end, are exempt), plus the end points against
    ``tcp_table_clearance``. ``[*S, *B]``.
    """
    options = graph.collision_options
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
        exempt = graph.align(graph.held_objects(), ndim)
        for tcp in (tcp_from, tcp_to):
            near = (position - tcp.unsqueeze(-2)).norm(dim=-1) < options.contact_radius
            exempt = exempt | (near & graph.related_objects)
    return total + (penalty * ~exempt).sum(-1)
