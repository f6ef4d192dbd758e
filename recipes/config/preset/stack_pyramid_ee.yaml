# @package _global_
# StackPyramid's proposal head from 200 pd_ee_delta_pose demonstrations: preset=stack_cube_ee's recipe in the action
# space that also turns the TCP (the motion planner turns the hand to each cube; replayed into pd_ee_delta_pos, whose
# hand turns freely, 2 of 9 planned episodes still succeeded, into pd_ee_delta_pose 9 of 9), on StackPyramid's 26
# placement-invariant state features (forge_tree/envs/state_entries.py):
#   python recipes/make_demos.py env_id=StackPyramid-v1 num_episodes=200 num_procs=2 control_mode=pd_ee_delta_pose \
#       out_dir=data/demos/StackPyramid-v1-ee-pose-200
#   python recipes/df_train.py preset=stack_pyramid_ee out_dir=runs/stackpyramid/stack_pyramid_ee
defaults:
  - stack_cube_ee
  - override /task: stack_pyramid_ee
