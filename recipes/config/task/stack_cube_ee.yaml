# StackCube-v1 in pd_ee_delta_pos: the 100 demonstrations preset=stack_cube_ee trains on (recipes/df_train.py) and
# the evaluation settings of the shipped heads, checkpoints/StackCube-v1/ee100 (recipes/evaluate.py task=stack_cube_ee;
# docs/results.md, measured 2026-12-24 and 2026-12-25): the plain sampler 83 of seeds 100000-100099, best of 8
# ranked by the shipped plan value 88
name: StackCube-v1
kind: demos
demo_dir: data/demos/StackCube-v1-ee-100
label_missing: false
min_valid: null
padding: hold         # tokens past the episode end: the last action held, trained
stride: 1
action_frame: absolute  # the demos' TCP displacements as they are
control_mode: pd_ee_delta_pos
observation_history: 2  # observations per window, a CatFrames stack at evaluation
observation_features: placement_invariant  # StackCube's 15 (forge_tree/envs/state_entries.py)
max_episodes: 100
evaluate:
  checkpoint_dir: checkpoints/StackCube-v1/ee100
  heads:                  # every search and its baselines plan with the full-sequence head
    mctd: full_sequence
    mctd_no_scene_graph: full_sequence
  policy:
    execution:
      n_exec: 8           # 8 of the 16 tokens executed, then a replan
    sampling:
      stride: 1           # all 32 levels of the sampler's grid
      refine_steps: 15    # on guided plans, as stack_cube.yaml (the rows of docs/results.md ran with it)
  rules:                  # no execution rules
    commit_through_release: null
    hold_when_satisfied: null
  ranking:
    value: checkpoints/StackCube-v1/ee100/plan_value.pt  # Q(context, plan) fitted on the plain sampler's play-outs ranks MCTD's and best-of-N's candidates
