from __future__ import annotations

import logging
import math
import time

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.planning.mctd import MCTDPlanner
from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionSpace
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.planning.search_tree import SearchNode, puct_scores, rollout_probabilities, select_child
from forge_tree.modules.planning.partial_denoise import PartialDenoise

L, D = 16, 2


@pytest.fixture(scope="module")
def schedule() -> CosineSchedule:
    return CosineSchedule()


@pytest.fixture
def denoiser(schedule, mixture_eps) -> PartialDenoise:
    """Exact denoiser for tokens whose coordinates are +-1 with equal odds."""
    return PartialDenoise(mixture_eps(schedule, [-1.0, 1.0]), schedule, num_inference_steps=16, context_dim=1)


@pytest.fixture
def space() -> MetaActionSpace:
    return MetaActionSpace(
        lengths=(4, 8), strides=(4, 8), guidance=(0.0,), temperatures=(0.5, 1.0), start_window=8, start_step=4
    )


def mean_token(x0: torch.Tensor) -> torch.Tensor:
    """Return with a known optimum: 1, reached by the plan whose every coordinate is +1."""
    return x0.mean((-1, -2))


def _noisy_plan(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(L, D, generator=torch.Generator().manual_seed(seed)), torch.full((L,), 1000)


def _action_score(state, actions):
    return torch.tensor(
        [math.sin(1.3 * a.start + 0.7 * a.length + 2.1 * a.stride + a.temperature) for a in actions]
    )


def test_puct_matches_hand_computation():
    q = torch.tensor([0.5, 0.2, 0.1], dtype=torch.float64)
    prior = torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64)
    visits = torch.tensor([3, 1, 2])
    expected = [
        0.5 + 1.5 * 0.2 * math.sqrt(math.log(7) / 4),
        0.2 + 1.5 * 0.5 * math.sqrt(math.log(7) / 2),
        0.1 + 1.5 * 0.3 * math.sqrt(math.log(7) / 3),
    ]
    scores = puct_scores(q, prior, visits, 6, c_puct=1.5)
    torch.testing.assert_close(scores, torch.tensor(expected, dtype=torch.float64))
    assert select_child(q, prior, visits, 6, torch.zeros(3), c_puct=1.5) == 1
    assert select_child(q, prior, visits, 6, torch.zeros(3), c_puct=0.0) == 0


def test_unvisited_children_first_by_fast_reward():
    q = torch.tensor([9.0, 0.0, 0.0, 5.0], dtype=torch.float64)
    prior = torch.full((4,), 0.25, dtype=torch.float64)
    r_fast = torch.tensor([10.0, 0.1, 0.5, float("nan")])
    visits = torch.tensor([2, 0, 0, 0])
    assert select_child(q, prior, visits, 2, r_fast, c_puct=1.0) == 2
    visits[2] = 1
    assert select_child(q, prior, visits, 3, r_fast, c_puct=1.0) == 1
    visits[1] = 1
    assert select_child(q, prior, visits, 4, r_fast, c_puct=1.0) == 3  # NaN ranks last, still unvisited
    visits[3] = 1
    assert select_child(q, prior, visits, 5, r_fast, c_puct=1.0) == 0  # all visited: P-UCT


def test_rollout_softmax_is_well_defined():
    assert rollout_probabilities(torch.full((5,), 3.0)).tolist() == [0.2] * 5
    assert rollout_probabilities(torch.full((3,), -math.inf)).tolist() == pytest.approx([1 / 3] * 3)
    p = rollout_probabilities(torch.tensor([0.0, float("nan"), math.log(3.0)]))
    assert p.tolist() == pytest.approx([0.25, 0.0, 0.75])
    assert rollout_probabilities(torch.tensor([1.0, 2.0, 2.0]), temperature=0).tolist() == [0.0, 0.5, 0.5]
    assert rollout_probabilities(torch.tensor([1.0, math.inf]), temperature=2.0).tolist() == [0.0, 1.0]


