"""FORGE-Tree on TorchRL: a Diffusion Forcing action head, partial denoising, a differentiable scene
graph and Monte Carlo Tree Diffusion, as TensorDict modules.

The public names load lazily, so ``import forge_tree`` is cheap and training needs no simulator: only
the names from :mod:`forge_tree.envs` (``ManiSkillEnv``, ``SceneGraphReward``) import ManiSkill, and
only when ManiSkill is used.

Examples:
    >>> from forge_tree import CosineSchedule, DiffusionHead
    >>> head = DiffusionHead(context_dim=8, horizon=16, width=32, depth=1, num_heads=2)
    >>> CosineSchedule().num_timesteps
    1000
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_PUBLIC = {
    # modules: the components of the paper
    "PandaKinematics": "forge_tree.modules.robot",
    "CosineSchedule": "forge_tree.modules.diffusion",
    "DiffusionHead": "forge_tree.modules.diffusion",
    "DiffusionHeadModule": "forge_tree.modules.diffusion",
    "DiffusionForcingLoss": "forge_tree.modules.diffusion",
    "StateEncoder": "forge_tree.modules.diffusion",
    "FrozenEncoder": "forge_tree.modules.diffusion",
    "ContextEncoderModule": "forge_tree.modules.diffusion",
    "Normalizer": "forge_tree.modules.diffusion",
    "Relation": "forge_tree.modules.scene",
    "SceneGraph": "forge_tree.modules.scene",
    "PredicateOptions": "forge_tree.modules.scene",
    "CollisionOptions": "forge_tree.modules.scene",
    "RolloutDynamics": "forge_tree.modules.scene",
    "PlanScorer": "forge_tree.modules.scene",
    "PartialDenoise": "forge_tree.modules.planning",
    "MetaAction": "forge_tree.modules.planning",
    "MetaActionSpace": "forge_tree.modules.planning",
    "MCTDPlanner": "forge_tree.modules.planning",
    "ForgeTreePolicy": "forge_tree.modules.policy",
    "ExecutionOptions": "forge_tree.modules.policy",
    "SamplingOptions": "forge_tree.modules.policy",
    "SearchOptions": "forge_tree.modules.policy",
    "CommitThroughRelease": "forge_tree.modules.policy",
    "CommitToGoal": "forge_tree.modules.policy",
    "HoldWhenSatisfied": "forge_tree.modules.policy",
    # data and training (no simulator)
    "WindowDataset": "forge_tree.data",
    "read_trajectories": "forge_tree.data",
    "write_trajectories": "forge_tree.data",
    # the simulator side
    "ManiSkillEnv": "forge_tree.envs",
    "SceneGraphReward": "forge_tree.envs",
    "SceneState": "forge_tree.envs",
    "BatchedActionSpace": "forge_tree.envs",
    "SceneAdapter": "forge_tree.envs",
    "generate_demos": "forge_tree.envs",
    "supported_tasks": "forge_tree.envs",
    # evaluation
    "from_checkpoint": "forge_tree.evaluation",
    "make_policy": "forge_tree.evaluation",
    "run_episodes": "forge_tree.evaluation",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'forge_tree' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
