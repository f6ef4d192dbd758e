# PegInsertionSide-v1: its motion-planner demonstrations (recipes/df_train.py task=peg_insertion_side) and the
# evaluation settings chosen on its tuning seeds (recipes/evaluate.py task=peg_insertion_side; docs/results.md)
name: PegInsertionSide-v1
kind: demos
demo_dir: data/demos/PegInsertionSide-v1
label_missing: false
min_valid: null
padding: masked       # tokens past the episode end: masked (outside the loss) or hold (the last action held, trained)
stride: 1
action_frame: relative  # joint targets minus the window's first joint positions (absolute: the targets)
control_mode: pd_joint_pos  # the demos' action space: pd_joint_pos or pd_ee_delta_pos (make_demos.py control_mode=)
observation_history: 1
observation_features: null  # what of the state the head sees: null (all), a feature set (placement_invariant) or entries by name (forge_tree/envs/state_entries.py)
max_episodes: null
evaluate:
  heads:
    mctd: full_sequence
  rules:
    commit_to_goal: {}    # execute a plan through its nearest approach to the goal: the push into the hole
                          # comes after token 32 (the Diffusion Policy 0 to 7 insertions of 100, 2026-12-16)
  policy:
    sampling:
      refine_steps: 15    # normalized refinement with the approach term: MCTD b16 18 of 100, the Diffusion
                          # Policy 6 (2026-12-17)
  weights:
    approach: 10.0        # the held peg on the hole's axis once its end is within 1 cm of the face (2026-12-17)
