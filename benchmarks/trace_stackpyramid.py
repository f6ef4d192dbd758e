"""Where a StackPyramid-v1 Diffusion Policy episode goes: the push of cubeA to cubeB, then cubeC.

A diagnostic of why StackPyramid fails (docs/results.md, StackPyramid-v1). Every ``--every`` steps: the
horizontal distance of cubeA to cubeB (ManiSkill's success asks for at most 6.2 cm, the norm of a
cube's xy size plus 5 mm), the TCP relative to cubeA and cubeC, cubeC's height, the gripper command
and ManiSkill's success flag. The policy runs with ``recipes/evaluate.py``'s
defaults for the Diffusion Policy at eta 1 (``n_exec`` 32, ``CommitThroughRelease`` 4, the hold), freshly
seeded per episode with the episode's seed, so an episode does not replay evaluate.py's on that seed.

    .venv/bin/python benchmarks/trace_stackpyramid.py 50002 --checkpoint checkpoints/StackPyramid-v1/demos205/dp_full_sequence.pt
"""
from __future__ import annotations

import argparse

import torch
from trace_stackcube import _fmt, run

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.evaluation.factory import make_policy
from forge_tree.modules.policy import CommitThroughRelease, HoldWhenSatisfied

ENV_ID = "StackPyramid-v1"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seeds", type=int, nargs="+")
    parser.add_argument("--checkpoint", default=f"checkpoints/{ENV_ID}/dp_full_sequence.pt")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--every", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = ManiSkillEnv(ENV_ID, max_episode_steps=args.steps, terminate_on_success=False)
    obs_dim = env.observation_spec["observation"].shape[-1]
    adapter = scene_graph_for(ENV_ID)
    rules = [CommitThroughRelease(extra=4), HoldWhenSatisfied(tolerances=adapter.scorer().tolerances)]
    policy = make_policy("diffusion_policy", args.checkpoint, env_id=ENV_ID, observation_dim=obs_dim,
                         rules=rules, sampling={"eta": 1.0}, scene_builder=adapter)
    print("| seed | step | cubeA - cubeB, xy (m) | TCP - cubeA (m) | TCP - cubeC (m) | cubeC z (m) | gripper command | success |")
    print("|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        policy.manual_seed(seed)

        def row(step, task, action, seed=seed):
            if (step + 1) % args.every:
                return
            a, b, c = (getattr(task, name).pose.p[0] for name in ("cubeA", "cubeB", "cubeC"))
            tcp = task.agent.tcp.pose.p[0]
            success = bool(task.evaluate()["success"][0])
            print(f"| {seed} | {step + 1} | {float((a - b)[:2].norm()):.3f} | {_fmt(tcp - a)} | {_fmt(tcp - c)} | "
                  f"{float(c[2]):.3f} | {float(action[0, -1]):+.2f} | {success} |")

        run(env, policy, seed, args.steps, after=row)
    env.close()


if __name__ == "__main__":
    main()
