from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.transforms import SceneGraphReward
from forge_tree.modules.scene.graph import Relation

BREAKDOWN = ("on_top_cubeA_cubeB", "released_cubeA")


@pytest.fixture(scope="module")
def env():
    e = TransformedEnv(ManiSkillEnv("StackCube-v1"), SceneGraphReward("StackCube-v1"))
    yield e
    e.close()


def _box(position):
    return TensorDict(
        position=torch.tensor([position]), orientation=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        half_size=torch.full((1, 3), 0.02), batch_size=[1],
    )


def _scene(a, *, opening=0.08, tcp=(0.0, 0.0, 0.3)):
    return TensorDict(
        cubeA=_box(a), cubeB=_box((0.0, 0.0, 0.02)), tcp_position=torch.tensor([tcp]),
        tcp_orientation=torch.tensor([[0.0, 1.0, 0.0, 0.0]]), gripper_opening=torch.tensor([[opening]]),
        batch_size=[1],
    )


class TestOnTheEnv:
    def test_specs(self, env):
        check_env_specs(env)
        reward_spec = env.reward_spec
        assert isinstance(reward_spec, Bounded)
        assert reward_spec.space.low.item() == 0 and reward_spec.space.high.item() == 1
        assert set(env.observation_spec["scene_reward"].keys()) == set(BREAKDOWN)

    def test_random_rollout_writes_reward_and_breakdown(self, env):
        env.set_seed(0)
        td = env.rollout(6)
        reward = td["next", "reward"]
        assert reward.shape == (1, 6, 1) and ((reward > 0) & (reward <= 1)).all()
        for where in (td, td["next"]):  # an observation: at reset and after every step
            assert set(where["scene_reward"].keys()) == set(BREAKDOWN)
        mean = torch.stack([td["next", "scene_reward", k] for k in BREAKDOWN]).mean(0)
        assert torch.allclose(reward, mean)  # ManiSkill's dense reward is replaced
        assert td["next", "scene_reward", "on_top_cubeA_cubeB"].max() < 0.01  # a random arm stacks nothing

    def test_demo_replay_ends_with_full_reward(self, env, stackcube_episodes):
        episode = stackcube_episodes[0]
        env.set_seed(episode.seed)
        td = env.reset()
        rewards, successes = [], []
        for action in episode.actions:
            td["action"] = torch.as_tensor(action).reshape(1, -1)
            td = env.step(td)
            rewards.append(td["next", "reward"].item())
            successes.append(bool(td["next", "success"].item()))
            td = td["next"].clone()
        first = successes.index(True)
        assert rewards[first] == pytest.approx(1.0)  # ManiSkill's success: every relation holds
        assert max(rewards[: first - 10]) < 1.0  # before the release, `released` is unmet

    def test_wrong_instruction_for_the_specs_is_refused(self, env):
        td = env.reset()
        td["next"] = td.clone()
        td["next"].set_non_tensor("instruction", "the red cube on the green cube")  # on_top only
        with pytest.raises(ValueError, match="differ from those of the specs"):
            env.transform(td)


class TestOnStoredData:
    def test_replay_buffer_relabels_transitions_like_the_env(self, env):
        env.set_seed(1)
        rollout = env.rollout(8).reshape(-1)
        stored = rollout.clone()
        stored["next", "reward"].zero_()
        del stored["scene_reward"], stored["next", "scene_reward"]
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(16), batch_size=5)
        buffer.extend(stored)
        buffer.append_transform(SceneGraphReward("StackCube-v1"))
        sample = buffer.sample()
        index = sample["index"]
        assert torch.allclose(sample["next", "reward"], rollout["next", "reward"][index])
        for key in BREAKDOWN:
            assert torch.allclose(sample["next", "scene_reward", key], rollout["next", "scene_reward", key][index])
            assert torch.allclose(sample["scene_reward", key], rollout["scene_reward", key][index])

    def test_plain_tensordict_with_a_scene(self):
        reward = SceneGraphReward("StackCube-v1")
        stacked = reward(TensorDict(scene=_scene((0.0, 0.0, 0.06)), batch_size=[1]))
        assert stacked["reward"].item() == pytest.approx(1.0)
        held = reward(TensorDict(scene=_scene((0.0, 0.0, 0.06), opening=0.04, tcp=(0.0, 0.0, 0.06)), batch_size=[1]))
        assert held["scene_reward", "on_top_cubeA_cubeB"].item() == pytest.approx(1.0)
        assert held["reward"].item() < 1.0

    def test_fixed_relations_and_scale(self):
        reward = SceneGraphReward(relations=[Relation("left_of", "cubeA", "cubeB")], reward_key="shaped", scale=2.0)
        td = reward(TensorDict(scene=_scene((0.0, 0.1, 0.02)), batch_size=[1]))
        assert td["shaped"].item() == pytest.approx(2.0) and "reward" not in td.keys()
        assert list(td["scene_reward"].keys()) == ["left_of_cubeA_cubeB"]

    def test_mixed_instructions_must_share_relations(self):
        reward = SceneGraphReward("StackCube-v1")
        scenes = torch.cat([_scene((0.0, 0.0, 0.06)), _scene((0.0, 0.0, 0.06))])
        td = TensorDict(scene=scenes, batch_size=[2])
        td["instruction"] = ["stack the red cube on the green cube", "put the red block onto the green one"]
        assert torch.allclose(reward(td.clone())["reward"], torch.ones(2, 1))  # paraphrases: same relations
        td["instruction"] = ["stack the red cube on the green cube", "the red cube on the green cube"]
        with pytest.raises(ValueError, match="mixes instructions"):
            reward(td)

    def test_needs_a_task_or_relations(self):
        with pytest.raises(ValueError, match="either"):
            SceneGraphReward()
        with pytest.raises(ValueError, match="either"):
            SceneGraphReward("StackCube-v1", relations=[Relation("left_of", "cubeA", "cubeB")])


def test_data_without_a_scene_is_refused_naming_the_key_and_the_fix():
    from forge_tree.envs.transforms import MissingSceneError

    with pytest.raises(MissingSceneError, match=r"'scene' entry, but the data has none.*SceneState"):
        SceneGraphReward("StackCube-v1")(TensorDict(observation=torch.zeros(1, 3), batch_size=[1]))
