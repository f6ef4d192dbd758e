"""Tree bookkeeping of the MCTD planner: nodes, P-UCT selection, rollout distribution, backup."""
from __future__ import annotations

import math
from typing import Any, Mapping

import torch

from forge_tree.modules.planning.meta_actions import MetaAction

__all__ = ["SearchNode", "puct_scores", "rollout_probabilities", "select_child"]


def puct_scores(
    q: torch.Tensor,
    prior: torch.Tensor,
    visits: torch.Tensor,
    parent_visits: int,
    *,
    c_puct: float,
) -> torch.Tensor:
    """P-UCT ``Q + c * P * sqrt(log(N + 1) / (N_a + 1))`` per child.

    Args:
        q (torch.Tensor): child values ``Q`` ``[A]``.
        prior (torch.Tensor): child priors ``P`` ``[A]``.
        visits (torch.Tensor): child visit counts ``N_a`` ``[A]``.
        parent_visits (int): the node's visit count ``N``.

    Keyword Args:
        c_puct (float): exploration constant ``c``.
    """
    exploration = torch.sqrt(math.log(parent_visits + 1) / (visits.to(q.dtype) + 1))
    return q + c_puct * prior * exploration


def _finite_or_neg_inf(x: torch.Tensor) -> torch.Tensor:
    return torch.nan_to_num(x.to(torch.float64), nan=-math.inf)


def select_child(
    q: torch.Tensor,
    prior: torch.Tensor,
    visits: torch.Tensor,
    parent_visits: int,
    r_fast: torch.Tensor,
    *,
    c_puct: float,
) -> int:
    """Child to descend into: unvisited children first, best ``r_fast`` first; then arg-max P-UCT.

    Ties go to the lowest index (the meta-action grid order), so selection is deterministic.
    A NaN ``r_fast`` ranks last.
    """
    unvisited = (visits == 0).nonzero().flatten()
    if unvisited.numel():
        return int(unvisited[torch.argmax(_finite_or_neg_inf(r_fast[unvisited]))])
    return int(torch.argmax(_finite_or_neg_inf(puct_scores(q, prior, visits, parent_visits, c_puct=c_puct))))


def rollout_probabilities(r_fast: torch.Tensor, *, temperature: float = 1.0) -> torch.Tensor:
    """Softmax ``exp(r_fast / temperature)`` over children, for rollout sampling.

    Well defined for any input: equal rewards give the uniform distribution, NaN counts as
    ``-inf``, and when no entry is finite-or-``+inf`` the distribution is uniform.
    ``temperature == 0`` is the arg-max (ties shared uniformly).

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.search_tree import rollout_probabilities
        >>> rollout_probabilities(torch.full((4,), 7.0)).tolist()
        [0.25, 0.25, 0.25, 0.25]
    """
    if temperature < 0:
        raise ValueError(f"rollout temperature must be >= 0, got {temperature}.")
    r = _finite_or_neg_inf(r_fast)
    if not bool((r > -math.inf).any()):
        return torch.full_like(r, 1.0 / r.numel())
    if temperature == 0 or bool(torch.isinf(r).logical_and(r > 0).any()):
        best = r == r.max()
        return best.to(r.dtype) / best.sum()
    return torch.softmax(r / temperature, dim=-1)


