"""What the scene-graph reward adds to an env step: ms per step with and without ``SceneGraphReward``.

    .venv/bin/python benchmarks/bench_reward_cost.py [--steps 300] [--tasks PickCube-v1 StackCube-v1]

One ``ManiSkillEnv`` per task (CPU backend, one thread), random actions, the same seed for every row;
rows: the env alone, with ``SceneGraphReward(mode="satisfaction")`` and with the default
``mode="shaped"``. ``overhead`` is the extra time per step over the env alone. On a shared machine
compare rows of one run only.
"""
from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import EnvBase, TransformedEnv

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.transforms import SceneGraphReward


def ms_per_step(env: EnvBase, steps: int, *, seed: int = 0) -> float:
    env.set_seed(seed)
    td = env.reset()
    torch.manual_seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        td = env.rand_step(td)
        td = td["next"] if not bool(td["next", "done"].any()) else env.reset()
    return 1000.0 * (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--tasks", nargs="+", default=["PickCube-v1", "StackCube-v1"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| task | env | ms per step | overhead |")
    print("|---|---|---|---|")
    for task in args.tasks:
        base = ManiSkillEnv(task)
        ms_per_step(base, 20)  # warm-up
        alone = ms_per_step(base, args.steps)
        print(f"| {task} | ManiSkillEnv | {alone:.2f} | |")
        for mode in ("satisfaction", "shaped"):
            env = TransformedEnv(base, SceneGraphReward(task, mode=mode))
            ms = ms_per_step(env, args.steps)
            print(f"| {task} | + SceneGraphReward(mode={mode!r}) | {ms:.2f} | {100 * (ms - alone) / alone:+.0f}% |")
        base.close()


if __name__ == "__main__":
    main()
