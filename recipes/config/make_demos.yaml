# python recipes/make_demos.py env_id=StackCube-v1 num_episodes=50 num_procs=2
env_id: StackCube-v1
num_episodes: 20
out_dir: data/demos/${env_id}
start_seed: 0
episodes_per_shard: 4
num_procs: 1
max_attempts: null
control_mode: pd_joint_pos  # or pd_ee_delta_pos: the planner's joint targets replayed as TCP displacements

hydra:
  run:
    dir: outputs/make_demos/${env_id}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
