"""Cost of one training step of ``UNetHead`` per width: a bare forward, backward and AdamW step.

    .venv/bin/python benchmarks/bench_unet_widths.py                  # StackCube's ee recipe: 4-D actions, H2 x 48
    .venv/bin/python benchmarks/bench_unet_widths.py --batch-size 128 --threads 1

Prints, per width and kernel, the parameters, milliseconds per step (median of ``--rounds`` rounds
of ``--steps`` steps, the widths interleaved so other load hits them alike) and windows per second.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from forge_tree.modules.diffusion.unet import UNetHead

WIDTHS = (((64, 128, 256), 5), ((48, 96, 192), 5), ((32, 64, 128), 5), ((64, 128, 256), 3), ((32, 64, 128), 3))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--context-dim", type=int, default=96)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B, L = args.batch_size, args.horizon
    x = torch.randn(B, L, args.action_dim)
    t = torch.randint(1, 1001, (B, 1)).expand(B, L)
    c = torch.randn(B, args.context_dim)
    runs = []
    for widths, kernel in WIDTHS:
        head = UNetHead(context_dim=args.context_dim, action_dim=args.action_dim, horizon=L, widths=widths,
                        kernel_size=kernel)
        runs.append((widths, kernel, head, torch.optim.AdamW(head.parameters(), lr=1e-4)))

    def step(head: UNetHead, opt: torch.optim.Optimizer) -> None:
        loss = (head(x, t, c) - x).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    times = {id(h): [] for _, _, h, _ in runs}
    for _, _, head, opt in runs:
        step(head, opt)  # warm-up
    for _ in range(args.rounds):
        for _, _, head, opt in runs:
            start = time.perf_counter()
            for _ in range(args.steps):
                step(head, opt)
            times[id(head)].append((time.perf_counter() - start) / args.steps)
    print(f"batch {B}, {L} tokens of {args.action_dim}, context {args.context_dim}, {args.threads} thread(s)\n")
    print("| widths | kernel | parameters | ms / step | windows / s |")
    print("|---|---|---|---|---|")
    for widths, kernel, head, _ in runs:
        ms = 1000 * statistics.median(times[id(head)])
        params = sum(p.numel() for p in head.parameters()) / 1e6
        print(f"| {widths} | {kernel} | {params:.2f}M | {ms:.0f} | {1000 * B / ms:.0f} |")


if __name__ == "__main__":
    main()
