"""How ManiSkill's Panda follows pd_joint_pos targets, against the rollout's controller model.

Ramps the arm joint targets for 25 steps (away from the table) and holds them for 15 more, from
StackCube-v1's seed-0 start, and prints the observed lag and each gain's mean error over the 40
steps (session 14, docs/results.md):

    OMP_NUM_THREADS=1 .venv/bin/python results/StackCube-v1/session14/joint_tracking.py
"""
import logging

import torch

from forge_tree.envs.maniskill import ManiSkillEnv

torch.set_num_threads(1)
logging.getLogger("mani_skill").setLevel(logging.ERROR)
RAMP = torch.tensor([0.02, -0.01, 0.0, 0.01, 0.0, -0.01, 0.02])
env = ManiSkillEnv("StackCube-v1", max_episode_steps=100, terminate_on_success=False, reward_mode="sparse")
env.set_seed(0)
td = env.reset()
start = td["observation"][0, :7].clone()
targets, reached = [], [start]
for t in range(40):
    target = start + RAMP * min(t + 1, 25)
    td["action"] = torch.cat([target, torch.tensor([1.0])]).unsqueeze(0)
    td = env.step(td)["next"]
    targets.append(target)
    reached.append(td["observation"][0, :7].clone())
A, Q = torch.stack(targets), torch.stack(reached)
print("step | target - reached, joint 0 (rad) | in steps of the ramp")
for t in (0, 2, 5, 10, 20, 24, 26, 28, 32):
    lag = float(A[t, 0] - Q[t + 1, 0])
    print(f"{t:4d} | {lag:+.4f} | {lag / float(RAMP[0]):.2f}")
dq, e = Q[1:] - Q[:-1], A - Q[:-1]
print(f"least-squares gain of q_t - q_(t-1) = g (a_t - q_(t-1)): {float((dq * e).sum() / (e * e).sum()):.3f}")
print("gain | mean joint error over the 40 steps (rad)")
for gain in (0.3, 0.4, 0.5, 0.7, 1.0):
    q, err = Q[0].clone(), 0.0
    for t in range(len(A)):
        q = q + gain * (A[t] - q)
        err += float((q - Q[t + 1]).norm())
    print(f"{gain:.1f} | {err / len(A):.4f}")
