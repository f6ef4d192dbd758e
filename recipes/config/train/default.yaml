steps: 10000
batch_size: 64        # global: split evenly over DDP processes
lr: 3.0e-4            # peak, after linear warmup; cosine decay to min_lr_ratio * lr
betas: [0.9, 0.999]
weight_decay: 0.05
warmup_steps: 500
min_lr_ratio: 0.0
grad_clip: 1.0
ema_decay: 0.999
bf16: false           # bfloat16 autocast
log_every: 10
checkpoint_every: 1000
keep_checkpoints: 3   # newest N kept
num_threads: null     # torch intra-op threads (null: torch's default)
progress: true        # tqdm bar
max_minutes: null     # wall-clock budget: stop (and checkpoint) once training has run this long
checkpoint_minutes: []  # also checkpoint when training has run this many minutes, e.g. [15, 30, 45, 60]
