# Motion-planner demonstrations written by recipes/make_demos.py (ManiSkill .h5 + .json with stages).
name: StackCube-v1
kind: demos
demo_dir: data/demos/StackCube-v1
label_missing: false  # run the stage parser on trajectories without stage labels
min_valid: null       # fewest real tokens per window (default: horizon // 4)
padding: hold         # tokens past the episode end: hold (the last action held, trained) or masked (outside the loss)
stride: 1
action_frame: relative  # joint targets minus the window's first joint positions (absolute: the targets)
control_mode: pd_joint_pos  # the demos' action space: pd_joint_pos or pd_ee_delta_pos (make_demos.py control_mode=)
observation_history: 1  # observations per window, up to its first step (H > 1: a CatFrames stack at evaluation)
observation_features: null  # what of the state the head sees: null (all), a feature set (placement_invariant) or entries by name (forge_tree/envs/state_entries.py)
max_episodes: null    # train on the demos of the lowest seeds only (null: all)
evaluate:             # recipes/evaluate.py task=stack_cube (or env_id=StackCube-v1): the settings chosen here
  heads:
    mctd: full_sequence   # MCTD searches with the Diffusion Policy's head (the stage heads never stack, docs/results.md)
  policy:
    sampling:
      refine_steps: 15    # normalized refinement of guided plans: b16 38 of 100 against 36 unrefined (2026-12-17)
  ranking:                # rank the candidates with the arm's lag modelled and a 10 mm on_top tolerance:
    predicates:           # MCTD b16 42 of 100 on seeds 100000-100099, 38 without (2026-12-17)
      on_top_horizontal_tolerance: 0.01
    dynamics:
      tracking_gain: 0.4
