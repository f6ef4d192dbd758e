"""Observation history for policies trained on stacked observations."""
from __future__ import annotations

from tensordict.utils import NestedKey
from torchrl.envs import CatFrames, Compose, Transform, UnsqueezeTransform

__all__ = ["observation_history"]


def observation_history(history: int, *, in_key: NestedKey = "observation") -> Transform:
    """A transform that replaces ``in_key [*B, d]`` by its last ``history`` values ``[*B, history, d]``;
    for a history of 1 it changes nothing (an empty ``Compose``), as a head trained on single
    observations reads them.

    Oldest first; at a reset the first observation fills the whole stack, as
    :class:`~forge_tree.data.windows.WindowDataset` pads an episode's start. TorchRL's own parts:
    ``UnsqueezeTransform`` then ``CatFrames``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from forge_tree.envs import ManiSkillEnv
        >>> from forge_tree.envs.history import observation_history
        >>> env = TransformedEnv(ManiSkillEnv("StackCube-v1"), observation_history(2))
        >>> env.reset()["observation"].shape
        torch.Size([1, 2, 48])
        >>> env.close()
    """
    if history < 1:
        raise ValueError(f"history must be >= 1 observation, got {history}")
    if history == 1:
        return Compose()
    return Compose(
        UnsqueezeTransform(-2, in_keys=[in_key], out_keys=[in_key]),
        CatFrames(N=history, dim=-2, in_keys=[in_key], out_keys=[in_key]),
    )
