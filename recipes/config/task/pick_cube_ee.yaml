# PickCube-v1 in pd_ee_delta_pos: the 100 demonstrations preset=pick_cube_ee trains on (recipes/df_train.py) and
# the evaluation settings of the shipped head, checkpoints/PickCube-v1/ee100 (recipes/evaluate.py task=pick_cube_ee;
# docs/results.md, measured 2026-12-25): its plain sampler 60 of seeds 100000-100099, MCTD b16 ranked by the
# shipped plan value 77
name: PickCube-v1
kind: demos
demo_dir: data/demos/PickCube-v1-ee-100
label_missing: false
min_valid: null
padding: hold         # tokens past the episode end: the last action held, trained
stride: 1
action_frame: absolute  # the demos' TCP displacements as they are
control_mode: pd_ee_delta_pos
observation_history: 2  # observations per window, a CatFrames stack at evaluation
observation_features: placement_invariant  # PickCube's 13 (forge_tree/envs/state_entries.py)
max_episodes: 100
evaluate:
  checkpoint_dir: checkpoints/PickCube-v1/ee100
  heads:                  # every search and its baselines plan with the full-sequence head
    mctd: full_sequence
    mctd_no_scene_graph: full_sequence
  policy:
    execution:
      n_exec: 8           # 8 of the 16 tokens executed, then a replan
    sampling:
      stride: 1           # all 32 levels of the sampler's grid
  rules:                  # no execution rules
    commit_through_release: null
    hold_when_satisfied: null
  ranking:
    value: checkpoints/PickCube-v1/ee100/plan_value.pt  # Q(context, plan) fitted on the plain sampler's play-outs ranks MCTD's and best-of-N's candidates
