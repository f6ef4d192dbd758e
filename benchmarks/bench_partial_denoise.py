"""Partial denoising accuracy of trained heads: one segment denoised, the rest of the window held.

    .venv/bin/python benchmarks/bench_partial_denoise.py [StackCube-v1 [checkpoints/StackCube-v1/*.pt]]

For 64 demo windows (seeded), the first ``--segment`` tokens are noised to a start level and denoised
to 0 by the policy's ``PartialDenoise`` (eta=0, stride 1 on the 32-step grid) while the other tokens
are held at one of three contexts: clean (the demo's own tokens, the paper's stage-mode training), at
level 600 (a warm-started plan) or at T (a fresh window). This is what the DF and MCTD variants ask
of a head at test time. The table gives the mean absolute joint error of the first 8 tokens (the
executed ones) against the demo, the mean |gripper command| (1 for a decisive open/close, 0 for a
hedge) and the gripper sign agreement.
"""
from __future__ import annotations

import argparse

import torch
from _demo_windows import demo_windows, denoise_segment, missing_demos, shipped_checkpoints

from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.training.checkpoint import load_diffusion_head

CASES = ((600, "clean"), (1000, "clean"), (600, "at 600"), (1000, "at T"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env_id", nargs="?", default="StackCube-v1")
    parser.add_argument("checkpoints", nargs="*", help="default: the shipped checkpoints/<env_id>/*.pt")
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--segment", type=int, default=16)
    args = parser.parse_args()
    reason = missing_demos(args.env_id)
    if reason is not None:
        print(reason)
        return
    checkpoints = args.checkpoints or shipped_checkpoints(args.env_id)
    schedule = CosineSchedule()
    T = schedule.num_timesteps
    print("| checkpoint | step | segment from | rest of the window | joint error, first 8 (rad) | mean abs gripper | gripper sign agreement |")
    print("|---|---|---|---|---|---|---|")
    for path in checkpoints:
        head, ckpt = load_diffusion_head(path)
        ds, batch, _ = demo_windows(args.env_id, ckpt.get("action_frame", "absolute"), args.windows)
        x0 = batch["action"]
        target = ds.action_normalizer.denormalize(x0)  # same frame on both sides: no reference needed
        for start, rest in CASES:
            levels = torch.full(x0.shape[:2], {"clean": 0, "at 600": 600, "at T": T}[rest])
            levels[:, : args.segment] = start
            noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(1))
            x = denoise_segment(head, batch, schedule.q_sample(x0, levels, noise), levels, args.segment)
            plan = ds.action_normalizer.denormalize(x)
            err = (plan - target)[:, :8, :7].abs().mean()
            grip = plan[:, :8, 7]
            sign = ((grip * target[:, :8, 7]) > 0).float().mean()
            print(f"| {path} | {ckpt.get('step')} | {start} | {rest} | {err:.4f} | {grip.abs().mean():.2f} | {sign:.0%} |")


if __name__ == "__main__":
    main()
