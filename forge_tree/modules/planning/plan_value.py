"""``PlanValue``: how likely a candidate plan is to end in success, learned from the policy's own play-outs."""
from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import Tensor, nn

__all__ = ["PlanValue"]


class PlanValue(nn.Module):
    """``Q(context, plan)``: the logit of the probability that an episode succeeds when ``plan`` is executed.

    An MLP over the head's context (what the Diffusion Policy is conditioned on) and the plan's
    normalized tokens, flattened. Fitted on play-outs of the policy itself
    (:func:`~forge_tree.training.plan_value.fit_plan_value`): the states the policy visits and the plans
    it executes there, each labelled with its episode's success, so ``Q`` is the Monte Carlo value of
    the sampler's plans, and ranking a replan's candidates by it is one step of policy improvement
    over the sampler. Most of ``Q`` is the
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

    def config(self) -> dict[str, Any]:
        """The constructor's arguments, for :meth:`from_config` (what a checkpoint stores beside the weights)."""
        return {"context_dim": self.context_dim, "horizon": self.horizon, "action_dim": self.action_dim,
                "hidden": list(self.hidden)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> PlanValue:
        """A fresh value of :meth:`config`'s shapes."""
        return cls(config["context_dim"], config["horizon"], config["action_dim"], hidden=config["hidden"])
