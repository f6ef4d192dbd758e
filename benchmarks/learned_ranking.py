"""Can a value fitted on play-outs rank StackCube's candidate plans better than the scene-graph return?

Reads the rows that ``benchmarks/bench_return_ranking.py --save`` wrote (tuning seeds only: the
candidate plans of each replan state, the scene there, the return ``R`` of each candidate and the
success of its play-out), describes each candidate by the unweighted terms of the plan score
(:meth:`~forge_tree.modules.scene.scorer.PlanScorer.score_terms`, with the controller model
``tracking_gain=0.4``) plus where the plan releases cubeA against cubeB (horizontal and vertical
offset from stacked, the release token), and fits a logistic regression on the play-out outcomes,
leaving one seed out at a time. It prints the success of the candidate the fitted value ranks first
on the held-out seed's states, against the return's top pick, a random pick and the best candidate.

    .venv/bin/python benchmarks/learned_ranking.py \
        results/StackCube-v1/return_ranking_2026-12-17/rows_seeds50000-50009.pt \
        results/StackCube-v1/return_ranking_2026-12-17/rows_seeds50010-50019.pt
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from forge_tree.envs.scenes import scene_graph_for

TERMS = ("terminal", "stage", "reach", "relation", "satisfaction", "collision", "roughness")


def features(row, adapter, scorer) -> np.ndarray:
    graph = adapter(row["scene"], row["instruction"])
    plans = row["plans"].to(graph.objects["position"].dtype)
    with torch.no_grad():
        terms = scorer.score_terms(graph, plans)
        plan = scorer.rollout(graph, plans)
    a, b = graph.index("cubeA"), graph.index("cubeB")
    opens = plans[..., 7] > 0
    last = plans.shape[-2] - 1
    release = torch.where(opens.any(-1), opens.float().argmax(-1), torch.full_like(opens[:, 0], last, dtype=torch.long))
    index = torch.arange(len(plans))
    offset = plan.object_position[index, release, a] - plan.object_position[index, release, b]
    columns = [terms[k].numpy() for k in TERMS]
    columns += [offset[:, :2].norm(dim=-1).numpy(), (offset[:, 2] - 0.04).abs().numpy(), release.numpy() / (last + 1.0)]
    return np.stack(columns, -1)


def fit(x: np.ndarray, y: np.ndarray, l2: float = 1.0, steps: int = 2000, lr: float = 0.1):
    w, b = np.zeros(x.shape[1]), 0.0
    for _ in range(steps):
        p = 1 / (1 + np.exp(-(x @ w + b)))
        w -= lr * (x.T @ (p - y) / len(y) + l2 * w / len(y))
        b -= lr * float((p - y).mean())
    return w, b


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rows", nargs="+", help="files written by bench_return_ranking.py --save (StackCube-v1)")
    args = parser.parse_args()
    rows = [r for path in args.rows for r in torch.load(path, weights_only=False)]
    adapter = scene_graph_for("StackCube-v1")
    scorer = adapter.scorer(dynamics={"tracking_gain": 0.4})
    X = [features(r, adapter, scorer) for r in rows]
    seeds = sorted({r["seed"] for r in rows})
    learned, by_return, random_pick, oracle = [], [], [], []
    for held in seeds:
        train = [i for i, r in enumerate(rows) if r["seed"] != held]
        x = np.concatenate([X[i] for i in train])
        mean, std = x.mean(0), x.std(0) + 1e-9
        y = np.concatenate([rows[i]["success"] for i in train])
        w, _ = fit((x - mean) / std, y)
        for i, r in enumerate(rows):
            if r["seed"] == held:
                score = ((X[i] - mean) / std) @ w
                learned.append(r["success"][int(np.argmax(score))])
                by_return.append(r["success"][int(np.argmax(r["ret"]))])
                random_pick.append(r["success"].mean())
                oracle.append(r["success"].max())
    print(f"{len(rows)} states, seeds {seeds[0]}..{seeds[-1]}, leave-one-seed-out")
    print("| random pick | top by R | top by the learned value | any candidate (oracle) |")
    print("|---|---|---|---|")
    print(f"| {np.mean(random_pick):.3f} | {np.mean(by_return):.3f} | {np.mean(learned):.3f} | {np.mean(oracle):.3f} |")


if __name__ == "__main__":
    main()
