"""How one env's plan window is re-planned: the policy's planners.

Every strategy takes the window at a replan (token 0 = the current step) and returns it with the
first ``n_exec`` tokens (those the policy executes next) clean:

- :class:`FullSequenceReplanner` (``"diffusion_policy"``): a fresh window, DDIM over all tokens
  from ``T`` to 0 at its sampler's ``eta``; no search, no guidance;
- :class:`StageReplanner` (``"df"``): Diffusion-Forcing partial denoising, one segment at a time
  from the first noisy token to the next predicted stage boundary; greedy, one candidate,
  optional guidance;
- :class:`SearchReplanner` (``"mctd"``, with a scorer or without one): MCTD decisions (each commits
  the best root child of one search) until the executed tokens are clean;
- :class:`BestOfNReplanner` (``"best_of_n"``, ``"random_of_n"``): the baselines a search must beat at
  equal compute: ``N`` fresh Diffusion Policy samples, ranked by the return (or one picked at random).

Each is a planning coroutine (:meth:`replan_steps`, see :mod:`~forge_tree.modules.planning.lockstep`):
:meth:`replan` plans one env, :meth:`replan_batch` several, every denoising step of all of them (and
of all their candidates) in one network call, each env with its own generator, so that an env's
plan is the one it gets alone.
"""
from __future__ import annotations

import logging
import math
from typing import Callable, NamedTuple, Sequence

import torch
from torch import nn

from forge_tree.modules.planning.lockstep import Denoise, Planning, Predict, run_lockstep, run_one
from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaAction, next_boundary, plan_frontier
from forge_tree.modules.planning.objectives import PlanObjectives
from forge_tree.modules.planning.plan_window import PlanWindow
from forge_tree.modules.planning.partial_denoise import DenoiseRequest, PartialDenoise

__all__ = [
    "BestOfNReplanner",
    "FullSequenceReplanner",
    "ReplanProblem",
    "ReplanResult",
    "SearchReplanner",
    "StageReplanner",
    "predict_clean",
]

logger = logging.getLogger(__name__)

BoundaryFn = Callable[[torch.Tensor], Sequence[int]]


class ReplanResult(NamedTuple):
    """Outcome of one replan of one env.

    Attributes:
        window (PlanWindow): the new window, first ``n_exec`` tokens clean, ``pointer == 0``.
        nfe (int): network evaluations spent (each may batch many candidates).
        decisions (int): segment edits committed.
        fallback (bool): the planner found no candidate and the current plan was kept.
        trace (list of dict): one entry per decision (filled when asked for).
        plan_nfe (int): network evaluations counted per plan: a batched call on ``B`` plans counts
            ``B`` (the compute that best-of-N is matched on).

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import PlanWindow
        >>> from forge_tree.modules.planning.replanners import ReplanResult
        >>> window = PlanWindow(torch.zeros(8, 8), torch.zeros(8, dtype=torch.long))
        >>> ReplanResult(window, nfe=4, decisions=1, fallback=False, trace=[]).nfe
        4
    """

    window: PlanWindow
    nfe: int
    decisions: int
    fallback: bool
    trace: list[dict]
    plan_nfe: int = 0


class ReplanProblem(NamedTuple):
    """One env's share of :meth:`replan_batch`: the arguments :meth:`replan` takes for it.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import ReplanProblem
        >>> ReplanProblem(fresh_window(16, 8, 1000), torch.zeros(4)).generator is None
        True
    """

    window: PlanWindow
    context: torch.Tensor
    objectives: PlanObjectives | None = None
    boundaries_fn: BoundaryFn | None = None
    generator: torch.Generator | None = None


def predict_clean(denoiser: PartialDenoise, window: PlanWindow, context: torch.Tensor) -> torch.Tensor:
    """One network evaluation: the window's clean prediction ``[L, D]`` (clean tokens kept)."""
    return denoiser.predict_batch([(window.x, window.t, context)])[0]


