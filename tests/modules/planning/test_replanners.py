"""The replanners as planning coroutines: best-of-N / random-of-N, and many envs planned in one batch."""
from __future__ import annotations

import math

import pytest
import torch

from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.planning.lockstep import run_lockstep
from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionSpace
from forge_tree.modules.planning.objectives import PlanObjectives, smoothness_objectives
from forge_tree.modules.planning.partial_denoise import DenoiseRequest, PartialDenoise
from forge_tree.modules.planning.plan_window import PlanWindow, fresh_window, shift_window
from forge_tree.modules.planning.replanners import (
    BestOfNReplanner,
    FullSequenceReplanner,
    ReplanProblem,
    SearchReplanner,
    StageReplanner,
)

L, D, C, STEPS = 16, 8, 3, 8


class RowwiseEps:
    """An eps-model whose every output row depends on its own input row only (bit-for-bit batch-invariant),
    counting its calls and the rows they evaluated."""

    def __init__(self) -> None:
        self.calls, self.rows = 0, 0

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        self.rows += x_t.shape[0]
        level = t.to(x_t.dtype).unsqueeze(-1) / 1000
        return torch.tanh(0.7 * x_t - 0.3 * level + context.mean(-1).view(-1, 1, 1))


def _denoiser(eps=None, **options) -> PartialDenoise:
    return PartialDenoise(eps or RowwiseEps(), CosineSchedule(), num_inference_steps=STEPS, **options)


def _window(seed: int, prefix: int = 0) -> PlanWindow:
    window = fresh_window(L, D, 1000, generator=torch.Generator().manual_seed(seed))
    window.t[:prefix] = 0
    return window


def _context(seed: int) -> torch.Tensor:
    return torch.randn(C, generator=torch.Generator().manual_seed(100 + seed))


