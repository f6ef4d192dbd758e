"""Trace one StackCube episode: cube A against cube B per step, and each replan's predicted place.

Every 4 steps and at every replan: A's centre relative to B's (x, y, and z minus the stacked 4 cm,
mm), whether A is held, the gripper opening and ManiSkill's success. At a replan while A is held:
the new plan's predicted A relative to B (x/y, mm) at its release token (the first token whose
gripper command opens) and the token index. Session 14 (docs/results.md):

    .venv/bin/python results/StackCube-v1/session14/trace_episode.py 50002 --refine 15 --rate 0.02 --mode normalized
    # and with --on-top-tolerance 0.005 (the planner's on_top horizontal tolerance), --overlap 10, --settle 10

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
from forge_tree.modules.scene_options import PredicateOptions, ScoreWeights

ENV_ID = "StackCube-v1"
ROOT = Path(__file__).resolve().parents[3]
p = argparse.ArgumentParser()
p.add_argument("seed", type=int); p.add_argument("--refine", type=int, default=0); p.add_argument("--rate", type=float, default=0.1)
p.add_argument("--mode", default="smoothed"); p.add_argument("--variant", default="mctd"); p.add_argument("--steps", type=int, default=200)
p.add_argument("--on-top-tolerance", type=float, default=None); p.add_argument("--overlap", type=float, default=0.0)
p.add_argument("--settle", type=float, default=0.0)
a = p.parse_args()
torch.set_num_threads(1); logging.getLogger("mani_skill").setLevel(logging.ERROR)
env = ManiSkillEnv(ENV_ID, max_episode_steps=a.steps, terminate_on_success=False, reward_mode="sparse")
options = {} if a.on_top_tolerance is None else {"predicates": PredicateOptions(on_top_horizontal_tolerance=a.on_top_tolerance)}
scene_fn = scene_graph_for(ENV_ID, weights=ScoreWeights(overlap=a.overlap, settle=a.settle), **options)
base = OmegaConf.to_container(OmegaConf.load(str(ROOT / "recipes" / "config" / "evaluate.yaml")).policy)
base.update(refine_steps=a.refine, refine_rate=a.rate, refine_mode=a.mode, num_simulations=16)
pol = make_policy(a.variant, str(ROOT / "checkpoints" / ENV_ID / "dp_full_sequence.pt"), env_id=ENV_ID, options=base,
                  scene_graph_fn=scene_fn, observation_dim=env.observation_spec["observation"].shape[-1])
predicted = {}
env.set_seed(a.seed); td = env.reset(); pol.reset(); pol.manual_seed(a.seed)
for step in range(a.steps):
    with torch.no_grad():
        td = pol(td)
    st = pol._envs[0]
    g = scene_fn(td["scene"][0]); A, B = g.index("cubeA"), g.index("cubeB")
    rel = g.objects["position"][A] - g.objects["position"][B]
    held = bool(g.held_objects()[A])
    replanned = st.window is not None and st.window.pointer == 1
    if replanned and held:
        plan_tokens = pol.denormalize(pol.plan_window().x, st.reference)
        plan = g.rollout(plan_tokens)
        opens = (plan_tokens[:, -1] > 0).nonzero()
        k = int(opens[0]) if len(opens) else len(plan_tokens) - 1
        prel = plan.object_position[k, A] - plan.object_position[k, B]
        predicted = {step + 1 + t: plan.object_position[t, A] - plan.object_position[t, B] for t in range(len(plan_tokens))}
        print(f"   plan: release at token {k} (commit {st.n_commit}), predicted A-B there "
              f"{1000*float(prel[0]):.0f}/{1000*float(prel[1]):.0f}/{1000*(float(prel[2])-0.04):.0f} mm", flush=True)
    td = env.step(td)["next"]
    if replanned or step % 4 == 0:
        if held and step in predicted:  # the plan's A for the token just executed (A-B before it)
            q = predicted[step]
            print(f"   plan had A-B {1000*float(q[0]):6.1f} {1000*float(q[1]):6.1f} {1000*(float(q[2])-0.04):6.1f} mm")
        print(f"step {step:3d} {'REPLAN' if replanned else '      '} held {held:d} A-B "
              f"{1000*float(rel[0]):6.1f} {1000*float(rel[1]):6.1f} {1000*(float(rel[2])-0.04):6.1f} mm "
              f"open {1000*float(g.gripper['opening']) if 'opening' in g.gripper.keys() else float('nan'):5.1f} "
              f"succ {bool(td['success'].any())}", flush=True)
