"""Which plan features order the candidates of a saved ranking run the way the simulator did?

Reads the rows that ``bench_return_ranking.py --save`` wrote (candidate plans, the scene at the replan
state, the play-out outcomes) and prints, per feature, the success of the candidate each feature ranks
first (``top by max`` / ``top by min``), its concordance with the outcomes (the probability that of
two candidates from one state, the one that did better scores higher; 0.5 is no signal) and its
spread within a state. Features: the weighted terms of the scene-graph return ``R``, the grasp
geometry at the plan's first closing token, and a few path statistics of the executed tokens.

    .venv/bin/python benchmarks/return_features.py PickCube-v1 results/PickCube-v1/return_ranking_2026-12-15/rows_seeds50000-50019.pt
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_return_ranking import concordance  # noqa: E402

from forge_tree.envs.scenes import scene_graph_for  # noqa: E402
from forge_tree.modules.scene.attach import gripper_switches  # noqa: E402


def features(row: dict, graph, scorer, n_exec: int) -> dict[str, np.ndarray]:
    joints = row["plans"].to(graph.objects["position"].dtype)
    terms, weights = scorer.score_terms(graph, joints), scorer.weights
    out = {"R": np.asarray(row["ret"], float)}
    for term, weight in scorer.terms:
        if term.in_return:
            sign = 1.0 if term.reward else -1.0
            out[f"R term: {term.name}"] = (sign * weight * terms[term.name]).detach().numpy()
    plan = scorer.rollout(graph, joints)
    tcp, closed = plan.tcp_position.detach(), plan.closed
    target = graph.objects["position"][0]  # the task's first object: the one to move
    closing = gripper_switches(joints[..., -1]) & closed  # open before the first token, as in the old rows
    horizon = closed.shape[1]
    first = torch.where(closing.any(1), closing.float().argmax(1), torch.full((len(tcp),), horizon))
    at_close = tcp[torch.arange(len(tcp)), first.clamp(max=horizon - 1)] - target
    never = (first == horizon).numpy()
    out["closing token"] = first.numpy().astype(float)
    out["TCP-object distance at closing"] = np.where(never, 1.0, at_close.norm(dim=-1).numpy())
    out["TCP-object height (abs) at closing"] = np.where(never, 1.0, at_close[:, 2].abs().numpy())
    out["TCP-object horizontal offset at closing"] = np.where(never, 1.0, at_close[:, :2].norm(dim=-1).numpy())
    out["lowest TCP, executed tokens"] = tcp[:, :n_exec, 2].min(1).values.numpy()
    out["TCP path length"] = (tcp[:, 1:] - tcp[:, :-1]).norm(dim=-1).sum(1).numpy()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id")
    parser.add_argument("rows", nargs="+", help="files written by bench_return_ranking.py --save")
    parser.add_argument("--n-exec", type=int, default=32)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = [r for path in args.rows for r in torch.load(path, weights_only=False)]
    adapter = scene_graph_for(args.env_id)
    scorer = adapter.scorer()
    table: dict[str, list[np.ndarray]] = {}
    for r in rows:
        for name, value in features(r, adapter(r["scene"], r["instruction"]), scorer, args.n_exec).items():
            table.setdefault(name, []).append(value)
    print(f"{args.env_id}: {len(rows)} replan states, {len(rows[0]['success'])} candidates each, "
          f"random pick {np.mean([r['success'].mean() for r in rows]):.3f}")
    print("| feature | top by max | top by min | concordance (higher = better outcome) | spread within a state (std) |")
    print("|---|---|---|---|---|")
    for name, values in table.items():
        top = np.mean([r["success"][int(np.argmax(v))] for r, v in zip(rows, values)])
        bottom = np.mean([r["success"][int(np.argmin(v))] for r, v in zip(rows, values)])
        scored = [{**r, "feature": v} for r, v in zip(rows, values)]
        spread = np.mean([np.std(v) for v in values])
        print(f"| {name} | {top:.3f} | {bottom:.3f} | {concordance(scored, 'feature'):.3f} | {spread:.3g} |")


if __name__ == "__main__":
    main()
