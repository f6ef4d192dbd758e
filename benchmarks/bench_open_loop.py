"""Open-loop accuracy of trained heads on demonstration windows (a training-quality check).

    .venv/bin/python benchmarks/bench_open_loop.py StackCube-v1 checkpoints/StackCube-v1/*.pt

Each head denoises 64 demo windows from pure noise (plain DDIM, eta=0, 32 steps, conditioned on the
window's observation); the table gives the mean absolute joint error (rad) against the demo's actions,
the gripper sign agreement, and a "hold the first action" baseline for scale.
"""
from __future__ import annotations

import argparse

import torch

from forge_tree.data.windows import WindowDataset
from forge_tree.modules.schedules import CosineSchedule
from forge_tree.modules.segment_sampler import denoising_grid
from forge_tree.training.checkpoint import load_diffusion_head


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("env_id")
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--steps", type=int, default=32)
    args = parser.parse_args()
    datasets: dict[str, WindowDataset] = {}

    def windows(frame: str):
        """The same demo windows (same seed, same order) in ``frame``, and their absolute joint targets."""
        if frame not in datasets:
            datasets[frame] = WindowDataset.from_path(f"data/demos/{args.env_id}", horizon=64, action_frame=frame)
        ds = datasets[frame]
        batch = ds.sample(args.windows, generator=torch.Generator().manual_seed(0))
        return ds, batch, ds.action_normalizer.denormalize(batch["action"]) + reference(batch, frame)

    def reference(batch, frame: str) -> torch.Tensor:
        return batch["action_reference"].unsqueeze(1) if frame == "relative" else 0.0

    _, batch, target = windows("absolute")
    valid = batch["valid"]
    schedule = CosineSchedule()
    grid = denoising_grid(schedule.num_timesteps, args.steps).flip(0)
    hold = target[:, :1].expand_as(target)
    print("| checkpoint | action frame | training step | joint error, first 8 tokens (rad) | joint error, all tokens | gripper sign agreement |")
    print("|---|---|---|---|---|---|")
    print(f"| hold the first action | - | - | {(hold - target)[:, :8, :7].abs().mean():.4f} | "
          f"{(hold - target)[..., :7].abs()[valid].mean():.4f} | - |")
    for path in args.checkpoints:
        head, ckpt = load_diffusion_head(path)
        frame = ckpt.get("action_frame", "absolute")
        ds, own, _ = windows(frame)
        x = torch.randn(own["action"].shape, generator=torch.Generator().manual_seed(1))
        with torch.no_grad():
            for hi, lo in zip(grid[:-1], grid[1:]):
                t = torch.full(x.shape[:2], int(hi))
                eps = head(x, t, own["observation"])
                x = schedule.ddim_step(x, eps, t, torch.full_like(t, int(lo)), eta=0.0)
        err = (ds.action_normalizer.denormalize(x) + reference(own, frame) - target)[..., :7].abs()
        sign = ((x[..., 7] * own["action"][..., 7]) > 0)[valid].float().mean()
        print(f"| {path} | {frame} | {ckpt.get('step')} | {err[:, :8].mean():.4f} | {err[valid].mean():.4f} | {sign:.1%} |")


if __name__ == "__main__":
    main()
