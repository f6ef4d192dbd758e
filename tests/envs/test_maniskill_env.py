import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.task_specs import supported_tasks


@pytest.fixture(scope="module")
def env():
    e = ManiSkillEnv("StackCube-v1")
    yield e
    e.close()


def test_specs_pass_torchrl_check(env):
    check_env_specs(env)


def test_step_output_has_scene_success_instruction(env):
    env.set_seed(0)
    td = env.rollout(3)
    assert td.batch_size == torch.Size([1, 3])
    assert td["next", "success"].dtype == torch.bool
    for name in ("cubeA", "cubeB"):
        assert td["scene", name, "position"].shape == (1, 3, 3)
        assert td["scene", name, "half_size"][0, 0].tolist() == pytest.approx([0.02] * 3)
    assert td["scene", "gripper_opening"].shape == (1, 3, 1)
    assert "red cube" in td[0, 0]["instruction"]
    # the scene agrees with the simulator's own state
    sim_p = env.unwrapped.cubeA.pose.p
    assert torch.allclose(td["next", "scene", "cubeA", "position"][:, -1], sim_p)


def test_seed_makes_resets_reproducible(env):
    env.set_seed(7)
    a = env.reset()["observation"]
    env.reset()
    env.set_seed(7)
    b = env.reset()["observation"]
    env.set_seed(8)
    c = env.reset()["observation"]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_demo_actions_replayed_through_env_reach_success(env, stackcube_episodes):
    ep = stackcube_episodes[0]
    env.set_seed(ep.seed)
    td = env.reset()
    assert torch.allclose(td["observation"][0], torch.as_tensor(ep.observations[0]), atol=1e-5)
    success = False
    for a in ep.actions:
        td["action"] = torch.as_tensor(a).reshape(1, -1)
        td = env.step(td)
        success |= bool(td["next", "success"].item())
        td = td["next"].clone()
    assert success


def _replay(env: ManiSkillEnv, episode) -> torch.Tensor:
    env.set_seed(episode.seed)
    td = env.reset()
    observations = []
    for a in episode.actions:
        td["action"] = torch.as_tensor(a).reshape(1, -1)
        td = env.step(td)["next"].clone()
        observations.append(td["observation"])
    return torch.cat(observations)


def test_reconfigure_on_reset_makes_an_episode_independent_of_the_ones_before(stackcube_episodes):
    first, second = stackcube_episodes[:2]
    alone = ManiSkillEnv("StackCube-v1", terminate_on_success=False, reconfigure_on_reset=True)
    after = ManiSkillEnv("StackCube-v1", terminate_on_success=False, reconfigure_on_reset=True)
    try:
        expected = _replay(alone, second)
        _replay(after, first)  # a grasp and a stack: contacts the simulator could carry over
        assert torch.equal(_replay(after, second), expected)
    finally:
        alone.close()
        after.close()


def test_wrong_action_shape_is_refused(env):
    td = env.reset()
    td["action"] = torch.zeros(1, 7)
    with pytest.raises(ValueError, match=r"action of shape \(1, 7\).*\(1, 8\)"):
        env.step(td)


def test_unknown_task_lists_supported():
    with pytest.raises(ValueError, match="Supported tasks: .*StackCube-v1"):
        ManiSkillEnv("StackCubee-v1")
    assert {"PickCube-v1", "StackCube-v1", "StackPyramid-v1", "PegInsertionSide-v1", "PlugCharger-v1"} <= set(
        supported_tasks()
    )


def test_cpu_backend_refuses_many_envs():
    with pytest.raises(ValueError, match="ParallelEnv"):
        ManiSkillEnv("PickCube-v1", num_envs=2, sim_backend="cpu")


def _make_pick():
    return ManiSkillEnv("PickCube-v1")


def test_parallel_env_rollout():
    penv = ParallelEnv(2, _make_pick, mp_start_method="spawn")
    try:
        penv.set_seed(0)
        td = penv.rollout(2)
        assert td.batch_size == torch.Size([2, 1, 2])
        assert td["next", "scene", "cube", "position"].shape == (2, 1, 2, 3)
        # different seeds per worker give different initial scenes
        assert not torch.equal(td[0]["scene", "cube", "position"], td[1]["scene", "cube", "position"])
    finally:
        penv.close()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="ManiSkill's GPU backend needs CUDA")
def test_gpu_backend_many_envs():
    env = ManiSkillEnv("StackCube-v1", num_envs=4, sim_backend="physx_cuda")
    try:
        check_env_specs(env)
        assert env.rollout(3).batch_size == torch.Size([4, 3])
    finally:
        env.close()
