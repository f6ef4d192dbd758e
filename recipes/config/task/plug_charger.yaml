# PlugCharger-v1: its motion-planner demonstrations (recipes/df_train.py task=plug_charger). No head is shipped and
# no policy was evaluated on it (docs/results.md): recipes/evaluate.py task=plug_charger
# checkpoint_dir=... runs the library's defaults.
name: PlugCharger-v1
kind: demos
demo_dir: data/demos/PlugCharger-v1
label_missing: false
min_valid: null
padding: masked       # tokens past the episode end: masked (outside the loss) or hold (the last action held, trained)
stride: 1
action_frame: relative  # joint targets minus the window's first joint positions (absolute: the targets)
control_mode: pd_joint_pos  # the demos' action space: pd_joint_pos or pd_ee_delta_pos (make_demos.py control_mode=)
observation_history: 1
observation_features: null  # what of the state the head sees: null (all), a feature set (placement_invariant) or entries by name (forge_tree/envs/state_entries.py)
max_episodes: null
evaluate: {}
