# PPO on a ManiSkill task (recipes/ppo.py); the defaults follow ManiSkill's PPO baseline where a CPU allows.
#   python recipes/ppo.py env_id=PickCube-v1 reward=shaped
#   python recipes/ppo.py env_id=PickCube-v1 reward=dense out_dir=runs/ppo/pick_dense
defaults:
  - logger: csv           # the config group df_train uses: csv | tensorboard | wandb | none
  - _self_

env_id: PickCube-v1
reward: shaped            # shaped | satisfaction (the scene graph's) | dense | sparse (ManiSkill's own)
control_mode: pd_ee_delta_pos
max_episode_steps: 50     # ManiSkill's PPO episode length for PickCube and PushCube
num_workers: 1            # > 1: a TorchRL ParallelEnv of that many ManiSkill envs (CPU backend: one per process)
num_threads: 1            # torch threads of the learner
seed: 0

frames: 200000
frames_per_batch: 2000
epochs: 4
minibatch_size: 200
lr: 3.0e-4
gamma: 0.8
gae_lambda: 0.9
clip_epsilon: 0.2
entropy_coef: 0.0
critic_coef: 0.5
max_grad_norm: 0.5
hidden: [256, 256, 256]

checkpoint_every: 10      # batches
progress: true
out_dir: runs/ppo/${env_id}/${reward}
resume: false

hydra:
  run:
    dir: outputs/ppo/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
