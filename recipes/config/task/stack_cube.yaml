# Motion-planner demonstrations written by recipes/make_demos.py (ManiSkill .h5 + .json with stages).
name: StackCube-v1
kind: demos
demo_dir: data/demos/StackCube-v1
label_missing: false  # run the stage parser on trajectories without stage labels
min_valid: null       # fewest real tokens per window (default: horizon // 4)
stride: 1
action_frame: absolute  # absolute: joint targets | relative: joint targets minus the window's first joint positions
observation_history: 1  # observations per window, up to its first step (H > 1: a CatFrames stack at evaluation)
max_episodes: null    # train on the demos of the lowest seeds only (null: all)
