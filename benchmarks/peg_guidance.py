"""Does guidance move a PegInsertionSide plan's peg onto the hole's axis? One state, guided samples.

The Diffusion Policy (the library's options, the ``CommitToGoal`` rule) plays episode ``seed`` for
``--at`` steps. From that state, for every guidance weight, ``--samples`` whole-window plans are
drawn the way one MCTD child is (``lengths [64]``, stride 4, temperature 1, that weight only, fresh
noise per sample), and the scene graph's attach model says where each plan leaves the peg at its
last token, in the hole's frame: how far its head and its centre are off the hole's axis (the hole
clears the peg by 3 mm), how deep its head is (x; ManiSkill counts x >= -0.015 m inserted) and the
``inserted`` violation. Predictions, not simulation: what the guidance asks of the plan.

    .venv/bin/python benchmarks/peg_guidance.py 50002 --at 96 --weights 0 1 2 4 6 8 16
    .venv/bin/python benchmarks/peg_guidance.py 50002 --at 96 --weights 1 4 --refine-steps 15 --refine-rates 0.02 0.1

``--refine-steps`` adds the normalized gradient steps after denoising (``policy.sampling.refine_steps``); the
entry column is the head's off-axis error at the first token whose head reaches ``--entry``.

``--execute`` also plays each plan's future tokens open loop in the simulator from the same state
(ManiSkill's state dict, restored before every plan) and adds where the simulated peg's head ends,
how far it is from the predicted head at the plan's last token, and whether ManiSkill counts the peg
inserted at any executed step: does the simulator follow the prediction?

    .venv/bin/python benchmarks/peg_guidance.py 50002 --at 96 --weights 0 1 --refine-steps 15 --execute
"""
from __future__ import annotations

import argparse
import logging
import statistics
from pathlib import Path

import torch

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.evaluation.factory import make_policy
from forge_tree.modules.policy import CommitThroughRelease, CommitToGoal, HoldWhenSatisfied
from forge_tree.modules.scene.graph import Relation

