from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from forge_tree.training.checkpoint import latest_checkpoint, load_checkpoint
from forge_tree.envs.rl_env import RL_REWARDS, make_rl_env

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "ppo.py"
CONFIG_DIR = ROOT / "recipes" / "config"
TINY = [
    "num_workers=1", "frames_per_batch=100", "minibatch_size=50", "epochs=1", "hidden=[16]",
    "max_episode_steps=20", "checkpoint_every=1", "progress=false",
]


def _recipe():
    name = "ppo_recipe"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, RECIPE)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose(config_name="ppo", overrides=[*TINY, *overrides])


def test_a_tiny_run_logs_its_curve_checkpoints_and_resumes(tmp_path):
    recipe = _recipe()
    first = recipe.train(_cfg("frames=200", f"out_dir={tmp_path}"))
    assert first["frames"] == 200
    assert load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))["frames"] == 200
    rows = list(csv.reader(open(next((tmp_path / "logs").rglob("reward.csv")))))
    assert [int(r[0]) for r in rows] == [100, 200]  # one row per batch, at its frame count
    resumed = recipe.train(_cfg("frames=300", f"out_dir={tmp_path}", "resume=true"))
    assert resumed["frames"] == 300
    state = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))
    assert state["frames"] == 300 and set(state) >= {"actor", "critic", "optimizer"}


@pytest.mark.parametrize("reward", sorted(RL_REWARDS))
def test_every_reward_gives_one_reward_per_step(reward):
    env = make_rl_env("PickCube-v1", reward=reward, max_episode_steps=4)
    try:
        td = env.rollout(4)
        assert td["next", "reward"].shape == (1, 4, 1) and torch.isfinite(td["next", "reward"]).all()
        assert td["next", "step_count"][0, -1].item() == 4
        if reward == "sparse":
            assert (td["next", "reward"] == 0).all()  # a random arm does not solve PickCube in 4 steps
    finally:
        env.close()


def test_an_unknown_reward_is_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"reward='ppo' is not one of \['dense', 'satisfaction', 'shaped', 'sparse'\]"):
        make_rl_env("PickCube-v1", reward="ppo")
