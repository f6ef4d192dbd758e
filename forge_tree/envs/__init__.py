"""Everything that knows ManiSkill: the TorchRL env, task specs and scenes, demonstrations, transforms.

ManiSkill itself is imported only when an env is built or demonstrations are generated.
"""

from forge_tree.envs.demos import DemoConfig, generate_demos
from forge_tree.envs.gym_compat import BatchedActionSpace
from forge_tree.envs.history import observation_history
from forge_tree.envs.maniskill import ManiSkillEnv, scene_state
from forge_tree.envs.scene_transform import SceneState
from forge_tree.envs.state_entries import PLACEMENT_INVARIANT, select_state_features, state_features
from forge_tree.envs.scenes import SceneAdapter, TaskProgress, scene_graph_for, task_progress
from forge_tree.envs.task_specs import TaskSpec, get_task_spec, supported_tasks
from forge_tree.envs.transforms import SceneGraphReward

__all__ = [
    "BatchedActionSpace",
    "DemoConfig",
    "ManiSkillEnv",
    "PLACEMENT_INVARIANT",
    "SceneAdapter",
    "SceneGraphReward",
    "SceneState",
    "TaskProgress",
    "TaskSpec",
    "generate_demos",
    "get_task_spec",
    "observation_history",
    "scene_graph_for",
    "scene_state",
    "select_state_features",
    "state_features",
    "supported_tasks",
    "task_progress",
]
