"""Fit, save and load a :class:`~forge_tree.modules.planning.plan_value.PlanValue` (no simulator)."""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import Tensor, nn

from forge_tree.modules.planning.plan_value import PlanValue
from forge_tree.training.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["PlanValueMismatch", "fit_plan_value", "load_plan_value", "save_plan_value"]

logger = logging.getLogger(__name__)


class PlanValueMismatch(ValueError):
    """A saved :class:`~forge_tree.modules.planning.plan_value.PlanValue` was fitted for another task, head
    shape or plan length."""


def save_plan_value(path: str | os.PathLike, value: PlanValue, *, env_id: str, **metadata: Any) -> Path:
    """Write ``value``'s weights and what they were fitted for (``env_id``, shapes, ``metadata``), atomically.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = save_plan_value(f"{d}/value.pt", PlanValue(3, 4, 2), env_id="PickCube-v1")
        ...     load_plan_value(path, env_id="PickCube-v1", context_dim=3, horizon=4, action_dim=2).horizon
        4
    """
    return save_checkpoint(path, {
        "kind": "plan_value", "env_id": env_id, **value.config(), "state_dict": value.state_dict(),
        "metadata": metadata,
    })


def load_plan_value(
    path: str | os.PathLike, *, env_id: str, context_dim: int, horizon: int, action_dim: int
) -> PlanValue:
    """The value saved at ``path``, refused unless it was fitted for ``env_id`` and these shapes.

    Raises:
        PlanValueMismatch: the file is not a plan value, or its task or shapes differ (both named).
    """
    saved = load_checkpoint(path)
    if saved.get("kind") != "plan_value":
        raise PlanValueMismatch(f"{path} is not a PlanValue checkpoint (kind={saved.get('kind')!r})")
    wanted = {"env_id": env_id, "context_dim": int(context_dim), "horizon": int(horizon), "action_dim": int(action_dim)}
    differ = {key: (saved.get(key), value) for key, value in wanted.items() if saved.get(key) != value}
    if differ:
        listed = ", ".join(f"{key} {have!r} (the policy's: {want!r})" for key, (have, want) in differ.items())
        raise PlanValueMismatch(f"the plan value {path} was fitted for {listed}")
    value = PlanValue.from_config(saved)
    value.load_state_dict(saved["state_dict"])
    return value.eval()


def fit_plan_value(
    contexts: Tensor,
    plans: Tensor,
    success: Tensor,
    *,
    epochs: int = 60,
    batch_size: int = 256,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    hidden: Sequence[int] = (256, 256),
    seed: int = 0,
) -> PlanValue:
    """Fit a :class:`PlanValue` to ``success [N]`` (0 / 1) of ``plans [N, L, D]`` executed at ``contexts [N, d_c]``.

    Binary cross-entropy, ``torch.optim.AdamW``, shuffled minibatches; ``seed`` fixes the initial
    weights and the order (drawn in a forked random state), so a fit is reproducible on the CPU.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> plans = torch.randn(512, 4, 2, generator=g)
        >>> success = (plans[:, 0, 0] > 0).float()  # success when the first token moves right
        >>> value = fit_plan_value(torch.zeros(512, 3), plans, success, epochs=30, hidden=(32,))
        >>> right, left = torch.tensor([[[1.0, 0.0]] * 4]), torch.tensor([[[-1.0, 0.0]] * 4])
        >>> bool(value(torch.zeros(1, 3), right) > value(torch.zeros(1, 3), left))
        True
    """
    n = len(success)
    if contexts.shape[0] != n or plans.shape[0] != n or plans.dim() != 3 or contexts.dim() != 2:
        raise ValueError(
            f"fit_plan_value takes contexts [N, d_c], plans [N, L, D] and success [N]; got "
            f"{tuple(contexts.shape)}, {tuple(plans.shape)} and {tuple(success.shape)}"
        )
    contexts, plans, success = contexts.float(), plans.float(), success.float()
    with torch.random.fork_rng(devices=[]):  # the caller's random state is left as it was
        torch.manual_seed(seed)
        value = PlanValue(contexts.shape[1], plans.shape[1], plans.shape[2], hidden=hidden)
        optimizer = torch.optim.AdamW(value.parameters(), lr=lr, weight_decay=weight_decay)
        value.train()
        for epoch in range(epochs):
            total = 0.0
            for batch in torch.randperm(n).split(batch_size):
                logits = value(contexts[batch], plans[batch])
                loss = nn.functional.binary_cross_entropy_with_logits(logits, success[batch])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                total += float(loss.detach()) * len(batch)
            logger.debug("plan value epoch %d: loss %.4f", epoch, total / n)
    return value.eval()
