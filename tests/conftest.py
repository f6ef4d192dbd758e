"""Shared pytest set-up: the machine is small and shared, keep every test single-threaded.

Tests that run ManiSkill carry the ``sim`` marker (``pytest -m "not sim"`` runs the rest, without a
simulator): every test in ``tests/envs``, the evaluation recipe's tests, the docstring examples of
``forge_tree/envs``, and every test that asks for one of :data:`SIM_FIXTURES`.
"""
from pathlib import Path

import torch

torch.set_num_threads(1)

import pytest  # noqa: E402

SIM_FIXTURES = frozenset({"stackcube_demo_dir", "stackcube_episodes", "pick_env"})
_ROOT = Path(__file__).resolve().parent.parent
_SIM_PATHS = (_ROOT / "tests" / "envs", _ROOT / "tests" / "recipes" / "test_evaluate.py", _ROOT / "forge_tree" / "envs")


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = Path(str(item.fspath)).resolve()
        in_sim_dir = any(path.is_relative_to(d) for d in _SIM_PATHS)
        if in_sim_dir or SIM_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.sim)


def _mixture_eps(schedule, modes):
    """Exact eps-model for data whose coordinates are i.i.d. uniform over the point masses ``modes``.

    The posterior over modes is closed form, so ``E[x0 | x_t]`` and the implied noise are exact.
    """
    modes = torch.as_tensor(modes, dtype=torch.float64)

    def eps_fn(x_t, t, context):
        abar = schedule.alphas_cumprod[t].unsqueeze(-1)  # [B, L, 1], float64
        x = x_t.to(torch.float64).unsqueeze(-1)
        var = (1 - abar).clamp_min(1e-12).unsqueeze(-1)
        logits = -((x - abar.sqrt().unsqueeze(-1) * modes) ** 2) / (2 * var)
        x0 = (logits.softmax(-1) * modes).sum(-1)
        eps = (x_t.to(torch.float64) - abar.sqrt() * x0) / (1 - abar).clamp_min(1e-12).sqrt()
        return torch.where(abar < 1, eps, torch.zeros_like(eps)).to(x_t.dtype)

    return eps_fn


@pytest.fixture
def mixture_eps():
    """Factory ``mixture_eps(schedule, modes) -> eps_fn(x_t, t, context)`` of an exact eps-model."""
    return _mixture_eps


@pytest.fixture(scope="session")
def stackcube_demo_dir(tmp_path_factory):
    """Two successful, stage-labelled StackCube-v1 motion-planner demos (made once per session)."""
    from forge_tree.envs.demos import DemoConfig, generate_demos

    out = tmp_path_factory.mktemp("demos") / "StackCube-v1"
    stats = generate_demos(DemoConfig("StackCube-v1", str(out), num_episodes=2, episodes_per_shard=2))
    assert stats["episodes"] >= 2
    return out


@pytest.fixture(scope="session")
def stackcube_episodes(stackcube_demo_dir):
    from forge_tree.data.trajectories import read_trajectories

    return read_trajectories(stackcube_demo_dir)


def _drift_env_class():
    from tensordict import TensorDict
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import EnvBase

    class DriftEnv(EnvBase):
        """A simulator-free TorchRL env of one env (batch ``[1]``): the observation starts at 0 and drifts
        by 0.01 per step; ``env_id`` and ``control_mode`` as a :class:`~forge_tree.envs.ManiSkillEnv` has them."""

        def __init__(self, observation_dim: int, *, action_dim: int = 8, env_id: str | None = None,
                     control_mode: str | None = None) -> None:
            super().__init__(batch_size=torch.Size([1]))
            self.env_id, self.control_mode = env_id, control_mode
            self.observation_spec = Composite(observation=Unbounded(shape=(1, observation_dim)), shape=(1,))
            self.action_spec = Unbounded(shape=(1, action_dim))
            self.reward_spec = Unbounded(shape=(1, 1))
            self.observation_dim = observation_dim

        def _reset(self, tensordict=None, **kwargs):
            return TensorDict(observation=torch.zeros(1, self.observation_dim), batch_size=[1])

        def _step(self, tensordict):
            done = torch.zeros(1, 1, dtype=torch.bool)
            return TensorDict(observation=tensordict["observation"] + 0.01, reward=torch.zeros(1, 1), done=done,
                              terminated=done.clone(), batch_size=[1])

        def _set_seed(self, seed):
            return None

    return DriftEnv


@pytest.fixture
def drift_env():
    """Factory ``drift_env(observation_dim, *, action_dim=8, env_id=None, control_mode=None)`` of a
    simulator-free TorchRL env whose observations ``[1, observation_dim]`` drift by 0.01 per step."""
    return _drift_env_class()
