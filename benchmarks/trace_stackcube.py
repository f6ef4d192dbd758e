"""Where a StackCube-v1 Diffusion Policy episode ends up: cubeA relative to cubeB every 10 steps.

A diagnostic of the hover failure (docs/results.md, session 4). Each seed runs with a freshly seeded
policy, so an episode does not replay the one ``recipes/evaluate.py`` ran on that seed: the runner
keeps one policy generator across its episodes.

    .venv/bin/python benchmarks/trace_stackcube.py 100000 100001 --checkpoint checkpoints/StackCube-v1/dp_full_sequence.pt
"""
from __future__ import annotations

import argparse

import torch

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.evaluation.factory import make_policy

ENV_ID = "StackCube-v1"


def trace(env: ManiSkillEnv, policy, seed: int, steps: int, every: int) -> None:
    env.set_seed(seed)
    td = env.reset()
    policy.reset()
    task = env.unwrapped
    for step in range(steps):
        with torch.no_grad():
            action = policy(td.clone())["action"]
        td = env.step(td.clone().set("action", action.reshape(1, -1))).get("next")
        if (step + 1) % every == 0:
            offset = (task.cubeA.pose.p[0] - task.cubeB.pose.p[0]).numpy()
            flags = task.evaluate()
            print(f"| {seed} | {step + 1} | {' '.join(f'{v:+.3f}' for v in offset)} | {float(action[0, -1]):+.2f} | "
                  f"{bool(flags['is_cubeA_grasped'][0])} | {bool(flags['is_cubeA_on_cubeB'][0])} | {bool(flags['success'][0])} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seeds", type=int, nargs="+")
    parser.add_argument("--checkpoint", default=f"checkpoints/{ENV_ID}/dp_full_sequence.pt")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=40)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = ManiSkillEnv(ENV_ID, max_episode_steps=args.steps, terminate_on_success=False)
    obs_dim = env.observation_spec["observation"].shape[-1]
    options = dict(n_exec=32, num_inference_steps=32, stride=4, seed=0)
    policy = make_policy("diffusion_policy", args.checkpoint, env_id=ENV_ID, observation_dim=obs_dim, options=options)
    print("| seed | step | cubeA - cubeB (m) | gripper command | grasped | on cubeB | success |")
    print("|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        policy.manual_seed(0)
        trace(env, policy, seed, args.steps, args.every)
    env.close()


if __name__ == "__main__":
    main()
