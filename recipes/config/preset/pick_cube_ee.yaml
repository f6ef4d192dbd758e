# @package _global_
# PickCube's proposal head from 100 pd_ee_delta_pos demonstrations: preset=stack_cube_ee's recipe on PickCube's
# 13 placement-invariant state features (forge_tree/envs/state_entries.py):
#   python recipes/make_demos.py env_id=PickCube-v1 num_episodes=100 num_procs=2 control_mode=pd_ee_delta_pos \
#       out_dir=data/demos/PickCube-v1-ee-100
#   python recipes/df_train.py preset=pick_cube_ee train.max_minutes=30 out_dir=runs/pickcube/pick_cube_ee_invariant
# On the whole state (task.observation_features=null) the same 30 minutes solved 46 of seeds 100000-100099,
# on these features 60 (docs/results.md).
defaults:
  - stack_cube_ee
  - override /task: pick_cube_ee
