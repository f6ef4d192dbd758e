"""DistributedDataParallel over the DiffusionForcingLoss averages gradients across processes."""

from __future__ import annotations

import gc
import time
import warnings
from datetime import timedelta

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from tensordict import TensorDict

from forge_tree.modules.diffusion.loss import DiffusionForcingLoss
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.training.train_step import TrainStep


class _Identity:
    def denormalize(self, z):
        return z


def _loss(rank: int) -> DiffusionForcingLoss:
    torch.manual_seed(0)
    head = DiffusionHead(context_dim=3, horizon=8, width=16, depth=1, num_heads=2)
    return DiffusionForcingLoss(
        head, action_normalizer=_Identity(), generator=torch.Generator().manual_seed(100 + rank)
    )


def _batch(rank: int) -> TensorDict:
    gen = torch.Generator().manual_seed(rank)
    B, L = 4, 8
    return TensorDict(
        action=torch.randn(B, L, 8, generator=gen).clamp(-3, 3),
        context=torch.randn(B, 3, generator=gen),
        stage_id=(torch.arange(L) >= 4).long().expand(B, L),
        stage_end=((torch.arange(L) == 3) | (torch.arange(L) == 7)).expand(B, L),
        stage_goal=torch.zeros(B, L, 3),
        final_goal=torch.zeros(B, 3),
        valid=torch.ones(B, L, dtype=torch.bool),
        batch_size=[B],
    )


def _worker(rank: int, store: str, out: str) -> None:
    torch.set_num_threads(1)
    # A file store outlives either rank; with a TCP store hosted by rank 0, rank 1 could be left
    # waiting in destroy_process_group once rank 0 had exited (seen once in CI). The timeout turns
    # any such wait into an error instead of a hung suite.
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2,
                            timeout=timedelta(seconds=120))
    loss = _loss(rank)
    ddp = torch.nn.parallel.DistributedDataParallel(loss, broadcast_buffers=False)
    step = TrainStep(
        loss, torch.optim.SGD(loss.head.parameters(), lr=0.1), forward_module=ddp, grad_clip=None
    )
    step(_batch(rank))
    if rank == 0:
        torch.save(loss.head.state_dict(), out)
    dist.barrier()
    # Free DDP (its reducer holds the process group) while the group is alive, as df_train does:
    # freed after destroy_process_group, at the worker's return, a rank can hang at exit.
    del step, ddp
    gc.collect()
    dist.destroy_process_group()


def _run_ranks(store: str, out: str, *, timeout_s: float = 120.0) -> list[int]:
    """Run both ranks as daemons; past ``timeout_s`` kill them. Returns the ranks that hung.

    ``mp.spawn`` waits without a deadline, and its non-daemon workers keep the interpreter from
    exiting: one hung rank would hold the whole suite, past pytest's own timeout.
    """
    ctx = mp.get_context("spawn")
    ranks = [ctx.Process(target=_worker, args=(rank, store, out), daemon=True) for rank in (0, 1)]
    for p in ranks:
        p.start()
    deadline = time.monotonic() + timeout_s
    for p in ranks:
        p.join(max(0.0, deadline - time.monotonic()))
    hung = [rank for rank, p in enumerate(ranks) if p.is_alive()]
    for p in ranks:
        if p.is_alive():
            p.kill()
            p.join()
    if not hung:
        failed = {rank: p.exitcode for rank, p in enumerate(ranks) if p.exitcode != 0}
        assert not failed, f"DDP ranks exited with codes {failed}"
    return hung


def test_ddp_step_equals_the_averaged_single_process_step(tmp_path):
    out = str(tmp_path / "rank0.pt")
    # Two CI runs saw a rank hang (never reproduced here, 0 of 42); one retry on fresh processes and
    # a fresh store, so a rare hang of the gloo group costs minutes, and two in a row fail the test.
    for attempt in range(2):
        hung = _run_ranks(str(tmp_path / f"store{attempt}"), out)
        if not hung:
            break
        warnings.warn(f"DDP ranks {hung} hung on attempt {attempt + 1} (killed)")
    else:
        pytest.fail(f"DDP ranks {hung} hung twice (killed after 120 s each)")

    reference = _loss(0)
    grads = []
    for rank in (0, 1):
        loss = _loss(rank)
        sum(loss(_batch(rank)).values()).backward()
        grads.append([p.grad for p in loss.head.parameters()])
    with torch.no_grad():
        for p, g0, g1 in zip(reference.head.parameters(), *grads):
            p -= 0.1 * (g0 + g1) / 2
    got = torch.load(out, weights_only=True)
    moved = 0
    for name, value in reference.head.state_dict().items():
        torch.testing.assert_close(got[name], value, atol=1e-6, rtol=1e-5, msg=name)
        moved += int(not torch.equal(value, _loss(0).head.state_dict()[name]))
    assert moved > 0