class SearchNode:
    """A plan state in the search tree together with the statistics of its children.

    Children are created all at once by :meth:`expand` (their plans come from one batched
    :class:`~forge_tree.modules.planning.partial_denoise.PartialDenoise` call); a child's own node,
    needed only once the search descends through it, is built lazily by :meth:`child`.
    Statistics live on the CPU in float64; plans stay on their device.

    Args:
        x (torch.Tensor): plan ``[L, D]``.
        t (torch.Tensor): levels ``[L]``.
        x0_hat (torch.Tensor, optional): the plan's clean prediction ``[L, D]``.

    Keyword Args:
        depth (int, optional): distance to the root. Defaults to ``0``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.search_tree import SearchNode
        >>> node = SearchNode(torch.zeros(4, 2), torch.full((4,), 10))
        >>> node.expand(
        ...     [MetaAction(0, 2, 1), MetaAction(2, 2, 1)],
        ...     x=torch.zeros(2, 4, 2), t=torch.tensor([[0, 0, 10, 10], [10, 10, 0, 0]]),
        ...     x0_hat=torch.zeros(2, 4, 2), prior=torch.tensor([0.5, 0.5]),
        ...     r_fast=torch.tensor([0.0, 1.0]), ret=torch.tensor([0.2, 0.1]),
        ...     terminal=torch.tensor([False, False]),
        ... )
        >>> node.select(c_puct=1.0)  # unvisited first, best r_fast first
        1
    """

    def __init__(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        x0_hat: torch.Tensor | None = None,
        *,
        depth: int = 0,
    ) -> None:
        self.x = x
        self.t = t
        self.x0_hat = x0_hat
        self.depth = depth
        self.visits = 0
        self.actions: list[MetaAction] | None = None
        self.children: dict[int, SearchNode] = {}

    @property
    def expanded(self) -> bool:
        return self.actions is not None

    def expand(
        self,
        actions: list[MetaAction],
        *,
        x: torch.Tensor,
        t: torch.Tensor,
        x0_hat: torch.Tensor,
        prior: torch.Tensor,
        r_fast: torch.Tensor,
        ret: torch.Tensor,
        terminal: torch.Tensor,
        breakdown: Mapping[str, torch.Tensor] | None = None,
    ) -> None:
        """Stores all children: their plans ``[A, ...]`` and per-child prior, fast reward, return."""
        self.actions = []
        self.child_x, self.child_t, self.child_x0 = x[:0], t[:0], x0_hat[:0]
        empty = torch.zeros(0, dtype=torch.float64)
        self.prior, self.r_fast, self.ret = empty, empty, empty
        self.terminal = torch.zeros(0, dtype=torch.bool)
        self.breakdown = {k: v.detach().to("cpu", torch.float64)[:0] for k, v in (breakdown or {}).items()}
        self.child_visits = torch.zeros(0, dtype=torch.int64)
        self.value_sum, self.q = empty, empty
        self.add_children(
            actions, x=x, t=t, x0_hat=x0_hat, prior=prior, r_fast=r_fast, ret=ret, terminal=terminal,
            breakdown=breakdown,
        )

    def add_children(self, actions: list[MetaAction], **children: Any) -> None:
        """Appends unvisited children to an expanded node (progressive widening).

        Takes the keyword arguments of :meth:`expand`. The priors of the old and new children are
        renormalized together; a breakdown term that either batch lacks is dropped.
        """
        if not self.expanded:
            raise RuntimeError("add_children needs an expanded node; call expand first.")
        as_stat = lambda v: v.detach().to("cpu", torch.float64).flatten()  # noqa: E731
        self.actions = self.actions + list(actions)
        self.child_x = torch.cat([self.child_x, children["x"]])
        self.child_t = torch.cat([self.child_t, children["t"]])
        self.child_x0 = torch.cat([self.child_x0, children["x0_hat"]])
        prior = torch.cat([self.prior, as_stat(children["prior"])])
        self.prior = prior / prior.sum() if len(self.prior) else prior  # expand keeps its prior as given
        self.r_fast = torch.cat([self.r_fast, as_stat(children["r_fast"])])
        self.ret = torch.cat([self.ret, _finite_or_neg_inf(as_stat(children["ret"]))])
        self.terminal = torch.cat([self.terminal, children["terminal"].detach().cpu().flatten().to(torch.bool)])
        new = {k: v.detach().to("cpu", torch.float64) for k, v in (children.get("breakdown") or {}).items()}
        self.breakdown = {k: torch.cat([v, new[k]]) for k, v in self.breakdown.items() if k in new}
        n = len(actions)
        self.child_visits = torch.cat([self.child_visits, torch.zeros(n, dtype=torch.int64)])
        self.value_sum = torch.cat([self.value_sum, torch.zeros(n, dtype=torch.float64)])
        self.q = torch.cat([self.q, torch.zeros(n, dtype=torch.float64)])

    def select(self, *, c_puct: float) -> int:
        """Index of the child to descend into (see :func:`select_child`)."""
        return select_child(self.q, self.prior, self.child_visits, self.visits, self.r_fast, c_puct=c_puct)

    def puct(self, *, c_puct: float) -> torch.Tensor:
        """P-UCT scores of all children ``[A]``."""
        return puct_scores(self.q, self.prior, self.child_visits, self.visits, c_puct=c_puct)

    def child(self, index: int) -> SearchNode:
        """The node of child ``index``, built on first use."""
        if index not in self.children:
            self.children[index] = SearchNode(
                self.child_x[index], self.child_t[index], self.child_x0[index], depth=self.depth + 1
            )
        return self.children[index]

    def update(self, index: int, value: float, *, backup: str = "mean") -> None:
        """Backs a simulation's return up into ``(N, W, Q)`` of child ``index``."""
        first = int(self.child_visits[index]) == 0
        self.visits += 1
        self.child_visits[index] += 1
        self.value_sum[index] += value
        if backup == "max":
            self.q[index] = value if first else max(float(self.q[index]), value)
        else:
            self.q[index] = self.value_sum[index] / self.child_visits[index]