def test_backup_mean_and_max():
    node = SearchNode(torch.zeros(L, D), torch.full((L,), 1000))
    n = 2
    node.expand(
        [MetaAction(0, 4, 4), MetaAction(4, 4, 4)], x=torch.zeros(n, L, D), t=torch.zeros(n, L, dtype=torch.long),
        x0_hat=torch.zeros(n, L, D), prior=torch.full((n,), 0.5), r_fast=torch.zeros(n), ret=torch.zeros(n),
        terminal=torch.zeros(n, dtype=torch.bool),
    )
    for v in (1.0, 3.0, 2.0):
        node.update(0, v, backup="mean")
        node.update(1, v, backup="max")
    assert node.visits == 6 and node.child_visits.tolist() == [3, 3]
    assert node.value_sum.tolist() == [6.0, 6.0]
    assert node.q.tolist() == [2.0, 3.0]


def test_meta_action_space_starts_near_the_next_boundary():
    space = MetaActionSpace(lengths=(8, 12, 16), strides=(2,), guidance=(0.0,))
    t = torch.full((64,), 1000)
    t[:10] = 0
    actions = space.candidates(t, prefix_len=10, boundaries=[5, 40])
    starts = sorted({a.start for a in actions})
    assert starts == [10, 24, 28, 32, 36]  # the frontier, then within 16 tokens before 40
    assert {a.length for a in actions} == {8, 12, 16}
    # the window end clips segments and removes the duplicates it creates
    near_end = space.candidates(t, prefix_len=10, boundaries=[62])
    assert all(a.end <= 64 for a in near_end)
    assert len({(a.start, a.length) for a in near_end}) == len(near_end)
    clean = torch.zeros(64, dtype=torch.long)
    assert space.candidates(clean, prefix_len=10, boundaries=[40]) == []
    with pytest.raises(ValueError, match="strides is empty"):
        MetaActionSpace(strides=())


def test_budget_one_is_the_greedy_choice(denoiser, space):
    x, t = _noisy_plan(0)
    planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=1)
    out = planner.plan(
        x, t, torch.zeros(1), boundaries=[7, 15], reward_fn=mean_token, fast_reward_fn=_action_score,
        generator=torch.Generator().manual_seed(0),
    )
    candidates = space.candidates(t, boundaries=[7, 15])
    greedy = candidates[int(torch.argmax(_action_score(None, candidates)))]
    assert out.action == greedy and out.visits == 1 and out.num_simulations == 1
    assert out.best_ret == out.ret
    assert out.nfe == max(denoiser.num_steps(t, candidates).tolist()) + 1  # + the root's x0 prediction


def test_found_return_rises_with_budget(denoiser, space):
    budgets = (1, 4, 16, 64)
    found = {b: [] for b in budgets}
    for seed in range(6):
        x, t = _noisy_plan(seed)
        for budget in budgets:
            planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=budget, c_puct=0.5)
            out = planner.plan(
                x, t, torch.zeros(1), boundaries=[7, 15], reward_fn=mean_token,
                generator=torch.Generator().manual_seed(100 + seed),
            )
            assert out.best_ret <= 1.0 + 1e-5  # the known optimum
            assert float(mean_token(out.best_x0_hat.unsqueeze(0))) == pytest.approx(out.best_ret, abs=1e-6)
            found[budget].append(out.best_ret)
    means = [sum(found[b]) / len(found[b]) for b in budgets]
    assert all(lo < hi for lo, hi in zip(means, means[1:])), means


def test_guided_children_win_when_the_potential_agrees_with_the_return(denoiser):
    x, t = _noisy_plan(1)

    def search(guidance: tuple[float, ...]):
        space = MetaActionSpace(lengths=(8,), strides=(4,), guidance=guidance, start_window=8, start_step=8)
        planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=16, select_by="value", backup="max")
        return planner.plan(
            x, t, torch.zeros(1), boundaries=[7, 15], reward_fn=mean_token,
            potential_fn=lambda x0: (x0 - 1).pow(2).sum((-1, -2)), generator=torch.Generator().manual_seed(0),
        )

    unguided, guided = search((0.0,)), search((0.0, 0.5))
    assert guided.action.guidance == 0.5
    assert guided.best_ret > unguided.best_ret + 0.2
    assert guided.best_ret == pytest.approx(1.0, abs=1e-2)  # the known optimum


