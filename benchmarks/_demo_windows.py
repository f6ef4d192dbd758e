"""Seeded demo windows in a head's action frame, shared by the head-accuracy benchmarks."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import torch
from tensordict import TensorDictBase

from forge_tree.data.windows import WindowDataset
from forge_tree.modules.planning.meta_actions import MetaAction
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.planning.partial_denoise import PartialDenoise


@lru_cache(maxsize=None)
def _dataset(env_id: str, frame: str) -> WindowDataset:
    return WindowDataset.from_path(f"data/demos/{env_id}", horizon=64, action_frame=frame)


def demo_windows(env_id: str, frame: str, count: int) -> tuple[WindowDataset, TensorDictBase, torch.Tensor]:
    """The same ``count`` windows (seed 0) for every frame, and their absolute joint targets ``[count, L, 8]``."""
    ds = _dataset(env_id, frame)
    batch = ds.sample(count, generator=torch.Generator().manual_seed(0))
    targets = ds.action_normalizer.denormalize(batch["action"])
    if frame == "relative":
        targets = targets + batch["action_reference"].unsqueeze(1)
    return ds, batch, targets


def denoise_segment(
    head, batch: TensorDictBase, x: torch.Tensor, t: torch.Tensor, length: int, *, steps: int = 32
) -> torch.Tensor:
    """Plain DDIM (eta=0) of tokens ``[0, length)`` of every window to level 0 with the policy's sampler."""
    sampler = PartialDenoise(head, CosineSchedule(), num_inference_steps=steps, eta=0.0)
    actions = [MetaAction(0, length, 1)] * x.shape[0]
    with torch.no_grad():
        return sampler(x, t, batch["observation"], actions).x


def shipped_checkpoints(env_id: str) -> list[str]:
    """The checkpoints in ``checkpoints/<env_id>/``, the default heads to measure."""
    return sorted(str(p) for p in Path("checkpoints", env_id).glob("*.pt"))


def missing_demos(env_id: str) -> str | None:
    """Why the benchmark cannot run (no demos for ``env_id``), or ``None``."""
    path = Path("data/demos", env_id)
    if path.is_dir():
        return None
    return f"no demos under {path}: run recipes/make_demos.py env_id={env_id} first"
