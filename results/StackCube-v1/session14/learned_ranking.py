"""Could a value learned from play-outs rank StackCube's candidates better than the return?

Reads rows saved by ``benchmarks/bench_return_ranking.py --save`` (tuning seeds only), describes
each candidate by the unweighted terms of the plan score (``score_terms``, with the controller model
``tracking_gain=0.4``) plus where the plan releases cube A against cube B, and fits a logistic
regression on the play-out outcomes, leaving one seed out at a time: the top pick of the fitted
value on the held-out seed's states against the return's and a random pick (session 14,
docs/results.md):

    .venv/bin/python results/StackCube-v1/session14/learned_ranking.py results/StackCube-v1/session14/return_ranking_rows.pt [more.pt ...]
"""
import sys

import numpy as np
import torch

from forge_tree.envs.scenes import scene_graph_for
from forge_tree.modules.scene_options import PredicateOptions

TERMS = ("terminal", "stage", "reach", "relation", "satisfaction", "collision", "roughness")


def features(row, adapter):
    graph = adapter(row["scene"], row["instruction"])
    plans = row["plans"].to(graph.objects["position"].dtype)
    with torch.no_grad():
        terms = graph.score_terms(plans)
        rollout = graph.rollout(plans)
    a, b = graph.index("cubeA"), graph.index("cubeB")
    opens = plans[..., 7] > 0
    release = torch.where(opens.any(-1), opens.float().argmax(-1), torch.full_like(opens[:, 0], 63, dtype=torch.long))
    offset = rollout.object_position[torch.arange(len(plans)), release, a] - rollout.object_position[torch.arange(len(plans)), release, b]
    columns = [terms[k].numpy() for k in TERMS]
    columns += [offset[:, :2].norm(dim=-1).numpy(), (offset[:, 2] - 0.04).abs().numpy(), release.numpy() / 64.0]
    return np.stack(columns, -1)


def fit(x, y, l2=1.0, steps=2000, lr=0.1):
    w, b = np.zeros(x.shape[1]), 0.0
    for _ in range(steps):
        p = 1 / (1 + np.exp(-(x @ w + b)))
        w -= lr * (x.T @ (p - y) / len(y) + l2 * w / len(y))
        b -= lr * float((p - y).mean())
    return w, b


rows = [r for path in sys.argv[1:] for r in torch.load(path, weights_only=False)]
adapter = scene_graph_for("StackCube-v1", predicates=PredicateOptions(tracking_gain=0.4))
X = [features(r, adapter) for r in rows]
seeds = sorted({r["seed"] for r in rows})
learned, by_return, random_pick, oracle = [], [], [], []
for held in seeds:
    train = [i for i, r in enumerate(rows) if r["seed"] != held]
    x = np.concatenate([X[i] for i in train])
    mean, std = x.mean(0), x.std(0) + 1e-9
    y = np.concatenate([rows[i]["success"] for i in train])
    w, b = fit((x - mean) / std, y)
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