def test_planner_keeps_the_prefix_and_stays_bounded_under_extreme_settings(schedule, mixture_eps):
    denoiser = PartialDenoise(mixture_eps(schedule, [-1.0, 1.0]), schedule, num_inference_steps=16, eta=1.0)
    space = MetaActionSpace(lengths=(4, 8), strides=(4,), guidance=(1e3, -1e3), temperatures=(5.0,), start_window=8)
    x, t = _noisy_plan(2)
    x[:3] = torch.tensor([0.3, -0.2])
    t[:3] = 0
    planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=24)
    out = planner.plan(
        x, t, torch.zeros(1), prefix_len=3, boundaries=[9], reward_fn=mean_token,
        potential_fn=lambda x0: x0.pow(2).sum((-1, -2)), generator=torch.Generator().manual_seed(0),
    )
    assert torch.equal(out.x[:3], x[:3]) and torch.equal(out.t[:3], t[:3])
    for plan in (out.x, out.x0_hat, out.best_x0_hat):
        assert torch.isfinite(plan).all()
    assert out.x0_hat.abs().max() <= 3.0 and out.x[out.t == 0].abs().max() <= 3.0
    assert math.isfinite(out.ret) and math.isfinite(out.best_ret)


def test_same_seed_same_result_and_trace(denoiser, space):
    x, t = _noisy_plan(3)

    def run(seed: int):
        planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=24, rollout_depth=1)
        return planner.plan(
            x, t, torch.zeros(1), boundaries=[7, 15], reward_fn=mean_token, fast_reward_fn=_action_score,
            generator=torch.Generator().manual_seed(seed), trace=True,
        )

    a, b, c = run(7), run(7), run(8)
    assert torch.equal(a.x, b.x) and a.action == b.action and a.path == b.path and a.trace == b.trace
    assert a.nfe == b.nfe and a.best_ret == b.best_ret
    assert not torch.equal(a.best_x0_hat, c.best_x0_hat)


@pytest.mark.parametrize("as_tensordict", [False, True])
def test_decision_trace_reports_root_children_and_breakdown(denoiser, space, as_tensordict):
    x, t = _noisy_plan(4)

    def reward_with_breakdown(x0):
        first, second = x0[:, :8].mean((-1, -2)), x0[:, 8:].mean((-1, -2))
        terms = {"first_half": first, "second_half": second}
        if as_tensordict:
            terms = TensorDict(terms, batch_size=[x0.shape[0]])
        return (first + second) / 2, terms

    planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=20)
    out = planner.plan(
        x, t, torch.zeros(1), boundaries=[7, 15], reward_fn=reward_with_breakdown,
        generator=torch.Generator().manual_seed(0), trace=True,
    )
    assert len(out.trace) == len(space.candidates(t, boundaries=[7, 15]))
    chosen = [e for e in out.trace if e["chosen"]]
    assert len(chosen) == 1 and chosen[0]["start"] == out.action.start and chosen[0]["visits"] == out.visits
    assert sum(e["visits"] for e in out.trace) == out.num_simulations == 20
    entry = chosen[0]
    assert set(entry["breakdown"]) == {"first_half", "second_half"}
    halves = entry["breakdown"]
    assert entry["return"] == pytest.approx((halves["first_half"] + halves["second_half"]) / 2)
    assert out.path[0] == out.action


def test_select_by_value_and_max_children(denoiser, space):
    x, t = _noisy_plan(5)
    planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=12, select_by="value", max_children=3)
    out = planner.plan(
        x, t, torch.zeros(1), boundaries=[7, 15], reward_fn=mean_token, fast_reward_fn=_action_score,
        generator=torch.Generator().manual_seed(0), trace=True,
    )
    assert len(out.trace) == 3
    kept = sorted(space.candidates(t, boundaries=[7, 15]), key=lambda a: -float(_action_score(None, [a])))[:3]
    assert {(e["start"], e["length"], e["stride"], e["temperature"]) for e in out.trace} == {
        (a.start, a.length, a.stride, a.temperature) for a in kept
    }
    assert out.value == max(e["q"] for e in out.trace)


def test_wall_clock_cap_stops_early(schedule, mixture_eps, space):
    exact = mixture_eps(schedule, [-1.0, 1.0])

    def slow_eps(x_t, t, context):
        time.sleep(0.002)
        return exact(x_t, t, context)

    denoiser = PartialDenoise(slow_eps, schedule, num_inference_steps=16)
    planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=1000, max_time_s=0.01, max_children=2)
    x, t = _noisy_plan(0)
    out = planner.plan(x, t, torch.zeros(1), boundaries=[7, 15], reward_fn=mean_token)
    assert 1 <= out.num_simulations < 1000


