"""Monte Carlo Tree Diffusion: P-UCT search over segment edits of a diffusion plan."""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, NamedTuple, Sequence, Union

import torch
from tensordict import TensorDictBase
from torch import nn

from forge_tree.modules.planning.lockstep import Denoise, Planning, Predict, run_one
from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionSpace
from forge_tree.modules.planning.search_tree import SearchNode, rollout_probabilities
from forge_tree.modules.planning.partial_denoise import DenoiseRequest, PartialDenoise, PotentialFn, segment_mask

__all__ = ["MCTDPlanner", "PlanOutput", "PlanState"]

logger = logging.getLogger(__name__)


class PlanState(NamedTuple):
    """What the prior, fast-reward and boundary callables see of a tree node.

    Attributes:
        x (torch.Tensor): plan ``[L, D]`` (normalized).
        t (torch.Tensor): levels ``[L]``.
        x0_hat (torch.Tensor): the plan's clean prediction ``[L, D]``.
        prefix_len (int): executed prefix length.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.mctd import PlanState
        >>> def prefer_early_segments(state: PlanState, actions: list[MetaAction]) -> torch.Tensor:
        ...     return -torch.tensor([float(a.start - state.prefix_len) for a in actions])
        >>> state = PlanState(torch.zeros(8, 8), torch.full((8,), 1000), torch.zeros(8, 8), 0)
        >>> prefer_early_segments(state, [MetaAction(0, 4, 2), MetaAction(4, 4, 2)]).tolist()
        [-0.0, -4.0]
    """

    x: torch.Tensor
    t: torch.Tensor
    x0_hat: torch.Tensor
    prefix_len: int


RewardOutput = Union[torch.Tensor, tuple[torch.Tensor, Mapping[str, torch.Tensor]]]
RewardFn = Callable[[torch.Tensor], RewardOutput]
ActionScoreFn = Callable[[PlanState, Sequence[MetaAction]], torch.Tensor]
BoundariesFn = Callable[[PlanState], Sequence[int]]


@dataclass
class PlanOutput:
    """Result of one replan.

    Attributes:
        x (torch.Tensor): the chosen root child's plan ``[L, D]`` (the input plan on fallback).
        t (torch.Tensor): its levels ``[L]``.
        x0_hat (torch.Tensor): its full-window clean prediction ``[L, D]``.
        action (MetaAction or None): the chosen root meta-action; ``None`` on fallback.
        ret (float): the return ``R(x0_hat)`` of the chosen child.
        value (float): its backed-up value ``Q`` (``ret`` on fallback).
        visits (int): its visit count.
        best_ret (float): the best return any simulation backed up (visited plans only).
        best_x0_hat (torch.Tensor): that plan's clean prediction ``[L, D]``.
        path (list of MetaAction): the most visited line of play from the root.
        nfe (int): batched network evaluations spent.
        num_simulations (int): simulations run.
        plan_nfe (int): network evaluations counted per plan (a batched call on ``B`` plans counts ``B``).
        fallback (bool): True when no meta-action applied and the input plan came back.
        trace (list of dict, optional): one entry per root child when requested: its
            meta-action fields, ``chosen``, ``visits``, ``q``, ``prior``, ``r_fast``, ``return``,
            ``puct`` and the reward ``breakdown``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.mctd import MCTDPlanner
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> planner = MCTDPlanner(
        ...     PartialDenoise(lambda x, t, c: torch.zeros_like(x)), meta_actions=[MetaAction(0, 8, 8)]
        ... )
        >>> out = planner.plan(
        ...     torch.randn(8, 8), torch.full((8,), 1000), torch.zeros(1),
        ...     reward_fn=lambda x0: -x0.abs().mean((-1, -2)), trace=True,
        ... )
        >>> out.action, out.trace[0]["visits"], out.fallback
        (MetaAction(start=0, length=8, stride=8, guidance=0.0, temperature=1.0, to_level=0), 16, False)
    """

    x: torch.Tensor
    t: torch.Tensor
    x0_hat: torch.Tensor
    action: MetaAction | None
    ret: float
    value: float
    visits: int
    best_ret: float
    best_x0_hat: torch.Tensor
    path: list[MetaAction] = field(default_factory=list)
    nfe: int = 0
    num_simulations: int = 0
    fallback: bool = False
    trace: list[dict] | None = None
    plan_nfe: int = 0


