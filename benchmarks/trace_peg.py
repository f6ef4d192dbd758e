"""Where a PegInsertionSide-v1 episode ends up: the peg's head in the hole's frame along the episode.

A diagnostic of where the peg stops short of the hole (written 2026-12-16). Every ``--every`` steps
it prints the peg head's position in the hole's frame (ManiSkill's ``has_peg_inserted``: success
needs x >= -0.015 m and |y|, |z| within the hole's radius), whether ManiSkill sees the peg grasped,
the TCP's distance to the peg's centre, whether the scene graph counts the peg held, how far the
peg's axis is turned from the hole's beyond ``aligned_with``'s tolerance, and the steps the
evaluation counted in collision since the last row. The policy runs with the library's options (the
MCTD grid included) and evaluate.yaml's rules (``CommitThroughRelease``, ``HoldWhenSatisfied``),
changed by the flags below, and is seeded with the episode's seed, as `recipes/evaluate.py` does.

``--plans``: one row per replan instead, where the TCP is and where the new plan puts it (forward
kinematics of its joint targets) at token 0, at token ``--n-exec`` - 1 and at the window's end,
all in the hole's frame (x is the insertion axis), and how many tokens the policy executes before
it replans (more than ``--n-exec`` where ``--commit-to-goal`` or the release rule extends it).

    .venv/bin/python benchmarks/trace_peg.py 50000 50001
    .venv/bin/python benchmarks/trace_peg.py 50000 --plans
    .venv/bin/python benchmarks/trace_peg.py 50000 --variant mctd --budget 16
    .venv/bin/python benchmarks/trace_peg.py 50001 --variant mctd --commit-to-goal 4 --guidance 0 4
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import torch

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for, task_progress
from forge_tree.evaluation.factory import make_policy
from forge_tree.modules.policy import WHOLE_WINDOW_GRID, CommitThroughRelease, CommitToGoal, HoldWhenSatisfied
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.robot.rotations import quaternion_to_matrix
from forge_tree.modules.scene.graph import Relation

ENV_ID = "PegInsertionSide-v1"
ROOT = Path(__file__).resolve().parents[1]


def _fmt(vector) -> str:
    return " ".join(f"{float(v):+.3f}" for v in vector)


def _plan_row(seed: int, step: int, policy, task, kinematics: PandaKinematics, n_exec: int) -> None:
    window = policy.plan_window()
    if window is None or window.pointer != 1:  # not planned in this call
        return
    joints = policy.denormalize(window.x, policy._envs[0].reference)
    tcp = kinematics.tcp_position(joints[:, :7].unsqueeze(0))[0]
    hole = task.box_hole_pose
    rotation = quaternion_to_matrix(hole.q[0])

    def local(point: torch.Tensor) -> str:
        return _fmt((point - hole.p[0]) @ rotation)

    print(f"| {seed} | {step} | {local(task.agent.tcp.pose.p[0])} | {local(tcp[0])} | {local(tcp[n_exec - 1])} "
          f"| {local(tcp[-1])} | {policy._envs[0].n_commit} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seeds", type=int, nargs="+")
    parser.add_argument("--checkpoint", default=f"checkpoints/{ENV_ID}/dp_full_sequence.pt")
    parser.add_argument("--variant", default="diffusion_policy", help="an evaluate.py variant")
    parser.add_argument("--budget", type=int, default=16, help="MCTD simulations per decision (mctd variants)")
    parser.add_argument("--eta", type=float, default=1.0, help="the sampler's DDIM stochasticity")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--every", type=int, default=25)
    parser.add_argument("--n-exec", type=int, default=32, help="tokens executed per replan")
    parser.add_argument("--commit-to-goal", type=int, default=None,
                        help="the CommitToGoal rule's extra tokens (default off, as evaluate.yaml)")
    parser.add_argument("--guidance", type=float, nargs="+", default=None,
                        help="the MCTD grid's guidance weights (default: the library's)")
    parser.add_argument("--plans", action="store_true", help="one row per replan: where the plan puts the TCP")
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    env = ManiSkillEnv(ENV_ID, max_episode_steps=args.steps, terminate_on_success=False, reward_mode="sparse")
    scene_fn = scene_graph_for(ENV_ID)
    scorer = scene_fn.scorer()
    rules = [CommitThroughRelease(), HoldWhenSatisfied(tolerances=scorer.tolerances)]
    if args.commit_to_goal is not None:
        rules.append(CommitToGoal(extra=args.commit_to_goal, scorer=scorer))
    search = {"num_simulations": args.budget}
    if args.guidance is not None:
        search["meta_actions"] = {**WHOLE_WINDOW_GRID, "guidance": args.guidance}
    policy = make_policy(args.variant, args.checkpoint, env_id=ENV_ID, scene_builder=scene_fn, scorer=scorer,
                         rules=rules, execution={"n_exec": args.n_exec}, sampling={"eta": args.eta}, search=search,
                         observation_dim=env.observation_spec["observation"].shape[-1])
    metrics = task_progress(ENV_ID)
    kinematics = PandaKinematics()
    if args.plans:
        print(f"| seed | replan step | TCP now, hole frame (m) | plan token 0 | token {args.n_exec - 1} | last token "
              "| tokens executed |")
        print("|---|---|---|---|---|---|---|")
    else:
        print("| seed | step | peg head in the hole's frame (m) | hole radius | grasped (ManiSkill) "
              "| TCP to peg centre (m) | held (scene graph) | aligned_with violation (rad) | collision steps |")
        print("|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        env.set_seed(seed)
        td = env.reset()
        policy.reset()
        policy.manual_seed(seed)
        task = env.unwrapped
        collisions = 0
        for step in range(args.steps):
            with torch.no_grad():
                td = policy(td)
            if args.plans:
                _plan_row(seed, step, policy, task, kinematics, args.n_exec)
            td = env.step(td)["next"]
            if args.plans:
                continue
            collisions += int(metrics(td)[0]["collision"])
            if (step + 1) % args.every:
                continue
            _, head = task.has_peg_inserted()
            graph = scene_fn(td["scene"][0])
            held = bool(scorer.held_objects(graph)[graph.index("peg")])
            angle = float(graph.violations(scorer.tolerances)[list(graph.relations).index(Relation("aligned_with", "peg", "hole"))])
            print(f"| {seed} | {step + 1} | {_fmt(head[0])} | {float(task.box_hole_radii[0]):.3f} "
                  f"| {bool(task.agent.is_grasping(task.peg)[0])} "
                  f"| {float((task.agent.tcp.pose.p - task.peg.pose.p).norm()):.3f} | {held} | {angle:.3f} "
                  f"| {collisions} |")
            collisions = 0
    env.close()


if __name__ == "__main__":
    main()