def test_no_candidate_falls_back_with_a_warning(denoiser, space, caplog):
    x = torch.rand(L, D)
    t = torch.zeros(L, dtype=torch.long)
    planner = MCTDPlanner(denoiser, meta_actions=space)
    with caplog.at_level(logging.WARNING, logger="forge_tree.modules.planning.mctd"):
        out = planner.plan(x, t, torch.zeros(1), prefix_len=4, reward_fn=mean_token)
    assert out.fallback and out.action is None and out.num_simulations == 0
    assert torch.equal(out.x, x) and torch.equal(out.t, t) and torch.equal(out.x0_hat, x)
    assert out.ret == pytest.approx(float(x.mean()))
    assert "falling back to the current plan" in caplog.text
    # a fixed meta-action set that covers no noisy token falls back as well
    t_noisy = t.clone()
    t_noisy[12:] = 1000
    fixed = MCTDPlanner(denoiser, meta_actions=[MetaAction(0, 8, 4)])
    with caplog.at_level(logging.WARNING, logger="forge_tree.modules.planning.mctd"):
        assert fixed.plan(x, t_noisy, torch.zeros(1), reward_fn=mean_token).fallback


def test_bad_inputs_name_the_problem(denoiser, space):
    x, t = _noisy_plan(0)
    with pytest.raises(ValueError, match="num_simulations"):
        MCTDPlanner(denoiser, num_simulations=0)
    planner = MCTDPlanner(denoiser, meta_actions=space)
    with pytest.raises(ValueError, match="num_simulations"):
        planner.plan(x, t, torch.zeros(1), reward_fn=mean_token, num_simulations=0)
    with pytest.raises(ValueError, match="meta-action set is empty"):
        MCTDPlanner(denoiser, meta_actions=[])
    with pytest.raises(ValueError, match="guidance is empty"):
        MCTDPlanner(denoiser, meta_actions=MetaActionSpace(guidance=()))
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="plan x contains NaN"):
        planner.plan(bad, t, torch.zeros(1), reward_fn=mean_token)
    with pytest.raises(ValueError, match="context contains NaN"):
        planner.plan(x, t, torch.full((1,), float("nan")), reward_fn=mean_token)
    with pytest.raises(ValueError, match="context has width 3, expected context_dim=1"):
        planner.plan(x, t, torch.zeros(3), reward_fn=mean_token)
    with pytest.raises(ValueError, match="one env per call"):
        planner.plan(x.expand(2, L, D), t.expand(2, L), torch.zeros(2, 1), reward_fn=mean_token)
    with pytest.raises(ValueError, match="reward_fn must return one return per plan"):
        planner.plan(x, t, torch.zeros(1), reward_fn=lambda x0: x0.sum())


def _whole_window(temperatures=(1.0,)) -> list[MetaAction]:
    return [MetaAction(0, L, 8, 0.0, tau) for tau in temperatures]


def test_without_widening_terminal_children_are_rescored_not_resampled(denoiser):
    x, t = _noisy_plan(0)
    planner = MCTDPlanner(denoiser, meta_actions=_whole_window((1.0, 0.5)), num_simulations=6)
    out = planner.plan(x, t, torch.zeros(1), reward_fn=mean_token, generator=torch.Generator().manual_seed(0), trace=True)
    assert len(out.trace) == 2 and sum(e["visits"] for e in out.trace) == 6


