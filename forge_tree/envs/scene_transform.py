"""``SceneState``: the privileged ``scene`` entry for a ManiSkill env this project did not build."""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from forge_tree.envs.maniskill import _spec_like, scene_state
from forge_tree.envs.task_specs import TaskSpec, get_task_spec

__all__ = ["SceneState", "maniskill_env_of"]


def maniskill_env_of(env: EnvBase) -> Any | None:
    """The unwrapped ManiSkill env behind a TorchRL env, or ``None`` where it cannot be reached.

    Looks through the transforms (``base_env``), then a gym wrapper's ``_env`` (TorchRL's
    ``GymWrapper`` around ``gym.make(...)`` or a ``ManiSkillVectorEnv``), then ``unwrapped``.
    Batched TorchRL envs (``SerialEnv``, ``ParallelEnv``) hold their sub-envs elsewhere: ``None``.
    """
    base = getattr(env, "base_env", env)
    for candidate in (getattr(base, "_env", None), base):
        if candidate is None:
            continue
        unwrapped = getattr(candidate, "unwrapped", None)
        if unwrapped is not None and hasattr(unwrapped, "agent"):
            return unwrapped
    return None


class SceneState(Transform):
    """Writes the privileged ``scene`` entry of :class:`~forge_tree.envs.ManiSkillEnv` on any ManiSkill env.

    The scene is read from the simulator behind the parent env (TorchRL's
    :class:`~torchrl.envs.GymWrapper` around ``gym.make(task)`` or around ManiSkill's
    ``ManiSkillVectorEnv``), at every reset and step, with the task's
    :class:`~forge_tree.envs.TaskSpec`: per object ``position``, ``orientation`` (wxyz), ``half_size``;
    ``tcp_position``, ``tcp_orientation``, ``gripper_opening``, ``arm_joints``; ``goal_position`` where
    the task has one; ``[*batch, ...]`` float32 tensors, the same entry ``ManiSkillEnv`` writes. It
    joins the observation spec, so :class:`~forge_tree.envs.SceneGraphReward` and the policy can follow
    it. One env or a ManiSkill vector env with ``N`` sub-envs (the env's batch size ``[N]``).

    On ManiSkill's CPU backend an env holds one sub-env and its action space is not batched while its
    observations are, which TorchRL's ``GymWrapper`` refuses; wrap it in
    :class:`~forge_tree.envs.gym_compat.BatchedActionSpace` first. Build a ``ManiSkillVectorEnv`` with
    ``auto_reset=False``: TorchRL resets done envs itself, and with ManiSkill's auto-reset a step's
    ``next`` entries would show the new episode.

    Args:
        task: a task id (:func:`~forge_tree.envs.supported_tasks`) or a :class:`TaskSpec` for another
            task; ``None`` (default) takes the id of the wrapped ManiSkill env.

    Keyword Args:
        scene_key: where the scene goes.

    Examples:
        >>> import gymnasium as gym
        >>> import mani_skill.envs
        >>> from torchrl.envs import Compose, GymWrapper, TransformedEnv
        >>> from forge_tree.envs import BatchedActionSpace, SceneGraphReward, SceneState
        >>> raw = gym.make("StackCube-v1", obs_mode="state", control_mode="pd_joint_pos", sim_backend="cpu")
        >>> env = TransformedEnv(
        ...     GymWrapper(BatchedActionSpace(raw)), Compose(SceneState(), SceneGraphReward("StackCube-v1"))
        ... )
        >>> td = env.rand_step(env.reset())
        >>> td["next", "scene", "cubeA", "position"].shape, td["next", "reward"].shape
        (torch.Size([1, 3]), torch.Size([1]))
        >>> env.close()
    """

    def __init__(self, task: str | TaskSpec | None = None, *, scene_key: NestedKey = "scene") -> None:
        super().__init__(in_keys=[], out_keys=[scene_key])
        self._task = get_task_spec(task) if isinstance(task, str) else task
        self.scene_key = scene_key

    # ------------------------------------------------------------------------------ the simulator
    def _simulator(self) -> Any:
        parent = self.parent
        if parent is None:
            raise RuntimeError(
                f"{type(self).__name__} reads the scene from a ManiSkill simulator: use it on an env, "
                "TransformedEnv(GymWrapper(...), SceneState()), not on stored data"
            )
        sim = maniskill_env_of(parent)
        if sim is None:
            raise TypeError(
                f"{type(self).__name__} found no ManiSkill env behind {type(parent.base_env).__name__}: it "
                "reads one through a TorchRL wrapper's `_env` (GymWrapper(gym.make(...)) or "
                "GymWrapper(ManiSkillVectorEnv(...))). Under SerialEnv / ParallelEnv, put it in each "
                "sub-env: ParallelEnv(n, lambda: TransformedEnv(GymWrapper(...), SceneState()))"
            )
        return sim

    def _task_of(self, sim: Any) -> TaskSpec:
        if self._task is None:
            env_id = getattr(getattr(sim, "spec", None), "id", None)
            try:
                self._task = get_task_spec(env_id)
            except ValueError as err:
                raise ValueError(
                    f"{type(self).__name__}: the wrapped env is {env_id!r}, whose scene forge-tree does not "
                    f"know; pass SceneState(task=TaskSpec(...)) with its objects. {err}"
                ) from None
        return self._task

    @property
    def task(self) -> TaskSpec | None:
        """The task whose objects make up the scene (``None`` until the env's task is known)."""
        return self._task

    def _read(self, batch_size: torch.Size, device: torch.device | None) -> TensorDict:
        sim = self._simulator()
        scene = TensorDict(scene_state(sim, self._task_of(sim)), batch_size=[sim.num_envs]).float()
        if scene.batch_size != batch_size:
            if scene.batch_size.numel() != batch_size.numel():
                raise ValueError(
                    f"{type(self).__name__}: the simulator holds {sim.num_envs} sub-envs but the env's batch "
                    f"size is {tuple(batch_size)}"
                )
            scene = scene.reshape(batch_size)
        return scene.to(device) if device is not None else scene

    def _device(self) -> torch.device:
        parent = self.parent
        device = parent.device if parent is not None else None
        return torch.device("cpu") if device is None else device

    # ------------------------------------------------------------------------ transform entry points
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.scene_key, self._read(next_tensordict.batch_size, self._device()))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._simulator()  # refuses stored data, naming the fix
        return self._call(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        device = self._device()
        scene = self._read(observation_spec.shape, device)
        observation_spec[self.scene_key] = _spec_like(scene, device)
        return observation_spec

    def __repr__(self) -> str:
        task = self._task.env_id if self._task is not None else "from the env"
        return f"{type(self).__name__}(task={task!r}, scene_key={self.scene_key!r})"
