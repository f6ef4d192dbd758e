"""``BatchedActionSpace``: a ManiSkill env whose action space is batched like its observations.

ManiSkill batches observations (``[num_envs, d_obs]``) but, with one sub-env (always so on the CPU
backend), not the action space (``[d_a]``). TorchRL's ``GymWrapper`` takes the batch size from
``num_envs`` and refuses such an env ("The value of spec.shape (torch.Size([8])) must match the env
batch size (torch.Size([1]))"); with the action space batched too, it builds.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.vector.utils import batch_space

__all__ = ["BatchedActionSpace"]


class BatchedActionSpace(gym.Wrapper):
    """Declares a ManiSkill env's action space with its ``num_envs`` batch dimension.

    Actions of shape ``[num_envs, d_a]`` step the env as before; an env whose action space is already
    batched (the GPU backend with several sub-envs) is unchanged. For a ``ManiSkillVectorEnv``, wrap
    the env it is built from: ``ManiSkillVectorEnv(BatchedActionSpace(gym.make(...)), auto_reset=False)``.

    Args:
        env: a ManiSkill env from ``gym.make``.

    Examples:
        >>> import gymnasium as gym
        >>> import mani_skill.envs
        >>> raw = gym.make("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos", sim_backend="cpu")
        >>> raw.action_space.shape, BatchedActionSpace(raw).action_space.shape
        ((8,), (1, 8))
        >>> raw.close()
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        base: Any = env.unwrapped
        single = base.single_action_space
        if env.action_space.shape == single.shape:
            self.action_space = batch_space(single, n=base.num_envs)
