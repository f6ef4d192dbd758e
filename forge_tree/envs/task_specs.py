"""What forge-tree knows about each supported ManiSkill task.

For every task: its language instruction, the objects whose pose and size make up the privileged
``scene`` state, the task's goal position where it has one, and an evaluation step limit (ManiSkill's
defaults are shorter than the motion-planner demonstrations a policy imitates).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch

__all__ = ["ObjectSpec", "TaskSpec", "TASKS", "get_task_spec", "supported_tasks"]

# A reader returns (position [N, 3], orientation wxyz [N, 4], half_size [N, 3]) from the unwrapped env.
PoseReader = Callable[[Any], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class ObjectSpec:
    """One scene node of a task: a name and how to read its pose and half extents."""

    name: str
    read: PoseReader


@dataclass(frozen=True)
class TaskSpec:
    """Static description of a supported ManiSkill task."""

    env_id: str
    instruction: str
    objects: tuple[ObjectSpec, ...]
    goal: Callable[[Any], torch.Tensor] | None = None
    max_episode_steps: int = 200


def _broadcast(half_size: Any, like: torch.Tensor) -> torch.Tensor:
    hs = torch.as_tensor(half_size, dtype=like.dtype, device=like.device)
    return hs.expand(like.shape[0], 3) if hs.ndim == 1 else hs.reshape(like.shape[0], 3)


def _actor(attr: str, half_size: Any) -> PoseReader:
    def read(env: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pose = getattr(env, attr).pose
        hs = half_size(env) if callable(half_size) else half_size
        return pose.p, pose.q, _broadcast(hs, pose.p)

    return read


def _pose_property(attr: str, half_size: Any) -> PoseReader:
    def read(env: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pose = getattr(env, attr)
        hs = half_size(env) if callable(half_size) else half_size
        return pose.p, pose.q, _broadcast(hs, pose.p)

    return read


def _peg_hole_half_size(env: Any) -> torch.Tensor:
    """The hole as a channel: as deep as ManiSkill's box (half depth = the peg's half length), open ``r``."""
    r = env.box_hole_radii.reshape(-1, 1)
    depth = env.peg_half_sizes[:, :1].to(r)
    return torch.cat([depth, r, r], dim=-1)


_CUBE = (0.02, 0.02, 0.02)

TASKS: dict[str, TaskSpec] = {
    spec.env_id: spec
    for spec in (
        TaskSpec(
            env_id="PickCube-v1",
            instruction="pick up the red cube and move it to the goal position",
            objects=(ObjectSpec("cube", _actor("cube", lambda e: [float(e.cube_half_size)] * 3)),),
            goal=lambda e: e.goal_site.pose.p,
            max_episode_steps=100,
        ),
        TaskSpec(
            env_id="PushCube-v1",
            instruction="push the cube to the goal position",
            objects=(ObjectSpec("cube", _actor("obj", lambda e: [float(e.cube_half_size)] * 3)),),
            goal=lambda e: e.goal_region.pose.p,
            max_episode_steps=100,
        ),
        TaskSpec(
            env_id="StackCube-v1",
            instruction="stack the red cube on top of the green cube",
            objects=(
                ObjectSpec("cubeA", _actor("cubeA", _CUBE)),
                ObjectSpec("cubeB", _actor("cubeB", _CUBE)),
            ),
            max_episode_steps=200,
        ),
        TaskSpec(
            env_id="StackPyramid-v1",
            instruction=(
                "put the red cube next to the green cube, then stack the blue cube on top of both"
            ),
            objects=(
                ObjectSpec("cubeA", _actor("cubeA", _CUBE)),
                ObjectSpec("cubeB", _actor("cubeB", _CUBE)),
                ObjectSpec("cubeC", _actor("cubeC", _CUBE)),
            ),
            max_episode_steps=500,
        ),
        TaskSpec(
            env_id="PegInsertionSide-v1",
            instruction="insert the peg into the hole on the side of the box",
            objects=(
                ObjectSpec("peg", _actor("peg", lambda e: e.peg_half_sizes)),
                ObjectSpec("hole", _pose_property("box_hole_pose", _peg_hole_half_size)),
            ),
            goal=lambda e: e.goal_pose.p,
            max_episode_steps=400,
        ),
        TaskSpec(
            env_id="PlugCharger-v1",
            instruction="plug the charger into the receptacle",
            objects=(
                ObjectSpec("charger", _actor("charger", (0.02, 0.015, 0.012))),
                # the receptacle turned half round (ManiSkill's goal pose, at its position): its x
                # axis then points into the socket, the convention of ``inserted``; the actor's own
                # x axis points out, towards the charger
                ObjectSpec("receptacle", _pose_property("goal_pose", (0.01, 0.05, 0.05))),
            ),
            goal=lambda e: e.goal_pose.p,
            max_episode_steps=400,
        ),
    )
}


def supported_tasks() -> list[str]:
    """Ids of the ManiSkill tasks forge-tree supports."""
    return sorted(TASKS)


def get_task_spec(env_id: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``env_id``; unknown ids raise a ``ValueError`` listing the known ones."""
    try:
        return TASKS[env_id]
    except KeyError:
        raise ValueError(
            f"Unknown task id {env_id!r}. Supported tasks: {', '.join(supported_tasks())}."
        ) from None
