"""ManiSkill envs for reinforcement learning with a choice of reward: the scene graph's, or ManiSkill's own."""
from __future__ import annotations

from typing import Callable

from torchrl.envs import Compose, EnvBase, ParallelEnv, RewardSum, StepCounter, TransformedEnv

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.transforms import SceneGraphReward

__all__ = ["RL_REWARDS", "make_rl_env"]

RL_REWARDS: dict[str, str] = {
    "shaped": "SceneGraphReward(mode='shaped'): satisfaction plus potential-based shaping",
    "satisfaction": "SceneGraphReward(mode='satisfaction'): the mean relation satisfaction",
    "dense": "ManiSkill's hand-written dense reward (reward_mode='normalized_dense')",
    "sparse": "ManiSkill's success indicator (reward_mode='sparse')",
}
"""The rewards :func:`make_rl_env` offers, with what each is."""


def make_rl_env(
    env_id: str,
    *,
    reward: str = "shaped",
    control_mode: str = "pd_ee_delta_pos",
    max_episode_steps: int | None = None,
    discount: float = 1.0,
    num_workers: int = 1,
) -> EnvBase:
    """A ManiSkill task as a TorchRL env for an RL agent, rewarded by ``reward``.

    Episodes end on success (``terminate_on_success``) or after ``max_episode_steps``; a
    :class:`~torchrl.envs.StepCounter` and a :class:`~torchrl.envs.RewardSum` (``episode_reward``)
    are appended, as in TorchRL's own recipes.

    Args:
        env_id: a task of :mod:`forge_tree.envs.task_specs`.

    Keyword Args:
        reward: a key of :data:`RL_REWARDS`.
        control_mode: ManiSkill's controller.
        max_episode_steps: ``None``: the task spec's.
        discount: the shaped reward's shaping discount (:class:`SceneGraphReward`'s).
        num_workers: ``> 1``: a :class:`~torchrl.envs.ParallelEnv` of that many processes.

    Examples:
        >>> env = make_rl_env("PickCube-v1", reward="shaped", max_episode_steps=5)  # doctest: +SKIP
        >>> env.rollout(5)["next", "reward"].shape  # doctest: +SKIP
        torch.Size([1, 5, 1])
    """
    if reward not in RL_REWARDS:
        raise ValueError(f"reward={reward!r} is not one of {sorted(RL_REWARDS)}")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    counters = [StepCounter(), RewardSum(in_keys=["reward"], out_keys=["episode_reward"])]
    if num_workers > 1:
        make = _env_factory(env_id, reward, control_mode, max_episode_steps, discount)
        return TransformedEnv(ParallelEnv(num_workers, make, mp_start_method="spawn"), Compose(*counters))
    base = _base_env(env_id, reward, control_mode, max_episode_steps)
    return TransformedEnv(base, Compose(*_reward_transforms(env_id, reward, discount), *counters))


def _base_env(env_id: str, reward: str, control_mode: str, max_episode_steps: int | None) -> ManiSkillEnv:
    return ManiSkillEnv(
        env_id,
        control_mode=control_mode,
        max_episode_steps=max_episode_steps,
        reward_mode="normalized_dense" if reward == "dense" else "sparse",
    )


def _reward_transforms(env_id: str, reward: str, discount: float) -> list[SceneGraphReward]:
    if reward in ("shaped", "satisfaction"):
        return [SceneGraphReward(env_id, mode=reward, discount=discount)]
    return []


def _env_factory(
    env_id: str, reward: str, control_mode: str, max_episode_steps: int | None, discount: float
) -> Callable[[], EnvBase]:
    def make() -> EnvBase:
        base = _base_env(env_id, reward, control_mode, max_episode_steps)
        transforms = _reward_transforms(env_id, reward, discount)
        return TransformedEnv(base, Compose(*transforms)) if transforms else base

    return make
