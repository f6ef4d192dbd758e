"""What the scene-graph reward adds to an env step: its ms per step against the simulator's, in the same steps.

    .venv/bin/python benchmarks/bench_reward_cost.py [--steps 300] [--tasks PickCube-v1 StackCube-v1 PushCube-v1]

One ``ManiSkillEnv`` per task (CPU backend, one thread, ``reward_mode="sparse"``: the env the transform
replaces the reward of in :func:`~forge_tree.envs.rl_env.make_rl_env`, so ManiSkill's own dense reward is
not in the step) under ``SceneGraphReward`` (each mode), random actions, the same seed for every row. The transform's own ``_step`` and ``_reset`` are timed inside
each env step, so ``env`` (the step without them) and ``reward`` come from the same steps: their ratio,
``overhead``, holds on a loaded machine, where timing the env alone and then the transformed env, one
after the other, compared different moments.
"""
from __future__ import annotations

import argparse
import time
from typing import Callable

import torch
from torchrl.envs import TransformedEnv

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.transforms import SceneGraphReward


def _timed(method: Callable, spent: list[float]) -> Callable:
    def call(*args, **kwargs):
        start = time.perf_counter()
        out = method(*args, **kwargs)
        spent[0] += time.perf_counter() - start
        return out

    return call


def ms_per_step(env: TransformedEnv, steps: int, *, seed: int = 0) -> tuple[float, float]:
    """``(env ms, reward ms)`` per step of ``env``: the whole step less the transform, and the transform."""
    spent = [0.0]
    transform = env.transform
    transform._step = _timed(transform._step, spent)
    transform._reset = _timed(transform._reset, spent)
    env.set_seed(seed)
    td = env.reset()
    torch.manual_seed(seed)
    for _ in range(20):  # warm-up
        td = env.rand_step(td)
        td = td["next"] if not bool(td["next", "done"].any()) else env.reset()
    spent[0] = 0.0
    start = time.perf_counter()
    for _ in range(steps):
        td = env.rand_step(td)
        td = td["next"] if not bool(td["next", "done"].any()) else env.reset()
    total = 1000.0 * (time.perf_counter() - start) / steps
    reward = 1000.0 * spent[0] / steps
    return total - reward, reward


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--tasks", nargs="+", default=["PickCube-v1", "StackCube-v1", "PushCube-v1"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| task | mode | env ms per step | reward ms per step | overhead |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        base = ManiSkillEnv(task, reward_mode="sparse")
        for mode in ("satisfaction", "shaped"):
            env_ms, reward_ms = ms_per_step(TransformedEnv(base, SceneGraphReward(task, mode=mode)), args.steps)
            print(f"| {task} | {mode} | {env_ms:.2f} | {reward_ms:.2f} | {100 * reward_ms / env_ms:+.0f}% |")
        base.close()


if __name__ == "__main__":
    main()