def _rng(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _first_joint(x0_hat: torch.Tensor) -> torch.Tensor:
    """A hand-built return: the first token's first entry, higher is better."""
    return x0_hat[:, 0, 0]


def _assert_same(a, b) -> None:
    assert torch.equal(a.window.x, b.window.x) and torch.equal(a.window.t, b.window.t)
    assert torch.equal(a.window.x0_hat, b.window.x0_hat)
    assert (a.nfe, a.plan_nfe, a.decisions, a.fallback) == (b.nfe, b.plan_nfe, b.decisions, b.fallback)


# ------------------------------------------------------------------------------------ best-of-N
@pytest.mark.parametrize("select", BestOfNReplanner.SELECT)
def test_one_candidate_is_the_diffusion_policy_s_sample(select):
    denoiser = _denoiser()
    objectives = PlanObjectives(reward_fn=_first_joint)
    dp = FullSequenceReplanner(denoiser, stride=2).replan(_window(0), _context(0), n_exec=4, generator=_rng(1))
    one = BestOfNReplanner(denoiser, candidates=1, stride=2, select=select).replan(
        _window(0), _context(0), objectives, n_exec=4, generator=_rng(1)
    )
    _assert_same(one, dp)


def test_best_of_n_keeps_the_argmax_of_the_return():
    seen = []

    def reward_fn(x0_hat):
        seen.append(x0_hat)
        return _first_joint(x0_hat)

    best = BestOfNReplanner(_denoiser(), candidates=6, stride=2)
    out = best.replan(_window(0), _context(0), PlanObjectives(reward_fn=reward_fn), n_exec=4, generator=_rng(1),
                      trace=True)
    (candidates,) = seen  # one batched call ranks all six
    assert candidates.shape == (6, L, D)
    returns = candidates[:, 0, 0]
    chosen = int(returns.argmax())
    assert out.trace[0]["chosen"] == chosen and out.trace[0]["returns"] == pytest.approx(returns.tolist())
    assert torch.equal(out.window.x0_hat, candidates[chosen]) and out.window.committed_clean(L)
    assert len(set(returns.tolist())) == 6  # six different samples, not one six times


def test_best_of_n_ties_go_to_candidate_zero_the_given_window():
    seen = []

    def tie(x0_hat):
        seen.append(x0_hat)
        return torch.zeros(x0_hat.shape[0])

    window = _window(0)
    out = BestOfNReplanner(_denoiser(), candidates=4, stride=2).replan(
        window, _context(0), PlanObjectives(reward_fn=tie), n_exec=4, generator=_rng(1), trace=True
    )
    assert out.trace[0]["chosen"] == 0 and torch.equal(out.window.x0_hat, seen[0][0])


def test_random_of_n_is_uniform_over_the_candidates_and_reproducible_per_seed():
    replanner = BestOfNReplanner(_denoiser(lambda x, t, c: torch.zeros_like(x)), candidates=4, stride=STEPS,
                                 select="random")
    assert not replanner.uses_scene

    def choices(seed: int, n: int) -> list[int]:
        generator = _rng(seed)
        return [
            replanner.replan(_window(0), _context(0), n_exec=4, generator=generator, trace=True).trace[0]["chosen"]
            for _ in range(n)
        ]

    drawn = choices(0, 800)
    counts = [drawn.count(i) for i in range(4)]
    # 800 draws of p = 1/4: mean 200, sd 12.2; 4 sd either side
    assert all(150 <= c <= 250 for c in counts), counts
    chi2 = sum((c - 200) ** 2 / 200 for c in counts)
    assert chi2 < 16.3  # the 99.9% quantile of chi-square with 3 degrees of freedom
    assert choices(0, 50) == drawn[:50] and choices(1, 50) != drawn[:50]


def test_best_of_n_nfe_counts_batched_calls_and_plan_evaluations():
    eps = RowwiseEps()
    out = BestOfNReplanner(_denoiser(eps), candidates=5, stride=3).replan(
        _window(0), _context(0), PlanObjectives(reward_fn=_first_joint), n_exec=4, generator=_rng(0)
    )
    assert out.nfe == eps.calls == math.ceil(STEPS / 3) and out.plan_nfe == eps.rows == 5 * out.nfe


def test_best_of_n_is_validated():
    with pytest.raises(ValueError, match="candidates"):
        BestOfNReplanner(_denoiser(), candidates=0)
    with pytest.raises(ValueError, match="select"):
        BestOfNReplanner(_denoiser(), candidates=2, select="worst")
    with pytest.raises(ValueError, match="reward_fn"):
        BestOfNReplanner(_denoiser(), candidates=2).replan(_window(0), _context(0), n_exec=4)


# ------------------------------------------------------------------------------ stage segments
def test_boundary_level_reads_the_boundaries_from_the_coarse_pass_and_leaves_the_tail_there():
    """A coarse pass 1000 -> 500 (4 of the 8 grid points), then two 4-token segments 500 -> 0 (4 steps
    each); the tokens after the executed 8 wait at 500, and the boundaries came from the pass's estimate."""
    eps = RowwiseEps()
    denoiser = _denoiser(eps)
    window, context = _window(0), _context(0)
    seen = []

    def boundaries(x0_hat: torch.Tensor) -> list[int]:
        seen.append(x0_hat.clone())
        return [5]

    replanner = StageReplanner(denoiser, stride=1, segment_lengths=(4, 4), boundary_level=500)
    out = replanner.replan(window, context, boundaries_fn=boundaries, n_exec=8, generator=_rng(0), trace=True)
    coarse = denoiser(window.x, window.t, context, [MetaAction(0, L, 1, to_level=500)], generator=_rng(0))
    assert torch.equal(seen[0], coarse.x0_hat[0])
    assert out.window.t.tolist() == [0] * 8 + [500] * 8
    assert (out.nfe, out.decisions) == (4 + 4 + 4, 2)
    assert [(e["start"], e["length"], e["to_level"]) for e in out.trace] == [(0, 4, 0), (4, 4, 0)]
    # warm-started after 8 executed tokens: the carried tokens wait at 500, so the coarse pass takes only
    # the 8 fresh ones (from token 8 on), then the two segments
    shifted = shift_window(out.window, 8, CosineSchedule(), level=0, generator=_rng(1))
    again = replanner.replan(shifted, context, boundaries_fn=boundaries, n_exec=8, generator=_rng(2), trace=True)
    assert (again.nfe, again.decisions) == (12, 2)
    assert again.window.t.tolist() == [0] * 8 + [500] * 8


def test_without_boundary_level_the_boundaries_come_from_the_prediction_at_the_window_s_levels():
    eps = RowwiseEps()
    denoiser = _denoiser(eps)
    window, context = _window(0), _context(0)
    seen = []
    out = StageReplanner(denoiser, stride=1, segment_lengths=(4, 4)).replan(
        window, context, boundaries_fn=lambda x0: seen.append(x0.clone()) or [5], n_exec=8, generator=_rng(0)
    )
    assert torch.equal(seen[0], denoiser.predict_batch([(window.x, window.t, context)])[0])
    assert out.window.t.tolist() == [0] * 8 + [1000] * 8 and out.nfe == 1 + 8 + 8


@pytest.mark.parametrize("level", [0, 1000, -3])
def test_a_boundary_level_outside_the_open_range_is_refused(level):
    with pytest.raises(ValueError, match=r"boundary_level must lie in \[1, 999\]"):
        StageReplanner(_denoiser(), boundary_level=level)


# ------------------------------------------------------------------------- many envs, one batch
def _potential(x0_hat: torch.Tensor) -> torch.Tensor:
    return (x0_hat - 0.5).square().sum((-1, -2))


def _objectives() -> PlanObjectives:
    reward = smoothness_objectives(lambda z: z).reward_fn
    return PlanObjectives(reward_fn=reward, potential_fn=_potential)


def _replanners(eps) -> dict[str, object]:
    guided = _denoiser(eps, refine_steps=2, refine_rate=0.05, refine_mode="normalized")
    grid = MetaActionSpace(lengths=(8,), strides=(2, 4), guidance=(0.0, 1.0), start_window=8)
    return {
        "diffusion_policy": FullSequenceReplanner(_denoiser(eps), stride=2),
        "best_of_n": BestOfNReplanner(_denoiser(eps), candidates=3, stride=2),
        "random_of_n": BestOfNReplanner(_denoiser(eps), candidates=3, stride=2, select="random"),
        "df": StageReplanner(guided, stride=2, guidance=1.0, segment_lengths=(4, 8)),
        "df_coarse": StageReplanner(guided, stride=2, guidance=1.0, segment_lengths=(4, 8), boundary_level=500),
        "mctd": SearchReplanner(MCTDPlanner(guided, meta_actions=grid, num_simulations=5, max_children=3),
                                StageReplanner(guided, stride=2)),
    }


def _boundaries(x0_hat: torch.Tensor) -> list[int]:
    return [7] if float(x0_hat[0, 0]) > 0 else [11]


@pytest.mark.parametrize("name", ["diffusion_policy", "best_of_n", "random_of_n", "df", "df_coarse", "mctd"])
def test_a_batch_of_envs_plans_as_each_env_alone(name):
    """Three envs (windows, contexts, generators of their own) in one batch: each gets what it gets alone,
    bit for bit (the eps-model is row-wise), from one network call per step for all."""
    eps = RowwiseEps()
    replanner = _replanners(eps)[name]
    problems = [
        ReplanProblem(_window(seed, prefix=2 * seed), _context(seed), _objectives(), _boundaries, _rng(10 + seed))
        for seed in range(3)
    ]
    alone, calls_alone = [], []
    for p in problems:
        eps.calls = 0
        fresh = ReplanProblem(PlanWindow(p.window.x.clone(), p.window.t.clone()), p.context, p.objectives,
                              p.boundaries_fn, _rng(p.generator.initial_seed()))
        alone.append(replanner.replan(*fresh[:4], n_exec=8, generator=fresh.generator, trace=True))
        calls_alone.append(eps.calls)
    eps.calls = 0
    together = replanner.replan_batch(problems, n_exec=8, trace=True)
    for a, b in zip(together, alone):
        _assert_same(a, b)
        assert a.trace == b.trace
    if name in ("diffusion_policy", "best_of_n", "random_of_n"):
        assert eps.calls == max(calls_alone)  # every env's candidates in the same calls
    else:
        assert max(calls_alone) <= eps.calls < sum(calls_alone)


def test_denoise_batch_answers_each_request_as_alone_and_drops_finished_ones():
    eps = RowwiseEps()
    sampler = _denoiser(eps, refine_steps=1, refine_rate=0.1, refine_mode="normalized")
    x, t = _window(0).x, _window(0).t
    requests = [
        DenoiseRequest(x, t, _context(0), [MetaAction(0, 8, 1), MetaAction(4, 8, 2, 1.0)], 0, _potential, _rng(0)),
        DenoiseRequest(x, t, _context(1), [MetaAction(0, 16, 4, temperature=0.5)], 0, None, _rng(1)),
        DenoiseRequest(x, t, _context(2), [MetaAction(2, 8, 8, 2.0)] * 2, 2 * 0, _potential, _rng(2)),
    ]
    alone = []
    for r in requests:
        alone.append(sampler(*r[:4], prefix_len=r.prefix_len, potential_fn=r.potential_fn,
                             generator=_rng(r.generator.initial_seed())))
    eps.rows = 0
    together = sampler.denoise_batch(requests)
    for a, b in zip(together, alone):
        assert torch.equal(a.x, b.x) and torch.equal(a.t, b.t) and torch.equal(a.x0_hat, b.x0_hat)
        assert (a.nfe, a.plan_nfe) == (b.nfe, b.plan_nfe) and torch.equal(a.steps, b.steps)
    assert [o.nfe for o in together] == [8, 2, 1]
    # 2 + 1 + 2 rows while all three denoise, then the first request's 2 alone
    assert eps.rows == 5 * 1 + 3 * 1 + 2 * 6


def test_run_lockstep_refuses_what_is_not_a_request():
    def bad():
        yield "eps please"

    with pytest.raises(TypeError, match="Denoise or Predict"):
        run_lockstep([bad()])
