"""What an env action is, per control mode, and the joint targets a plan of them amounts to.

The scene graph reasons about joint targets (forward kinematics gives the TCP, the link capsules and
what the gripper holds). A head may plan in another action space; :class:`ActionSpace` says how its
actions are bounded, which action keeps the arm where it is, and which joint targets a plan of
its actions reaches from the observed joints:

- :class:`JointTargets` (``pd_joint_pos``): 7 absolute arm joint targets and the gripper; a plan is
  its own joint targets.
- :class:`EEDisplacements` (``pd_ee_delta_pos``): a TCP displacement in the robot's root frame,
  ``[-1, 1]`` for ``[-step_limit, step_limit]`` m per axis, and the gripper. ManiSkill's controller
  moves the TCP there and keeps its orientation, by inverse kinematics from the current joints;
  :meth:`EEDisplacements.joint_targets` does the same along a plan with damped least squares (a
  finite-difference Jacobian): the tokens' goals compose from the observed TCP, a few solves walk the
  plan from the observed joints, and then all tokens are solved at once, so a plan of displacements is
  scored like a plan of joint targets at the cost of a few forward-kinematics passes.
- :class:`EEPoseDisplacements` (``pd_ee_delta_pose``): the same displacement, a turn of the TCP and
  the gripper. ManiSkill's controller reads the turn as XYZ Euler angles of ``-rot_limit`` rad per unit
  (its ``rot_lower``, the vector clipped to norm 1) applied about the root frame's axes at the TCP;
  the inverse kinematics then aims at the turned orientation instead of the kept one.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor

from forge_tree.modules.robot.action_frames import action_reference
from forge_tree.modules.robot.kinematics import PandaKinematics

__all__ = [
    "ACTION_SPACES", "ActionSpace", "EEDisplacements", "EEPoseDisplacements", "JointTargets", "action_space", "euler_xyz_matrix",
]

_NUM_JOINTS = 7
_GRIPPER_RANGE = (-1.0, 1.0)  # both control modes' gripper command: -1 closed, 1 open


class ActionSpace(ABC):
    """An env's action space, as planning needs it (see the module docstring); subclasses set
    :attr:`control_mode` and :attr:`dim`."""

    control_mode: str
    dim: int

    @abstractmethod
    def bounds(self) -> tuple[Tensor, Tensor]:
        """``(low [dim], high [dim])`` that actions are clipped into."""

    @abstractmethod
    def still(self, observation: Tensor) -> Tensor:
        """The action ``[..., dim]`` that keeps the arm where ``observation [..., d_obs]`` has it (gripper 0)."""

    @abstractmethod
    def joint_targets(self, actions: Tensor, observation: Tensor) -> Tensor:
        """Joint targets ``[..., L, 8]`` of a plan ``actions [..., L, dim]`` that starts at ``observation [..., d_obs]``."""


class JointTargets(ActionSpace):
    """``pd_joint_pos``: actions are the joint targets.

    Examples:
        >>> import torch
        >>> space = JointTargets(PandaKinematics())
        >>> plan = torch.zeros(3, 8)
        >>> torch.equal(space.joint_targets(plan, torch.zeros(48)), plan), space.still(torch.arange(9.0)).tolist()
        (True, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.0])
    """

    control_mode = "pd_joint_pos"
    dim = _NUM_JOINTS + 1

    def __init__(self, kinematics: PandaKinematics) -> None:
        self.kinematics = kinematics

    def bounds(self) -> tuple[Tensor, Tensor]:
        low, high = self.kinematics.joint_limits
        return (
            torch.cat([low.float(), torch.tensor(_GRIPPER_RANGE[:1])]),
            torch.cat([high.float(), torch.tensor(_GRIPPER_RANGE[1:])]),
        )

    def still(self, observation: Tensor) -> Tensor:
        return action_reference(torch.as_tensor(observation).float(), self.dim)

    def joint_targets(self, actions: Tensor, observation: Tensor) -> Tensor:
        return actions


class EEDisplacements(ActionSpace):
    """``pd_ee_delta_pos``: a TCP displacement (orientation kept) and the gripper.

    Keyword Args:
        step_limit: metres per axis that the action 1 stands for (ManiSkill's Panda: 0.1).
        iterations: damped least-squares steps at each knot and over the whole plan.
        damping: the damping ``lambda`` of ``dq = J^T (J J^T + lambda^2 I)^-1 e``.
        orientation_weight: metres per unit of axis error (the TCP's x and z axes against the ones
            the token starts from): how strongly the orientation is kept.
        knot_spacing: tokens between the knots that inverse kinematics solves along the plan before it
            solves all tokens at once (:meth:`joint_targets`).

    Examples:
        >>> import torch
        >>> kin = PandaKinematics()
        >>> space = EEDisplacements(kin)
        >>> joints = torch.tensor([0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.785])
        >>> plan = torch.tensor([[0.1, 0.0, 0.0, 1.0]]).repeat(5, 1)  # 1 cm along +x per step, 5 steps
        >>> targets = space.joint_targets(plan, joints)
        >>> moved = kin.tcp_position(targets[-1]) - kin.tcp_position(joints)
        >>> [round(v, 3) + 0.0 for v in moved.tolist()]
        [0.05, 0.0, 0.0]
    """

    control_mode = "pd_ee_delta_pos"
    dim = 4

    def __init__(
        self,
        kinematics: PandaKinematics,
        *,
        step_limit: float = 0.1,
        iterations: int = 2,
        damping: float = 1e-3,
        orientation_weight: float = 0.1,
        knot_spacing: int = 8,
    ) -> None:
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if knot_spacing < 1:
            raise ValueError(f"knot_spacing must be >= 1, got {knot_spacing}")
        self.knot_spacing = int(knot_spacing)
        self.kinematics = kinematics
        self.step_limit = float(step_limit)
        self.iterations = int(iterations)
        self.damping = float(damping)
        self.orientation_weight = float(orientation_weight)

    def bounds(self) -> tuple[Tensor, Tensor]:
        return torch.full((self.dim,), -1.0), torch.full((self.dim,), 1.0)

    def still(self, observation: Tensor) -> Tensor:
        return observation.new_zeros(*observation.shape[:-1], self.dim)

    def _pose(self, q: Tensor) -> Tensor:
        """``[..., 9]``: TCP position and, weighted, its x and z axes."""
        rotation, position = self.kinematics.frames(q, ["panda_hand_tcp"])
        rotation, position = rotation[..., 0, :, :], position[..., 0, :]
        w = self.orientation_weight
        return torch.cat([position, w * rotation[..., :, 0], w * rotation[..., :, 2]], dim=-1)

    def _pose_and_jacobian(self, q: Tensor, eps: float = 1e-3) -> tuple[Tensor, Tensor]:
        """:meth:`_pose` ``[..., 9]`` (differentiable) and its finite-difference Jacobian ``[..., 9, 7]``
        (no graph), from one forward-kinematics pass over ``q`` and its 7 shifts."""
        shifted = q.unsqueeze(-2) + eps * torch.eye(_NUM_JOINTS, dtype=q.dtype, device=q.device)
        poses = self._pose(torch.cat([q.unsqueeze(-2), shifted.detach()], dim=-2))
        pose = poses[..., 0, :]
        jacobian = ((poses[..., 1:, :] - pose.unsqueeze(-2)) / eps).detach().transpose(-1, -2)
        return pose, jacobian

    def _goal(self, pose: Tensor, step: Tensor) -> Tensor:
        """The pose ``[..., 9]`` (:meth:`_pose`'s layout) that token ``step`` aims the TCP at from ``pose``:
        moved by the displacement, its orientation where the token starts."""
        return torch.cat([pose[..., :3] + self.step_limit * step[..., :3].clamp(-1, 1), pose[..., 3:]], dim=-1)

    def _goals(self, pose: Tensor, actions: Tensor) -> Tensor:
        """The poses ``[..., L, 9]`` that the tokens of ``actions`` aim the TCP at, one after another from
        ``pose`` (:meth:`_goal` composed along the plan; no kinematics)."""
        goals = []
        for step in actions.unbind(-2):
            pose = self._goal(pose, step)
            goals.append(pose)
        return torch.stack(goals, dim=-2)

    def _ik_step(self, q: Tensor, goal: Tensor) -> Tensor:
        """One damped least-squares step of the joints ``q [..., 7]`` toward ``goal [..., 9]``, within the limits."""
        pose, jac = self._pose_and_jacobian(q)
        eye = torch.eye(9, dtype=q.dtype, device=q.device)
        gram = jac @ jac.transpose(-1, -2) + self.damping**2 * eye
        dq = (jac.transpose(-1, -2) @ torch.linalg.solve(gram, (goal - pose).unsqueeze(-1))).squeeze(-1)
        low, high = (b.to(q) for b in self.kinematics.joint_limits)
        return torch.minimum(torch.maximum(q + dq, low), high)

    def joint_targets(self, actions: Tensor, observation: Tensor) -> Tensor:
        """Joint targets of a plan, solved for all tokens at once after a few solves along it.

        The tokens' goals compose from the observed TCP (:meth:`_goals`). Inverse kinematics then walks the
        plan from the observed joints through every ``knot_spacing``-th token (and the last), ``iterations``
        steps at each; the joints between knots start where the straight line between the knots' joints puts
        them, and ``iterations`` steps over all tokens at once refine every token to its goal. A
        forward-kinematics pass per step serves the whole plan, instead of one per token.

        Gradients reach the tokens through the goals of the last step alone, ``dq = J^+ d goal`` with the
        damped pseudo-inverse at the solution: the derivative of the solved joints, without a backward
        through the kinematics of every step.
        """
        if actions.shape[-1] != self.dim:
            raise ValueError(f"{self.control_mode} plans have {self.dim}-D actions, got shape {tuple(actions.shape)}")
        q = _joints(observation).to(actions.dtype).expand(*actions.shape[:-2], _NUM_JOINTS).detach()
        goals = self._goals(self._pose(q), actions)
        fixed = goals.detach()
        length = actions.shape[-2]
        knots = list(range(self.knot_spacing - 1, length, self.knot_spacing))
        if not knots or knots[-1] != length - 1:
            knots.append(length - 1)
        solved = [q]
        for k in knots:
            for _ in range(self.iterations):
                q = self._ik_step(q, fixed[..., k, :])
            solved.append(q)
        solved = torch.stack(solved, dim=-2)  # [..., 1 + K, 7]: the observed joints, then each knot's
        starts = [-1] + knots
        after = [next(i for i, k in enumerate(knots) if k >= j) for j in range(length)]  # the knot at or after j
        weight = torch.tensor(
            [(j - starts[a]) / (knots[a] - starts[a]) for j, a in enumerate(after)], dtype=q.dtype, device=q.device
        ).unsqueeze(-1)
        below, above = solved[..., after, :], solved[..., [a + 1 for a in after], :]
        q = below + weight * (above - below)
        for i in range(self.iterations):
            q = self._ik_step(q, goals if i == self.iterations - 1 else fixed)
        return torch.cat([q, actions[..., -1:]], dim=-1)


class EEPoseDisplacements(EEDisplacements):
    """``pd_ee_delta_pose``: a TCP displacement, a turn of the TCP and the gripper (7 entries).

    The turn ``r = action[3:6]`` is ManiSkill's: clipped to norm 1, scaled by ``-rot_limit`` (the
    controller multiplies by its ``rot_lower``) and read as XYZ Euler angles, ``R = Rx Ry Rz``, that turn
    the TCP about the root frame's axes: ``R_target = R R_tcp``. The other options are
    :class:`EEDisplacements`'s.

    Keyword Args:
        rot_limit: radians per unit of the turn (ManiSkill's Panda: 0.1).

    Examples:
        >>> import torch
        >>> kin = PandaKinematics()
        >>> space = EEPoseDisplacements(kin)
        >>> joints = torch.tensor([0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.785])
        >>> plan = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0]]).repeat(3, 1)  # 0.1 rad about +z, 3 steps
        >>> targets = space.joint_targets(plan, joints)
        >>> before, _ = kin.frames(joints, ["panda_hand_tcp"])
        >>> after, _ = kin.frames(targets[-1], ["panda_hand_tcp"])
        >>> turn = after[0] @ before[0].transpose(-1, -2)  # R_target R_tcp^T: 0.3 rad about z
        >>> round(float(torch.atan2(turn[1, 0], turn[0, 0])), 2)
        0.3
    """

    control_mode = "pd_ee_delta_pose"
    dim = 7

    def __init__(self, kinematics: PandaKinematics, *, rot_limit: float = 0.1, **options: float) -> None:
        super().__init__(kinematics, **options)
        self.rot_limit = float(rot_limit)

    def _goal(self, pose: Tensor, step: Tensor) -> Tensor:
        turn = step[..., 3:6]
        norm = turn.norm(dim=-1, keepdim=True)
        turn = torch.where(norm > 1, turn / norm.clamp_min(1e-12), turn)
        rotation = euler_xyz_matrix(-self.rot_limit * turn)
        moved = super()._goal(pose, step)  # displaced, orientation kept
        axes = moved[..., 3:].unflatten(-1, (2, 3)).unsqueeze(-1)  # the weighted x and z axes, as columns
        turned = (rotation.unsqueeze(-3) @ axes).squeeze(-1).flatten(-2)
        return torch.cat([moved[..., :3], turned], dim=-1)


def euler_xyz_matrix(angles: Tensor) -> Tensor:
    """Rotation matrices ``[..., 3, 3]`` of XYZ Euler angles ``[..., 3]``: ``Rx(a) Ry(b) Rz(c)``, the
    convention of ManiSkill's (PyTorch3D's) ``euler_angles_to_matrix(angles, "XYZ")``.

    Examples:
        >>> import math, torch
        >>> (euler_xyz_matrix(torch.tensor([0.0, 0.0, math.pi / 2])).round() + 0.0).tolist()
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    cos, sin = angles.cos().unbind(-1), angles.sin().unbind(-1)
    one, zero = torch.ones_like(angles[..., 0]), torch.zeros_like(angles[..., 0])

    def matrix(*rows: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)

    rx = matrix((one, zero, zero), (zero, cos[0], -sin[0]), (zero, sin[0], cos[0]))
    ry = matrix((cos[1], zero, sin[1]), (zero, one, zero), (-sin[1], zero, cos[1]))
    rz = matrix((cos[2], -sin[2], zero), (sin[2], cos[2], zero), (zero, zero, one))
    return rx @ ry @ rz


ACTION_SPACES: dict[str, type[ActionSpace]] = {
    "pd_joint_pos": JointTargets, "pd_ee_delta_pos": EEDisplacements, "pd_ee_delta_pose": EEPoseDisplacements,
}


def action_space(control_mode: str, kinematics: PandaKinematics | None = None) -> ActionSpace:
    """The :class:`ActionSpace` of ``control_mode``.

    Examples:
        >>> action_space("pd_ee_delta_pos").dim
        4
    """
    if control_mode not in ACTION_SPACES:
        raise ValueError(f"unsupported control_mode {control_mode!r}; choose one of {list(ACTION_SPACES)}")
    return ACTION_SPACES[control_mode](kinematics if kinematics is not None else PandaKinematics())


def _joints(observation: Tensor) -> Tensor:
    observation = torch.as_tensor(observation)
    if observation.shape[-1] < _NUM_JOINTS:
        raise ValueError(
            f"the arm's joints are the first {_NUM_JOINTS} observation entries; got observations of "
            f"size {observation.shape[-1]}"
        )
    return observation[..., :_NUM_JOINTS].float()
