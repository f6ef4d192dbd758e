"""Does the attach model carry PegInsertionSide's peg where ManiSkill has it? (one motion-planner demo)

Makes the motion planner's demonstration of seed 2 (the first seed it solves) under ``--out``
unless it is there, then rolls the demo's own joint positions (gripper closed) through the plan
rollout (:meth:`~forge_tree.modules.scene.scorer.PlanScorer.rollout`) from the first frame where the
task's scorer counts the peg held, and compares the modelled peg with ManiSkill's: position error (mm) and
rotation error (rad) up to the first frame ManiSkill counts inserted, once with the held peg turning
with the wrist (from the TCP's orientation) and once translating only (a robot model that gives no
orientation: the attach model before commit 21a1672); then
the largest rotation error inside the hole, where the box pushes the peg in the grasp and no attach
model follows. ``tests/envs/test_scenes.py`` asserts the same bounds on a fresh demo.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/attach_agreement.py
"""
from __future__ import annotations

import argparse
import logging
import os

import torch

from forge_tree.data.trajectories import read_trajectories
from forge_tree.envs.agreement import episode_scene, state_success
from forge_tree.envs.demos import DemoConfig, generate_demos
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.modules.robot.rotations import quaternion_to_matrix
from forge_tree.modules.scene.predicates import aligned_rotation_violation
from forge_tree.modules.scene.scorer import PlanScorer

ENV_ID = "PegInsertionSide-v1"


class _PositionOnly:
    """A robot model without the TCP's orientation: the attach model then only translates a held object."""

    def __init__(self, kinematics):
        self.kinematics = kinematics

    def tcp_position(self, joints):
        return self.kinematics.tcp_position(joints)

    def link_capsules(self, joints):
        return self.kinematics.link_capsules(joints)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=f"/tmp/peg_demo_seed2/{ENV_ID}", help="where the seed-2 demo is (made if absent)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    if not os.path.exists(args.out):
        generate_demos(DemoConfig(ENV_ID, args.out, num_episodes=1, start_seed=2, episodes_per_shard=1))
    episode = read_trajectories(args.out)[0]
    scene = episode_scene(episode)
    adapter = scene_graph_for(ENV_ID)
    scorer = adapter.scorer()
    peg = adapter(scene).index("peg")
    held = scorer.held_objects(adapter(scene))[:, peg]
    first, last = int(held.nonzero()[0]), int(held.nonzero()[-1])
    inserted = int(torch.as_tensor(state_success(episode)).nonzero()[0])

    def errors(attach_rotation: bool, frames: slice):
        graph = adapter(scene[first])
        model = scorer if attach_rotation else PlanScorer(
            tolerances=scorer.tolerances, dynamics=scorer.dynamics, kinematics=_PositionOnly(scorer.kinematics)
        )
        joints = torch.as_tensor(episode.observations[frames, :7]).to(graph.objects["position"])
        plan = model.rollout(graph, torch.cat([joints, -torch.ones_like(joints[:, :1])], dim=-1))
        truth = scene[frames]["peg"]
        position = (plan.object_position[:, peg] - truth["position"]).norm(dim=-1)
        rotation = plan.object_rotation[:, peg] if attach_rotation else graph.object_rotation[peg].expand(len(truth), 3, 3)
        angle = aligned_rotation_violation(rotation, quaternion_to_matrix(truth["orientation"]), axis=None, tolerance=0.0)
        return position, angle

    print(f"{ENV_ID} demo of seed 2: peg held from frame {first}, inserted from frame {inserted}")
    print("| attach model | frames | position error mean / max (mm) | rotation error mean / max (rad) |")
    print("|---|---|---|---|")
    for rotation in (True, False):
        position, angle = errors(rotation, slice(first + 1, inserted))
        print(f"| {'turns with the wrist' if rotation else 'translates only'} | {first + 1}-{inserted - 1} "
              f"| {1000 * position.mean():.2f} / {1000 * position.max():.2f} | {angle.mean():.4f} / {angle.max():.4f} |")
    _, angle = errors(True, slice(first + 1, last + 1))
    print(f"inside the hole (frames {inserted}-{last}), turning with the wrist: rotation error max "
          f"{angle[inserted - first - 1:].max():.4f} rad")


if __name__ == "__main__":
    main()
