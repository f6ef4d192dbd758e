"""Does the attach model's drag put cubeA where StackPyramid's push leaves it? (recorded demos)

    .venv/bin/python benchmarks/drag_agreement.py [--episodes 30] [--heights 0 0.025 0.03 0.035]
    .venv/bin/python benchmarks/drag_agreement.py --trace 0   # one demo, step by step

ManiSkill's StackPyramid solution presses the closed gripper on cubeA and slides it next to cubeB.
For each recorded demonstration, the plan rollout (:meth:`~forge_tree.modules.scene.scorer.PlanScorer.rollout`)
runs from the episode's first frame along the demo's own joint *targets* (the actions, what a plan
holds) with the gripper commands, once per ``drag_height``, through the controller model of each
``tracking_gain``; the table gives the horizontal error of cubeA's final position against
ManiSkill's. ``drag_height`` 0 is the model without the drag: its error is how far the push moved
the cube. ``--trace K`` prints demo K instead, every other step of its push: cubeA's horizontal
speed, and the height above cubeA's centre of the measured TCP and of the commanded one (forward
kinematics of the action).
"""
from __future__ import annotations

import argparse

import torch
from _demo_windows import missing_demos

from forge_tree.data.trajectories import read_trajectories
from forge_tree.envs.agreement import episode_scene
from forge_tree.envs.scenes import scene_graph_for

ENV_ID = "StackPyramid-v1"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--heights", type=float, nargs="+", default=[0.0, 0.025, 0.03, 0.035])
    parser.add_argument("--gains", type=float, nargs="+", default=[1.0, 0.4])
    parser.add_argument("--trace", type=int, default=None, metavar="K")
    args = parser.parse_args()
    reason = missing_demos(ENV_ID)
    if reason is not None:
        print(reason)
        return
    if args.trace is not None:
        trace(read_trajectories(f"data/demos/{ENV_ID}")[args.trace])
        return
    episodes = read_trajectories(f"data/demos/{ENV_ID}")[: args.episodes]
    adapter = scene_graph_for(ENV_ID)
    errors: dict[tuple[float, float], list[float]] = {}
    pushed = []
    for episode in episodes:
        scene = episode_scene(episode)
        truth = scene["cubeA", "position"]
        pushed.append(float((truth[-1, :2] - truth[0, :2]).norm()))
        plan = torch.as_tensor(episode.actions).to(truth)
        for gain in args.gains:
            for height in args.heights:
                graph = adapter(scene[0])
                scorer = adapter.scorer(dynamics={"drag_height": height, "tracking_gain": gain})
                end = scorer.rollout(graph, plan).object_position[-1, graph.index("cubeA"), :2]
                errors.setdefault((gain, height), []).append(float((end - truth[-1, :2]).norm()))
    pushes = torch.tensor(pushed)
    print(f"{len(episodes)} demos of {ENV_ID}; the push moved cubeA {pushes.median():.3f} m (median), "
          f"{pushes.min():.3f}-{pushes.max():.3f} m")
    print("| tracking_gain | drag_height (m) | median error (m) | mean | max | under 1 cm |")
    print("|---|---|---|---|---|---|")
    for (gain, height), values in errors.items():
        v = torch.tensor(values)
        print(f"| {gain} | {height} | {v.median():.3f} | {v.mean():.3f} | {v.max():.3f} | "
              f"{int((v < 0.01).sum())}/{len(v)} |")


def trace(episode) -> None:
    """Every other step while cubeA moves or the TCP is within 6 cm above it."""
    scene = episode_scene(episode)
    kinematics = scene_graph_for(ENV_ID).scorer().kinematics
    cube = scene["cubeA", "position"][1:]
    measured = torch.as_tensor(episode.observations[1:, :7]).to(cube)
    commanded = torch.as_tensor(episode.actions[:, :7]).to(cube)
    measured_z = kinematics.tcp_position(measured)[:, 2] - cube[:, 2]
    commanded_z = kinematics.tcp_position(commanded)[:, 2] - cube[:, 2]
    speed = torch.cat([(cube[1:, :2] - cube[:-1, :2]).norm(dim=-1), cube.new_zeros(1)])
    print("| step | cubeA moves (m/step) | measured TCP above cubeA (m) | commanded TCP above cubeA (m) |")
    print("|---|---|---|---|")
    for t in range(0, len(cube), 2):
        if speed[t] > 1e-4 or measured_z[t] < 0.06:
            print(f"| {t} | {speed[t]:.4f} | {measured_z[t]:.3f} | {commanded_z[t]:.3f} |")


if __name__ == "__main__":
    main()
