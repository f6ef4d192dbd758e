# DiffusionHead: Transformer + FiLM eps-predictor, CPU-sized.
kind: transformer
horizon: 64
width: 128
depth: 4
num_heads: 4
num_stages: 0         # > 0 adds a learned stage embedding
mlp_ratio: 4.0
dropout: 0.0
