"""Simulator-free data: episodes, ManiSkill trajectory files, normalization, training windows, stages."""

from forge_tree.data.episode import PHASES, Episode, episode_tcp_positions
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.data.stages import label_stages, parse_stage_ends
from forge_tree.data.trajectories import (
    MissingStageLabelsError,
    TrajectoryFileError,
    read_trajectories,
    trajectory_files,
    write_trajectories,
)
from forge_tree.data.windows import WindowDataset, load_or_compute_normalizers

__all__ = [
    "Episode",
    "MissingStageLabelsError",
    "PHASES",
    "TrajectoryFileError",
    "WindowDataset",
    "episode_tcp_positions",
    "label_stages",
    "load_or_compute_normalizers",
    "parse_stage_ends",
    "read_trajectories",
    "trajectory_files",
    "write_trajectories",
]
