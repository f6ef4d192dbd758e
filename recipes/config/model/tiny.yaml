# A very small head for tests and smoke runs.
kind: transformer
horizon: 16
width: 32
depth: 1
num_heads: 2
num_stages: 0
mlp_ratio: 2.0
dropout: 0.0
