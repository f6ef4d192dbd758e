"""SceneState on ManiSkill envs this project did not build: TorchRL's GymWrapper, ManiSkill's vector env."""
from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, GymWrapper, TransformedEnv
from torchrl.envs.utils import check_env_specs

from forge_tree.envs import BatchedActionSpace, ManiSkillEnv, SceneGraphReward, SceneState
from forge_tree.envs.transforms import MissingSceneError

TASK = "StackCube-v1"
SEED = 5
STEPS = 4


def _raw(task: str = TASK):
    import mani_skill.envs  # noqa: F401

    return gym.make(task, obs_mode="state", control_mode="pd_joint_pos", sim_backend="cpu")


def _vector(task: str = TASK):
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    return ManiSkillVectorEnv(BatchedActionSpace(_raw(task)), auto_reset=False)


def _max_difference(a: TensorDict, b: TensorDict) -> float:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    return max((a[k] - b[k]).abs().max().item() for k in a.keys(True, True))


@pytest.fixture(scope="module")
def ours():
    env = ManiSkillEnv(TASK)
    yield env
    env.close()


@pytest.mark.parametrize("make", [_raw, _vector], ids=["gym.make", "ManiSkillVectorEnv"])
def test_scene_equals_the_project_envs_on_the_same_seed_and_actions(ours, make):
    theirs = TransformedEnv(GymWrapper(BatchedActionSpace(make()) if make is _raw else make()), SceneState())
    try:
        assert theirs.observation_spec["scene"] == ours.observation_spec["scene"]
        ours.set_seed(SEED)
        a, b = ours.reset(), theirs.reset(seed=SEED)
        assert _max_difference(a["scene"], b["scene"]) < 1e-6
        first = a["scene"].clone()
        actions = torch.stack([ours.action_spec.rand() for _ in range(STEPS)])
        for action in actions:
            a = ours.step(a.set("action", action.clone()))["next"].clone()
            b = theirs.step(b.set("action", action.clone()))["next"].clone()
            assert _max_difference(a["scene"], b["scene"]) < 1e-6
        assert _max_difference(a["scene"], first) > 1e-3  # the steps moved the arm
    finally:
        theirs.close()


@pytest.mark.parametrize("mode", ["satisfaction", "shaped"])
def test_scene_graph_reward_runs_on_a_gym_wrapped_env(mode):
    env = TransformedEnv(
        GymWrapper(BatchedActionSpace(_raw())), Compose(SceneState(), SceneGraphReward(TASK, mode=mode))
    )
    try:
        check_env_specs(env)
        td = env.rollout(3)
        reward = td["next", "reward"]
        assert reward.shape == td["next", "done"].shape[:-1] + env.reward_spec.shape[1:]
        assert set(td["next", "scene_reward"].keys()) == {"on_top_cubeA_cubeB", "released_cubeA"}
        if mode == "satisfaction":
            assert ((reward > 0) & (reward <= 1)).all()
        else:  # each step's shaping reads the potential the step before wrote
            phi = torch.cat([td["scene_potential"][..., :1, :], td["next", "scene_potential"]], dim=-2)
            mean = (td["next", "scene_reward", "on_top_cubeA_cubeB"] + td["next", "scene_reward", "released_cubeA"]) / 2
            expected = mean + 10.0 * (phi[..., 1:, :] - phi[..., :-1, :])
            assert torch.allclose(reward, expected.reshape(reward.shape), atol=1e-5)
    finally:
        env.close()


def test_a_missing_scene_is_refused_when_the_env_is_built():
    base = GymWrapper(BatchedActionSpace(_raw()))
    try:
        for transform in (SceneGraphReward(TASK), Compose(SceneGraphReward(TASK))):
            with pytest.raises(MissingSceneError, match=r"'scene' entry.*add forge_tree.envs.SceneState"):
                TransformedEnv(base, transform)
    finally:
        base.close()


def test_the_task_comes_from_the_env_or_is_refused_by_name():
    state = SceneState()
    assert state.task is None
    env = TransformedEnv(GymWrapper(BatchedActionSpace(_raw("PullCube-v1"))), state)
    try:
        with pytest.raises(ValueError, match=r"'PullCube-v1'.*SceneState\(task=TaskSpec"):
            env.reset()
    finally:
        env.close()


def test_stored_data_and_unreachable_simulators_are_refused():
    with pytest.raises(RuntimeError, match="use it on an env"):
        SceneState(TASK)(TensorDict(batch_size=[1]))
    env = TransformedEnv(_NoSimulator(), SceneState(TASK))
    with pytest.raises(TypeError, match="found no ManiSkill env.*ParallelEnv"):
        env.reset()


# ------------------------------------------------------------------ N sub-envs, without a GPU
class _FakeManiSkill:
    """What ``scene_state`` reads from a ManiSkill env with ``n`` sub-envs (the GPU backend's batch)."""

    def __init__(self, n: int) -> None:
        self.num_envs = n
        self.spec = SimpleNamespace(id=TASK)
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(n, 4)
        self.cubeA = SimpleNamespace(pose=SimpleNamespace(p=torch.rand(n, 3), q=identity))
        self.cubeB = SimpleNamespace(pose=SimpleNamespace(p=torch.rand(n, 3), q=identity))
        self.qpos = torch.rand(n, 9, dtype=torch.float64)
        tcp = SimpleNamespace(pose=SimpleNamespace(p=torch.rand(n, 3), q=identity))
        self.agent = SimpleNamespace(tcp=tcp, robot=SimpleNamespace(get_qpos=lambda: self.qpos))


class _BatchedWrapper(EnvBase):
    """A TorchRL wrapper of the fake simulator, holding it as ``_env`` like ``GymWrapper``."""

    def __init__(self, n: int) -> None:
        super().__init__(batch_size=[n])
        self.sim = _FakeManiSkill(n)
        self._env = SimpleNamespace(unwrapped=self.sim)
        self.observation_spec = Composite(observation=Unbounded((n, 3)), shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, (n, 8))
        self.reward_spec = Unbounded((n, 1))

    def _obs(self) -> TensorDict:
        return TensorDict(observation=self.sim.cubeA.pose.p.clone(), batch_size=self.batch_size)

    def _reset(self, tensordict=None, **kwargs):
        return self._obs().update({"done": torch.zeros(*self.batch_size, 1, dtype=torch.bool)})

    def _step(self, tensordict):
        sim = self.sim
        sim.cubeA.pose.p = sim.cubeA.pose.p + 0.01 * tensordict["action"][:, :3]
        sim.qpos = sim.qpos + 0.01
        return self._obs().update(
            {"reward": torch.zeros(*self.batch_size, 1), "done": torch.zeros(*self.batch_size, 1, dtype=torch.bool)}
        )

    def _set_seed(self, seed):
        pass


class _NoSimulator(_BatchedWrapper):
    def __init__(self) -> None:
        super().__init__(1)
        del self._env


def test_n_sub_envs_give_a_scene_of_batch_n():
    env = TransformedEnv(_BatchedWrapper(3), Compose(SceneState(), SceneGraphReward(TASK)))
    check_env_specs(env)
    assert env.observation_spec["scene", "cubeA", "position"].shape == (3, 3)
    td = env.rollout(2)
    sim = env.base_env.sim
    last = td["next", "scene"][:, -1]
    assert torch.equal(last["cubeA", "position"], sim.cubeA.pose.p)
    assert torch.equal(last["arm_joints"], sim.qpos[:, :7].float())
    assert torch.equal(last["gripper_opening"], sim.qpos[:, 7:9].sum(-1, keepdim=True).float())
    assert td["next", "reward"].shape == (3, 2, 1)
