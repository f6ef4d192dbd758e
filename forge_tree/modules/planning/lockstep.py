"""Planners as coroutines, so that many envs' planners share each network call.

A planner written as a generator yields what it needs of the network (a :class:`Denoise` or a
:class:`Predict` request) and receives the answer; :func:`run_one` answers one such planner,
:func:`run_lockstep` several side by side: each round, the pending requests to one denoiser go to it
in one batched call (:meth:`~forge_tree.modules.planning.partial_denoise.PartialDenoise.denoise_batch`
for segment edits, :meth:`~forge_tree.modules.planning.partial_denoise.PartialDenoise.predict_batch`
for clean predictions). Every request keeps its own generator and potential, so a planner's result
is the one it gets alone (up to the last bits of a head that is not batch-invariant).
"""
from __future__ import annotations

from typing import Any, Generator, NamedTuple, Sequence, TypeVar

import torch

from forge_tree.modules.planning.partial_denoise import DenoiseRequest, PartialDenoise

__all__ = ["Denoise", "Planning", "Predict", "run_lockstep", "run_one"]

Result = TypeVar("Result")


class Denoise(NamedTuple):
    """A request for one segment-edit batch: answered by its
    :class:`~forge_tree.modules.planning.partial_denoise.PartialDenoiseOutput`."""

    denoiser: PartialDenoise
    request: DenoiseRequest


class Predict(NamedTuple):
    """A request for the clean prediction ``[L, D]`` of one plan ``(x [L, D], t [L])`` (one network row)."""

    denoiser: PartialDenoise
    x: torch.Tensor
    t: torch.Tensor
    context: torch.Tensor


Planning = Generator["Denoise | Predict", Any, Result]
"""A planning coroutine: yields requests, receives their answers, returns its result."""


def _answer(kind: type, denoiser: PartialDenoise, requests: Sequence[Any]) -> list[Any]:
    if kind is Denoise:
        return denoiser.denoise_batch([r.request for r in requests])
    return denoiser.predict_batch([(r.x, r.t, r.context) for r in requests])


def run_one(planning: Planning[Result]) -> Result:
    """Drives one planning coroutine to its result, each request answered alone."""
    return run_lockstep([planning])[0]


@torch.no_grad()
def run_lockstep(plannings: Sequence[Planning[Result]]) -> list[Result]:
    """Drives planning coroutines side by side; returns their results in order.

    Each round collects every coroutine's pending request and answers those of one kind and one
    denoiser in one batched call, then resumes each coroutine with its answer.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.lockstep import Denoise, run_lockstep
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.partial_denoise import DenoiseRequest, PartialDenoise
        >>> rows = []
        >>> denoiser = PartialDenoise(lambda x, t, c: rows.append(len(x)) or torch.zeros_like(x))
        >>> def plan(seed):
        ...     x = torch.randn(16, 8, generator=torch.Generator().manual_seed(seed))
        ...     out = yield Denoise(denoiser, DenoiseRequest(x, torch.full((16,), 1000), torch.zeros(1),
        ...                                                  [MetaAction(0, 16, 8)]))
        ...     return out.nfe
        >>> run_lockstep([plan(0), plan(1), plan(2)]), rows  # 4 calls, each on the 3 envs' plans
        ([4, 4, 4], [3, 3, 3, 3])
    """
    results: list[Any] = [None] * len(plannings)
    pending: dict[int, Any] = {}

    def advance(i: int, answer: Any) -> None:
        try:
            pending[i] = plannings[i].send(answer)
        except StopIteration as stop:
            pending.pop(i, None)
            results[i] = stop.value

    for i in range(len(plannings)):
        advance(i, None)
    while pending:
        rounds: dict[tuple[type, int], list[int]] = {}
        for i, request in pending.items():
            if not isinstance(request, (Denoise, Predict)):
                raise TypeError(f"a planning coroutine yielded {type(request).__name__}; expected Denoise or Predict.")
            rounds.setdefault((type(request), id(request.denoiser)), []).append(i)
        for (kind, _), ids in rounds.items():
            requests = [pending[i] for i in ids]
            for i, answer in zip(ids, _answer(kind, requests[0].denoiser, requests)):
                advance(i, answer)
    return results