ENV_ID = "PegInsertionSide-v1"
ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seed", type=int, help="a tuning seed (50000+), never an evaluation seed")
    parser.add_argument("--at", type=int, default=96, help="steps the Diffusion Policy plays first")
    parser.add_argument("--weights", type=float, nargs="+", default=[0.0, 1.0, 4.0, 16.0])
    parser.add_argument("--samples", type=int, default=6)
    parser.add_argument("--refine-steps", type=int, default=0, help="sampling.refine_steps of the guided children")
    parser.add_argument("--refine-rates", type=float, nargs="+", default=[0.02], help="sampling.refine_rate values")
    parser.add_argument("--approach-weight", type=float, default=0.0, help="the approach term's weight of the scorer")
    parser.add_argument("--standoff", type=float, default=None, help="PredicateOptions.approach_standoff (m)")
    parser.add_argument("--entry", type=float, default=-0.03,
                        help="hole-frame x (m) where the entry column reads the head's off-axis error")
    parser.add_argument("--execute", action="store_true", help="play each plan in the simulator too")
    parser.add_argument("--checkpoint", default=f"checkpoints/{ENV_ID}/dp_full_sequence.pt")
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    env = ManiSkillEnv(ENV_ID, max_episode_steps=args.at + 200, terminate_on_success=False, reward_mode="sparse")
    scene_fn = scene_graph_for(ENV_ID)
    predicates = None if args.standoff is None else {"approach_standoff": args.standoff}
    scorer = scene_fn.scorer(weights={"approach": args.approach_weight}, predicates=predicates)
    observation_dim = env.observation_spec["observation"].shape[-1]
    rules = [CommitThroughRelease(), CommitToGoal(scorer=scorer), HoldWhenSatisfied(tolerances=scorer.tolerances)]
    policy = make_policy("diffusion_policy", args.checkpoint, env_id=ENV_ID, scene_builder=scene_fn, rules=rules,
                         observation_dim=observation_dim)
    env.set_seed(args.seed)
    td = env.reset()
    policy.reset()
    policy.manual_seed(args.seed)
    for _ in range(args.at):
        with torch.no_grad():
            td = policy(td)
        td = env.step(td)["next"]
    start = env.unwrapped.get_state_dict()

    graph = scene_fn(td["scene"][0])
    judge = scorer.replace(weights={"approach": 1.0})
    peg, hole = graph.index("peg"), graph.index("hole")
    inserted = list(graph.relations).index(Relation("inserted", "peg", "hole"))
    rotation, origin = graph.object_rotation[hole], graph.objects["position"][hole]
    half_length = graph.objects["half_size"][peg][0]  # ManiSkill's peg head is its +x end

    def local(point: torch.Tensor) -> torch.Tensor:
        return (point - origin) @ rotation

    def head_of(state_graph) -> torch.Tensor:
        axis = state_graph.object_rotation[peg][:, 0]
        return local(state_graph.objects["position"][peg] + axis * half_length)

    now = head_of(graph)
    print(f"seed {args.seed}, step {args.at}: peg held {bool(scorer.held_objects(graph)[peg])}, head now "
          f"x {float(now[0]):+.3f} m, {1000 * float(now[1:].norm()):.1f} mm off axis")

    def execute(actions: torch.Tensor) -> tuple[torch.Tensor, bool]:
        """Play ``actions [K, 8]`` from the traced state: the simulated heads ``[K, 3]`` (hole frame), inserted?"""
        env.unwrapped.set_state_dict(start)
        step, went_in, heads = td, False, []
        for action in actions:
            step = env.step(step.set("action", action.unsqueeze(0).to(step["observation"])))["next"]
            went_in |= bool(step["success"].any())
            heads.append(head_of(scene_fn(step["scene"][0])))
        return torch.stack(heads), went_in

    face = -float(graph.objects["half_size"][hole][0])  # the hole is a channel through the box
    simulated = ("| sim head off axis (mm) | sim head x (m) | sim vs predicted head (mm) | inserted in sim "
                 "| before the face: predicted off axis (mm) | sim off axis (mm) | sim vs predicted (mm) "
                 if args.execute else "")
    print("| guidance | refine rate | head off axis (mm) | at entry (mm) | centre off axis (mm) | head x (m) "
          f"| inserted violation | held at end {simulated}| approach (m, summed) |")
    print("|---|---|---|---|---|---|---|---|" + ("---|---|---|---|---|---|---|" if args.execute else "") + "---|")
    refine = [(0, 0.0)] if not args.refine_steps else [(args.refine_steps, rate) for rate in args.refine_rates]
    for weight, (steps, rate) in ((w, r) for w in args.weights for r in refine):
        rows = []
        for sample in range(args.samples):
            search = dict(num_simulations=1, meta_actions=dict(lengths=[64], start_window=0, strides=[4],
                                                               guidance=[weight], temperatures=[1.0]))
            child = make_policy("mctd", args.checkpoint, env_id=ENV_ID, scene_builder=scene_fn, scorer=scorer,
                                rules=rules, sampling=dict(refine_steps=steps, refine_rate=rate), search=search,
                                seed=sample, observation_dim=observation_dim)
            child.manual_seed(1000 + sample)
            with torch.no_grad():
                child(td.clone())
            window = child.plan_window()
            joints = child.denormalize(window.x, child._envs[0].reference)
            plan = scorer.rollout(graph, joints)
            axis = (plan.object_rotation[:, peg, :, 0] if plan.object_rotation is not None
                    else graph.object_rotation[peg][:, 0].expand(plan.tcp_position.shape))
            heads = local(plan.object_position[:, peg] + axis * half_length)  # [L, 3]
            head, centre = heads[-1], local(plan.object_position[-1, peg])
            entering = (heads[:, 0] >= args.entry).nonzero()
            entry = 1000 * float(heads[int(entering[0]), 1:].norm()) if len(entering) else float("nan")
            row = (1000 * float(head[1:].norm()), entry, 1000 * float(centre[1:].norm()), float(head[0]),
                   float(graph.violations(scorer.tolerances, plan.final)[inserted]), bool(plan.held[-1, peg]))
            if args.execute:
                future = child.denormalize(window.x[window.pointer - 1:], child._envs[0].reference)  # token 0 answered td
                sim_heads, sim_inserted = execute(future)
                predicted = heads[window.pointer - 1:]
                # the last executed token whose simulated head is still 1 cm short of the box's face
                short = (sim_heads[:, 0] < face - 0.01).nonzero()
                k = int(short[-1]) if len(short) else 0
                row += (1000 * float(sim_heads[-1, 1:].norm()), float(sim_heads[-1, 0]),
                        1000 * float((sim_heads[-1] - heads[-1]).norm()), sim_inserted,
                        1000 * float(predicted[k, 1:].norm()), 1000 * float(sim_heads[k, 1:].norm()),
                        1000 * float((sim_heads[k] - predicted[k]).norm()))
            rows.append(row + (float(judge.score_terms(graph, joints)["approach"]),))
        mean = [statistics.mean(r[k] for r in rows) for k in range(5)]
        line = (f"| {weight:g} | {rate:g} | {mean[0]:.1f} | {mean[1]:.1f} | {mean[2]:.1f} | {mean[3]:+.3f} "
                f"| {mean[4]:.4f} | {sum(r[5] for r in rows)}/{len(rows)} |")
        if args.execute:
            sim = [statistics.mean(r[k] for r in rows) for k in (6, 7, 8, 10, 11, 12)]
            line += (f" {sim[0]:.1f} | {sim[1]:+.3f} | {sim[2]:.1f} | {sum(r[9] for r in rows)}/{len(rows)} "
                     f"| {sim[3]:.1f} | {sim[4]:.1f} | {sim[5]:.1f} |")
        print(line + f" {statistics.mean(r[-1] for r in rows):.3f} |")
    env.close()


if __name__ == "__main__":
    main()
