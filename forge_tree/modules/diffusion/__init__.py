"""The diffusion action head: noise schedule, eps-predictor, context encoders, Diffusion Forcing loss."""

from forge_tree.modules.diffusion.encoders import ContextEncoder, ContextEncoderModule, FrozenEncoder, InstructionEncoder, StateEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.loss import DiffusionForcingLoss, TIMESTEP_MODES
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.diffusion.transformer import DiffusionHead, DiffusionHeadConfig, DiffusionHeadModule, timestep_embedding

__all__ = [
    "ContextEncoder",
    "ContextEncoderModule",
    "CosineSchedule",
    "DiffusionForcingLoss",
    "DiffusionHead",
    "DiffusionHeadConfig",
    "DiffusionHeadModule",
    "FrozenEncoder",
    "InstructionEncoder",
    "Normalizer",
    "StateEncoder",
    "TIMESTEP_MODES",
    "timestep_embedding",
]