def test_widening_adds_a_batch_of_children_once_all_are_visited_and_terminal(denoiser):
    x, t = _noisy_plan(1)
    actions = _whole_window((1.0, 0.5))
    for budget, children in ((2, 2), (3, 4), (6, 6), (7, 8)):
        planner = MCTDPlanner(denoiser, meta_actions=actions, num_simulations=budget, widen=True)
        out = planner.plan(
            x, t, torch.zeros(1), reward_fn=mean_token, generator=torch.Generator().manual_seed(0), trace=True
        )
        assert len(out.trace) == children, budget
        visits = [e["visits"] for e in out.trace]
        assert sum(visits) == budget and max(visits) == 1  # every simulation scored a new candidate
        assert [e["temperature"] for e in out.trace] == [1.0, 0.5] * (children // 2)
        returns = [e["return"] for e in out.trace]
        assert len(set(returns)) == children  # fresh sampler noise (eta = 1): all plans differ
        scored = [r for r, v in zip(returns, visits) if v]
        assert out.best_ret == pytest.approx(max(scored))
        assert out.ret == pytest.approx(max(scored))  # one visit each: ties broken by value


def test_widening_keeps_priors_normalized_and_segment_children_unwidened(denoiser, space):
    node = SearchNode(torch.zeros(4, 2), torch.full((4,), 10))
    batch = dict(
        x=torch.zeros(2, 4, 2), t=torch.zeros(2, 4, dtype=torch.long), x0_hat=torch.zeros(2, 4, 2),
        prior=torch.tensor([0.75, 0.25]), r_fast=torch.zeros(2), ret=torch.tensor([0.5, 0.25]),
        terminal=torch.tensor([True, True]), breakdown={"a": torch.ones(2), "b": torch.ones(2)},
    )
    node.expand([MetaAction(0, 4, 1)] * 2, **batch)
    node.add_children([MetaAction(0, 4, 1)] * 2, **{**batch, "breakdown": {"a": torch.zeros(2)}})
    assert node.prior.tolist() == [0.375, 0.125, 0.375, 0.125]
    assert node.child_visits.tolist() == [0, 0, 0, 0] and node.ret.tolist() == [0.5, 0.25, 0.5, 0.25]
    assert list(node.breakdown) == ["a"] and node.breakdown["a"].tolist() == [1, 1, 0, 0]
    with pytest.raises(RuntimeError, match="expanded"):
        SearchNode(torch.zeros(4, 2), torch.full((4,), 10)).add_children([], **batch)
    # segment edits leave noisy tokens: their children are not terminal and are never widened
    x, t = _noisy_plan(2)
    planner = MCTDPlanner(denoiser, meta_actions=space, num_simulations=24, widen=True)
    plain = MCTDPlanner(denoiser, meta_actions=space, num_simulations=24)
    kwargs = dict(boundaries=[7, 15], reward_fn=mean_token, trace=True)
    a = planner.plan(x, t, torch.zeros(1), generator=torch.Generator().manual_seed(3), **kwargs)
    b = plain.plan(x, t, torch.zeros(1), generator=torch.Generator().manual_seed(3), **kwargs)
    assert a.trace == b.trace


def test_fresh_noise_makes_deterministic_children_differ(schedule, mixture_eps):
    eta0 = PartialDenoise(mixture_eps(schedule, [-1.0, 1.0]), schedule, num_inference_steps=16, context_dim=1, eta=0.0)
    x, t = _noisy_plan(3)
    actions = _whole_window((1.0, 0.5, 0.25))
    kwargs = dict(reward_fn=mean_token, trace=True)
    same = MCTDPlanner(eta0, meta_actions=actions, num_simulations=3).plan(
        x, t, torch.zeros(1), generator=torch.Generator().manual_seed(0), **kwargs
    )
    assert len({e["return"] for e in same.trace}) == 1  # eta 0: temperature has no effect
    fresh = MCTDPlanner(eta0, meta_actions=actions, num_simulations=3, fresh_noise=True).plan(
        x, t, torch.zeros(1), generator=torch.Generator().manual_seed(0), **kwargs
    )
    assert len({e["return"] for e in fresh.trace}) == 3
    # only top-level tokens inside the segment are re-drawn: a clean prefix and clean tokens stay
    t_mixed = t.clone()
    t_mixed[:4] = 0
    t_mixed[12:] = 500
    planner = MCTDPlanner(eta0, meta_actions=[MetaAction(4, L, 8)], fresh_noise=True)
    search_x = planner._fresh_noise(
        SearchNode(x, t_mixed), [MetaAction(4, 12, 8)] * 2,
        type("S", (), {"prefix_len": 4, "generator": torch.Generator().manual_seed(0)})(),
    )
    assert torch.equal(search_x[:, :4], x[:4].expand(2, -1, -1))
    assert torch.equal(search_x[:, 12:], x[12:].expand(2, -1, -1))
    assert not torch.equal(search_x[0, 4:12], x[4:12]) and not torch.equal(search_x[0, 4:12], search_x[1, 4:12])
