"""Synthetic stage-annotated windows with the keys of ``forge_tree.data.windows``, for smoke runs.

Each episode moves the Panda from a start configuration to a via configuration with the gripper
open (stage 0), closes it and moves on to a goal configuration (stage 1). The observation holds the
start, via and goal configurations (normalized), so the trajectory is a function of the context and
a head can learn it. Goals are FK of the joint targets, exactly what the loss's ``pos3`` computes.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.robot.kinematics import PandaKinematics

__all__ = ["PANDA_REST", "synthetic_windows"]

PANDA_REST = (0.0, math.pi / 8, 0.0, -5 * math.pi / 8, 0.0, 3 * math.pi / 4, math.pi / 4)
_OPEN, _CLOSED = 0.04, -0.01


def _episode_joints(gen: torch.Generator, num: int, length: int, spread: float):
    rest = torch.tensor(PANDA_REST)
    q = rest + spread * torch.randn(num, 3, 7, generator=gen)
    boundary = torch.randint(length // 3, 2 * length // 3, (num,), generator=gen)
    steps = torch.arange(length)
    before = steps[None] <= boundary[:, None]
    # smooth (cosine) interpolation inside each stage
    s0 = (steps[None] / boundary[:, None].clamp_min(1)).clamp(0, 1)
    s1 = ((steps[None] - boundary[:, None]) / (length - 1 - boundary[:, None]).clamp_min(1)).clamp(
        0, 1
    )
    w0 = (0.5 - 0.5 * torch.cos(math.pi * s0))[..., None]
    w1 = (0.5 - 0.5 * torch.cos(math.pi * s1))[..., None]
    arm = torch.where(
        before[..., None],
        q[:, None, 0] + w0 * (q[:, None, 1] - q[:, None, 0]),
        q[:, None, 1] + w1 * (q[:, None, 2] - q[:, None, 1]),
    )
    grip = torch.where(before, _OPEN, _CLOSED)[..., None]
    return torch.cat([arm, grip], -1), q, boundary


def synthetic_windows(
    num_episodes: int = 64,
    horizon: int = 16,
    *,
    episode_length: int | None = None,
    spread: float = 0.3,
    seed: int = 0,
    kinematics: PandaKinematics | None = None,
) -> tuple[TensorDict, Normalizer, Normalizer]:
    """Windows ``[N]`` of length ``horizon`` from synthetic two-stage episodes.

    Every window start in ``[0, episode_length - horizon // 2]`` is used, so windows near an
    episode's end are padded (last token repeated, ``valid == False``).

    Args:
        num_episodes (int, optional): number of episodes. Defaults to ``64``.
        horizon (int, optional): window length ``L``. Defaults to ``16``.

    Keyword Args:
        episode_length (int, optional): tokens per episode. Defaults to ``2.5 * horizon``.
        spread (float, optional): std (rad) of the random configurations around the rest pose.
        seed (int, optional): generator seed. Defaults to ``0``.
        kinematics (PandaKinematics, optional): FK for the goals. Defaults to a new one.

    Returns:
        ``(windows, action_normalizer, observation_normalizer)``; windows carry normalized
        ``action`` and ``observation``.

    Examples:
        >>> from forge_tree.training.synthetic import synthetic_windows
        >>> windows, action_norm, obs_norm = synthetic_windows(4, 16)
        >>> windows["action"].shape[1:], windows["observation"].shape[-1]
        (torch.Size([16, 8]), 21)
    """
    length = episode_length if episode_length is not None else int(2.5 * horizon)
    if length < horizon:
        raise ValueError(f"episode_length ({length}) must be >= horizon ({horizon}).")
    gen = torch.Generator().manual_seed(seed)
    kin = kinematics if kinematics is not None else PandaKinematics()
    joints, q, boundary = _episode_joints(gen, num_episodes, length, spread)
    action_norm = Normalizer.from_data(joints.reshape(-1, 8))
    # goals from the tokens as the loss sees them (clipped to 3 sigma), so clean data has zero loss
    joints = action_norm.denormalize(action_norm.normalize(joints))
    with torch.no_grad():
        tcp = kin.tcp_position(joints)  # [E, T, 3]
    steps = torch.arange(length)
    stage_id = (steps[None] > boundary[:, None]).long()
    stage_end = (steps[None] == boundary[:, None]) | (steps[None] == length - 1)
    end_index = torch.where(stage_id == 0, boundary[:, None], length - 1)
    stage_goal = tcp.gather(1, end_index[..., None].expand(-1, -1, 3))

    starts = torch.arange(0, length - horizon // 2 + 1)
    ep = torch.arange(num_episodes).repeat_interleave(len(starts))
    start = starts.repeat(num_episodes)
    index = start[:, None] + torch.arange(horizon)[None]
    valid = index < length
    index = index.clamp_max(length - 1)
    take = lambda x: x[ep[:, None], index]  # noqa: E731

    window_joints = take(joints)
    obs_raw = torch.cat([window_joints[:, 0, :7], q[ep, 1], q[ep, 2]], -1)
    obs_norm = Normalizer.from_data(obs_raw)
    last = valid.long().sum(1) - 1
    windows = TensorDict(
        observation=obs_norm.normalize(obs_raw),
        action=action_norm.normalize(window_joints),
        stage_id=take(stage_id),
        stage_end=take(stage_end) & valid,
        stage_goal=take(stage_goal),
        final_goal=take(tcp)[torch.arange(len(ep)), last],
        valid=valid,
        batch_size=[len(ep)],
    )
    return windows, action_norm, obs_norm
