"""Training throughput: the recipe's step versus a bare PyTorch loop on the same model and batches.

    python benchmarks/bench_training.py                 # the quick preset's head, L=64, batch 32
    python benchmarks/bench_training.py --width 32 --depth 1 --horizon 16 --batch-size 16

Three variants run interleaved (rounds of ``--steps`` steps each, median reported), so load from
other processes on the machine hits them alike:

- ``recipe``: ``TrainStep`` over ``DiffusionForcingLoss`` (TensorDict batch, LossModule, EMA,
  warmup-cosine schedule, clipping), exactly what ``recipes/df_train.py`` runs per step;
- ``bare``: the same five loss terms, optimizer, clipping, schedule and EMA written as a plain loop
  over tensors;
- ``bare_noise_only``: a plain loop with the noise MSE alone (the cost of the FK anchoring terms).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.nn import functional as F

from forge_tree.modules.diffusion.loss import DiffusionForcingLoss
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.diffusion.encoders import ContextEncoderModule, StateEncoder
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.training.checkpoint import make_ema
from forge_tree.training.optim import make_optimizer, make_scheduler
from forge_tree.training.synthetic import synthetic_windows
from forge_tree.training.train_step import SeededBatches, TrainStep, uniform_source


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--depth", type=int, default=4)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--horizon", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--steps", type=int, default=5, help="steps per variant per round")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    return p.parse_args()


def _head(args, context_dim: int, device) -> DiffusionHead:
    torch.manual_seed(0)
    return DiffusionHead(
        context_dim=context_dim,
        horizon=args.horizon,
        width=args.width,
        depth=args.depth,
        num_heads=args.heads,
    ).to(device)


def _stage_levels(stage_id, valid, gen):
    """The ``stage`` rule as plain tensor code: 1-2 stages per window share one U[400, 900] level."""
    batch = stage_id.shape[0]
    sid = torch.where(valid, stage_id, 0)
    present = torch.zeros(batch, int(sid.max()) + 1, dtype=torch.bool, device=sid.device)
    present.scatter_(1, sid, valid)
    scores = torch.where(present, torch.rand(present.shape, generator=gen, device=sid.device), -1.0)
    rank = scores.argsort(1, descending=True).argsort(1)
    count = torch.minimum(
        1 + (torch.rand(batch, generator=gen, device=sid.device) < 0.5).long(), present.sum(1)
    )
    level = torch.randint(400, 901, (batch, 1), generator=gen, device=sid.device)
    noised = (present & (rank < count[:, None])).gather(1, sid) & valid
    return torch.where(noised, level, 0)


def _bare_loss(head, batch, gen, abar, kin, action_norm, *, noise_only: bool):
    x0, valid = batch["action"], batch["valid"]
    vm = valid[..., None]
    x0 = torch.where(vm, x0, 0.0)
    t = _stage_levels(batch["stage_id"], valid, gen)
    noise = torch.where(vm, torch.randn(x0.shape, generator=gen, device=x0.device), 0.0)
    a = abar[t][..., None].float()
    x_t = a.sqrt() * x0 + (1 - a).sqrt() * noise
    eps = head(x_t, t, batch["observation"], valid=valid)
    noised = (t > 0) & valid
    loss = ((eps - noise).pow(2).mean(-1) * noised).sum() / noised.sum().clamp_min(1)
    if noise_only:
        return loss
    x0_hat = torch.where(vm, ((x_t - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-3, 3), 0.0)
    loss = loss + ((x0_hat - x0).pow(2).mean(-1) * valid).sum() / valid.sum()
    acc = x0_hat[:, 2:] - 2 * x0_hat[:, 1:-1] + x0_hat[:, :-2]
    triples = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]
    loss = loss + 0.1 * (acc.pow(2).sum(-1) * triples).sum() / triples.sum().clamp_min(1)
    last = (valid.long() * torch.arange(valid.shape[1], device=valid.device)).argmax(-1)
    ends = batch["stage_end"] & valid
    rows = torch.arange(x0.shape[0], device=x0.device)
    pos = kin.tcp_position(action_norm.denormalize(torch.cat([x0_hat[rows, last], x0_hat[ends]])))
    loss = loss + 5 * (pos[: len(rows)] - batch["final_goal"]).pow(2).sum(-1).mean()
    return loss + 3 * (pos[len(rows) :] - batch["stage_goal"][ends]).pow(2).sum(-1).sum() / len(
        rows
    )


def main() -> None:
    args = _parse()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    kin = PandaKinematics().to(device)
    windows, action_norm, _ = synthetic_windows(32, args.horizon, kinematics=kin)
    action_norm = action_norm.to(device)
    obs_dim = windows["observation"].shape[-1]
    batches = SeededBatches(uniform_source(windows), args.batch_size, seed=0, device=device)
    pool = [batches(k) for k in range(args.steps)]
    total = (args.rounds * args.steps + args.warmup) * 2

    # recipe
    encoder = ContextEncoderModule(StateEncoder(obs_dim))
    head_r = _head(args, encoder.context_dim, device)
    loss = DiffusionForcingLoss(
        head_r,
        action_normalizer=action_norm,
        kinematics=kin,
        context_encoder=encoder,
        generator=torch.Generator(device=device).manual_seed(0),
    ).to(device)
    opt_r = make_optimizer(head_r)
    recipe = TrainStep(
        loss,
        opt_r,
        scheduler=make_scheduler(opt_r, warmup_steps=10, total_steps=total),
        ema=make_ema(head_r),
    )

    # bare loops
    abar = CosineSchedule().alphas_cumprod.to(device)

    def bare_variant(noise_only: bool):
        head = _head(args, obs_dim, device)
        opt = torch.optim.AdamW(head.parameters(), lr=3e-4, betas=(0.9, 0.999), weight_decay=0.05)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min((s + 1) / 10, 1.0))
        ema = torch.optim.swa_utils.AveragedModel(
            head, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(0.999), use_buffers=True
        )
        gen = torch.Generator(device=device).manual_seed(0)

        def step(batch):
            opt.zero_grad(set_to_none=True)
            value = _bare_loss(head, batch, gen, abar, kin, action_norm, noise_only=noise_only)
            value.backward()
            torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
            opt.step()
            sched.step()
            ema.update_parameters(head)
            return value.detach()

        return step

    variants = {
        "recipe": recipe,
        "bare": bare_variant(False),
        "bare_noise_only": bare_variant(True),
    }
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for fn in variants.values():
        for k in range(args.warmup):
            fn(pool[k % len(pool)])
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, fn in variants.items():
            sync()
            start = time.perf_counter()
            for batch in pool:
                fn(batch)
            sync()
            times[name].append((time.perf_counter() - start) / len(pool))

    base = statistics.median(times["bare"])
    print(
        f"Training step, head width={args.width} depth={args.depth} heads={args.heads}, "
        f"L={args.horizon}, batch={args.batch_size}, {args.threads} thread(s), {device}; "
        f"median of {args.rounds} rounds x {args.steps} steps\n"
    )
    print("| variant | ms/step | steps/s | time vs bare |")
    print("|---|---:|---:|---:|")
    for name, values in times.items():
        ms = statistics.median(values) * 1e3
        print(f"| {name} | {ms:.1f} | {1e3 / ms:.2f} | {statistics.median(values) / base:.2f}x |")


if __name__ == "__main__":
    main()
