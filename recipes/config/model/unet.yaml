# UNetHead: Diffusion Policy's 1-D conditional UNet (about 4.4M parameters at these widths).
kind: unet
horizon: 16
widths: [64, 128, 256]
kernel_size: 5
groups: 8
time_dim: 64
num_stages: 0
