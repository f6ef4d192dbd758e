"""Action frames of plan tokens: absolute joint targets, or targets relative to the current joints."""
from __future__ import annotations

import torch

__all__ = ["ACTION_FRAMES", "action_reference"]

ACTION_FRAMES = ("absolute", "relative")
_NUM_JOINTS = 7


def action_reference(observation: torch.Tensor, action_dim: int = _NUM_JOINTS + 1) -> torch.Tensor:
    """The offset of ``"relative"`` action tokens: the arm's joint positions, 0 for the gripper.

    ManiSkill's state observation of a Panda starts with its 9 ``qpos`` entries, so the first 7
    observation entries are the arm's joint angles. A relative token is ``action - reference`` with
    the reference taken at the window's first step; the gripper command stays absolute.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.robot.action_frames import action_reference
        >>> action_reference(torch.arange(10.0).reshape(1, 10)).tolist()
        [[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.0]]
    """
    observation = torch.as_tensor(observation)
    if observation.shape[-1] < _NUM_JOINTS:
        raise ValueError(
            f"relative actions need the joint positions in the first {_NUM_JOINTS} observation entries; "
            f"got observations of size {observation.shape[-1]}"
        )
    joints = observation[..., :_NUM_JOINTS]
    pad = joints.new_zeros(*joints.shape[:-1], action_dim - _NUM_JOINTS)
    return torch.cat([joints, pad], dim=-1)
