"""ManiSkill's GPU backend at 1, 16 and 64 parallel envs: env steps/s and evaluation episodes/min.

Each count runs in a fresh process (GPU PhysX is enabled once per process, before any other PhysX
code): a :class:`~forge_tree.envs.ManiSkillEnv` of ``num_envs`` sub-envs on ``sim_backend="physx_cuda"``,
stepped ``--steps`` times with random actions (env steps/s counts every sub-env's step), then one
episode of ``--max-steps`` actions per sub-env with the task's evaluation policy
(``from_checkpoint``, on ``--policy-device``), which plans every sub-env due for a replan in one
batch (``replan_batch``). Episodes run their full length (no early end on success); the env is
seeded ``seed + i`` per sub-env and the policy reseeded per episode as the evaluation does. Without
CUDA it says so and exits 0.

    .venv/bin/python benchmarks/gpu_scale.py [--task StackCube-v1] [--variant diffusion_policy]
        [--counts 1 16 64] [--steps 100] [--max-steps 100] [--policy-device cuda]
"""
from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
SEED = 100000
log = logging.getLogger("gpu_scale")


def _synchronize() -> None:
    torch.cuda.synchronize()


def _measure(args: argparse.Namespace, num_envs: int) -> dict:
    """One count, in this process: env steps/s with random actions, then one policy episode per sub-env."""
    from torchrl.envs import TransformedEnv

    from forge_tree.envs.history import observation_history
    from forge_tree.envs.maniskill import ManiSkillEnv
    from forge_tree.evaluation.factory import from_checkpoint, head_settings
    from forge_tree.evaluation.settings import evaluation_settings
    from forge_tree.training.checkpoint import load_diffusion_head

    settings = evaluation_settings(env_id=args.task)
    checkpoint = ROOT / settings.checkpoint_dir / settings.checkpoints[settings.heads[args.variant]]
    trained = head_settings(*load_diffusion_head(checkpoint))
    base = ManiSkillEnv(args.task, num_envs=num_envs, sim_backend="physx_cuda", max_episode_steps=args.max_steps,
                        terminate_on_success=False, reward_mode="sparse", control_mode=trained["control_mode"])
    history = trained["observation_history"]
    env = base if history == 1 else TransformedEnv(base, observation_history(history))
    try:
        env.set_seed(SEED)
        td = env.reset()
        for step in range(10 + args.steps):  # 10 warm-up steps
            if step == 10:
                _synchronize()
                start = time.perf_counter()
            td["action"] = env.action_spec.rand()
            td = env.step(td)["next"]
        _synchronize()
        steps_per_s = num_envs * args.steps / (time.perf_counter() - start)

        device = torch.device(args.policy_device)
        policy = from_checkpoint(checkpoint, env=env, variant=args.variant, episode_resets="manual").to(device)
        batched = hasattr(policy.replanner, "replan_batch")
        env.set_seed(SEED)
        td = env.reset()
        policy(td.to(device))  # warm-up: CUDA kernels, the first replan
        policy.reset()
        policy.manual_seed(SEED + int(settings.policy.seed))
        success = torch.zeros(num_envs, dtype=torch.bool, device=env.device)
        _synchronize()
        start = time.perf_counter()
        for _ in range(args.max_steps):
            td["action"] = policy(td.to(device))["action"].to(env.device)
            td = env.step(td)["next"]
            success |= td["success"].reshape(num_envs)
        _synchronize()
        wall = time.perf_counter() - start
    finally:
        env.close()
    return {"num_envs": num_envs, "steps_per_s": steps_per_s, "episodes_per_min": 60 * num_envs / wall,
            "episode_s": wall, "successes": int(success.sum()), "batched": batched}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="StackCube-v1")
    parser.add_argument("--variant", default="diffusion_policy")
    parser.add_argument("--counts", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--steps", type=int, default=100, help="random-action steps for env steps/s")
    parser.add_argument("--max-steps", type=int, default=100, help="actions per evaluation episode")
    parser.add_argument("--policy-device", default="cuda")
    parser.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # a child process: one count
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    if not torch.cuda.is_available():
        log.info("gpu_scale: no CUDA device here; ManiSkill's GPU backend needs one. Nothing measured.")
        return
    if args.one is not None:
        print(json.dumps(_measure(args, args.one)))
        return
    rows = []
    for count in args.counts:
        command = [sys.executable, __file__, "--one", str(count), "--task", args.task, "--variant", args.variant,
                   "--steps", str(args.steps), "--max-steps", str(args.max_steps), "--policy-device", args.policy_device]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"num_envs={count} failed:\n{done.stderr[-3000:]}")
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    print(f"\n{args.task} {args.variant}, {torch.cuda.get_device_name()}, policy on {args.policy_device}; "
          f"{args.steps} random steps, then one episode of {args.max_steps} actions per env\n")
    print("| envs | env steps/s | evaluation episodes/min | episode wall (s) | successes | planned in one batch |")
    print("|---:|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['num_envs']} | {r['steps_per_s']:.0f} | {r['episodes_per_min']:.1f} | {r['episode_s']:.1f} "
              f"| {r['successes']}/{r['num_envs']} | {'yes' if r['batched'] else 'no'} |")


if __name__ == "__main__":
    main()
