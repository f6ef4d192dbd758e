from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.transforms import SceneGraphReward
from forge_tree.modules.scene.graph import Relation

BREAKDOWN = ("on_top_cubeA_cubeB", "released_cubeA")


@pytest.fixture(scope="module")
def env():
    e = TransformedEnv(ManiSkillEnv("StackCube-v1"), SceneGraphReward("StackCube-v1", mode="satisfaction"))
    yield e
    e.close()


@pytest.fixture(scope="module")
def shaped_env():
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
        buffer.append_transform(SceneGraphReward("StackCube-v1", mode="satisfaction"))
        sample = buffer.sample()
        index = sample["index"]
        assert torch.allclose(sample["next", "reward"], rollout["next", "reward"][index])
        for key in BREAKDOWN:
            assert torch.allclose(sample["next", "scene_reward", key], rollout["next", "scene_reward", key][index])
            assert torch.allclose(sample["scene_reward", key], rollout["scene_reward", key][index])

    def test_plain_tensordict_with_a_scene(self):
        reward = SceneGraphReward("StackCube-v1", mode="satisfaction")
        stacked = reward(TensorDict(scene=_scene((0.0, 0.0, 0.06)), batch_size=[1]))
        assert stacked["reward"].item() == pytest.approx(1.0)
        held = reward(TensorDict(scene=_scene((0.0, 0.0, 0.06), opening=0.04, tcp=(0.0, 0.0, 0.06)), batch_size=[1]))
        assert held["scene_reward", "on_top_cubeA_cubeB"].item() == pytest.approx(1.0)
        assert held["reward"].item() < 1.0

    def test_fixed_relations_and_scale(self):
        reward = SceneGraphReward(
            relations=[Relation("left_of", "cubeA", "cubeB")], reward_key="shaped", scale=2.0, mode="satisfaction"
        )
        td = reward(TensorDict(scene=_scene((0.0, 0.1, 0.02)), batch_size=[1]))
        assert td["shaped"].item() == pytest.approx(2.0) and "reward" not in td.keys()
        assert list(td["scene_reward"].keys()) == ["left_of_cubeA_cubeB"]

    def test_mixed_instructions_must_share_relations(self):
        reward = SceneGraphReward("StackCube-v1", mode="satisfaction")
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
        SceneGraphReward("StackCube-v1", mode="satisfaction")(TensorDict(observation=torch.zeros(1, 3), batch_size=[1]))


