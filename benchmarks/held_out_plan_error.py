"""How far a head's plans land from demonstrations it was not trained on, without the simulator.

    .venv/bin/python benchmarks/held_out_plan_error.py runs/stackcube/dp_unet32_ee_h2_hold_60min/checkpoints/*.pt \
        --demos data/demos/StackCube-v1-ee-500 --first-seed 104

For every ``--every``-th step of each demonstration whose seed is at least ``--first-seed`` (the
seeds a head of ``task.max_episodes=100`` never saw), the head plans a window from the
demonstration's observations with the plain sampler (the library's ``PartialDenoise`` on the
evaluation's level grid, 8 network calls, ``--eta``), and the first ``--tokens`` tokens are compared with
the demonstrated actions. Prints, per checkpoint, the mean absolute error per action dimension in
the action space's units, and the mean over the arm's dimensions. A quick screen for how a recipe
generalizes from its demonstrations: it does not replace closed-loop success.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from forge_tree.data.trajectories import read_trajectories
from forge_tree.modules.diffusion.encoders import StateEncoder
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.planning.meta_actions import MetaAction
from forge_tree.modules.planning.partial_denoise import PartialDenoise
from forge_tree.training.checkpoint import load_diffusion_head


def held_out_windows(
    demo_dir: Path, *, first_seed: int, every: int, horizon: int, history: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw observation stacks ``[N, history, d_obs]`` and demonstrated actions ``[N, horizon, d_act]``."""
    episodes = [e for e in read_trajectories(demo_dir) if e.seed is not None and e.seed >= first_seed]
    if not episodes:
        raise ValueError(f"{demo_dir} holds no demonstrations with seed >= {first_seed}")
    observations, actions = [], []
    for e in episodes:
        for t in range(0, len(e) - horizon + 1, every):
            past = np.maximum(np.arange(t - history + 1, t + 1), 0)
            observations.append(e.observations[past])
            actions.append(e.actions[t : t + horizon])
    return torch.as_tensor(np.stack(observations)).float(), torch.as_tensor(np.stack(actions)).float()


@torch.no_grad()
def plan(head, action_norm: Normalizer, context: torch.Tensor, *, horizon: int, action_dim: int,
         eta: float, calls: int, seed: int) -> torch.Tensor:
    """Whole-window plans ``[N, horizon, action_dim]`` (raw units) for a batch of contexts, sampled
    as the plain sampler samples them: :class:`PartialDenoise` on the 32-level grid at stride ``32 / calls``."""
    generator = torch.Generator().manual_seed(seed)
    n = context.shape[0]
    x = torch.randn(n, horizon, action_dim, generator=generator)
    t = torch.full((n, horizon), 1000, dtype=torch.long)
    sampler = PartialDenoise(head, num_inference_steps=32, eta=eta)
    out = sampler(x, t, context, [MetaAction(0, horizon, 32 // calls)] * n, generator=generator)
    return action_norm.denormalize(out.x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--demos", type=Path, default=Path("data/demos/StackCube-v1-ee-500"))
    parser.add_argument("--first-seed", type=int, default=104)
    parser.add_argument("--every", type=int, default=5)
    parser.add_argument("--tokens", type=int, default=8)
    parser.add_argument("--eta", type=float, default=1.0)
    parser.add_argument("--calls", type=int, default=8, help="network calls: every (32 / calls)-th level of the 32-level grid")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print("| checkpoint | windows | error per action dimension | arm mean |")
    print("|---|---|---|---|")
    cache: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
    for path in args.checkpoints:
        head, ckpt = load_diffusion_head(path)
        horizon, history = int(head.config.horizon), int(ckpt.get("encoder", {}).get("history", 1))
        if (horizon, history) not in cache:
            cache[horizon, history] = held_out_windows(
                args.demos, first_seed=args.first_seed, every=args.every, horizon=horizon, history=history
            )
        observations, actions = cache[horizon, history]
        obs_norm = Normalizer.from_state_dict(ckpt["normalization"]["observation"])
        action_norm = Normalizer.from_state_dict(ckpt["normalization"]["action"])
        encoder = StateEncoder.from_config(ckpt.get("encoder", {}), observation_dim=observations.shape[-1])
        context = encoder(obs_norm.normalize(observations if history > 1 else observations[:, -1]))
        planned = plan(head, action_norm, context, horizon=horizon, action_dim=actions.shape[-1], eta=args.eta,
                       calls=args.calls, seed=args.seed)
        error = (planned[:, : args.tokens] - actions[:, : args.tokens]).abs().mean((0, 1))
        print(f"| {path} | {len(actions)} | {' '.join(f'{float(v):.4f}' for v in error)} | {float(error[:-1].mean()):.4f} |")


if __name__ == "__main__":
    main()
