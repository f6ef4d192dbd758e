"""One demonstration episode as arrays, the stage vocabulary, and the episode's TCP path."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from forge_tree.modules.robot.kinematics import PandaKinematics

__all__ = ["Episode", "PHASES", "episode_tcp_positions"]

PHASES: tuple[str, ...] = ("reach", "grasp", "lift", "move", "align", "place", "insert", "release")
"""Stage names, in the order their indices are stored (``phase`` arrays index into it)."""


@dataclass
class Episode:
    """One demonstration episode.

    Attributes:
        actions: ``[T, A]`` float32 actions of ``control_mode``: ``pd_joint_pos`` targets (7 joints and
            the gripper), ``pd_ee_delta_pos`` TCP displacements (3 and the gripper) or ``pd_ee_delta_pose``
            displacements and turns (3, 3 and the gripper).
        observations: ``[T+1, D]`` float32 state observations (the last one follows the last action).
        success: ``[T]`` bool success flag after each action.
        stage_id: ``[T]`` int64 stage index of each action, or None when the file has no labels.
        phase: ``[T]`` int64 index into :data:`PHASES`, or None.
        tcp_pose: ``[T+1, 7]`` TCP pose (position, wxyz quaternion), or None.
        scene: nested dict of ``[T+1, ...]`` arrays (per object position / orientation / half_size,
            ``tcp_position``, ``gripper_opening``, ``goal_position``), or None.
        env_id: the ManiSkill task id.
        control_mode: the ManiSkill control mode the actions drive.
        seed: the episode's reset seed.
        episode_id: the id in its file.
    """

    actions: np.ndarray
    observations: np.ndarray
    success: np.ndarray
    stage_id: np.ndarray | None = None
    phase: np.ndarray | None = None
    tcp_pose: np.ndarray | None = None
    scene: dict[str, Any] | None = None
    env_states: dict[str, Any] | None = None
    env_id: str = ""
    control_mode: str = "pd_joint_pos"
    seed: int | None = None
    episode_id: int = 0
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def stages(self) -> list[dict[str, Any]]:
        """``[{"name", "start", "end"}]`` with ``end`` inclusive, from ``stage_id`` and ``phase``."""
        if self.stage_id is None:
            return []
        out = []
        ids = self.stage_id
        bounds = np.flatnonzero(np.diff(ids)) + 1
        starts = np.concatenate([[0], bounds])
        ends = np.concatenate([bounds - 1, [len(ids) - 1]])
        for s, e in zip(starts, ends):
            name = PHASES[int(self.phase[s])] if self.phase is not None else f"stage_{int(ids[s])}"
            out.append({"name": name, "start": int(s), "end": int(e)})
        return out



def episode_tcp_positions(episode: Episode, kinematics=None) -> np.ndarray:
    """TCP positions ``[T+1, 3]``: recorded ones, else FK of the observed joint angles."""
    if episode.tcp_pose is not None:
        return np.asarray(episode.tcp_pose[:, :3], dtype=np.float32)
    if kinematics is None:
        kinematics = PandaKinematics()
    with torch.no_grad():
        qpos = torch.as_tensor(episode.observations[:, :7])
        return kinematics.tcp_position(qpos).numpy()
