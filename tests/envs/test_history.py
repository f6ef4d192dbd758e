import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from forge_tree.envs.history import observation_history
from forge_tree.envs.maniskill import ManiSkillEnv


def test_the_stack_holds_the_last_observations_oldest_first_and_the_first_one_at_a_reset():
    env = TransformedEnv(ManiSkillEnv("StackCube-v1"), observation_history(3))
    try:
        check_env_specs(env)
        td = env.reset()
        stack = td["observation"]
        assert stack.shape == (1, 3, 48) and env.observation_spec["observation"].shape == (1, 3, 48)
        assert torch.equal(stack[:, 0], stack[:, 2])  # the reset observation fills the stack
        first = stack[:, -1].clone()
        td = env.step(env.rand_action(td))
        nxt = td["next", "observation"]
        assert torch.equal(nxt[:, 1], first) and not torch.equal(nxt[:, 2], first)
        td = env.reset()
        assert torch.equal(td["observation"][:, 0], td["observation"][:, 2])  # a new episode starts afresh
    finally:
        env.close()


def test_a_history_of_one_leaves_the_observation_as_it_is_and_shorter_is_refused():
    import pytest

    env = TransformedEnv(ManiSkillEnv("StackCube-v1"), observation_history(1))
    try:
        assert env.reset()["observation"].shape == (1, 48)
    finally:
        env.close()
    with pytest.raises(ValueError, match="history must be >= 1"):
        observation_history(0)
