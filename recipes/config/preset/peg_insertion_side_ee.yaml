# @package _global_
# PegInsertionSide's proposal head from 200 pd_ee_delta_pose demonstrations: preset=stack_cube_ee's recipe in the
# action space that also turns the TCP (the planner turns the hand to the peg's yaw), on the whole state (43
# entries: the Panda's joints, the TCP, the peg's pose and half size, the hole's pose and radius), as ManiSkill's
# own baseline sees it:
#   python recipes/make_demos.py env_id=PegInsertionSide-v1 num_episodes=200 num_procs=2 control_mode=pd_ee_delta_pose \
#       out_dir=data/demos/PegInsertionSide-v1-ee-pose-200
#   python recipes/df_train.py preset=peg_insertion_side_ee out_dir=runs/peginsertionside/peg_insertion_side_ee
defaults:
  - stack_cube_ee
  - override /task: peg_insertion_side_ee