class _Replanner(nn.Module):
    """What every replanner shares: :meth:`replan` and :meth:`replan_batch` over its :meth:`replan_steps`."""

    def replan_steps(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> Planning[ReplanResult]:
        """The replan as a planning coroutine (:mod:`~forge_tree.modules.planning.lockstep`); every
        replanner defines it."""
        raise NotImplementedError(f"{type(self).__name__} defines no replan_steps")

    def replan(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> ReplanResult:
        """Plans one env's window until its first ``n_exec`` tokens are clean."""
        return run_one(self.replan_steps(
            window, context, objectives, boundaries_fn, n_exec=n_exec, generator=generator, trace=trace
        ))

    def replan_batch(
        self, problems: Sequence[ReplanProblem], *, n_exec: int, trace: bool = False
    ) -> list[ReplanResult]:
        """Plans several envs' windows side by side: one network call per denoising step for all.

        Each problem's result is the one :meth:`replan` gives it alone with its generator.
        """
        return run_lockstep([
            self.replan_steps(p.window, p.context, p.objectives, p.boundaries_fn, n_exec=n_exec,
                              generator=p.generator, trace=trace)
            for p in problems
        ])


class FullSequenceReplanner(_Replanner):
    """Diffusion Policy: every replan samples a fresh window with DDIM from ``T`` to 0.

    Spends ``ceil(num_inference_steps / stride)`` network evaluations per replan. With the
    denoiser's ``eta == 0`` (the usual baseline) the sample is a deterministic function of the
    initial noise; ``eta > 0`` draws fresh noise at every step, as DF and MCTD's sampler does.

    Args:
        denoiser (PartialDenoise): the sampler (any ``eta``).

    Keyword Args:
        stride (int, optional): jump on the denoising grid. Defaults to ``1``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import FullSequenceReplanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), num_inference_steps=8, eta=0.0)
        >>> out = FullSequenceReplanner(denoiser).replan(fresh_window(16, 8, 1000), torch.zeros(1), n_exec=4)
        >>> out.nfe, out.window.committed_clean(16)
        (8, True)
    """

    warm_start = False
    uses_scene = False

    def __init__(self, denoiser: PartialDenoise, *, stride: int = 1) -> None:
        super().__init__()
        self.denoiser = denoiser
        self.stride = int(stride)

    def replan_steps(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> Planning[ReplanResult]:
        action = MetaAction(0, window.horizon, self.stride)
        out = yield Denoise(self.denoiser, DenoiseRequest(window.x, window.t, context, [action], generator=generator))
        planned = PlanWindow(out.x[0], out.t[0], out.x0_hat[0])
        entries = [{**action.as_dict(), "nfe": out.nfe}] if trace else []
        return ReplanResult(planned, out.nfe, 1, False, entries, out.plan_nfe)


class BestOfNReplanner(_Replanner):
    """Best-of-N (or random-of-N): ``N`` fresh Diffusion Policy samples of a window, one of them kept.

    The baseline any search must beat at equal compute: every replan samples ``candidates`` fresh
    windows with DDIM from ``T`` to 0 (:class:`FullSequenceReplanner`'s sampler: no guidance, no
    search), all ``N`` in one network call per denoising step, and keeps

    - ``select="best"``: the one of the highest return (``objectives.reward_fn``, the policy's ranker or
      scorer; ties to the first), or
    - ``select="random"``: one drawn uniformly with the env's generator (the return is not read), the
      control that spends the same compute and gains nothing from it.

    Candidate 0 is the window it is given (the policy's fresh ``N(0, I)`` window), the other ``N - 1``
    are drawn from ``generator`` after it, so ``N = 1`` is the Diffusion Policy's sample under the
    same generator. A replan spends ``ceil(num_inference_steps / stride)`` batched network calls and
    ``N`` times as many plan evaluations (``plan_nfe``).

    Args:
        denoiser (PartialDenoise): the sampler (any ``eta``).

    Keyword Args:
        candidates (int): ``N >= 1``.
        stride (int, optional): jump on the denoising grid. Defaults to ``1``.
        select (str, optional): ``"best"`` or ``"random"``. Defaults to ``"best"``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.objectives import PlanObjectives
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import BestOfNReplanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), num_inference_steps=8)
        >>> best = BestOfNReplanner(denoiser, candidates=4, stride=2)
        >>> lowest_first_token = PlanObjectives(reward_fn=lambda x0: -x0[:, 0, 0])
        >>> out = best.replan(fresh_window(16, 8, 1000), torch.zeros(1), lowest_first_token, n_exec=8,
        ...                   generator=torch.Generator().manual_seed(0), trace=True)
        >>> out.nfe, out.plan_nfe, out.trace[0]["chosen"] == max(range(4), key=lambda i: out.trace[0]["returns"][i])
        (4, 16, True)
    """

    warm_start = False
    SELECT = ("best", "random")

    def __init__(self, denoiser: PartialDenoise, *, candidates: int, stride: int = 1, select: str = "best") -> None:
        if int(candidates) < 1:
            raise ValueError(f"candidates (N) must be >= 1, got {candidates}.")
        if select not in self.SELECT:
            raise ValueError(f"select must be one of {list(self.SELECT)}, got {select!r}.")
        MetaAction(0, 1, stride)  # validates the stride
        super().__init__()
        self.denoiser = denoiser
        self.candidates = int(candidates)
        self.stride = int(stride)
        self.select = select

    @property
    def uses_scene(self) -> bool:
        """Best-of-N ranks by the scene graph's return; random-of-N reads no scene."""
        return self.select == "best"

    def extra_repr(self) -> str:
        return f"candidates={self.candidates}, stride={self.stride}, select={self.select!r}"

    def replan_steps(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> Planning[ReplanResult]:
        if self.select == "best" and (objectives is None or objectives.reward_fn is None):
            raise ValueError("BestOfNReplanner(select='best') ranks by a return: give objectives with a reward_fn.")
        n, x = self.candidates, window.x.unsqueeze(0)
        if n > 1:
            more = torch.randn((n - 1, *window.x.shape), generator=generator, device=x.device, dtype=x.dtype)
            x = torch.cat([x, more])
        t = window.t.expand(n, -1)
        action = MetaAction(0, window.horizon, self.stride)
        out = yield Denoise(self.denoiser, DenoiseRequest(x, t, context, [action] * n, generator=generator))
        returns = None
        if self.select == "best":
            returns = torch.as_tensor(_return_only(objectives.reward_fn(out.x0_hat))).detach().to("cpu", torch.float64)
            returns = torch.nan_to_num(returns.flatten(), nan=-math.inf)
            if returns.shape != (n,):
                raise ValueError(f"reward_fn must return one return per plan ({n}), got {tuple(returns.shape)}.")
            chosen = int(torch.argmax(returns))
        else:
            chosen = int(torch.randint(n, (1,), generator=generator, device=x.device)) if n > 1 else 0
        planned = PlanWindow(out.x[chosen], out.t[chosen], out.x0_hat[chosen])
        entries = []
        if trace:
            entries.append({
                **action.as_dict(), "nfe": out.nfe, "candidates": n, "select": self.select, "chosen": chosen,
                "returns": None if returns is None else returns.tolist(),
            })
        return ReplanResult(planned, out.nfe, 1, False, entries, out.plan_nfe)


def _return_only(value):
    """``R`` of a reward function that may also give a breakdown, ``(R, terms)``."""
    return value[0] if isinstance(value, tuple) else value


class StageReplanner(_Replanner):
    """Diffusion Forcing without search: denoise segment by segment along predicted stage boundaries.

    Each decision denoises ``[f, b + 1)`` from its levels to 0, ``f`` the first noisy token and
    ``b`` the next predicted stage boundary (see
    :func:`~forge_tree.modules.planning.plan_window.predicted_boundaries`) of the latest clean prediction,
    the length clipped to ``segment_lengths``; decisions repeat until the first ``n_exec`` tokens
    are clean.

    With ``boundary_level``, a coarse pass first brings every noisy token above that level down to
    it (one meta-action over the rest of the window, ``to_level=boundary_level``), and the
    boundaries are read from that pass's clean estimate; the segments then go from there to 0
    while the tokens after them wait at ``boundary_level``. An eps-predicting head's clean estimate
    at ``T`` is the input minus the predicted noise, divided by ``sqrt(abar_T)`` (4.9e-5 for the
    cosine schedule at ``T = 1000``) and clipped: its gripper is the network's residual amplified
    some 2e4 times, so boundaries read there are noise; at a middle level it is the head's plan. A stage-aligned head trained with ``noisy_future`` saw
    exactly these levels: its current stage below the stages after it.

    Args:
        denoiser (PartialDenoise): the segment operator.

    Keyword Args:
        stride (int, optional): jump on the denoising grid. Defaults to ``2``.
        guidance (float, optional): guidance weight on the potential (needs one). Defaults to ``0.0``.
        temperature (float, optional): scale of the sampler's stochastic term. Defaults to ``1.0``.
        segment_lengths (tuple of int, optional): ``(min, max)`` segment length. Defaults to ``(8, 16)``.
        boundary_level (int, optional): the level of the coarse pass whose clean estimate gives the
            boundaries; ``None``: no coarse pass, boundaries from the clean prediction at the
            window's own levels. Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import StageReplanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), num_inference_steps=8)
        >>> replanner = StageReplanner(denoiser, stride=2, segment_lengths=(4, 4))
        >>> out = replanner.replan(fresh_window(16, 8, 1000), torch.zeros(1), boundaries_fn=lambda x0: [], n_exec=8)
        >>> out.decisions, out.nfe, out.window.t.tolist()[:9]  # 1 prediction + 2 segments x 4 steps
        (2, 9, [0, 0, 0, 0, 0, 0, 0, 0, 1000])
        >>> coarse = StageReplanner(denoiser, stride=1, segment_lengths=(4, 16), boundary_level=500)
        >>> out = coarse.replan(fresh_window(16, 8, 1000), torch.zeros(1), boundaries_fn=lambda x0: [5], n_exec=8)
        >>> out.decisions, out.nfe, out.window.t.tolist()  # 4 steps to 500, 4 on [0, 6), 4 on [6, 16)
        (2, 12, [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    """

    warm_start = True

    def __init__(
        self,
        denoiser: PartialDenoise,
        *,
        stride: int = 2,
        guidance: float = 0.0,
        temperature: float = 1.0,
        segment_lengths: tuple[int, int] = (8, 16),
        boundary_level: int | None = None,
    ) -> None:
        low, high = (int(v) for v in segment_lengths)
        if not 1 <= low <= high:
            raise ValueError(f"segment_lengths must be (min, max) with 1 <= min <= max, got {segment_lengths}.")
        MetaAction(0, low, stride, guidance, temperature)  # validates the values
        num_timesteps = denoiser.schedule.num_timesteps
        if boundary_level is not None and not 1 <= int(boundary_level) < num_timesteps:
            raise ValueError(
                f"boundary_level must lie in [1, {num_timesteps - 1}] (a level strictly between clean and T) "
                f"or be None, got {boundary_level}."
            )
        super().__init__()
        self.denoiser = denoiser
        self.stride = int(stride)
        self.guidance = float(guidance)
        self.temperature = float(temperature)
        self.segment_lengths = (low, high)
        self.boundary_level = None if boundary_level is None else int(boundary_level)

    @property
    def uses_scene(self) -> bool:
        return self.guidance != 0

    def coarse_pass(self, window: PlanWindow) -> MetaAction | None:
        """The meta-action that brings the window's noisy tokens down to ``boundary_level``; ``None``
        when there is no such level or no token above it."""
        if self.boundary_level is None:
            return None
        above = (window.t > self.boundary_level).nonzero()
        if above.numel() == 0:
            return None
        start = int(above[0])
        return MetaAction(
            start, window.horizon - start, self.stride, self.guidance, self.temperature, to_level=self.boundary_level
        )

    def segment(self, window: PlanWindow, boundaries: Sequence[int]) -> MetaAction | None:
        """The next segment edit of ``window``; ``None`` when every token is clean."""
        frontier = plan_frontier(window.t, 0)
        if frontier is None:
            return None
        low, high = self.segment_lengths
        end = next_boundary(boundaries, frontier, window.horizon) + 1
        length = min(max(end - frontier, low), high)
        return MetaAction(frontier, length, self.stride, self.guidance, self.temperature)

    def replan_steps(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> Planning[ReplanResult]:
        potential_fn = objectives.potential_fn if objectives is not None and self.guidance != 0 else None
        if self.guidance != 0 and potential_fn is None:
            raise ValueError("StageReplanner: guidance != 0 needs objectives with a potential_fn.")
        nfe, plan_nfe, decisions, entries = 0, 0, 0, []
        while not window.committed_clean(n_exec):
            coarse = self.coarse_pass(window)
            if coarse is not None:
                out = yield Denoise(self.denoiser, DenoiseRequest(
                    window.x, window.t, context, [coarse], potential_fn=potential_fn, generator=generator
                ))
                window = PlanWindow(out.x[0], out.t[0], out.x0_hat[0])
                nfe, plan_nfe = nfe + out.nfe, plan_nfe + out.plan_nfe
            elif window.x0_hat is None:
                x0_hat = yield Predict(self.denoiser, window.x, window.t, context)
                window = PlanWindow(window.x, window.t, x0_hat)
                nfe, plan_nfe = nfe + 1, plan_nfe + 1
            boundaries = list(boundaries_fn(window.x0_hat)) if boundaries_fn is not None else []
            action = self.segment(window, boundaries)
            out = yield Denoise(self.denoiser, DenoiseRequest(
                window.x, window.t, context, [action], potential_fn=potential_fn, generator=generator
            ))
            window = PlanWindow(out.x[0], out.t[0], out.x0_hat[0])
            nfe, plan_nfe = nfe + out.nfe, plan_nfe + out.plan_nfe
            decisions += 1
            if trace:
                entries.append({**action.as_dict(), "boundaries": boundaries, "nfe": out.nfe})
        return ReplanResult(window, nfe, decisions, False, entries, plan_nfe)


class SearchReplanner(_Replanner):
    """MCTD decisions until the executed tokens are clean.

    A decision is one :meth:`MCTDPlanner.plan` search from the current window; its best root child
    becomes the window. When the planner finds no candidate (it then logs a warning and returns the
    current plan), or after ``max_decisions``, the plan is kept and the executed tokens still
    noisy are finished by the greedy ``completion`` strategy.

    Args:
        planner (MCTDPlanner): the search.
        completion (StageReplanner): finishes what the search leaves noisy in the executed tokens.

    Keyword Args:
        max_decisions (int, optional): searches per replan. Defaults to ``None`` (no cap).
        uses_scene (bool, optional): whether the objectives come from a scene graph. Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from forge_tree.modules.planning.mctd import MCTDPlanner
        >>> from forge_tree.modules.planning.meta_actions import MetaAction
        >>> from forge_tree.modules.planning.objectives import smoothness_objectives
        >>> from forge_tree.modules.planning.plan_window import fresh_window
        >>> from forge_tree.modules.planning.replanners import SearchReplanner, StageReplanner
        >>> from forge_tree.modules.planning.partial_denoise import PartialDenoise
        >>> denoiser = PartialDenoise(lambda x, t, c: torch.zeros_like(x), num_inference_steps=8)
        >>> planner = MCTDPlanner(denoiser, meta_actions=[MetaAction(0, 8, 4)], num_simulations=2)
        >>> replanner = SearchReplanner(planner, StageReplanner(denoiser), uses_scene=False)
        >>> out = replanner.replan(fresh_window(16, 8, 1000), torch.zeros(1), smoothness_objectives(lambda z: z),
        ...     n_exec=8)
        >>> out.decisions, out.fallback, out.window.committed_clean(8)
        (1, False, True)
    """

    warm_start = True

    def __init__(
        self,
        planner: MCTDPlanner,
        completion: StageReplanner,
        *,
        max_decisions: int | None = None,
        uses_scene: bool = True,
    ) -> None:
        if max_decisions is not None and max_decisions < 1:
            raise ValueError(f"max_decisions must be >= 1, got {max_decisions}.")
        super().__init__()
        self.planner = planner
        self.completion = completion
        self.max_decisions = max_decisions
        self.uses_scene = uses_scene

    def replan_steps(
        self,
        window: PlanWindow,
        context: torch.Tensor,
        objectives: PlanObjectives | None = None,
        boundaries_fn: BoundaryFn | None = None,
        *,
        n_exec: int,
        generator: torch.Generator | None = None,
        trace: bool = False,
    ) -> Planning[ReplanResult]:
        if objectives is None:
            raise ValueError("SearchReplanner needs objectives (at least a reward_fn).")
        boundaries = (lambda state: list(boundaries_fn(state.x0_hat))) if boundaries_fn is not None else None
        nfe, plan_nfe, decisions, fallback, entries = 0, 0, 0, False, []
        while not window.committed_clean(n_exec):
            if self.max_decisions is not None and decisions >= self.max_decisions:
                break
            out = yield from self.planner.plan_steps(
                window.x,
                window.t,
                context,
                reward_fn=objectives.reward_fn,
                boundaries=boundaries,
                fast_reward_fn=objectives.fast_reward_fn,
                prior_fn=objectives.prior_fn,
                potential_fn=objectives.potential_fn,
                x0_hat=window.x0_hat,
                generator=generator,
                trace=trace,
            )
            nfe, plan_nfe = nfe + out.nfe, plan_nfe + out.plan_nfe
            if out.fallback:
                fallback = True
                window = PlanWindow(window.x, window.t, out.x0_hat)
                break
            window = PlanWindow(out.x, out.t, out.x0_hat)
            decisions += 1
            if trace:
                entries.append(
                    {"action": out.action.as_dict(), "return": out.ret, "nfe": out.nfe,
                     "simulations": out.num_simulations, "children": out.trace}
                )
        if not window.committed_clean(n_exec):
            if fallback:
                logger.warning(
                    "SearchReplanner: the planner found no candidate; keeping the current plan and "
                    "finishing its executed tokens greedily."
                )
            else:
                logger.debug("SearchReplanner: %d decisions (the cap); finishing executed tokens greedily.", decisions)
            done = yield from self.completion.replan_steps(
                window, context, objectives, boundaries_fn, n_exec=n_exec, generator=generator, trace=trace
            )
            window, nfe, plan_nfe = done.window, nfe + done.nfe, plan_nfe + done.plan_nfe
            decisions += done.decisions
            entries += [{"completion": entry} for entry in done.trace]
        return ReplanResult(window, nfe, decisions, fallback, entries, plan_nfe)
