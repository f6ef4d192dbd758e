"""Control modes: the motion planner's ``pd_joint_pos`` and ManiSkill's ``pd_ee_delta_pos`` / ``pd_ee_delta_pose``.

ManiSkill's motion-planning solutions drive ``pd_joint_pos`` (7 absolute arm joint targets and the
gripper command). ManiSkill's Diffusion Policy baseline learns end-effector deltas instead:
``pd_ee_delta_pos``, a TCP displacement in the robot's root frame, scaled so that ``[-1, 1]`` is
``[-10, 10]`` cm per step, and the same gripper command; ``pd_ee_delta_pose``, the same displacement
and a turn of the TCP (0.1 rad per unit), for tasks whose grasps turn the hand (StackPyramid, the
peg). :func:`replay_as_ee_delta` turns a joint-target episode into either action space the way
ManiSkill's ``replay_trajectory -c pd_ee_delta_pos`` (``-c pd_ee_delta_pose``) does: each joint
target becomes the TCP pose it reaches under forward kinematics, and the ee controller is stepped
toward it (again, up to ``max_repeats`` times, while the step is clipped).
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from forge_tree.modules.robot.action_spaces import ACTION_SPACES

__all__ = ["ACTION_DIMS", "CONTROL_MODES", "EE_CONTROL_MODES", "check_control_mode", "replay_as_ee_delta"]

CONTROL_MODES: tuple[str, ...] = tuple(ACTION_SPACES)
ACTION_DIMS: dict[str, int] = {mode: space.dim for mode, space in ACTION_SPACES.items()}
"""Action size of each control mode on the Panda: 7 joints, 3 TCP coordinates or 3 coordinates and 3 turns,
then the gripper."""

EE_CONTROL_MODES: tuple[str, ...] = ("pd_ee_delta_pos", "pd_ee_delta_pose")
"""The end-effector delta modes, whose demonstrations are joint targets replayed (:func:`replay_as_ee_delta`)."""


def check_control_mode(control_mode: str) -> str:
    """Returns ``control_mode`` if this library drives it, else raises naming the supported ones.

    Examples:
        >>> check_control_mode("pd_ee_delta_pos")
        'pd_ee_delta_pos'
    """
    if control_mode not in CONTROL_MODES:
        raise ValueError(f"unsupported control_mode {control_mode!r}; choose one of {list(CONTROL_MODES)}")
    return control_mode


def replay_as_ee_delta(
    env: Any, joint_actions: Sequence[np.ndarray], *, seed: int, max_repeats: int = 4
) -> list[int]:
    """Replays ``pd_joint_pos`` targets in an ee-delta env; returns each new step's source step.

    ``env`` is a ManiSkill gym env (or a wrapper of one) built with ``control_mode="pd_ee_delta_pos"``
    or ``"pd_ee_delta_pose"``; it is reset with ``seed`` and stepped. For source step ``t`` the target is
    the TCP pose forward kinematics gives for the arm at ``joint_actions[t][:7]`` (the fingers as they
    are); the action is the displacement to it from the current TCP (and, for ``pd_ee_delta_pose``, the
    turn: ManiSkill's ``(tcp * target^-1).q`` as a compact axis-angle, which its controller's negative
    ``rot_lower`` turns into ``target * tcp^-1``), in units of the controller's limits. A displacement
    past the limits is clipped (a turn past norm 1 scaled to it) and the step is repeated toward the
    same target, at most ``max_repeats`` times, as ManiSkill's converter does. The gripper command is
    copied.

    Returns:
        ``source[j]``: the index of the joint target that the ``j``-th ee step moved toward.
    """
    import sapien
    from mani_skill.trajectory.utils.actions.conversion import delta_pose_to_pd_ee_delta
    from mani_skill.utils.structs.pose import Pose

    env.reset(seed=seed)  # first: a task that reconfigures on reset (PegInsertionSide) builds a new agent
    u = env.unwrapped
    arm = u.agent.controller.controllers["arm"]
    kind = type(arm).__name__
    if kind not in ("PDEEPosController", "PDEEPoseController") or not arm.config.use_delta or arm.config.use_target:
        raise ValueError(
            f"replay_as_ee_delta needs an env built with control_mode in {list(EE_CONTROL_MODES)}; its arm "
            f"controller is {kind}"
        )
    pos_only = kind == "PDEEPosController"
    robot = u.agent.robot
    pin = robot.create_pinocchio_model()
    arm_joints = arm.active_joint_indices.cpu().numpy()
    source: list[int] = []
    for t, joint_action in enumerate(joint_actions):
        qpos = robot.get_qpos().cpu().numpy()[0].copy()
        qpos[arm_joints] = np.asarray(joint_action[: len(arm_joints)], dtype=qpos.dtype)
        pin.compute_forward_kinematics(qpos)
        target = Pose.create(robot.pose.sp * pin.get_link_pose(arm.ee_link.index))
        for _ in range(max_repeats):
            tcp = arm.ee_link.pose
            delta = (target.p - tcp.p).cpu().numpy()[0]
            turn = [1.0, 0.0, 0.0, 0.0] if pos_only else (tcp.sp * target.sp.inv()).q
            step = delta_pose_to_pd_ee_delta(arm, sapien.Pose(delta, turn), pos_only=pos_only)
            clipped = bool(np.abs(step[:3]).max() > 1)
            step[:3] = np.clip(step[:3], -1, 1)
            if not pos_only and np.linalg.norm(step[3:]) > 1:
                step[3:] = step[3:] / np.linalg.norm(step[3:])
                clipped = True
            action = np.concatenate([step, np.asarray(joint_action[-1:])]).astype(np.float32)
            env.step(action)
            source.append(t)
            if not clipped:
                break
    return source
