# @package _global_
# StackCube's proposal head on 2 CPU cores, from 100 pd_ee_delta_pos demonstrations:
#   python recipes/make_demos.py env_id=StackCube-v1 num_episodes=100 num_procs=2 control_mode=pd_ee_delta_pos \
#       out_dir=data/demos/StackCube-v1-ee-100
#   python recipes/df_train.py preset=stack_cube_ee out_dir=runs/stack_cube_ee
#   python recipes/df_train.py preset=stack_cube_ee loss=random_all train.max_minutes=30   # a level per token
# ManiSkill's Diffusion Policy recipe (its action space, 2 observations, 16 tokens, hold padding, batch 256,
# lr 1e-4) with a UNet of half its widths (1.28M parameters) and a context of the 15 placement-invariant state
# features. Evaluated with 8 of 16 tokens executed, all 32 levels of the sampler's grid (policy.sampling.stride=1)
# and no execution rules: benchmarks/success_vs_training_time.py's EVALUATION, docs/results.md.
defaults:
  - override /task: stack_cube_ee  # the demos, their action space, 2 observations, the placement-invariant features
  - override /model: unet
  - override /loss: full_sequence
model:
  widths: [32, 64, 128]
loss:  # noise MSE only, whatever the loss's levels (loss=stage, loss=random_all): the eot and stage terms place
  eot_coef: 0  # joint targets by forward kinematics, and these tokens are TCP displacements
  stage_coef: 0
  traj_coef: 0
  smooth_coef: 0
train:
  batch_size: 256
  lr: 1.0e-4
  weight_decay: 1.0e-6
  warmup_steps: 500
  steps: 30000
  num_threads: 2
  max_minutes: 60
