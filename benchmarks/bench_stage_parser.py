"""Agreement of the stage parser with the motion planner's stage labels on generated demos.

    .venv/bin/python benchmarks/bench_stage_parser.py [--root data/demos] [--tolerance 3]

A planner stage end counts as recovered when a parsed end lies within ``tolerance`` steps (one-to-one).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from forge_tree.data.stages import commanded_tcp_positions, parse_stage_ends, stage_end_agreement
from forge_tree.data.trajectories import read_trajectories
from forge_tree.modules.robot.kinematics import PandaKinematics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--root", default="data/demos")
    parser.add_argument("--tolerance", type=int, default=3)
    args = parser.parse_args()
    kin = PandaKinematics()
    print(f"| task | episodes | planner stage ends | recovered within {args.tolerance} steps (recall) | precision | mean abs offset (steps) |")
    print("|---|---|---|---|---|---|")
    for task_dir in sorted(p for p in Path(args.root).iterdir() if p.is_dir()):
        try:
            episodes = read_trajectories(task_dir)
        except ValueError as err:
            print(f"| {task_dir.name} | - | {err} | | | |")
            continue
        matched = total = parsed = 0
        offsets = []
        for ep in episodes:
            ref = [s["end"] for s in ep.stages][:-1]
            ends = parse_stage_ends(commanded_tcp_positions(ep, kin), ep.actions[:, -1])
            m, r, p = stage_end_agreement(ref, ends, tolerance=args.tolerance)
            matched, total, parsed = matched + m, total + r, parsed + p
            offsets += [min(abs(e - x) for x in ends) for e in ref] if len(ends) else []
        print(
            f"| {task_dir.name} | {len(episodes)} | {total} | {matched / max(total, 1):.1%} | "
            f"{matched / max(parsed, 1):.1%} | {np.mean(offsets):.1f} |"
        )


if __name__ == "__main__":
    main()
