"""Training: checkpoints, optimisation, the Diffusion Forcing train step (no simulator)."""

from forge_tree.training.checkpoint import load_checkpoint, load_diffusion_head, save_checkpoint
from forge_tree.training.optim import WarmupCosine, make_optimizer, make_scheduler
from forge_tree.training.train_step import TrainStep

__all__ = [
    "TrainStep",
    "WarmupCosine",
    "load_checkpoint",
    "load_diffusion_head",
    "make_optimizer",
    "make_scheduler",
    "save_checkpoint",
]
