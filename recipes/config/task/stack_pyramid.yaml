# StackPyramid-v1: its motion-planner demonstrations (recipes/df_train.py task=stack_pyramid) and the evaluation
# settings chosen for it (recipes/evaluate.py task=stack_pyramid; docs/results.md). The task's planner drags the
# cube its closed fingers press on (forge_tree/envs/task_scenes.py: dynamics.drag_height 0.03).
name: StackPyramid-v1
kind: demos
demo_dir: data/demos/StackPyramid-v1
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
  checkpoint_dir: checkpoints/StackPyramid-v1/demos205   # the head trained on 205 demonstrations (2026-12-17)
  heads:
    mctd: full_sequence
  policy:
    sampling:
      refine_steps: 15    # normalized refinement: MCTD b16 with the drag 15 of 100, the Diffusion Policy 3 (2026-12-18)