@dataclass
class _Search:
    """Everything one :meth:`MCTDPlanner.plan` call shares between its simulations."""

    context: torch.Tensor
    prefix_len: int
    boundaries: Sequence[int] | BoundariesFn | None
    reward_fn: RewardFn
    fast_reward_fn: ActionScoreFn | None
    prior_fn: ActionScoreFn | None
    likelihood_fn: ActionScoreFn | None
    potential_fn: PotentialFn | None
    generator: torch.Generator | None
    choice_generator: torch.Generator | None
    nfe: int = 0
    plan_nfe: int = 0
    best_ret: float = -math.inf
    best_x0_hat: torch.Tensor | None = None


class MCTDPlanner(nn.Module):
    """Monte Carlo Tree Diffusion over segment edits of a plan, with P-UCT and dual rewards.

    A node is a plan state ``(x, t)``; its children apply the meta-actions of
    :class:`~forge_tree.modules.planning.meta_actions.MetaActionSpace` (or a fixed list) to it, all of
    them in ONE batched :class:`~forge_tree.modules.planning.partial_denoise.PartialDenoise` call. The
    true return ``R`` of every child is then computed in one batched ``reward_fn`` call on its
    ``x0_hat``, but a child's return enters the statistics only when the search visits it.

    One simulation descends from the root: at each node, unvisited children are taken first, in
    decreasing fast reward ``r_fast``; once all are visited, the arg-max of
    ``Q + c * P * sqrt(log(N + 1) / (N_a + 1))`` with prior ``P = softmax(psi)``. The first
    visit of a child ends the simulation with its return (after an optional rollout of
    ``rollout_depth`` meta-actions sampled from ``softmax(r_fast / rollout_temperature)``); a
    visited child is expanded when the search passes through it. The return is backed up along
    the path into ``(N, W, Q)``, ``Q`` the mean (or the max) of the returns seen below.
    After the budget, the root child with the most visits (or the best value) is chosen.

    So a budget of 1 expands the root and picks its best child by ``r_fast`` (the greedy
    choice); every further simulation costs at most one batched expansion.

    Args:
        denoiser (PartialDenoise): the expansion operator (eps-model, schedule, grid).

    Keyword Args:
        meta_actions (MetaActionSpace or sequence of MetaAction, optional): the grid, or a
            fixed set filtered per node to segments with a noisy token. Defaults to
            ``MetaActionSpace()``.
        num_simulations (int, optional): budget, simulations per replan. Defaults to ``16``.
        max_time_s (float, optional): wall-clock cap per replan (at least one simulation runs);
            results then depend on timing. Defaults to ``None``.
        c_puct (float, optional): exploration constant ``c``. Defaults to ``1.0``.
        backup (str, optional): ``"mean"`` or ``"max"``. Defaults to ``"mean"``.
        select_by (str, optional): final choice by ``"visits"`` (ties by value) or ``"value"``
            (ties by visits). Defaults to ``"visits"``.
        max_children (int, optional): keep only the best children by ``r_fast`` (ties in grid
            order) at each node. Defaults to ``None`` (all).
        max_depth (int, optional): depth below which nodes count as terminal.
            Defaults to ``None`` (until the window is clean).
        rollout_depth (int, optional): meta-actions sampled after a first visit before ``R`` is
            taken; ``0`` scores the child's own ``x0_hat`` (the jumpy prediction is the
            simulation). Defaults to ``0``.
        rollout_temperature (float, optional): softmax temperature of rollouts. Defaults to ``1.0``.
        likelihood_weight (float, optional): weight of ``likelihood_fn`` in ``r_fast``.
            Defaults to ``1.0``.
        widen (bool, optional): progressive widening of terminal children. When a simulation
            reaches a node whose children are all visited and terminal (whole-window edits, for
            instance), the node draws one more batch of children of the same meta-actions and
            appends them, so a budget above the child count adds candidates instead of
            re-scoring the same plans. New children differ from the old ones only by the
            sampler's noise: use ``eta > 0`` or ``fresh_noise``. Defaults to ``False``.
        fresh_noise (bool, optional): before denoising, re-draw for each child the tokens of its
            segment that are still at the top level ``T`` (pure noise, so the re-draw does not
            change their distribution); children of one node then differ even at ``eta = 0``.
            Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.meta_actions import MetaActionSpace
        >>> from forge_tree.modules.planning.mctd import MCTDPlanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), context_dim=2)
        >>> planner = MCTDPlanner(
        ...     denoiser, meta_actions=MetaActionSpace(lengths=(8,), strides=(8,), guidance=(0.0,)),
        ...     num_simulations=4,
        ... )
        >>> out = planner.plan(
        ...     torch.randn(32, 8), torch.full((32,), 1000), torch.zeros(2),
        ...     boundaries=[15], reward_fn=lambda x0: -x0.pow(2).mean((-1, -2)),
        ...     generator=torch.Generator().manual_seed(0),
        ... )
        >>> segment = slice(out.action.start, out.action.end)
        >>> out.num_simulations, out.action.stride, bool((out.t[segment] == 0).all())
        (4, 8, True)
    """

    def __init__(
        self,
        denoiser: PartialDenoise,
        *,
        meta_actions: MetaActionSpace | Sequence[MetaAction] | None = None,
        num_simulations: int = 16,
        max_time_s: float | None = None,
        c_puct: float = 1.0,
        backup: str = "mean",
        select_by: str = "visits",
        max_children: int | None = None,
        max_depth: int | None = None,
        rollout_depth: int = 0,
        rollout_temperature: float = 1.0,
        likelihood_weight: float = 1.0,
        widen: bool = False,
        fresh_noise: bool = False,
    ) -> None:
        super().__init__()
        if meta_actions is None:
            meta_actions = MetaActionSpace()
        elif not isinstance(meta_actions, MetaActionSpace):
            meta_actions = list(meta_actions)
            if not meta_actions:
                raise ValueError("the meta-action set is empty; give at least one MetaAction.")
        _check_budget(num_simulations)
        if max_time_s is not None and not max_time_s > 0:
            raise ValueError(f"max_time_s must be > 0, got {max_time_s}.")
        if c_puct < 0:
            raise ValueError(f"c_puct must be >= 0, got {c_puct}.")
        if backup not in ("mean", "max"):
            raise ValueError(f"backup must be 'mean' or 'max', got {backup!r}.")
        if select_by not in ("visits", "value"):
            raise ValueError(f"select_by must be 'visits' or 'value', got {select_by!r}.")
        if max_children is not None and max_children < 1:
            raise ValueError(f"max_children must be >= 1, got {max_children}.")
        if max_depth is not None and max_depth < 1:
            raise ValueError(f"max_depth must be >= 1, got {max_depth}.")
        if rollout_depth < 0 or rollout_temperature < 0:
            raise ValueError(
                "rollout_depth and rollout_temperature must be >= 0, "
                f"got {rollout_depth}, {rollout_temperature}."
            )
        self.denoiser = denoiser
        self.meta_actions = meta_actions
        self.num_simulations = int(num_simulations)
        self.max_time_s = max_time_s
        self.c_puct = float(c_puct)
        self.backup = backup
        self.select_by = select_by
        self.max_children = max_children
        self.max_depth = max_depth
        self.rollout_depth = int(rollout_depth)
        self.rollout_temperature = float(rollout_temperature)
        self.likelihood_weight = float(likelihood_weight)
        self.widen = bool(widen)
        self.fresh_noise = bool(fresh_noise)

    def extra_repr(self) -> str:
        return (
            f"meta_actions={self.meta_actions!r}, num_simulations={self.num_simulations}, "
            f"max_time_s={self.max_time_s}, c_puct={self.c_puct}, backup={self.backup!r}, "
            f"select_by={self.select_by!r}, max_children={self.max_children}, max_depth={self.max_depth}, "
            f"rollout_depth={self.rollout_depth}, widen={self.widen}, fresh_noise={self.fresh_noise}"
        )

    def forward(self, *args, **kwargs) -> PlanOutput:
        """Same as :meth:`plan`."""
        return self.plan(*args, **kwargs)

    def plan(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        context: torch.Tensor,
        *,
        reward_fn: RewardFn,
        prefix_len: int = 0,
        boundaries: Sequence[int] | torch.Tensor | BoundariesFn | None = None,
        fast_reward_fn: ActionScoreFn | None = None,
        prior_fn: ActionScoreFn | None = None,
        likelihood_fn: ActionScoreFn | None = None,
        potential_fn: PotentialFn | None = None,
        x0_hat: torch.Tensor | None = None,
        num_simulations: int | None = None,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> PlanOutput:
        """Searches segment edits of one env's plan and returns the best root child.

        The arguments are :meth:`plan_steps`' (see there), whose network requests it answers alone.
        """
        return run_one(self.plan_steps(
            x, t, context, reward_fn=reward_fn, prefix_len=prefix_len, boundaries=boundaries,
            fast_reward_fn=fast_reward_fn, prior_fn=prior_fn, likelihood_fn=likelihood_fn, potential_fn=potential_fn,
            x0_hat=x0_hat, num_simulations=num_simulations, generator=generator, trace=trace,
        ))

    def plan_steps(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        context: torch.Tensor,
        *,
        reward_fn: RewardFn,
        prefix_len: int = 0,
        boundaries: Sequence[int] | torch.Tensor | BoundariesFn | None = None,
        fast_reward_fn: ActionScoreFn | None = None,
        prior_fn: ActionScoreFn | None = None,
        likelihood_fn: ActionScoreFn | None = None,
        potential_fn: PotentialFn | None = None,
        x0_hat: torch.Tensor | None = None,
        num_simulations: int | None = None,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> Planning[PlanOutput]:
        """The search as a planning coroutine (:mod:`~forge_tree.modules.planning.lockstep`): it yields
        its network requests, so :func:`~forge_tree.modules.planning.lockstep.run_lockstep` can run the
        searches of several envs side by side, their expansions in one network call.

        Args:
            x (torch.Tensor): current plan ``[L, D]`` (or ``[1, L, D]``), normalized.
            t (torch.Tensor): its levels ``[L]`` (or ``[1, L]``), int64; the prefix is clean.
            context (torch.Tensor): ``[d_c]`` (or ``[1, d_c]``).

        Keyword Args:
            reward_fn (callable): the true return ``R(x0_hat [B, L, D]) -> [B]``, or
                ``(R, breakdown)`` with ``breakdown`` a mapping (or TensorDict) of named
                ``[B, ...]`` terms, e.g. the scene graph's ``score_terms``, copied into the trace.
            prefix_len (int, optional): executed prefix length. Defaults to ``0``.
            boundaries (sequence of int, torch.Tensor or callable, optional): predicted stage
                boundaries (stage-end token indices), or ``boundaries(state) -> indices``
                evaluated per node on its :class:`PlanState`. Defaults to none (window end).
            fast_reward_fn (callable, optional): ``r_fast(state, actions) -> [A]`` scored before
                denoising. Defaults to zeros (grid order).
            prior_fn (callable, optional): ``psi(state, actions) -> [A]``, ``P = softmax(psi)``.
                Defaults to a uniform prior.
            likelihood_fn (callable, optional): ``(state, actions) -> [A]`` added to
                ``r_fast`` with ``likelihood_weight``.
            potential_fn (callable, optional): differentiable ``U(x0_hat [B, L, D]) -> [B]``
                used for guidance.
            x0_hat (torch.Tensor, optional): the plan's clean prediction ``[L, D]``; when a
                callable above needs it and it is not given, one network evaluation computes it.
            num_simulations (int, optional): overrides the budget for this call.
            generator (torch.Generator, optional): source of all randomness (the sampler's noise
                on ``x``'s device and, through a seed drawn from it, the rollout choices).
                Same generator state, same result (without ``max_time_s``).
            trace (bool, optional): return a decision trace. Defaults to ``False``.

        Returns:
            a :class:`PlanOutput`.
        """
        budget = self.num_simulations if num_simulations is None else num_simulations
        _check_budget(budget)
        x, t, context = self._check_inputs(x, t, context, prefix_len, x0_hat)
        search = _Search(
            context=context,
            prefix_len=int(prefix_len),
            boundaries=boundaries.flatten().tolist() if isinstance(boundaries, torch.Tensor) else boundaries,
            reward_fn=reward_fn,
            fast_reward_fn=fast_reward_fn,
            prior_fn=prior_fn,
            likelihood_fn=likelihood_fn,
            potential_fn=potential_fn,
            generator=generator,
            choice_generator=_choice_generator(generator),
        )
        start_time = time.perf_counter()
        needs_prediction = any(
            f is not None for f in (fast_reward_fn, prior_fn, likelihood_fn)
        ) or callable(boundaries)
        if x0_hat is None and needs_prediction:
            x0_hat = yield from self._predict(x, t, search)
        root = SearchNode(x, t, x0_hat)
        if not (yield from self._expand(root, search)):
            return (yield from self._fallback(root, search, trace))

        done = 0
        while done < budget:
            yield from self._simulate(root, search)
            done += 1
            if self.max_time_s is not None and time.perf_counter() - start_time >= self.max_time_s:
                break
        return self._result(root, search, done, trace, time.perf_counter() - start_time)

    def _check_inputs(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        context: torch.Tensor,
        prefix_len: int,
        x0_hat: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if x.dim() == 3 and x.shape[0] == 1:
            x = x[0]
        if t.dim() == 2 and t.shape[0] == 1:
            t = t[0]
        if context.dim() == 2 and context.shape[0] == 1:
            context = context[0]
        if x.dim() != 2 or t.shape != x.shape[:1]:
            raise ValueError(
                "plan x must be [L, D] with levels t [L] (one env per call), "
                f"got {tuple(x.shape)} and {tuple(t.shape)}."
            )
        if context.dim() != 1:
            raise ValueError(f"context must be [d_c] (one env per call), got {tuple(context.shape)}.")
        width = self.denoiser.context_dim
        if width is not None and context.shape[-1] != width:
            raise ValueError(f"context has width {context.shape[-1]}, expected context_dim={width}.")
        if torch.isnan(x).any():
            raise ValueError("plan x contains NaN.")
        if torch.isnan(context).any():
            raise ValueError("context contains NaN.")
        if x0_hat is not None and (x0_hat.shape[-2:] != x.shape or torch.isnan(x0_hat).any()):
            raise ValueError(f"x0_hat must be a NaN-free [L, D] = {tuple(x.shape)} tensor.")
        if not 0 <= prefix_len <= x.shape[0]:
            raise ValueError(f"prefix_len must lie in [0, {x.shape[0]}], got {prefix_len}.")
        if (t[:prefix_len] != 0).any():
            raise ValueError("the executed prefix (tokens before prefix_len) must be clean, t == 0.")
        return x, t, context

    def _predict(self, x: torch.Tensor, t: torch.Tensor, search: _Search) -> Planning[torch.Tensor]:
        x0_hat = yield Predict(self.denoiser, x, t, search.context)
        search.nfe += 1
        search.plan_nfe += 1
        return x0_hat

    def _candidates(self, node: SearchNode, search: _Search) -> list[MetaAction]:
        boundaries = search.boundaries
        if callable(boundaries):
            boundaries = boundaries(self._state(node, search))
        if isinstance(self.meta_actions, MetaActionSpace):
            return self.meta_actions.candidates(node.t, prefix_len=search.prefix_len, boundaries=boundaries)
        noisy = (node.t > 0).tolist()
        lo = search.prefix_len
        return [a for a in self.meta_actions if any(noisy[max(a.start, lo) : a.end])]

    def _state(self, node: SearchNode, search: _Search) -> PlanState:
        return PlanState(node.x, node.t, node.x0_hat, search.prefix_len)

    def _action_scores(
        self, node: SearchNode, actions: list[MetaAction], search: _Search
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(psi, r_fast)`` of ``actions`` at ``node``, each ``[A]`` float64 on the CPU."""
        state = self._state(node, search)

        def score(fn: ActionScoreFn | None, name: str) -> torch.Tensor:
            if fn is None:
                return torch.zeros(len(actions), dtype=torch.float64)
            value = torch.as_tensor(fn(state, actions)).detach().to("cpu", torch.float64).flatten()
            if value.shape != (len(actions),):
                raise ValueError(
                    f"{name} must return one score per meta-action ({len(actions)}), "
                    f"got {tuple(value.shape)}."
                )
            return value

        r_fast = score(search.fast_reward_fn, "fast_reward_fn")
        if search.likelihood_fn is not None:
            r_fast = r_fast + self.likelihood_weight * score(search.likelihood_fn, "likelihood_fn")
        return score(search.prior_fn, "prior_fn"), r_fast

    def _returns(self, x0_hat: torch.Tensor, search: _Search) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        out = search.reward_fn(x0_hat)
        ret, breakdown = out if isinstance(out, tuple) else (out, {})
        if isinstance(breakdown, TensorDictBase):
            breakdown = {
                key if isinstance(key, str) else ".".join(key): value
                for key, value in breakdown.items(include_nested=True, leaves_only=True)
            }
        ret = torch.as_tensor(ret).detach().to("cpu", torch.float64).flatten()
        if ret.shape != (x0_hat.shape[0],):
            raise ValueError(
                f"reward_fn must return one return per plan ({x0_hat.shape[0]}), got {tuple(ret.shape)}."
            )
        if torch.isnan(ret).any():
            logger.warning(
                "MCTDPlanner: reward_fn returned NaN for %d plan(s); they count as -inf.",
                int(torch.isnan(ret).sum()),
            )
        return torch.nan_to_num(ret, nan=-math.inf), breakdown

    def _expand(self, node: SearchNode, search: _Search) -> Planning[bool]:
        """Creates all children of ``node`` in one batched denoising call; False if none applies."""
        children = yield from self._children(node, search)
        if children is None:
            return False
        node.expand(**children)
        return True

    def _widen(self, node: SearchNode, search: _Search) -> Planning[None]:
        """Appends one more batch of children of the node's meta-actions (see ``widen``)."""
        children = yield from self._children(node, search)
        if children is not None:
            node.add_children(**children)

    def _children(self, node: SearchNode, search: _Search) -> Planning[dict | None]:
        """The keyword arguments of :meth:`SearchNode.expand` for ``node``'s children, or None."""
        actions = self._candidates(node, search)
        if not actions:
            return None
        psi, r_fast = self._action_scores(node, actions, search)
        if self.max_children is not None and len(actions) > self.max_children:
            order = torch.argsort(-torch.nan_to_num(r_fast, nan=-math.inf), stable=True)
            keep = torch.sort(order[: self.max_children]).values
            actions = [actions[i] for i in keep.tolist()]
            psi, r_fast = psi[keep], r_fast[keep]
        x, t = node.x, node.t
        if self.fresh_noise:
            x, t = self._fresh_noise(node, actions, search), t.expand(len(actions), -1)
        out = yield Denoise(self.denoiser, DenoiseRequest(
            x, t, search.context, actions, search.prefix_len, search.potential_fn, search.generator
        ))
        search.nfe += out.nfe
        search.plan_nfe += out.plan_nfe
        ret, breakdown = self._returns(out.x0_hat, search)
        terminal = ~(out.t[:, search.prefix_len :] > 0).any(-1).cpu()
        if self.max_depth is not None and node.depth + 1 >= self.max_depth:
            terminal = torch.ones_like(terminal)
        return dict(
            actions=actions,
            x=out.x,
            t=out.t,
            x0_hat=out.x0_hat,
            prior=torch.softmax(psi, dim=0),
            r_fast=r_fast,
            ret=ret,
            terminal=terminal,
            breakdown=breakdown,
        )

    def _fresh_noise(self, node: SearchNode, actions: list[MetaAction], search: _Search) -> torch.Tensor:
        """``node.x`` per child, its segment's top-level tokens re-drawn from ``N(0, I)``."""
        horizon = node.x.shape[-2]
        start = torch.tensor([a.start for a in actions], device=node.x.device)
        length = torch.tensor([a.length for a in actions], device=node.x.device)
        redraw = segment_mask(start, length, horizon, prefix_len=search.prefix_len)
        redraw = redraw & (node.t == self.denoiser.schedule.num_timesteps)
        noise = torch.randn(
            (len(actions), *node.x.shape), generator=search.generator, device=node.x.device, dtype=node.x.dtype
        )
        return torch.where(redraw.unsqueeze(-1), noise, node.x)

    def _simulate(self, root: SearchNode, search: _Search) -> Planning[None]:
        node, path = root, []
        while True:
            if self.widen and bool(node.terminal.all()) and bool((node.child_visits > 0).all()):
                yield from self._widen(node, search)
            index = node.select(c_puct=self.c_puct)
            path.append((node, index))
            if bool(node.terminal[index]):
                value, x0_hat = float(node.ret[index]), node.child_x0[index]
                break
            if int(node.child_visits[index]) == 0:
                value, x0_hat = yield from self._leaf_value(node, index, search)
                break
            child = node.child(index)
            if not child.expanded and not (yield from self._expand(child, search)):
                node.terminal[index] = True
                value, x0_hat = float(node.ret[index]), node.child_x0[index]
                break
            node = child
        if value > search.best_ret or search.best_x0_hat is None:
            search.best_ret, search.best_x0_hat = value, x0_hat
        for visited, index in path:
            visited.update(index, value, backup=self.backup)

    def _leaf_value(self, node: SearchNode, index: int, search: _Search) -> Planning[tuple[float, torch.Tensor]]:
        """Return of a first-visited child (after the optional rollout) and the plan it scored."""
        if self.rollout_depth == 0:
            return float(node.ret[index]), node.child_x0[index]
        rollout = node.child(index)
        for _ in range(self.rollout_depth):
            actions = self._candidates(rollout, search)
            if not actions:
                break
            _, r_fast = self._action_scores(rollout, actions, search)
            probs = rollout_probabilities(r_fast, temperature=self.rollout_temperature)
            choice = int(torch.multinomial(probs, 1, generator=search.choice_generator))
            out = yield Denoise(self.denoiser, DenoiseRequest(
                rollout.x, rollout.t, search.context, [actions[choice]], search.prefix_len, search.potential_fn,
                search.generator,
            ))
            search.nfe += out.nfe
            search.plan_nfe += out.plan_nfe
            rollout = SearchNode(out.x[0], out.t[0], out.x0_hat[0], depth=rollout.depth + 1)
        return float(self._returns(rollout.x0_hat.unsqueeze(0), search)[0][0]), rollout.x0_hat

    def _best_child(self, node: SearchNode) -> int:
        visits = node.child_visits.to(torch.float64)
        visited = node.child_visits > 0
        q = torch.where(visited, node.q, torch.full_like(node.q, -math.inf))
        # lexicographic arg-max: the primary key dominates, the secondary breaks ties
        primary, secondary = (visits, q) if self.select_by == "visits" else (q, visits)
        best = (primary == primary.max()).nonzero().flatten()
        return int(best[torch.argmax(secondary[best])])

    def _principal_variation(self, root: SearchNode) -> list[MetaAction]:
        path, node = [], root
        while node is not None and node.expanded and int(node.child_visits.sum()) > 0:
            index = self._best_child(node)
            path.append(node.actions[index])
            node = node.children.get(index)
        return path

    def _result(
        self, root: SearchNode, search: _Search, done: int, trace: bool, elapsed: float
    ) -> PlanOutput:
        index = self._best_child(root)
        action = root.actions[index]
        logger.debug(
            "MCTDPlanner: %d simulations, %d NFE, %.3fs; chose %s (N=%d, Q=%.4g, R=%.4g) of %d children.",
            done, search.nfe, elapsed, action, int(root.child_visits[index]), float(root.q[index]),
            float(root.ret[index]), len(root.actions),
        )
        return PlanOutput(
            x=root.child_x[index],
            t=root.child_t[index],
            x0_hat=root.child_x0[index],
            action=action,
            ret=float(root.ret[index]),
            value=float(root.q[index]),
            visits=int(root.child_visits[index]),
            best_ret=search.best_ret,
            best_x0_hat=search.best_x0_hat,
            path=self._principal_variation(root),
            nfe=search.nfe,
            num_simulations=done,
            trace=self._trace(root, index) if trace else None,
            plan_nfe=search.plan_nfe,
        )

    def _trace(self, root: SearchNode, chosen: int) -> list[dict]:
        puct = root.puct(c_puct=self.c_puct)
        entries = []
        for i, action in enumerate(root.actions):
            entries.append(
                {
                    **action.as_dict(),
                    "chosen": i == chosen,
                    "visits": int(root.child_visits[i]),
                    "q": float(root.q[i]),
                    "prior": float(root.prior[i]),
                    "r_fast": float(root.r_fast[i]),
                    "return": float(root.ret[i]),
                    "puct": float(puct[i]),
                    "breakdown": {name: v[i].tolist() for name, v in root.breakdown.items()},
                }
            )
        return entries

    def _fallback(self, root: SearchNode, search: _Search, trace: bool) -> Planning[PlanOutput]:
        logger.warning(
            "MCTDPlanner: no meta-action applies to the current plan (no noisy token after the "
            "executed prefix, or none the meta-action set covers); falling back to the current plan."
        )
        x0_hat = root.x0_hat if root.x0_hat is not None else (yield from self._predict(root.x, root.t, search))
        ret = float(self._returns(x0_hat.unsqueeze(0), search)[0][0])
        return PlanOutput(
            x=root.x,
            t=root.t,
            x0_hat=x0_hat,
            action=None,
            ret=ret,
            value=ret,
            visits=0,
            best_ret=ret,
            best_x0_hat=x0_hat,
            nfe=search.nfe,
            num_simulations=0,
            fallback=True,
            trace=[] if trace else None,
            plan_nfe=search.plan_nfe,
        )


def _check_budget(num_simulations: int) -> None:
    if num_simulations < 1:
        raise ValueError(f"num_simulations (the search budget) must be >= 1, got {num_simulations}.")


def _choice_generator(generator: torch.Generator | None) -> torch.Generator | None:
    """A CPU generator for the tree's discrete choices, seeded from ``generator``."""
    if generator is None:
        return None
    seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device))
    return torch.Generator().manual_seed(seed)
