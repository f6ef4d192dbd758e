"""Attach model against ManiSkill's peg on the seed-2 motion-planner demo (session 10, docs/results.md).

    .venv/bin/python results/PegInsertionSide-v1/session10/attach_agreement.py
"""
import dataclasses, torch
from forge_tree.data.trajectories import read_trajectories
from forge_tree.envs.agreement import episode_scene, state_success
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.modules.predicates import aligned_rotation_violation
from forge_tree.modules.rotations import quaternion_to_matrix
import os
from forge_tree.envs.demos import DemoConfig, generate_demos
OUT = "/tmp/peg_demo_seed2/PegInsertionSide-v1"
if not os.path.exists(OUT):  # seed 2: the first seed the motion planner solves
    generate_demos(DemoConfig("PegInsertionSide-v1", OUT, num_episodes=1, start_seed=2, episodes_per_shard=1))
ep=read_trajectories(OUT)[0]
scene=episode_scene(ep); adapter=scene_graph_for("PegInsertionSide-v1")
peg=adapter(scene).index("peg"); held=adapter(scene).held_objects()[:,peg]
first=int(held.nonzero()[0]); ins=int(torch.as_tensor(state_success(ep)).nonzero()[0])
for rot in (True, False):
    g=adapter(scene[first]); g.predicate_options=dataclasses.replace(g.predicate_options, attach_rotation=rot)
    fr=slice(first+1, ins); j=torch.as_tensor(ep.observations[fr,:7]).to(g.objects["position"])
    p=g.rollout(torch.cat([j,-torch.ones_like(j[:,:1])],-1)); tr=scene[fr]["peg"]
    pe=(p.object_position[:,peg]-tr["position"]).norm(dim=-1)
    R=p.object_rotation[:,peg] if rot else g.object_rotation[peg].expand(len(tr),3,3)
    a=aligned_rotation_violation(R, quaternion_to_matrix(tr["orientation"]), axis=None, tolerance=0.0)
    print(f"rot={rot} frames {first+1}-{ins-1} ({ins-first-1}): position error mean {1000*pe.mean():.2f} max {1000*pe.max():.2f} mm; angle mean {a.mean():.4f} max {a.max():.4f} rad")
# after the peg enters the hole: the box pushes it in the grasp
last = int(held.nonzero()[-1])
g = adapter(scene[first])
fr = slice(first + 1, last + 1)
j = torch.as_tensor(ep.observations[fr, :7]).to(g.objects["position"])
p = g.rollout(torch.cat([j, -torch.ones_like(j[:, :1])], -1))
tr = scene[fr]["peg"]
a = aligned_rotation_violation(p.object_rotation[:, peg], quaternion_to_matrix(tr["orientation"]), axis=None, tolerance=0.0)
print(f"rot=True frames {ins}-{last} (inside the hole): angle max {a[ins - first - 1:].max():.4f} rad")
