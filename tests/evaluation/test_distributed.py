"""run_episodes_on_ray on the real simulator: the serial run's records, seed by seed, on two Ray actors."""
import json
import sys
from functools import partial
from pathlib import Path

import pytest
import torch

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import task_progress
from forge_tree.evaluation.distributed import EpisodeFailed, run_episodes_on_ray
from forge_tree.evaluation.factory import make_policy
from forge_tree.evaluation.runner import run_episodes

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.sim

CKPT = Path(__file__).resolve().parents[2] / "checkpoints" / "StackCube-v1" / "dp_full_sequence.pt"
MAKE_ENV = partial(ManiSkillEnv, "StackCube-v1", max_episode_steps=8, terminate_on_success=False,
                   reward_mode="sparse", reconfigure_on_reset=True)  # as recipes/evaluate.py builds it
MAKE_POLICY = partial(make_policy, "diffusion_policy", CKPT, env_id="StackCube-v1", observation_dim=48)
TIMINGS = ("wall_s", "plan_times")


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray instance for the module (run_episodes_on_ray joins it and leaves it running)."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


def _without_timings(record: dict) -> str:
    return json.dumps({k: v for k, v in record.items() if k not in TIMINGS}, sort_keys=True)  # NaN == NaN here


def test_two_processes_give_the_serial_records_seed_by_seed(ray_session):
    metrics = task_progress("StackCube-v1")
    serial = run_episodes(MAKE_ENV, MAKE_POLICY(), num_episodes=4, seed=100000, max_steps=8, metrics_fn=metrics,
                          policy_seed=0)
    ended = []
    records = run_episodes_on_ray(MAKE_ENV, MAKE_POLICY, seeds=range(100000, 100004), max_steps=8, processes=2,
                                  metrics_fn=metrics, on_episode=ended.append)
    assert [r["seed"] for r in records] == [100000, 100001, 100002, 100003]  # sorted by seed
    assert sorted(r["seed"] for r in ended) == [100000, 100001, 100002, 100003]  # once per episode
    assert [_without_timings(r) for r in records] == [_without_timings(r) for r in serial]
    assert len({r["terminal_error"] for r in records}) == 4  # four different episodes, not one four times
    assert ray.is_initialized()  # started by the caller: left running


class _FailsAtSeed:
    """Holds the arm where it is; raises when reseeded for ``seed`` (the runner reseeds with seed + policy_seed)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def reset(self, env_ids=None) -> None:
        pass

    def manual_seed(self, seed: int) -> None:
        if seed == self.seed:
            raise RuntimeError(f"no plan for {seed}")

    def __call__(self, td):
        td.set("action", td["observation"][..., :8].clone())
        return td


def test_an_episode_that_raises_names_its_seed(ray_session):
    module = sys.modules[__name__]
    ray.cloudpickle.register_pickle_by_value(module)  # the actors cannot import this test module
    ended = []
    try:
        message = "(?s)the episode of seed 100001 raised on its Ray actor: .*no plan for 100001"
        with pytest.raises(EpisodeFailed, match=message) as err:
            run_episodes_on_ray(MAKE_ENV, partial(_FailsAtSeed, 100001), seeds=[100000, 100001, 100002], max_steps=2,
                                processes=1, on_episode=ended.append)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(module)
    assert err.value.seed == 100001
    assert [r["seed"] for r in ended] == [100000]  # the one before it ended and was handed on


def test_an_actor_whose_env_fails_to_build_names_the_seed_it_held(ray_session):
    broken = partial(ManiSkillEnv, "StackCube-v1", control_mode="pd_teleport")
    with pytest.raises(EpisodeFailed, match="the Ray actor playing the episode of seed 10000[01] died") as err:
        run_episodes_on_ray(broken, MAKE_POLICY, seeds=[100000, 100001], max_steps=2, processes=2)
    assert "pd_teleport" in str(err.value)


def test_options_are_checked_before_ray_starts():
    with pytest.raises(ValueError, match="processes must be >= 1"):
        run_episodes_on_ray(MAKE_ENV, MAKE_POLICY, seeds=[1], max_steps=2, processes=0)
    with pytest.raises(ValueError, match="seeds repeat"):
        run_episodes_on_ray(MAKE_ENV, MAKE_POLICY, seeds=[1, 1], max_steps=2, processes=2)
    assert run_episodes_on_ray(MAKE_ENV, MAKE_POLICY, seeds=[], max_steps=2, processes=2) == []
