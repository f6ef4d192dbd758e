"""Partial denoising accuracy of trained heads: one segment denoised, the rest of the window held.

    .venv/bin/python benchmarks/bench_partial_denoise.py StackCube-v1 checkpoints/StackCube-v1/*.pt

For 64 demo windows (seeded), the first ``--segment`` tokens are noised to a start level and denoised
to 0 with plain DDIM (eta=0, the 32-step grid below the start level) while the other tokens are held
at one of three contexts: clean (the demo's own tokens, the paper's stage-mode training), at level 600
(a warm-started plan) or at T (a fresh window). This is what ``PartialDenoise`` asks of a head at test
time. The table gives the mean absolute joint error of the first 8 tokens (the executed ones) against
the demo, the mean |gripper command| (1 for a decisive open/close, 0 for a hedge) and the gripper sign
agreement.
"""
from __future__ import annotations

import argparse

import torch

from forge_tree.data.windows import WindowDataset
from forge_tree.modules.schedules import CosineSchedule
from forge_tree.modules.segment_sampler import denoising_grid
from forge_tree.training.checkpoint import load_diffusion_head

CASES = ((600, "clean"), (1000, "clean"), (600, "at 600"), (1000, "at T"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env_id")
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--segment", type=int, default=16)
    args = parser.parse_args()
    schedule = CosineSchedule()
    T = schedule.num_timesteps
    datasets: dict[str, WindowDataset] = {}
    print("| checkpoint | step | segment from | rest of the window | joint error, first 8 (rad) | mean abs gripper | gripper sign agreement |")
    print("|---|---|---|---|---|---|---|")
    for path in args.checkpoints:
        head, ckpt = load_diffusion_head(path)
        frame = ckpt.get("action_frame", "absolute")
        if frame not in datasets:
            datasets[frame] = WindowDataset.from_path(f"data/demos/{args.env_id}", horizon=64, action_frame=frame)
        ds = datasets[frame]
        batch = ds.sample(args.windows, generator=torch.Generator().manual_seed(0))
        x0 = batch["action"]
        target = ds.action_normalizer.denormalize(x0)
        for start, rest in CASES:
            levels = torch.full(x0.shape[:2], {"clean": 0, "at 600": 600, "at T": T}[rest])
            levels[:, : args.segment] = start
            grid = denoising_grid(T, 32)
            grid = grid[grid <= start].flip(0)
            noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(1))
            x = schedule.q_sample(x0, levels, noise)
            with torch.no_grad():
                for hi, lo in zip(grid[:-1], grid[1:]):
                    t_from, t_to = levels.clone(), levels.clone()
                    t_from[:, : args.segment], t_to[:, : args.segment] = int(hi), int(lo)
                    x = schedule.ddim_step(x, head(x, t_from, batch["observation"]), t_from, t_to, eta=0.0)
            plan = ds.action_normalizer.denormalize(x)
            err = (plan - target)[:, :8, :7].abs().mean()
            grip = plan[:, :8, 7]
            sign = ((grip * target[:, :8, 7]) > 0).float().mean()
            print(f"| {path} | {ckpt.get('step')} | {start} | {rest} | {err:.4f} | {grip.abs().mean():.2f} | {sign:.0%} |")


if __name__ == "__main__":
    main()
