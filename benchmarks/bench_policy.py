"""ForgeTreePolicy speed: wall time per action and per replan, NFE per action, per variant and budget.

The head is an untrained :class:`~forge_tree.modules.diffusion.transformer.DiffusionHead` of the default
size (width 128, depth 4, 4 heads, L = 64): speed does not depend on the weights. Observations are
synthetic (PickCube-sized, d_obs = 42) and so is the scene (one cube, a goal, ``near(cube, goal)``).
Each configuration runs ``--steps`` actions of one env (a replan every ``n_exec = 8``); the budget
(MCTD simulations per decision) has no effect on ``diffusion_policy`` and ``df``, which are listed
at every budget for a like-for-like table.

    python benchmarks/bench_policy.py [--device cpu] [--budgets 1 4 16] [--steps 16] [--threads 1]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.policy import ForgeTreePolicy
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.scorer import PlanScorer

# the planners, and MCTD without a scorer (the "no scene graph" ablation)
VARIANTS = ("diffusion_policy", "df", "mctd", "mctd_no_scene_graph")

D_OBS, HORIZON, N_EXEC = 42, 64, 8
HOME = (0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.8, 0.0)


def synthetic_input(device: torch.device) -> TensorDict:
    def row(*values: float) -> torch.Tensor:
        return torch.tensor([values], device=device)

    cube = TensorDict(position=row(0.05, 0.0, 0.02), orientation=row(1.0, 0, 0, 0), half_size=row(0.02, 0.02, 0.02),
                      batch_size=[1])
    scene = TensorDict(cube=cube, tcp_position=row(0.0, 0.0, 0.2), tcp_orientation=row(0.0, 1, 0, 0),
                       gripper_opening=row(0.08), goal_position=row(0.0, 0.1, 0.2), batch_size=[1])
    observation = torch.randn(1, D_OBS, generator=torch.Generator().manual_seed(0)).to(device)
    td = TensorDict(observation=observation, scene=scene, batch_size=[1], device=device)
    td.set_non_tensor("instruction", "pick up the red cube and move it to the goal position")
    return td


def scene_graph_fn(scene: TensorDict, instruction: str) -> SceneGraph:
    return SceneGraph.from_scene(scene, [Relation("near", "cube", "goal")])


def run(policy: ForgeTreePolicy, td: TensorDict, steps: int, device: torch.device) -> dict[str, float]:
    start = time.perf_counter()
    for _ in range(steps):
        policy(td.clone())
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wall = time.perf_counter() - start
    (stats,) = policy.pop_stats()
    return {
        "action_ms": 1e3 * wall / steps,
        "replan_ms": 1e3 * statistics.median(stats["replan_time_s"]),
        "replan_nfe": statistics.mean(stats["replan_nfe"]),
        "action_nfe": stats["nfe_per_action"],
        "decisions": statistics.mean(stats["replan_decisions"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--budgets", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--steps", type=int, default=16)
    parser.add_argument("--max-children", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)

    head = DiffusionHead(context_dim=D_OBS, horizon=HORIZON).to(device).eval()
    normalizer = Normalizer(torch.tensor(HOME), torch.tensor([0.2] * 7 + [1.0])).to(device)
    td = synthetic_input(device)
    rows = []
    for budget in args.budgets:
        for variant in args.variants:
            scored = variant == "mctd"
            policy = ForgeTreePolicy(
                head, StateEncoder(D_OBS), normalizer, planner="mctd" if variant.startswith("mctd") else variant,
                scene_builder=scene_graph_fn if scored else None, scorer=PlanScorer() if scored else None,
                execution={"n_exec": N_EXEC}, search={"num_simulations": budget, "max_children": args.max_children},
                seed=args.seed, episode_resets="manual",
            ).to(device)
            rows.append((budget, variant, run(policy, td, args.steps, device)))

    print(
        f"\nForgeTreePolicy, DiffusionHead(width=128, depth=4, heads=4) untrained, L={HORIZON}, n_exec={N_EXEC}, "
        f"device={device}, threads={args.threads}, max_children={args.max_children}, {args.steps} actions "
        f"per configuration (replan time: median)\n"
    )
    print("| budget | variant | wall / action (ms) | wall / replan (ms) | NFE / replan | NFE / action | decisions / replan |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for budget, variant, r in rows:
        print(
            f"| {budget} | {variant} | {r['action_ms']:.1f} | {r['replan_ms']:.1f} | {r['replan_nfe']:.1f} "
            f"| {r['action_nfe']:.2f} | {r['decisions']:.1f} |"
        )


if __name__ == "__main__":
    main()
