"""``PlanValue``: how likely a candidate plan is to end in success, learned from the policy's own play-outs."""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import Tensor, nn

from forge_tree.training.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["PlanValue", "PlanValueMismatch", "fit_plan_value"]

logger = logging.getLogger(__name__)


class PlanValueMismatch(ValueError):
    """A saved :class:`PlanValue` was fitted for another task, head shape or plan length."""


class PlanValue(nn.Module):
    """``Q(context, plan)``: the logit of the probability that an episode succeeds when ``plan`` is executed.

    An MLP over the head's context (what the Diffusion Policy is conditioned on) and the plan's
    normalized tokens, flattened. Fitted on play-outs of the policy itself (:func:`fit_plan_value`):
    the states the policy visits and the plans it executes there, each labelled with its episode's
    success, so ``Q`` is the Monte Carlo value of the sampler's plans, and ranking a replan's
    candidates by it is one step of policy improvement over the sampler. Most of ``Q`` is the
    state's value, which is the same for every candidate of a replan; the rest ranks them.

    Args:
        context_dim: the head's context width ``d_c``.
        horizon: the plan's tokens ``L``.
        action_dim: a token's entries ``D``.

    Keyword Args:
        hidden: widths of the hidden layers.

    Examples:
        >>> import torch
        >>> value = PlanValue(8, 16, 4)
        >>> value(torch.zeros(1, 8), torch.zeros(5, 16, 4)).shape  # one context, five candidates
        torch.Size([5])
    """

    def __init__(self, context_dim: int, horizon: int, action_dim: int, *, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.context_dim, self.horizon, self.action_dim = int(context_dim), int(horizon), int(action_dim)
        self.hidden = tuple(int(h) for h in hidden)
        widths = [self.context_dim + self.horizon * self.action_dim, *self.hidden]
        layers: list[nn.Module] = []
        for fan_in, fan_out in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(fan_in, fan_out), nn.SiLU()]
        self.net = nn.Sequential(*layers, nn.Linear(widths[-1], 1))

    def forward(self, context: Tensor, plans: Tensor) -> Tensor:
        """Logits ``[B]`` of ``plans [B, L, D]`` under ``context [B, d_c]`` (or ``[1, d_c]`` for all of them)."""
        if plans.dim() != 3 or plans.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"PlanValue takes plans [B, {self.horizon}, {self.action_dim}], got {tuple(plans.shape)}"
            )
        if context.dim() != 2 or context.shape[-1] != self.context_dim or context.shape[0] not in (1, plans.shape[0]):
            raise ValueError(
                f"PlanValue takes a context [1 or {plans.shape[0]}, {self.context_dim}], got {tuple(context.shape)}"
            )
        context = context.to(plans.dtype).expand(plans.shape[0], -1)
        return self.net(torch.cat([context, plans.flatten(1)], -1)).squeeze(-1)

    def save(self, path: str | os.PathLike, *, env_id: str, **metadata: Any) -> Path:
        """Write the weights and what they were fitted for (``env_id``, shapes, ``metadata``), atomically."""
        return save_checkpoint(path, {
            "kind": "plan_value", "env_id": env_id, "context_dim": self.context_dim, "horizon": self.horizon,
            "action_dim": self.action_dim, "hidden": list(self.hidden), "state_dict": self.state_dict(),
            "metadata": metadata,
        })

    @classmethod
    def load(
        cls, path: str | os.PathLike, *, env_id: str, context_dim: int, horizon: int, action_dim: int
    ) -> PlanValue:
        """The value saved at ``path``, refused unless it was fitted for ``env_id`` and these shapes.

        Raises:
            PlanValueMismatch: the file is not a plan value, or its task or shapes differ (both named).
        """
        saved = load_checkpoint(path)
        if saved.get("kind") != "plan_value":
            raise PlanValueMismatch(f"{path} is not a PlanValue checkpoint (kind={saved.get('kind')!r})")
        wanted = {"env_id": env_id, "context_dim": int(context_dim), "horizon": int(horizon),
                  "action_dim": int(action_dim)}
        differ = {key: (saved.get(key), value) for key, value in wanted.items() if saved.get(key) != value}
        if differ:
            listed = ", ".join(f"{key} {have!r} (the policy's: {want!r})" for key, (have, want) in differ.items())
            raise PlanValueMismatch(f"the plan value {path} was fitted for {listed}")
        value = cls(saved["context_dim"], saved["horizon"], saved["action_dim"], hidden=saved["hidden"])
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
        >>> import torch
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
