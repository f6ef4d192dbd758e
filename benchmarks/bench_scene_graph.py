"""Scene-graph scoring speed: the potential U with its gradient, the return R, and their parts.

A StackCube-like scene (two 4 cm cubes and an obstacle, relations ``on_top`` and ``left_of``) scores
a batch of Panda plans (joint tokens around the rest pose) through pytorch-kinematics. Rows time
one call each (median over repeats, after a warm-up); ``U + grad`` is what guidance pays per step.

    python benchmarks/bench_scene_graph.py [--batch 64] [--length 64] [--repeats 10] [--threads 1]
"""
from __future__ import annotations

import argparse
import math
import statistics
import time
from typing import Callable

import torch
from tensordict import TensorDict

from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.scene.graph import Relation, SceneGraph
from forge_tree.modules.scene.scorer import PlanScorer

REST = (0.0, math.pi / 8, 0.0, -5 * math.pi / 8, 0.0, 3 * math.pi / 4, math.pi / 4, 0.04)


def _box(position: tuple[float, float, float]) -> TensorDict:
    return TensorDict(
        position=torch.tensor(position),
        orientation=torch.tensor([1.0, 0.0, 0.0, 0.0]),
        half_size=torch.full((3,), 0.02),
    )


def _graph() -> SceneGraph:
    scene = TensorDict(
        cubeA=_box((0.05, -0.05, 0.02)), cubeB=_box((0.0, 0.1, 0.02)), obstacle=_box((0.05, 0.05, 0.1))
    )
    scene["tcp_position"] = torch.tensor([0.0, 0.0, 0.17])
    scene["tcp_orientation"] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    scene["gripper_opening"] = torch.tensor([0.08])
    relations = [Relation("on_top", "cubeA", "cubeB"), Relation("left_of", "cubeB", "cubeA")]
    return SceneGraph.from_scene(scene, relations)


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--length", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    graph = _graph()
    scorer = PlanScorer(kinematics=PandaKinematics())
    generator = torch.Generator().manual_seed(0)
    joints = torch.tensor(REST) + 0.1 * torch.randn(args.batch, args.length, 8, generator=generator)
    joints[..., 7] = torch.where(torch.arange(args.length) < args.length // 2, 0.04, -0.01)

    def u_and_grad() -> torch.Tensor:
        x = joints.clone().requires_grad_()
        (grad,) = torch.autograd.grad(scorer.potential(graph, x).sum(), x)
        return grad

    def no_grad(fn: Callable[[torch.Tensor], object]) -> Callable[[], object]:
        def run() -> object:
            with torch.no_grad():
                return fn(graph, joints)

        return run

    kinematics = scorer.kinematics

    def forward_kinematics(graph: SceneGraph, j: torch.Tensor) -> object:
        return kinematics.tcp_position(j), kinematics.link_capsules(j)

    def straight_line(graph: SceneGraph, j: torch.Tensor) -> object:
        tcp = kinematics.tcp_position(j[:, [0, -1]])
        return scorer.straight_line_collision(graph, tcp[:, 0], tcp[:, 1])

    rows = [
        ("U + grad (guidance step)", u_and_grad),
        ("U", no_grad(scorer.potential)),
        ("R (plan_return)", no_grad(scorer.plan_return)),
        ("FK: tcp_position + link_capsules", no_grad(forward_kinematics)),
        ("rollout (FK + attach model)", no_grad(scorer.rollout)),
        ("straight-line proxy (r_fast, FK of 2 tokens)", no_grad(straight_line)),
    ]
    print(f"plans: {args.batch} x {args.length} tokens, CPU, torch threads: {torch.get_num_threads()}")
    print("| call | median ms | plans/s |")
    print("|---|---|---|")
    for name, fn in rows:
        ms = _median_ms(fn, args.repeats)
        print(f"| {name} | {ms:.1f} | {args.batch / ms * 1e3:.0f} |")


if __name__ == "__main__":
    main()
