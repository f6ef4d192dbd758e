# PegInsertionSide-v1 in pd_ee_delta_pose: the 200 demonstrations preset=peg_insertion_side_ee trains on
# (recipes/df_train.py) and the evaluation settings its head was measured with (docs/results.md, 2026-12-25: 0 of
# 100). No head of it is shipped: recipes/evaluate.py task=peg_insertion_side_ee checkpoint_dir=<your run's export>
name: PegInsertionSide-v1
kind: demos
demo_dir: data/demos/PegInsertionSide-v1-ee-pose-200
label_missing: false
min_valid: null
padding: hold         # tokens past the episode end: the last action held, trained
stride: 1
action_frame: absolute  # the demos' TCP displacements as they are
control_mode: pd_ee_delta_pose  # also turns the TCP, as the planner turns the hand to the peg's yaw
observation_history: 2  # observations per window, a CatFrames stack at evaluation
observation_features: null  # the whole state (43 entries), as ManiSkill's own baseline sees it
max_episodes: 200
evaluate:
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
