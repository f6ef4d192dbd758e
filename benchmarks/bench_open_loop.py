"""Open-loop accuracy of trained heads on demonstration windows (a training-quality check).

    .venv/bin/python benchmarks/bench_open_loop.py [StackCube-v1 [checkpoints/StackCube-v1/*.pt]]

Each head denoises 64 demo windows from pure noise, the whole window at once (plain DDIM, eta=0, 32
steps with the policy's ``PartialDenoise``, conditioned on the window's observation), as the
Diffusion Policy variant does; the table gives the mean absolute joint error (rad) against the demo's
actions, the gripper sign agreement, and a "hold the first action" baseline for scale.
"""
from __future__ import annotations

import argparse

import torch
from _demo_windows import demo_windows, denoise_segment, missing_demos, shipped_checkpoints

from forge_tree.training.checkpoint import load_diffusion_head


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("env_id", nargs="?", default="StackCube-v1")
    parser.add_argument("checkpoints", nargs="*", help="default: the shipped checkpoints/<env_id>/*.pt")
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--steps", type=int, default=32)
    args = parser.parse_args()
    reason = missing_demos(args.env_id)
    if reason is not None:
        print(reason)
        return
    checkpoints = args.checkpoints or shipped_checkpoints(args.env_id)
    _, batch, target = demo_windows(args.env_id, "absolute", args.windows)
    valid = batch["valid"]
    hold = target[:, :1].expand_as(target)
    print("| checkpoint | action frame | training step | joint error, first 8 tokens (rad) | joint error, all tokens | gripper sign agreement |")
    print("|---|---|---|---|---|---|")
    print(f"| hold the first action | - | - | {(hold - target)[:, :8, :7].abs().mean():.4f} | "
          f"{(hold - target)[..., :7].abs()[valid].mean():.4f} | - |")
    for path in checkpoints:
        head, ckpt = load_diffusion_head(path)
        frame = ckpt.get("action_frame", "absolute")
        ds, own, _ = demo_windows(args.env_id, frame, args.windows)
        noise = torch.randn(own["action"].shape, generator=torch.Generator().manual_seed(1))
        level = torch.full(noise.shape[:2], 1000)
        x = denoise_segment(head, own, noise, level, noise.shape[1], steps=args.steps)
        plan = ds.action_normalizer.denormalize(x)
        if frame == "relative":
            plan = plan + own["action_reference"].unsqueeze(1)
        err = (plan - target)[..., :7].abs()
        sign = ((x[..., 7] * own["action"][..., 7]) > 0)[valid].float().mean()
        print(f"| {path} | {frame} | {ckpt.get('step')} | {err[:, :8].mean():.4f} | {err[valid].mean():.4f} | {sign:.1%} |")


if __name__ == "__main__":
    main()
