"""What one evaluation step costs per task, besides the policy: the ManiSkill step and the metrics.

Compares, side by side in one run, ManiSkill's step with the task's default reward against the
sparse reward the evaluation uses, and the per-step task metrics (`TaskProgress`) against the way
they were computed before commit 28e4ea1: two full `score_terms` passes, one per collision option,
each on its own scene graph. Both metric paths are checked to agree on every step.

    .venv/bin/python benchmarks/bench_eval_step.py [--steps 100] [--tasks StackCube-v1 ...]
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import time

import torch

from forge_tree.envs.maniskill import ManiSkillEnv, default_reward_mode
from forge_tree.envs.scenes import task_progress
from forge_tree.modules.scene.rollout import observed_gripper_command
from forge_tree.modules.scene.scorer import PlanScorer

TASKS = ["PickCube-v1", "StackCube-v1", "StackPyramid-v1", "PegInsertionSide-v1"]


def _walk(env: ManiSkillEnv, steps: int, seed: int = 0) -> list:
    """``steps`` step outputs of a random walk of joint targets around the observed pose."""
    g = torch.Generator().manual_seed(seed)
    env.set_seed(seed)
    td = env.reset()
    out = []
    for _ in range(steps):
        td["action"] = td["observation"][..., :8] + 0.2 * torch.randn(1, 8, generator=g)
        td = env.step(td)["next"]
        out.append(td.clone())
    return out


def _ms_per_step(env: ManiSkillEnv, steps: int) -> float:
    start = time.perf_counter()
    _walk(env, steps)
    return 1e3 * (time.perf_counter() - start) / steps


def _two_pass_collision(adapter, td) -> tuple[torch.Tensor, torch.Tensor]:
    """The metrics path before commit 28e4ea1: a scene graph and a full ``score_terms`` per collision option."""
    scene = td["scene"]
    graph = adapter(scene)
    success = adapter.success_predicates
    collisions = adapter.task.collisions
    judge = PlanScorer.from_weights({}, tolerances=success, collisions=collisions)
    arm = td["observation"][..., :7].to(graph.objects["position"])
    token = torch.cat([arm, observed_gripper_command(graph, success).reshape(1, 1)], dim=-1).unsqueeze(-2)
    penalty = judge.score_terms(graph, token)["collision"]
    touching = dataclasses.replace(collisions, link_margin=0.0, object_margin=0.0)
    contact = judge.replace(collisions=touching).score_terms(graph, token)["collision"] > 0
    adapter(scene).violations(success)  # the relation metrics both paths compute
    return penalty, contact


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    args = parser.parse_args()
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    print(f"torch threads: {torch.get_num_threads()}, {args.steps} steps per cell")
    print("| task | step, default reward (ms) | step, sparse (ms) | metrics, two passes (ms) "
          "| metrics, shared pass (ms) | metrics speed-up | agree |")
    print("|---|---|---|---|---|---|---|")
    for env_id in args.tasks:
        dense_env = ManiSkillEnv(env_id)
        sparse_env = ManiSkillEnv(env_id, reward_mode="sparse")
        dense = _ms_per_step(dense_env, args.steps)
        sparse = _ms_per_step(sparse_env, args.steps)
        steps = _walk(sparse_env, args.steps)
        dense_env.close()
        sparse_env.close()
        progress = task_progress(env_id)
        start = time.perf_counter()
        old = [_two_pass_collision(progress.adapter, td) for td in steps]
        two_pass = 1e3 * (time.perf_counter() - start) / args.steps
        start = time.perf_counter()
        new = [progress.tensors(td) for td in steps]
        shared = 1e3 * (time.perf_counter() - start) / args.steps
        agree = all(
            torch.equal(p, n["collision"]) and torch.equal(c, n["in_collision"]) for (p, c), n in zip(old, new)
        )
        print(f"| {env_id} ({default_reward_mode(env_id)}) | {dense:.1f} | {sparse:.1f} | {two_pass:.1f} "
              f"| {shared:.1f} | {two_pass / shared:.2f}x | {agree} |")


if __name__ == "__main__":
    main()
