"""A TorchRL environment for ManiSkill3 tabletop tasks.

ManiSkill envs are torch-native and batched (``num_envs`` sub-envs in one process, one on the CPU
backend, many on ``physx_cuda``), so this wrapper is an :class:`~torchrl.envs.EnvBase` in the spirit of
TorchRL's IsaacLab wrapper rather than a ``GymWrapper`` (which trips on ManiSkill's batch sizes).
"""
from __future__ import annotations

import logging
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from forge_tree.envs.control_modes import check_control_mode
from forge_tree.envs.task_specs import TaskSpec, get_task_spec

__all__ = ["ManiSkillEnv", "scene_state"]

logger = logging.getLogger(__name__)

_ACTION_LAYOUT = {
    "pd_joint_pos": "7 arm joint targets + 1 gripper",
    "pd_ee_delta_pos": "3 TCP displacements + 1 gripper",
    "pd_ee_delta_pose": "3 TCP displacements + 3 TCP turns + 1 gripper",
}


def _import_maniskill() -> Any:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    return gym


def default_reward_mode(env_id: str) -> str:
    """ManiSkill's ``normalized_dense`` reward where the task has one, else ``sparse``."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    supported = getattr(REGISTERED_ENVS[env_id].cls, "SUPPORTED_REWARD_MODES", ())
    return "normalized_dense" if "normalized_dense" in supported else "sparse"


def scene_state(env: Any, spec: TaskSpec) -> dict[str, Any]:
    """Privileged scene state of an unwrapped ManiSkill env as a nested dict of ``[N, ...]`` tensors."""
    out: dict[str, Any] = {}
    for obj in spec.objects:
        p, q, hs = obj.read(env)
        out[obj.name] = {"position": p, "orientation": q, "half_size": hs}
    tcp = env.agent.tcp.pose
    qpos = env.agent.robot.get_qpos()
    out["tcp_position"] = tcp.p
    out["tcp_orientation"] = tcp.q
    out["gripper_opening"] = qpos[:, 7:9].sum(-1, keepdim=True)
    out["arm_joints"] = qpos[:, :7]
    if spec.goal is not None:
        out["goal_position"] = spec.goal(env)
    return out


class ManiSkillEnv(EnvBase):
    """ManiSkill3 task with state observations, as a TorchRL env.

    The env is batch-first with ``batch_size=[num_envs]``. Each step writes:

    - ``observation``: ManiSkill's flat state observation ``[N, d_obs]``;
    - ``scene``: the privileged scene state (per object ``position``, ``orientation`` (wxyz),
      ``half_size``; ``tcp_position``, ``tcp_orientation``, ``gripper_opening``, ``arm_joints``
      (the 7 arm joint positions); ``goal_position`` where the task has one);
    - ``success``: ManiSkill's success flag ``[N, 1]``;
    - ``instruction``: the task's language instruction (non-tensor);
    - ``reward``, ``done``, ``terminated``, ``truncated``.

    Args:
        env_id: a ManiSkill task id, one of :func:`~forge_tree.envs.task_specs.supported_tasks`.

    Keyword Args:
        num_envs: sub-envs in one process (CPU backend: 1; GPU backend: many).
        sim_backend: ``"cpu"``, ``"physx_cuda"`` or ``"auto"`` (GPU when CUDA is available and
            ``num_envs > 1``).
        max_episode_steps: time limit; defaults to the task spec's evaluation limit, about twice the
            motion-planner demonstration length.
        reward_mode: ManiSkill reward mode; defaults to ``normalized_dense`` where the task has it,
            else ``sparse``.
        render_mode: ``None`` (no rendering) or ``"rgb_array"`` for videos.
        control_mode: ``"pd_joint_pos"`` (7 absolute joint targets and the gripper, what the motion
            planner drives), ``"pd_ee_delta_pos"`` (a TCP displacement of up to 10 cm per axis and
            the gripper, what ManiSkill's Diffusion Policy baseline drives) or ``"pd_ee_delta_pose"``
            (the displacement, a turn of up to 0.1 rad per axis and the gripper).
        terminate_on_success: end an episode as soon as ``success`` is reached.
        reconfigure_on_reset: rebuild the simulated scene at every full reset (ManiSkill's
            ``reconfigure`` option, about 0.3 s on the CPU backend). Without it an episode's dynamics
            can depend on the episodes before it in the same env, not only on its seed: on StackCube
            the same seed and actions gave different trajectories after a grasp (commit a1dd270,
            tests/envs/test_maniskill_env.py). Partial resets (``_reset`` masks) never reconfigure.
        device: device of the output tensors; defaults to the simulator's.

    Examples:
        >>> env = ManiSkillEnv("StackCube-v1")
        >>> td = env.reset()
        >>> td["observation"].shape, td["scene", "cubeA", "position"].shape
        (torch.Size([1, 48]), torch.Size([1, 3]))
        >>> td = env.rand_step(td)
        >>> td["next", "success"].shape
        torch.Size([1, 1])
        >>> env.close()
    """

    def __init__(
        self,
        env_id: str,
        *,
        num_envs: int = 1,
        sim_backend: str = "auto",
        max_episode_steps: int | None = None,
        reward_mode: str | None = None,
        render_mode: str | None = None,
        control_mode: str = "pd_joint_pos",
        terminate_on_success: bool = True,
        reconfigure_on_reset: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        self.task = get_task_spec(env_id)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if sim_backend == "auto":
            sim_backend = "physx_cuda" if (torch.cuda.is_available() and num_envs > 1) else "cpu"
        if sim_backend == "cpu" and num_envs > 1:
            raise ValueError(
                "ManiSkill's CPU backend runs one env per process; use ParallelEnv for several, "
                "or sim_backend='physx_cuda' on a GPU."
            )
        self.env_id = env_id
        self.control_mode = check_control_mode(control_mode)
        self.num_envs = num_envs
        self.sim_backend = sim_backend
        self.max_episode_steps = max_episode_steps or self.task.max_episode_steps
        self.terminate_on_success = terminate_on_success
        self.reconfigure_on_reset = bool(reconfigure_on_reset)
        gym = _import_maniskill()
        self._env = gym.make(
            env_id,
            num_envs=num_envs,
            obs_mode="state",
            control_mode=control_mode,
            reward_mode=reward_mode or default_reward_mode(env_id),
            render_mode=render_mode,
            sim_backend=sim_backend,
            max_episode_steps=self.max_episode_steps,
        )
        self._unwrapped = self._env.unwrapped
        sim_device = torch.device(self._unwrapped.device)
        super().__init__(device=device or sim_device, batch_size=torch.Size([num_envs]))
        self._next_seed: int | None = None
        self._make_specs()

    # ------------------------------------------------------------------ specs
    @property
    def instruction(self) -> str:
        """The task's language instruction."""
        return self.task.instruction

    @property
    def unwrapped(self) -> Any:
        """The underlying ManiSkill env (``gym.make(...).unwrapped``)."""
        return self._unwrapped

    def _make_specs(self) -> None:
        n = self.num_envs
        obs, _ = self._env.reset(seed=0)
        d_obs = obs.shape[-1]
        scene = self._scene_td()
        low = torch.tensor(self._unwrapped.single_action_space.low, dtype=torch.float32)
        high = torch.tensor(self._unwrapped.single_action_space.high, dtype=torch.float32)
        self.action_spec = Bounded(
            low=low.expand(n, -1), high=high.expand(n, -1), shape=(n, low.numel()), device=self.device
        )
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, d_obs), dtype=torch.float32, device=self.device),
            scene=_spec_like(scene, self.device),
            success=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            instruction=NonTensor(shape=(n,), example_data=self.instruction, device=self.device),
            shape=(n,),
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            shape=(n,),
            device=self.device,
        )

    def _scene_td(self) -> TensorDict:
        state = scene_state(self._unwrapped, self.task)
        return TensorDict(state, batch_size=[self.num_envs]).to(self.device).float()

    def _observation_td(self, obs: torch.Tensor, success: torch.Tensor) -> TensorDict:
        td = TensorDict(
            {
                "observation": obs.to(self.device, torch.float32).reshape(self.num_envs, -1),
                "scene": self._scene_td(),
                "success": success.to(self.device, torch.bool).reshape(self.num_envs, 1),
            },
            batch_size=self.batch_size,
            device=self.device,
        )
        td.set_non_tensor("instruction", self.instruction)
        return td

    # ------------------------------------------------------------- dynamics
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        options: dict[str, Any] = {}
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs)
            if not mask.all():
                options["env_idx"] = mask.nonzero().squeeze(-1).to(self._unwrapped.device)
        if self.reconfigure_on_reset and "env_idx" not in options:
            options["reconfigure"] = True
        seed = self._next_seed
        self._next_seed = None
        if seed is not None and self.num_envs > 1:
            seed = [seed + i for i in range(self.num_envs)]
        obs, info = self._env.reset(seed=seed, options=options)
        success = info.get("success", torch.zeros(self.num_envs, dtype=torch.bool))
        return self._observation_td(obs, torch.as_tensor(success))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        expected = self.action_spec.shape
        if action.shape != expected:
            raise ValueError(
                f"{self.env_id}: action of shape {tuple(action.shape)} does not match the action spec "
                f"{tuple(expected)} ([num_envs, {_ACTION_LAYOUT[self.control_mode]}] for {self.control_mode})"
            )
        sim_action = action.to(self._unwrapped.device)
        obs, reward, terminated, truncated, info = self._env.step(sim_action)
        success = torch.as_tensor(info["success"]).reshape(self.num_envs, 1)
        terminated = torch.as_tensor(terminated).reshape(self.num_envs, 1).bool()
        if not self.terminate_on_success:
            terminated = torch.zeros_like(terminated)
        truncated = torch.as_tensor(truncated).reshape(self.num_envs, 1).bool()
        out = self._observation_td(obs, success)
        out.set("reward", torch.as_tensor(reward).reshape(self.num_envs, 1).to(self.device, torch.float32))
        out.set("terminated", terminated.to(self.device))
        out.set("truncated", truncated.to(self.device))
        out.set("done", (terminated | truncated).to(self.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._next_seed = None if seed is None else int(seed)

    # ------------------------------------------------------------- helpers
    def render(self) -> torch.Tensor:
        """An RGB frame ``[N, H, W, 3]`` (needs ``render_mode="rgb_array"``)."""
        return self._env.render()

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None
        super().close(raise_if_closed=raise_if_closed)


def _spec_like(td: TensorDictBase, device: torch.device) -> Composite:
    specs = {}
    for key, value in td.items():
        if isinstance(value, TensorDictBase):
            specs[key] = _spec_like(value, device)
        else:
            specs[key] = Unbounded(shape=value.shape, dtype=value.dtype, device=device)
    return Composite(specs, shape=td.batch_size, device=device)
