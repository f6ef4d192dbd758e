"""Trace one PegInsertionSide episode: the simulated peg per step, each replan's commit and plan.

Every 8 steps and at every replan: the peg head's distance past the box's face (negative: before
it), head and centre off the hole's axis, and where the TCP grasps the peg along its axis (a change
while held: the peg slid in the fingers). At a replan while held, the new plan's predicted head
(past the face / off the axis, mm) at every 6th token. Session 12 (docs/results.md):

    .venv/bin/python results/PegInsertionSide-v1/session12/trace_episode.py 50010 \
        --approach 10 --refine 15 --rate 0.02 --mode normalized  # session 13: --retreat 10

Not the evaluation's episode: the policy seed and scene rebuild differ from recipes/evaluate.py's.
"""
import argparse
import logging
from pathlib import Path
import torch
from omegaconf import OmegaConf
from forge_tree.envs.maniskill import ManiSkillEnv
from forge_tree.envs.scenes import scene_graph_for
from forge_tree.evaluation.factory import make_policy
from forge_tree.modules.scene_options import ScoreWeights
ENV_ID = "PegInsertionSide-v1"
ROOT = Path(__file__).resolve().parents[3]
p = argparse.ArgumentParser()
p.add_argument("seed", type=int); p.add_argument("--approach", type=float, default=0.0); p.add_argument("--retreat", type=float, default=0.0)
p.add_argument("--refine", type=int, default=0); p.add_argument("--max-step", type=float, default=None)
p.add_argument("--variant", default="mctd"); p.add_argument("--steps", type=int, default=400)
p.add_argument("--n-exec", type=int, default=None); p.add_argument("--mode", default="smoothed"); p.add_argument("--rate", type=float, default=0.1)
a = p.parse_args()
torch.set_num_threads(1); logging.getLogger("mani_skill").setLevel(logging.ERROR)
env = ManiSkillEnv(ENV_ID, max_episode_steps=a.steps, terminate_on_success=False, reward_mode="sparse")
scene_fn = scene_graph_for(ENV_ID, weights=ScoreWeights(approach=a.approach, retreat=a.retreat))
base = OmegaConf.to_container(OmegaConf.load(str(ROOT / "recipes" / "config" / "evaluate.yaml")).policy)
base.update(commit_to_goal=4, refine_steps=a.refine, refine_rate=a.rate, refine_max_step=a.max_step, refine_mode=a.mode, num_simulations=16)
if a.n_exec: base.update(n_exec=a.n_exec)
pol = make_policy(a.variant, str(ROOT / "checkpoints" / ENV_ID / "dp_full_sequence.pt"), env_id=ENV_ID, options=base,
                  scene_graph_fn=scene_fn, observation_dim=env.observation_spec["observation"].shape[-1])
env.set_seed(a.seed); td = env.reset(); pol.reset(); pol.manual_seed(a.seed)
for step in range(a.steps):
    with torch.no_grad():
        td = pol(td)
    st = pol._envs[0]
    g = scene_fn(td["scene"][0]); peg, hole = g.index("peg"), g.index("hole")
    R, o = g.object_rotation[hole], g.objects["position"][hole]
    hl = g.objects["half_size"][peg][0]; face = -float(g.objects["half_size"][hole][0])
    head = (g.objects["position"][peg] + g.object_rotation[peg][:, 0] * hl - o) @ R
    ptr = st.window.pointer if st.window is not None else None
    replanned = ptr == 1
    if replanned and bool(g.held_objects()[peg]):
        w = pol.plan_window()
        plan = g.rollout(pol.denormalize(w.x, st.reference))
        ax = plan.object_rotation[:, peg, :, 0]
        ph = (plan.object_position[:, peg] + ax * hl - o) @ R
        print("   predicted:", " ".join(f"[{k}] {1000*(float(ph[k,0])-face):.0f}/{1000*float(ph[k,1:].norm()):.0f}" for k in range(0, len(ph), 6)), flush=True)
    td = env.step(td)["next"]
    if replanned or step % 8 == 0:
        print(f"step {step:3d} {'REPLAN commit '+str(st.n_commit) if replanned else '':18s} held {bool(g.held_objects()[peg])} "
              f"head-face {1000*(float(head[0])-face):7.1f} mm off {1000*float(head[1:].norm()):6.1f} mm centre off {1000*float(((g.objects['position'][peg]-o)@R)[1:].norm()):5.1f} grip@ {1000*float((g.state().tcp_position - g.objects['position'][peg]) @ g.object_rotation[peg][:, 0]):6.1f} succ {bool(td['success'].any())}", flush=True)
    if bool(td["success"].any()):
        print("success at", step); break
