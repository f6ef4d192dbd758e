"""Where a StackCube-v1 Diffusion Policy episode ends up: cubeA relative to cubeB along the episode.

A diagnostic of the hover failure that the ``CommitThroughRelease`` rule fixed (2026-12-15). Each seed runs with a freshly
seeded policy, so an episode does not replay the one ``recipes/evaluate.py`` ran on that seed: the
runner keeps one policy generator across its episodes.

- default: every ``--every`` steps, cubeA - cubeB, the gripper command and ManiSkill's flags;
- ``--plans``: at every replan, where the new plan opens the gripper (its first open token while
  the gripper is closed) and where it leaves the TCP relative to cubeB, token 0 and the last token
  (forward kinematics of the joint targets), and how many tokens run before the next replan.
- ``--commit-to-release N``: the ``CommitThroughRelease(extra=N)`` rule (off by default here, as before it existed);
  ``--eta``: the sampler's DDIM stochasticity (0 by default here, the baseline of that time).
- ``--variant df --checkpoint <a stage head>``: the same for another evaluation variant.

The env drives the head's control mode and stacks as many observations as the head was trained on
(a ``pd_ee_delta_pos`` head of ``df_train.py task.control_mode=pd_ee_delta_pos`` runs as it was
evaluated; ``--plans`` reads joint-target plans only).

    .venv/bin/python benchmarks/trace_stackcube.py 100000 100001 --checkpoint checkpoints/StackCube-v1/dp_full_sequence.pt
    .venv/bin/python benchmarks/trace_stackcube.py 50000 50001 --plans
    .venv/bin/python benchmarks/trace_stackcube.py 50009 --checkpoint $H/head.pt --eta 1 --n-exec 8 --every 4  # an ee head
"""
from __future__ import annotations

import argparse

import torch
from torchrl.envs import TransformedEnv

from forge_tree.envs.history import observation_history
from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.evaluation.factory import head_settings, make_policy
from forge_tree.training.checkpoint import load_diffusion_head
from forge_tree.modules.policy import CommitThroughRelease
from forge_tree.modules.robot.kinematics import PandaKinematics

ENV_ID = "StackCube-v1"


def _fmt(vector: torch.Tensor) -> str:
    return " ".join(f"{float(v):+.3f}" for v in vector)


def run(env: ManiSkillEnv, policy, seed: int, steps: int, *, before=None, after=None) -> None:
    """One episode; ``before(step, task)`` runs after the policy's call, ``after(step, task, action)`` after the env step."""
    env.set_seed(seed)
    td = env.reset()
    policy.reset()
    task = env.unwrapped
    for step in range(steps):
        with torch.no_grad():
            action = policy(td.clone())["action"]
        if before is not None:
            before(step, task)
        td = env.step(td.clone().set("action", action.reshape(1, -1))).get("next")
        if after is not None:
            after(step, task, action)


def trace(env: ManiSkillEnv, policy, seed: int, steps: int, every: int) -> None:
    def row(step, task, action):
        if (step + 1) % every == 0:
            offset = task.cubeA.pose.p[0] - task.cubeB.pose.p[0]
            flags = task.evaluate()
            print(f"| {seed} | {step + 1} | {_fmt(offset)} | {float(action[0, -1]):+.2f} | "
                  f"{bool(flags['is_cubeA_grasped'][0])} | {bool(flags['is_cubeA_on_cubeB'][0])} | {bool(flags['success'][0])} |")

    run(env, policy, seed, steps, after=row)


def trace_plans(env: ManiSkillEnv, policy, seed: int, steps: int, kinematics: PandaKinematics) -> None:
    def row(step, task):
        window = policy.plan_window()
        if window.pointer != 1:  # not planned in this call
            return
        joints = policy.denormalize(window.x, policy._envs[0].reference)
        closed = joints[:, -1] < 0.0  # pd_joint_pos: -1 closed, 1 open
        opens = (~closed).nonzero().flatten()
        release = str(int(opens[0])) if bool(closed[0]) and opens.numel() else "-"
        tcp = kinematics.tcp_position(joints[:, :7].unsqueeze(0))[0] - task.cubeB.pose.p[0]
        offset = task.cubeA.pose.p[0] - task.cubeB.pose.p[0]
        print(f"| {seed} | {step} | {_fmt(offset)} | {release} | {_fmt(tcp[0])} | {_fmt(tcp[-1])} | "
              f"{policy._envs[0].n_commit} |")

    run(env, policy, seed, steps, before=row)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seeds", type=int, nargs="+")
    parser.add_argument("--checkpoint", default=f"checkpoints/{ENV_ID}/dp_full_sequence.pt")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=40)
    parser.add_argument("--plans", action="store_true", help="one row per replan: where the plan releases")
    parser.add_argument("--commit-to-release", type=int, default=None)
    parser.add_argument("--variant", default="diffusion_policy", help="an evaluate.py variant, e.g. df with a stage head")
    parser.add_argument("--eta", type=float, default=0.0, help="the sampler's DDIM stochasticity")
    parser.add_argument("--n-exec", type=int, default=None, help="tokens executed per plan (default: the library's)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    trained = head_settings(*load_diffusion_head(args.checkpoint))
    if args.plans and trained["control_mode"] != "pd_joint_pos":
        parser.error(f"--plans reads joint-target plans; {args.checkpoint} drives {trained['control_mode']}")
    env = ManiSkillEnv(ENV_ID, max_episode_steps=args.steps, terminate_on_success=False,
                       control_mode=trained["control_mode"])
    obs_dim = env.observation_spec["observation"].shape[-1]
    env = TransformedEnv(env, observation_history(trained["observation_history"]))
    rules = [] if args.commit_to_release is None else [CommitThroughRelease(extra=args.commit_to_release)]
    adapter = scene_graph_for(ENV_ID)
    execution = {} if args.n_exec is None else {"n_exec": args.n_exec}
    policy = make_policy(args.variant, args.checkpoint, env_id=ENV_ID, observation_dim=obs_dim, rules=rules,
                         sampling={"eta": args.eta}, execution=execution, scene_builder=adapter, scorer=adapter.scorer())
    if args.plans:
        print("| seed | replan step | cubeA - cubeB (m) | first release token | plan TCP - cubeB, token 0 | last token | tokens run |")
        print("|---|---|---|---|---|---|---|")
    else:
        print("| seed | step | cubeA - cubeB (m) | gripper command | grasped | on cubeB | success |")
        print("|---|---|---|---|---|---|---|")
    kinematics = PandaKinematics()
    for seed in args.seeds:
        policy.manual_seed(0)
        if args.plans:
            trace_plans(env, policy, seed, args.steps, kinematics)
        else:
            trace(env, policy, seed, args.steps, args.every)
    env.close()


if __name__ == "__main__":
    main()