class TestShaped:
    """``mode="shaped"``: the satisfaction reward plus ``potential_scale * (discount Phi(s') - Phi(s))``."""

    def test_specs(self, shaped_env):
        check_env_specs(shaped_env)
        assert isinstance(shaped_env.reward_spec, Unbounded)
        assert shaped_env.observation_spec["scene_potential"].shape == (1, 1)

    def test_demo_replay_telescopes_to_the_potential_gained(self, shaped_env, stackcube_episodes):
        episode = stackcube_episodes[0]
        shaped_env.set_seed(episode.seed)
        td = shaped_env.reset()
        first = td["scene_potential"].item()
        shaping, potentials = 0.0, [first]
        for action in episode.actions:
            td["action"] = torch.as_tensor(action).reshape(1, -1)
            td = shaped_env.step(td)
            nxt = td["next"]
            satisfied = torch.stack([nxt["scene_reward", k] for k in BREAKDOWN]).mean().item()
            shaping += nxt["reward"].item() - satisfied
            potentials.append(nxt["scene_potential"].item())
            td = nxt.clone()
        # discount 1: the shaping terms sum to 10 per metre times Phi(last) - Phi(first)
        assert shaping == pytest.approx(10.0 * (potentials[-1] - first), abs=1e-4)
        assert potentials[-1] > -0.01 and first < -0.1  # a solved demo ends near Phi = 0

    def test_transition_equals_the_discounted_potential_difference(self):
        reward = SceneGraphReward("StackCube-v1", discount=0.9, potential_scale=3.0)
        before = _scene((0.1, 0.0, 0.02), tcp=(0.1, 0.0, 0.2))
        after = _scene((0.1, 0.0, 0.02), tcp=(0.1, 0.0, 0.1))
        td = reward(TensorDict(scene=before, next=TensorDict(scene=after, batch_size=[1]), batch_size=[1]))
        adapter = reward.adapter
        phi = [adapter(s, None).progress_potential(adapter.success_predicates).item() for s in (before, after)]
        # by hand: on_top 10 cm off (7.2 cm past its tolerance) and 4 cm low (3.5 cm past it); released holds;
        # the TCP 18 then 8 cm above cubeA's grasp point while on_top is unmet
        horizontal = 0.1 - (0.02 * 2**0.5 + 0.005)
        assert phi[0] == pytest.approx(-(horizontal + 0.035 + 0.18), abs=1e-4)
        assert phi[1] == pytest.approx(-(horizontal + 0.035 + 0.08), abs=1e-4)
        mean = torch.stack([td["next", "scene_reward", k] for k in BREAKDOWN]).mean().item()
        assert td["next", "reward"].item() == pytest.approx(mean + 3.0 * (0.9 * phi[1] - phi[0]), abs=1e-5)
        assert td["scene_potential"].item() == pytest.approx(phi[0], abs=1e-6)

    def test_stored_transitions_read_the_first_potential_or_judge_it(self):
        reward = SceneGraphReward("StackCube-v1")
        before, after = _scene((0.1, 0.0, 0.02)), _scene((0.05, 0.0, 0.06))
        judged = reward(TensorDict(scene=before, next=TensorDict(scene=after, batch_size=[1]), batch_size=[1]))
        written = TensorDict(
            scene=before, scene_potential=judged["scene_potential"].clone(),
            next=TensorDict(scene=after, batch_size=[1]), batch_size=[1],
        )
        assert torch.equal(reward(written)["next", "reward"], judged["next", "reward"])

    def test_the_potential_rises_as_cubeA_is_carried_onto_cubeB(self):
        adapter = SceneGraphReward("StackCube-v1").adapter
        path = [(0.1, 0.0, 0.02), (0.1, 0.0, 0.08), (0.05, 0.0, 0.08), (0.0, 0.0, 0.06)]
        phi = [adapter(_scene(p, opening=0.04, tcp=p), None).progress_potential(adapter.success_predicates).item()
               for p in path]
        assert phi == sorted(phi) and phi[0] < phi[-1]

    def test_a_single_state_is_refused(self):
        with pytest.raises(ValueError, match=r"mode='shaped'.*rewards transitions.*mode='satisfaction'"):
            SceneGraphReward("StackCube-v1")(TensorDict(scene=_scene((0.0, 0.0, 0.06)), batch_size=[1]))

    @pytest.mark.parametrize("kwargs, match", [
        ({"mode": "dense"}, "mode must be one of"), ({"discount": 0.0}, r"discount must be in \(0, 1\]"),
    ])
    def test_bad_options_are_refused(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            SceneGraphReward("StackCube-v1", **kwargs)


def test_predicates_given_with_a_task_are_honoured():
    from forge_tree.modules.scene.options import PredicateOptions

    scene = TensorDict(scene=_scene((0.03, 0.0, 0.06)), batch_size=[1])  # 3 cm off: ManiSkill's 3.3 cm tolerates it
    default = SceneGraphReward("StackCube-v1", mode="satisfaction")(scene.clone())
    strict = SceneGraphReward(
        "StackCube-v1", mode="satisfaction", predicates=PredicateOptions(on_top_horizontal_tolerance=0.0)
    )(scene.clone())
    assert default["scene_reward", "on_top_cubeA_cubeB"].item() == pytest.approx(1.0)
    assert strict["scene_reward", "on_top_cubeA_cubeB"].item() < 0.1


@pytest.mark.parametrize("task", ["StackCube-v1", "PushCube-v1"])
def test_env_steps_are_rewarded_as_the_scene_graph_judges_them(task):
    """The transform's reward, breakdown and potential on real steps equal the scene graph's own
    ``satisfaction`` and ``progress_potential`` of each step's scenes (on_top and released; near, with
    the push point behind the cube)."""
    env = TransformedEnv(ManiSkillEnv(task), SceneGraphReward(task))
    try:
        env.set_seed(0)
        torch.manual_seed(0)
        td = env.rollout(12, break_when_any_done=False)
    finally:
        env.close()
    adapter = env.transform.adapter
    tolerances = adapter.success_predicates
    names = env.transform.relation_names()
    for t in range(td.shape[-1]):
        before, after = (adapter(s[0, t], None) for s in (td["scene"], td["next", "scene"]))
        phi = [g.progress_potential(tolerances) for g in (before, after)]
        sat = after.satisfaction(tolerances)
        assert torch.allclose(td["scene_potential"][0, t, 0], phi[0], atol=1e-6)
        assert torch.allclose(td["next", "scene_potential"][0, t, 0], phi[1], atol=1e-6)
        for i, name in enumerate(names):
            assert torch.allclose(td["next", "scene_reward", name][0, t, 0], sat[i], atol=1e-6)
        expected = sat.mean() + 10.0 * (phi[1] - phi[0])
        assert torch.allclose(td["next", "reward"][0, t, 0], expected, atol=1e-5)
