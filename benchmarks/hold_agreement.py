"""Does the ``HoldWhenSatisfied`` rule hold only where ManiSkill agrees the task is done?

``ForgeTreePolicy(rules=[HoldWhenSatisfied(...)])`` stops planning while every goal relation of the scene
graph holds. A hold where ManiSkill's success is false is a false positive: the robot stands still
in a state that is not a success, possibly to the end of the episode. This runs the policy with
the hold on (the library's options, the hold judging with the task's planner tolerances, tuning seeds, never the evaluation
seeds), and at every held step reads ManiSkill's own ``evaluate()`` flags. It prints one row per
episode that held, then a summary: episodes, successes, episodes that held, episodes that held and
never succeeded, and the held steps per combination of ManiSkill flags. The last column counts the held steps whose
observed scene also meets every relation at ManiSkill's success tolerances (``success_predicates``): the
hold itself judges with the planner's tolerances. Every episode starts in a rebuilt scene
(``reconfigure_on_reset``), so two runs that differ in one option are paired episode by episode.

    .venv/bin/python benchmarks/hold_agreement.py StackCube-v1 --seeds 50 --dp-eta 1
"""
from __future__ import annotations

import argparse
import collections
from pathlib import Path

import torch

from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.envs.task_specs import get_task_spec
from forge_tree.evaluation.factory import make_policy
from forge_tree.modules.policy import CommitThroughRelease, HoldWhenSatisfied

ROOT = Path(__file__).resolve().parents[1]
TUNING_SEED = 50000  # evaluation seeds start at 100000, demo seeds at 0


def _flags(env) -> dict[str, bool]:
    info = env.unwrapped.evaluate()
    return {k: bool(v.reshape(-1)[0]) for k, v in info.items() if k.startswith("is_") or k == "success"}


def run(env_id: str, checkpoint: str, *, variant: str, seeds: range, dp_eta: float) -> list[dict]:
    steps = get_task_spec(env_id).max_episode_steps
    env = ManiSkillEnv(env_id, max_episode_steps=steps, terminate_on_success=False, reconfigure_on_reset=True)
    adapter = scene_graph_for(env_id)
    scorer = adapter.scorer()
    rules = [CommitThroughRelease(), HoldWhenSatisfied(tolerances=scorer.tolerances)]
    policy = make_policy(variant, checkpoint, env_id=env_id, observation_dim=env.observation_spec["observation"].shape[-1],
                         scene_builder=adapter, scorer=scorer, rules=rules, sampling={"eta": dp_eta})
    options = {"seed": 0}
    rows = []
    for seed in seeds:
        env.set_seed(seed)
        td = env.reset()
        policy.reset()
        policy.manual_seed(seed + int(options["seed"]))  # as evaluate.py's per-episode reseeding
        held_flags, success, first_hold = collections.Counter(), False, None
        success_geometry = 0  # held steps whose scene meets every relation at ManiSkill's success tolerances
        for step in range(steps):
            held_before = policy.stats()[0]["held_steps"] if policy.stats() else 0
            with torch.no_grad():
                td = policy(td)
            held = policy.stats()[0]["held_steps"] > held_before
            if held:
                violations = adapter(td["scene"][0], env.instruction).violations(adapter.success_predicates)
                success_geometry += int(bool((violations <= 0).all()))
            td = env.step(td)["next"]
            flags = _flags(env)
            success |= flags["success"]
            if held:
                first_hold = step if first_hold is None else first_hold
                held_flags[" & ".join(k for k, v in flags.items() if v) or "(none)"] += 1
        rows.append({"seed": seed, "success": success, "first_hold": first_hold, "held_flags": held_flags,
                     "success_geometry": success_geometry})
    env.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", nargs="?", default="StackCube-v1")
    parser.add_argument("--checkpoint", default=None, help="default: checkpoints/<env_id>/dp_full_sequence.pt")
    parser.add_argument("--variant", default="diffusion_policy")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=TUNING_SEED)
    parser.add_argument("--dp-eta", type=float, default=1.0, help="DDIM eta of the Diffusion Policy")
    args = parser.parse_args()
    torch.set_num_threads(1)
    checkpoint = args.checkpoint or str(ROOT / "checkpoints" / args.env_id / "dp_full_sequence.pt")
    rows = run(args.env_id, checkpoint, variant=args.variant, seeds=range(args.first_seed, args.first_seed + args.seeds),
               dp_eta=args.dp_eta)
    print(f"{args.env_id}, {args.variant}, seeds {args.first_seed}..{args.first_seed + args.seeds - 1}, hold on")
    print("| seed | success | first held step | held steps by ManiSkill flags | held steps at success tolerances |")
    print("|---|---|---|---|---|")
    total = collections.Counter()
    for r in rows:
        total.update(r["held_flags"])
        if r["first_hold"] is not None:
            flags = ", ".join(f"{k}: {v}" for k, v in sorted(r["held_flags"].items()))
            print(f"| {r['seed']} | {r['success']} | {r['first_hold']} | {flags} | {r['success_geometry']} |")
    held = [r for r in rows if r["first_hold"] is not None]
    print()
    print("| episodes | successes | held | held, never a success | held steps | held steps with success false |")
    print("|---|---|---|---|---|---|")
    false_steps = sum(v for k, v in total.items() if "success" not in k.split(" & "))
    print(f"| {len(rows)} | {sum(r['success'] for r in rows)} | {len(held)} | "
          f"{sum(not r['success'] for r in held)} | {sum(total.values())} | {false_steps} |")


if __name__ == "__main__":
    main()
