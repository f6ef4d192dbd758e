# PickCube-v1: its motion-planner demonstrations (recipes/df_train.py task=pick_cube) and the evaluation settings
# its runs chose (recipes/evaluate.py task=pick_cube; docs/results.md: measured 2026-12-15, before the
# execution rules and today's defaults, not rerun since)
name: PickCube-v1
kind: demos
demo_dir: data/demos/PickCube-v1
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
    mctd: full_sequence   # MCTD b16 26 of 100 with it, 12 with the stage head (2026-12-15)
    df: random_all        # DF 46 of 100 on the noise-only random_all head, the best PickCube row (2026-12-15)
  rules:
    commit_through_release: null  # PickCube's goal is a lift: no release to run through (its 2026-12-15 runs ran without)
  variant_policy:
    diffusion_policy:
      sampling:
        eta: 0.0          # the baseline samples deterministically here: 39 of 100, 29 at eta 1 (2026-12-15)
