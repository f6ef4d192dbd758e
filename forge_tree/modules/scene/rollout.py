"""What a plan of joint tokens does to a scene: controller lag, forward kinematics and the attach model.

A plan is joint tokens ``[*S, *B, L, 8]`` (de-normalized ``pd_joint_pos`` targets: 7 arm joints and
the gripper command, -1 closed, +1 open). :func:`tracked_joints` passes the arm through the
controller's lag (:class:`~forge_tree.modules.scene.options.RolloutDynamics`), forward kinematics gives
the TCP path (and its orientation, where the robot model has ``tcp_pose``), and
:func:`~forge_tree.modules.scene.attach.attach_rollout` moves the objects the plan holds (and, with the
drag on, pushes) along with it. The result is a :class:`PlanRollout`, which the score terms read.
"""
from __future__ import annotations

from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from forge_tree.modules.scene import predicates as P
from forge_tree.modules.scene.attach import attach_rollout, gripper_closed
from forge_tree.modules.scene.graph import SceneGraph, SceneState
from forge_tree.modules.scene.options import PredicateOptions, RolloutDynamics

__all__ = [
    "Capsules",
    "KinematicsLike",
    "PlanRollout",
    "finger_gap",
    "forward_kinematics",
    "held_objects",
    "observed_gripper_command",
    "rollout",
    "tracked_joints",
]

_OPEN_GAP = 0.08  # finger gap (m) of the open Panda gripper, which the command +1 asks for
_CLOSING_GAP = 0.07  # a measured gap below this: the gripper is closing or closed
_CLOSED_BELOW = 0.0  # gripper commands below this close the gripper (pd_joint_pos: 1 open, -1 closed)


class KinematicsLike(Protocol):
    """What plan scoring needs from a robot model (:class:`~forge_tree.modules.robot.kinematics.PandaKinematics`)."""

    def tcp_position(self, joints: Tensor) -> Tensor: ...

    def link_capsules(self, joints: Tensor) -> tuple[Tensor, Tensor, Tensor]: ...


class Capsules(NamedTuple):
    """Link capsules of plan tokens: segment ends ``[..., L, K, 3]`` and radii ``[K]``."""

    start: Tensor
    end: Tensor
    radius: Tensor


