"""Does the scene-graph reward rise with task progress? Rank correlation along motion-planner demonstrations.

    .venv/bin/python benchmarks/reward_progress.py data/demos/StackCube-v1-ee-500 --first-seed 164
    .venv/bin/python benchmarks/reward_progress.py data/demos/PickCube-v1-40

For every demonstration (seed >= ``--first-seed``), the scene recorded at each step is judged by the
task's scene graph with its success tolerances, and two signals are ranked against the step index
(Spearman): the shaped mode's potential ``Phi`` (:meth:`SceneGraph.progress_potential`, what
``SceneGraphReward(mode="shaped")`` shapes with) and the satisfaction mode's reward (the mean
``sat_r``). A signal an agent can climb rises along a demonstration: a correlation near 1. Prints the
median and the 10th percentile over episodes, and the share of episodes at 0.9 or more.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from tensordict import TensorDict

from forge_tree.data.trajectories import read_trajectories
from forge_tree.envs.scenes import SceneAdapter

log = logging.getLogger(__name__)


def _tensors(tree: dict) -> dict:
    return {k: _tensors(v) if isinstance(v, dict) else torch.as_tensor(np.asarray(v)).float() for k, v in tree.items()}


def episode_signals(adapter: SceneAdapter, scene: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(potential [T], mean satisfaction [T])`` along one recorded episode's scenes."""
    tensors = _tensors(scene)
    steps = tensors["tcp_position"].shape[0]
    graph = adapter(TensorDict(tensors, batch_size=[steps]), None)
    tolerances = adapter.success_predicates
    potential = graph.progress_potential(tolerances)
    satisfaction = graph.satisfaction(tolerances).mean(-1)
    return potential.numpy(), satisfaction.numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demos", type=Path, nargs="+", help="demonstration directories (recipes/make_demos.py)")
    parser.add_argument("--first-seed", type=int, default=0, help="only demonstrations of this seed or later")
    args = parser.parse_args()
    print("| demos | task | episodes | signal | median rho | 10th percentile | rho >= 0.9 |")
    print("|---|---|---|---|---|---|---|")
    for directory in args.demos:
        episodes = [e for e in read_trajectories(directory) if e.seed is not None and e.seed >= args.first_seed]
        if not episodes:
            raise SystemExit(f"{directory} holds no demonstrations with seed >= {args.first_seed}")
        if any(e.scene is None for e in episodes):
            raise SystemExit(f"{directory}: demonstrations without recorded scenes (rerun recipes/make_demos.py)")
        adapter = SceneAdapter(episodes[0].env_id)
        rho: dict[str, list[float]] = {"potential (shaped)": [], "mean sat (satisfaction)": []}
        for episode in episodes:
            potential, satisfaction = episode_signals(adapter, episode.scene)
            steps = np.arange(len(potential))
            for name, signal in zip(rho, (potential, satisfaction)):
                value = spearmanr(signal, steps)[0] if np.ptp(signal) > 0 else 0.0
                rho[name].append(float(value))
        for name, values in rho.items():
            v = np.asarray(values)
            print(
                f"| {directory} | {episodes[0].env_id} | {len(v)} | {name} | {np.median(v):.3f} | "
                f"{np.percentile(v, 10):.3f} | {np.mean(v >= 0.9):.0%} |"
            )


if __name__ == "__main__":
    main()
