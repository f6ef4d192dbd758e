"""How ManiSkill's Panda follows ``pd_joint_pos`` targets, against the plan rollout's controller model.

From StackCube-v1's seed-0 start the arm joint targets ramp away from the table for 25 steps and
then hold for 15. The script prints how far the reached joints trail the targets (joint 0, in
radians and in ramp steps), the least-squares gain ``g`` of ``q_t - q_{t-1} = g (a_t - q_{t-1})``,
and the mean joint error over the 40 steps of the model that moves each step ``g`` of the way to
its targets (``RolloutDynamics.tracking_gain``, :func:`~forge_tree.modules.scene.rollout.tracked_joints`)
for a few gains; ``g = 1`` is the rollout that reaches every target at once. The output of
2026-12-17 is ``results/StackCube-v1/joint_tracking_2026-12-17.txt``;
``tests/envs/test_joint_tracking.py`` checks the gains 0.4 and 1.0.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/joint_tracking.py
"""
from __future__ import annotations

import argparse
import logging

import torch

from forge_tree.envs.maniskill import ManiSkillEnv

RAMP = torch.tensor([0.02, -0.01, 0.0, 0.01, 0.0, -0.01, 0.02])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ramp-steps", type=int, default=25)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--gains", type=float, nargs="+", default=[0.3, 0.4, 0.5, 0.7, 1.0])
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    env = ManiSkillEnv("StackCube-v1", max_episode_steps=100, terminate_on_success=False, reward_mode="sparse")
    env.set_seed(args.seed)
    td = env.reset()
    start = td["observation"][0, :7].clone()
    targets, reached = [], [start]
    for t in range(args.steps):
        target = start + RAMP * min(t + 1, args.ramp_steps)
        td["action"] = torch.cat([target, torch.tensor([1.0])]).unsqueeze(0)
        td = env.step(td)["next"]
        targets.append(target)
        reached.append(td["observation"][0, :7].clone())
    env.close()
    A, Q = torch.stack(targets), torch.stack(reached)
    print("step | target - reached, joint 0 (rad) | in steps of the ramp")
    for t in (0, 2, 5, 10, 20, 24, 26, 28, 32):
        if t + 1 < len(Q):
            lag = float(A[t, 0] - Q[t + 1, 0])
            print(f"{t:4d} | {lag:+.4f} | {lag / float(RAMP[0]):.2f}")
    dq, e = Q[1:] - Q[:-1], A - Q[:-1]
    print(f"least-squares gain of q_t - q_(t-1) = g (a_t - q_(t-1)): {float((dq * e).sum() / (e * e).sum()):.3f}")
    print(f"gain | mean joint error over the {len(A)} steps (rad)")
    for gain in args.gains:
        q, err = Q[0].clone(), 0.0
        for t in range(len(A)):
            q = q + gain * (A[t] - q)
            err += float((q - Q[t + 1]).norm())
        print(f"{gain:.1f} | {err / len(A):.4f}")


if __name__ == "__main__":
    main()
