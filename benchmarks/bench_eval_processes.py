"""Evaluation episodes/min at processes 1 and 2 (``recipes/evaluate.py processes=N``), on the same seeds.

``processes=1`` is :func:`~forge_tree.evaluation.runner.run_episodes` in this process (evaluate.py's
serial path); ``processes=N`` plays the same seeds on N Ray actors
(:func:`~forge_tree.evaluation.distributed.run_episodes_on_ray`), each with its own env and a copy
of the policy (the task's evaluation settings, ``from_checkpoint``), one torch thread each. "with
start-up" counts from the call to the last record (Ray, the actors' imports and env builds
included); "running" counts the episodes after the first one ended, over the time from the first
end to the last. The last column checks that each row's records equal the first row's, seed by seed
(timings aside).

    .venv/bin/python benchmarks/bench_eval_processes.py [--task StackCube-v1] [--variant diffusion_policy]
        [--episodes 8] [--max-steps 40] [--processes 1 2]
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import time
from functools import partial
from pathlib import Path

import torch
from torchrl.envs import EnvBase, TransformedEnv

from forge_tree.envs.history import observation_history
from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import task_progress
from forge_tree.evaluation.distributed import run_episodes_on_ray
from forge_tree.evaluation.factory import from_checkpoint, head_settings, load_head
from forge_tree.evaluation.runner import run_episodes
from forge_tree.evaluation.settings import evaluation_settings

ROOT = Path(__file__).resolve().parent.parent
SEED = 100000


def _make_env(env_id: str, max_steps: int, control_mode: str, history: int) -> EnvBase:
    """The env evaluate.py builds: sparse reward, no termination on success, the scene rebuilt each reset."""
    env = ManiSkillEnv(env_id, max_episode_steps=max_steps, terminate_on_success=False, reward_mode="sparse",
                       reconfigure_on_reset=True, control_mode=control_mode)
    return env if history == 1 else TransformedEnv(env, observation_history(history))


class _PolicyCopy:
    """``make_policy`` for the actors: each unpickles its own copy of the policy."""

    def __init__(self, policy) -> None:
        self.policy = policy

    def __call__(self):
        return self.policy


def _comparable(record: dict) -> str:
    return json.dumps({k: v for k, v in record.items() if k not in ("wall_s", "plan_times")}, sort_keys=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="StackCube-v1")
    parser.add_argument("--variant", default="diffusion_policy")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=40)
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    settings = evaluation_settings(env_id=args.task)
    checkpoint = ROOT / settings.checkpoint_dir / settings.checkpoints[settings.heads[args.variant]]
    probe = ManiSkillEnv(args.task)
    observation_dim = probe.observation_spec["observation"].shape[-1]
    probe.close()
    trained = head_settings(*load_head(checkpoint, env_id=args.task, observation_dim=observation_dim))
    make_env = partial(_make_env, args.task, args.max_steps, trained["control_mode"], trained["observation_history"])
    metrics_fn = task_progress(args.task)
    seeds = list(range(SEED, SEED + args.episodes))
    rows, first_records = [], None
    for processes in args.processes:
        env = make_env()
        policy = from_checkpoint(checkpoint, env=env, variant=args.variant, episode_resets="manual")
        env.close()
        ends: list[float] = []
        common = dict(max_steps=args.max_steps, metrics_fn=metrics_fn, policy_seed=int(settings.policy.seed),
                      on_episode=lambda record: ends.append(time.perf_counter()))
        start = time.perf_counter()
        if processes == 1:
            records = run_episodes(make_env, policy, num_episodes=args.episodes, seed=SEED, **common)
        else:
            records = run_episodes_on_ray(make_env, _PolicyCopy(policy), seeds=seeds, processes=processes, **common)
        wall = time.perf_counter() - start
        running = 60 * (len(ends) - 1) / (ends[-1] - ends[0]) if len(ends) > 1 and ends[-1] > ends[0] else float("nan")
        comparable = [_comparable(r) for r in records]
        first_records = first_records or comparable
        rows.append((processes, wall, 60 * len(records) / wall, running, sum(r["success_any"] for r in records),
                     comparable == first_records))
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"\n{args.task} {args.variant} ({checkpoint.name}), {args.episodes} episodes of at most {args.max_steps} "
          f"steps, seeds {SEED}-{SEED + args.episodes - 1}; {os.cpu_count()} cores, load average {load}; "
          "one torch thread per process\n")
    print("| processes | wall with start-up (s) | episodes/min with start-up | episodes/min running | successes "
          "| records equal the first row's |")
    print("|---:|---:|---:|---:|---:|---|")
    for processes, wall, with_start, running, successes, equal in rows:
        print(f"| {processes} | {wall:.1f} | {with_start:.1f} | {running:.1f} | {successes}/{args.episodes} | {equal} |")


if __name__ == "__main__":
    main()
