# The paper's Diffusion Forcing: 1-2 stages per window share a level in stage_levels, the rest clean.
timestep_mode: stage
stage_levels: [400, 900]
mixed_low_prob: 0.5
smooth_gripper: true  # false: the smoothness term skips the gripper token (a +-1 step)
noisy_future: false  # true: tokens after the noised stages get a level in [level, T] instead of staying clean
clip_x0: 3.0
noise_coef: 1.0
eot_coef: 5.0
stage_coef: 3.0
traj_coef: 1.0
smooth_coef: 0.1
