"""MCTD planner speed: wall time and network evaluations per replan, and the search's overhead.

The eps-model is an untrained :class:`~forge_tree.modules.diffusion.transformer.DiffusionHead` of the
default size (width 128, depth 4, 4 heads, L = 64, d_a = 8): speed does not depend on the weights.
The overhead ratio is ``replan wall time / (NFE x time of one batched head call)``; 1.0 means the
search costs nothing beyond its network calls (target: < 1.5 at budget 16). The call time is
measured inside the same replans (total head time / NFE, every call at the expansion batch size
``--max-children``), since on a shared machine a separately timed call drifts with the load; the
separately timed call is printed too.

    python benchmarks/bench_planner.py [--device cpu] [--budgets 1 4 16 64] [--repeats 3]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaActionSpace
from forge_tree.modules.planning.partial_denoise import PartialDenoise

HORIZON, ACTION_DIM, CONTEXT_DIM, PREFIX, BOUNDARIES = 64, 8, 32, 8, (23, 47)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _TimedEps:
    """The head as an eps-model that adds up the time spent in it."""

    def __init__(self, head: DiffusionHead, device: torch.device) -> None:
        self.head, self.device, self.seconds = head, device, 0.0

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        _sync(self.device)
        start = time.perf_counter()
        eps = self.head(x_t, t, context)
        _sync(self.device)
        self.seconds += time.perf_counter() - start
        return eps


def head_call_seconds(head: DiffusionHead, batch: int, device: torch.device, repeats: int = 20) -> float:
    x = torch.randn(batch, HORIZON, ACTION_DIM, device=device)
    t = torch.full((batch, HORIZON), 500, device=device)
    c = torch.randn(batch, CONTEXT_DIM, device=device)
    times = []
    with torch.no_grad():
        for i in range(repeats + 3):
            _sync(device)
            start = time.perf_counter()
            head(x, t, c)
            _sync(device)
            if i >= 3:
                times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--budgets", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-children", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)

    head = DiffusionHead(context_dim=CONTEXT_DIM, horizon=HORIZON, action_dim=ACTION_DIM).to(device).eval()
    timed = _TimedEps(head, device)
    denoiser = PartialDenoise(timed, context_dim=CONTEXT_DIM).to(device)
    goal = torch.linspace(-1, 1, ACTION_DIM, device=device)

    def reward_fn(x0: torch.Tensor) -> torch.Tensor:
        return -(x0 - goal).pow(2).mean((-1, -2))

    def potential_fn(x0: torch.Tensor) -> torch.Tensor:
        return (x0 - goal).pow(2).sum((-1, -2))

    def fast_reward_fn(state, actions) -> torch.Tensor:
        # prefers segments that end near a stage boundary, as the scene-graph prior will
        return torch.tensor([-min(abs(a.end - 1 - b) for b in BOUNDARIES) / 16 for a in actions])

    x = torch.randn(HORIZON, ACTION_DIM, device=device)
    t = torch.full((HORIZON,), 1000, device=device)
    x[:PREFIX] = 0.1
    t[:PREFIX] = 0
    context = torch.randn(CONTEXT_DIM, device=device)
    x0_hat = torch.zeros_like(x)  # the previous replan's prediction, as a policy would pass it
    space = MetaActionSpace()

    rows = []
    for budget in args.budgets:
        planner = MCTDPlanner(
            denoiser, meta_actions=space, num_simulations=budget, max_children=args.max_children
        )
        walls, calls, out = [], [], None
        for i in range(args.repeats + 1):
            generator = torch.Generator(device=device).manual_seed(args.seed + i)
            timed.seconds = 0.0
            _sync(device)
            start = time.perf_counter()
            out = planner.plan(
                x, t, context, prefix_len=PREFIX, boundaries=BOUNDARIES, reward_fn=reward_fn,
                fast_reward_fn=fast_reward_fn, potential_fn=potential_fn, x0_hat=x0_hat, generator=generator,
            )
            _sync(device)
            if i > 0:  # the first run warms up
                walls.append(time.perf_counter() - start)
                calls.append(timed.seconds / out.nfe)
        ratio = statistics.median(w / (out.nfe * c) for w, c in zip(walls, calls))
        alone = head_call_seconds(head, args.max_children, device)
        rows.append(
            (budget, out.num_simulations, out.nfe, statistics.median(walls), statistics.median(calls), alone,
             ratio, out.best_ret)
        )

    print(
        f"\nMCTD planner, DiffusionHead(width=128, depth=4, heads=4), L={HORIZON}, device={device}, "
        f"threads={args.threads}, expansion batch={args.max_children} (max_children), "
        f"median of {args.repeats} replans\n"
    )
    print(
        "| budget | simulations | NFE | wall / replan (ms) | head call in replan (ms) | head call alone (ms) "
        "| overhead ratio | best return |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for budget, sims, nfe, wall, call_s, alone, ratio, best in rows:
        print(
            f"| {budget} | {sims} | {nfe} | {wall * 1e3:.1f} | {call_s * 1e3:.2f} | {alone * 1e3:.2f} "
            f"| {ratio:.2f} | {best:.4f} |"
        )


if __name__ == "__main__":
    main()