class PlanRollout(NamedTuple):
    """Geometry of plans under the attach model.

    Attributes:
        tcp_position: ``[..., L, 3]``.
        closed: ``[..., L]`` bool, the gripper closed on each token.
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


def finger_gap(gripper: Tensor) -> Tensor:
    """The finger gap (m) a gripper command in ``[-1, 1]`` asks for.

    Examples:
        >>> finger_gap(torch.tensor([-1.0, 0.0, 1.0]))
        tensor([0.0000, 0.0400, 0.0800])
    """
    return _OPEN_GAP * (gripper.clamp(-1.0, 1.0) + 1.0) / 2.0


def forward_kinematics(kinematics: KinematicsLike, joints: Tensor) -> tuple[Tensor, Tensor | None, Capsules]:
    """TCP path, its rotations and link capsules, in one FK pass where the model has ``arm_geometry``."""
    if hasattr(kinematics, "arm_geometry"):
        geometry = kinematics.arm_geometry(joints)
        capsules = Capsules(geometry.capsule_start, geometry.capsule_end, geometry.capsule_radius)
        return geometry.tcp_position, geometry.tcp_rotation, capsules
    tcp, rotation = _tcp_path(kinematics, joints)
    return tcp, rotation, Capsules(*kinematics.link_capsules(joints))


def _tcp_path(kinematics: KinematicsLike, joints: Tensor) -> tuple[Tensor, Tensor | None]:
    """TCP positions and (where the robot model has ``tcp_pose``) rotations of plan tokens."""
    if hasattr(kinematics, "tcp_pose"):
        pose = kinematics.tcp_pose(joints)
        return pose[..., :3, 3], pose[..., :3, :3]
    return kinematics.tcp_position(joints), None


def tracked_joints(graph: SceneGraph, joints: Tensor, *, gain: float) -> Tensor:
    """Where the arm will be at each token of plans ``joints [*S, *B, L, 8]``, by the controller model.

    ``q_t = q_{t-1} + g (a_t - q_{t-1})`` for the 7 arm joints, with ``g`` the ``gain``
    (:attr:`RolloutDynamics.tracking_gain`) and ``q_{-1}`` the scene's observed ``arm_joints``; the
    gripper command is kept. Linear in the plan (a lower-triangular filter over tokens), so
    gradients pass. ``g = 1`` returns ``joints`` itself.

    Raises:
        KeyError: ``g < 1`` and the scene has no ``arm_joints`` to start from.
    """
    gain = float(gain)
    if gain == 1.0:
        return joints
    if "arm_joints" not in graph.gripper.keys():
        raise KeyError(
            f"tracking_gain={gain} starts the arm at the scene's observed joints, but the scene has no "
            "'arm_joints' entry (ManiSkillEnv writes it; scenes recorded before commit ea8233b lack it)"
        )
    length = joints.shape[-2]
    steps = torch.arange(length, device=joints.device, dtype=joints.dtype)
    lag = (steps[:, None] - steps[None, :]).clamp(min=0)
    kernel = gain * (1.0 - gain) ** lag * (steps[:, None] >= steps[None, :])  # [L, L]: a_s into q_t
    start_weight = (1.0 - gain) ** (steps + 1)  # [L]: q_{-1} into q_t
    start = graph.align(graph.gripper["arm_joints"].to(joints.dtype), joints.dim() - 2).unsqueeze(-2)
    arm = kernel @ joints[..., :7] + start_weight[:, None] * start
    return torch.cat([arm, joints[..., 7:]], dim=-1)


def held_objects(
    graph: SceneGraph,
    tolerances: PredicateOptions,
    dynamics: RolloutDynamics | None = None,
    state: SceneState | None = None,
) -> Tensor:
    """``[..., N]`` bool: the one object (at most) that ``grasped`` holds in ``state`` (default: the scene's).

    With the drag on (``dynamics.drag_height > 0``) an object also needs the finger gap wider than half
    its thinnest width: fingers closed past it press on it, empty, and drag it rather than hold it.
    """
    state = graph.state() if state is None else state
    ndim = state.tcp_position.dim() - 1
    tcp = state.tcp_position.unsqueeze(-2)
    reach_point = P.grasp_point(state.object_position, graph.align(graph.grasp_axis, ndim), tcp)
    closed_width = graph.align(graph.closed_width(tolerances), ndim)
    opening = state.gripper_opening.unsqueeze(-1)
    phi = P.grasped_violation(reach_point, tcp, opening, closed_width, radius=tolerances.grasp_radius)
    if dynamics is not None and dynamics.drags:
        empty = opening <= (closed_width - tolerances.grasp_slack) / 2.0
        phi = torch.where(empty, torch.full_like(phi, float("inf")), phi)
    distance = (reach_point - tcp).norm(dim=-1)
    candidate = torch.where(phi <= 0, distance, torch.full_like(distance, float("inf")))
    nearest = candidate.argmin(-1, keepdim=True)
    one_hot = torch.arange(len(graph.object_names), device=phi.device) == nearest
    return one_hot & (phi <= 0).any(-1, keepdim=True)


def observed_gripper_command(
    graph: SceneGraph, tolerances: PredicateOptions, dynamics: RolloutDynamics | None = None
) -> Tensor:
    """``[*S]`` the gripper command (-1 closed, +1 open) that leaves the observed gripper as it is.

    Closed where :func:`rollout` counts the gripper closed before a plan's first token: an object is
    held, or the measured gap is under 7 cm. A token that pairs the observed arm joints with this
    command judges the configuration as it is, a held object still held (a finger *position* in
    the command's place would read as open, and drop it).
    """
    now = graph.state()
    closed = held_objects(graph, tolerances, dynamics).any(-1) | (now.gripper_opening < _CLOSING_GAP)
    return torch.where(closed, -1.0, 1.0).to(now.gripper_opening)


def rollout(
    graph: SceneGraph,
    joints: Tensor,
    *,
    kinematics: KinematicsLike,
    tolerances: PredicateOptions,
    dynamics: RolloutDynamics,
    tcp_position: Tensor | None = None,
    tcp_rotation: Tensor | None = None,
) -> PlanRollout:
    """Forward kinematics plus the attach model for plans ``joints [*S, *B, L, 8]``.

    Held objects turn with the plan's wrist where the robot model gives the TCP's orientation. The
    joints are taken as they are: pass them through :func:`tracked_joints` first for the lag.

    Keyword Args:
        kinematics: the robot model.
        tolerances: the grasp radius and slack of the attach model.
        dynamics: the drag.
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
        tcp, tcp_rotation = _tcp_path(kinematics, joints)
    gripper = joints[..., 7]
    closed = gripper_closed(gripper, threshold=_CLOSED_BELOW)
    now = graph.state()
    held = held_objects(graph, tolerances, dynamics)
    was_closed = held.any(-1) | (now.gripper_opening < _CLOSING_GAP)
    attached = attach_rollout(
        tcp,
        closed,
        graph.align(now.object_position, ndim),
        grasp_radius=tolerances.grasp_radius,
        grasp_axis=graph.align(graph.grasp_axis, ndim),
        held=graph.align(held, ndim),
        tcp_start=graph.align(now.tcp_position, ndim),
        was_closed=graph.align(was_closed, ndim),
        tcp_rotation=tcp_rotation,
        object_rotation=None if tcp_rotation is None else graph.align(graph.object_rotation, ndim),
        tcp_rotation_start=None if tcp_rotation is None else graph.align(graph.tcp_rotation, ndim),
        drag_radius=dynamics.drag_radius,
        drag_height=dynamics.drag_height,
    )
    opening = finger_gap(gripper)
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
