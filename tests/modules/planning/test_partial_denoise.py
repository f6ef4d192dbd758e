from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from forge_tree.modules.planning.meta_actions import MetaAction, MetaActionBatch
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.planning.partial_denoise import PartialDenoise, denoising_grid, segment_mask

L, D, C = 24, 3, 4


@pytest.fixture(scope="module")
def schedule() -> CosineSchedule:
    return CosineSchedule()


class _TinyEps(nn.Module):
    """A small nonlinear eps-model that mixes tokens, so off-segment tokens influence the segment."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(2 * D + 1 + C, 32), nn.Tanh(), nn.Linear(32, D))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        mean = x_t.mean(-2, keepdim=True).expand_as(x_t)
        level = (t.to(x_t.dtype) / 1000).unsqueeze(-1)
        ctx = context.unsqueeze(-2).expand(*x_t.shape[:-1], C)
        return self.net(torch.cat([x_t, mean, level, ctx], -1))


def _quadratic_potential(target: torch.Tensor):
    return lambda x0: (x0 - target).pow(2).sum((-1, -2))


def _random_plan(generator: torch.Generator, batch: int, prefix_len: int):
    x = torch.randn(batch, L, D, generator=generator)
    t = torch.randint(0, 1001, (batch, L), generator=generator)
    t[:, :prefix_len] = 0
    return x, t


def test_denoising_grid_ends_and_stride():
    grid = denoising_grid(1000, 32)
    assert grid.shape == (33,) and grid[0] == 0 and grid[-1] == 1000
    assert (grid[1:] > grid[:-1]).all()
    with pytest.raises(ValueError, match="num_inference_steps"):
        denoising_grid(1000, 0)


def test_segment_mask_excludes_prefix_and_window_end():
    mask = segment_mask(torch.tensor([2, 10, 20]), torch.tensor([4, 8, 8]), L, prefix_len=4)
    assert mask[0].nonzero().flatten().tolist() == [4, 5]
    assert mask[1].nonzero().flatten().tolist() == list(range(10, 18))
    assert mask[2].nonzero().flatten().tolist() == list(range(20, 24))


@pytest.mark.parametrize("update", ["ddim", "renoise"])
def test_prefix_and_complement_bit_exact(schedule, update):
    sampler = PartialDenoise(_TinyEps(), schedule, update=update, eta=1.0)
    gen = torch.Generator().manual_seed(1)
    for _ in range(4):
        prefix_len = int(torch.randint(0, 8, (1,), generator=gen))
        batch = 5
        x, t = _random_plan(gen, batch, prefix_len)
        actions = [
            MetaAction(
                int(torch.randint(0, L, (1,), generator=gen)),
                int(torch.randint(1, 17, (1,), generator=gen)),
                int(torch.randint(1, 9, (1,), generator=gen)),
                guidance=float(torch.rand((), generator=gen)) * 5,
                temperature=[0.5, 1.0, 2.0][int(torch.randint(0, 3, (1,), generator=gen))],
            )
            for _ in range(batch)
        ]
        batch_actions = MetaActionBatch.from_actions(actions)
        out = sampler(
            x, t, torch.randn(batch, C, generator=gen), actions, prefix_len=prefix_len,
            potential_fn=_quadratic_potential(torch.ones(D)), generator=gen,
        )
        seg = segment_mask(batch_actions.start, batch_actions.length, L, prefix_len=prefix_len)
        assert not seg[:, :prefix_len].any()
        assert torch.equal(out.x[~seg], x[~seg])
        assert torch.equal(out.t[~seg], t[~seg])
        assert torch.equal(out.x[:, :prefix_len], x[:, :prefix_len])
        assert (out.t[seg] == 0).all()
        # the x0 prediction keeps clean tokens exactly too
        assert torch.equal(out.x0_hat[t == 0], x[t == 0])
        assert torch.isfinite(out.x).all() and torch.isfinite(out.x0_hat).all()


@pytest.mark.parametrize("stride, expected", [(1, 32), (2, 16), (4, 8), (8, 4), (32, 1), (64, 1)])
def test_nfe_from_pure_noise_follows_the_grid(schedule, stride, expected):
    sampler = PartialDenoise(_TinyEps(), schedule)
    t = torch.full((L,), 1000)
    out = sampler(torch.randn(L, D), t, torch.zeros(C), [MetaAction(0, 8, stride)])
    assert out.nfe == expected == math.ceil(32 / stride)
    assert out.steps.tolist() == [expected]


def test_mixed_batch_one_call_per_step_and_held_candidates(schedule):
    calls = []

    def eps_fn(x_t, t, context):
        calls.append(x_t.shape[0])
        return torch.zeros_like(x_t)

    sampler = PartialDenoise(eps_fn, schedule)
    t = torch.full((L,), 500)
    t[:4] = 0
    x = torch.randn(L, D)
    actions = [MetaAction(4, 8, 2), MetaAction(8, 8, 8), MetaAction(0, 4, 1)]  # last: prefix only
    out = sampler(x, t, torch.zeros(C), actions, prefix_len=4)
    # level 500 is grid point 16: ceil(16 / s) steps
    assert out.steps.tolist() == [8, 2, 0]
    assert sampler.num_steps(t, actions, prefix_len=4).tolist() == [8, 2, 0]
    assert out.nfe == 8 and calls == [3] * 8
    assert torch.equal(out.x[2], x) and torch.equal(out.t[2], t)


def test_exact_model_denoises_to_the_point_mass(schedule, mixture_eps):
    sampler = PartialDenoise(mixture_eps(schedule, [0.7]), schedule, eta=1.0)
    x = torch.randn(L, D)
    t = torch.full((L,), 1000)
    out = sampler(x, t, torch.zeros(1), [MetaAction(0, 12, 4)], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out.x[0, :12], torch.full((12, D), 0.7), atol=1e-4, rtol=0)
    # off the segment the prediction is made at level T, where float32 eps error is amplified
    # by 1 / sqrt(abar_T) ~ 2e4
    torch.testing.assert_close(out.x0_hat[0], torch.full((L, D), 0.7), atol=1e-2, rtol=0)


@pytest.mark.parametrize("stride", [16, 4])
def test_guided_step_lowers_the_potential(schedule, mixture_eps, stride):
    target = torch.tensor([0.5, -0.5, 0.25])
    potential = _quadratic_potential(target)
    sampler = PartialDenoise(mixture_eps(schedule, [-1.0, 1.0]), schedule, eta=0.0)
    x = torch.randn(L, D, generator=torch.Generator().manual_seed(3))
    t = torch.full((L,), 500)

    def u_after(weight: float) -> float:
        out = sampler(x, t, torch.zeros(1), [MetaAction(0, L, stride, guidance=weight)], potential_fn=potential)
        assert (out.t == 0).all()
        return float(potential(out.x)[0])

    unguided, guided, reversed_sign = u_after(0.0), u_after(0.2), u_after(-0.2)
    assert guided < unguided < reversed_sign


def test_guidance_does_not_backpropagate_into_the_network(schedule):
    model = _TinyEps()
    sampler = PartialDenoise(model, schedule)
    out = sampler(
        torch.randn(L, D), torch.full((L,), 800), torch.zeros(C), [MetaAction(0, 8, 4, guidance=1.0)],
        potential_fn=_quadratic_potential(torch.zeros(D)),
    )
    assert not out.x.requires_grad
    assert all(p.grad is None for p in model.parameters())


@pytest.mark.parametrize("update", ["ddim", "renoise"])
def test_extreme_guidance_and_temperature_stay_finite_and_bounded(schedule, update):
    sampler = PartialDenoise(_TinyEps(), schedule, update=update, eta=1.0)
    x = torch.randn(2, L, D) * 3
    t = torch.full((2, L), 1000)
    actions = [
        MetaAction(0, 16, 2, guidance=1e3, temperature=5.0),
        MetaAction(4, 16, 8, guidance=-1e3, temperature=5.0),
    ]
    out = sampler(
        x, t, torch.zeros(2, C), actions, potential_fn=lambda x0: x0.pow(4).sum((-1, -2)),
        generator=torch.Generator().manual_seed(0),
    )
    assert torch.isfinite(out.x).all() and torch.isfinite(out.x0_hat).all()
    clean = out.t == 0
    assert clean.sum() == 32
    assert out.x[clean].abs().max() <= 3.0
    assert out.x0_hat.abs().max() <= 3.0


def test_same_generator_same_result(schedule):
    sampler = PartialDenoise(_TinyEps(), schedule, eta=1.0)
    x, t = torch.randn(L, D), torch.full((L,), 900)
    actions = [MetaAction(0, 8, 2, temperature=0.5), MetaAction(6, 12, 4, temperature=1.0)]

    def run(seed: int):
        return sampler(x, t, torch.zeros(C), actions, generator=torch.Generator().manual_seed(seed))

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a.x, b.x) and torch.equal(a.x0_hat, b.x0_hat)
    assert not torch.equal(a.x, c.x)


def test_temperature_scales_only_the_stochastic_term_per_candidate(schedule, mixture_eps):
    sampler = PartialDenoise(mixture_eps(schedule, [-1.0, 1.0]), schedule, eta=1.0)
    x, t = torch.randn(L, D, generator=torch.Generator().manual_seed(0)), torch.full((L,), 1000)
    actions = [MetaAction(0, L, 4, temperature=tau) for tau in (0.0, 1.0, 0.0, 1.0)]

    def run(seed: int) -> torch.Tensor:
        return sampler(x, t, torch.zeros(1), actions, generator=torch.Generator().manual_seed(seed)).x

    a, b = run(0), run(1)
    # tau = 0 removes the fresh noise: those candidates are deterministic, the others are not
    assert torch.equal(a[0], b[0]) and torch.equal(a[0], a[2])
    assert not torch.equal(a[1], b[1]) and not torch.equal(a[1], a[3])


def test_bad_inputs_name_the_problem(schedule):
    sampler = PartialDenoise(_TinyEps(), schedule, context_dim=C)
    x, t = torch.randn(L, D), torch.full((L,), 1000)
    action = [MetaAction(0, 8, 2)]
    with pytest.raises(ValueError, match="context has width 3, expected context_dim=4"):
        sampler(x, t, torch.zeros(3), action)
    bad_x = x.clone()
    bad_x[3, 1] = float("nan")
    with pytest.raises(ValueError, match="plan x contains NaN"):
        sampler(bad_x, t, torch.zeros(C), action)
    with pytest.raises(ValueError, match="context contains NaN"):
        sampler(x, t, torch.full((C,), float("nan")), action)
    with pytest.raises(ValueError, match="executed prefix"):
        sampler(x, t, torch.zeros(C), action, prefix_len=2)
    with pytest.raises(ValueError, match="empty"):
        sampler(x, t, torch.zeros(C), [])
    with pytest.raises(ValueError, match="stride"):
        MetaAction(0, 8, 0)


class TestRefine:
    """Smoothed gradient steps on the clean segment after denoising (``refine_steps``)."""

    def test_a_pull_on_the_last_token_moves_the_segment_along_a_ramp_hand_computed(self, schedule):
        sampler = PartialDenoise(lambda x, t, c: torch.zeros_like(x), schedule, refine_steps=1, refine_rate=0.3,
                                 refine_dims=2, clip_x0=None)
        x = torch.randn(2, L, D, generator=torch.Generator().manual_seed(0))
        segment = torch.zeros(2, L, dtype=torch.bool)
        segment[:, 4:10] = True  # n = 6 tokens
        weight = torch.tensor([2.0, 0.0])
        out = sampler.refine(x, segment, weight, lambda plan: 5.0 * plan[:, 9, 0])
        # step_i = rate * w / n * (i - 3) * dU/dx_9 for the segment's tokens i = 4..9, entry 0 only
        expected = x[0, 4:10, 0] - 0.3 * 2.0 / 6 * torch.arange(1, 7, dtype=x.dtype) * 5.0
        torch.testing.assert_close(out[0, 4:10, 0], expected)
        assert torch.equal(out[0, :4], x[0, :4]) and torch.equal(out[0, 10:], x[0, 10:])
        assert torch.equal(out[0, :, 1:], x[0, :, 1:])  # entry 1 has no gradient, entry 2 is past refine_dims
        assert torch.equal(out[1], x[1])  # unguided candidate

    def test_a_step_larger_than_refine_max_step_is_scaled_down_whole(self, schedule):
        def sampler(max_step):
            return PartialDenoise(lambda x, t, c: torch.zeros_like(x), schedule, refine_steps=1, refine_rate=0.3,
                                  refine_dims=2, clip_x0=None, refine_max_step=max_step)

        x = torch.randn(2, L, D, generator=torch.Generator().manual_seed(0))
        segment = torch.zeros(2, L, dtype=torch.bool)
        segment[:, 4:10] = True
        weight = torch.tensor([2.0, 1e-4])  # the second candidate's step is 0.0015 at most
        potential = lambda plan: 5.0 * plan[:, 9, 0] + 1.0 * plan[:, 9, 1]  # noqa: E731
        free, bounded = sampler(None).refine(x, segment, weight, potential), sampler(0.5).refine(x, segment, weight, potential)
        step, bounded_step = x - free, x - bounded
        # the free step moves token 9's entry 0 by 0.3 * 2 / 6 * 6 * 5 = 3: scaled by 0.5 / 3, same direction
        assert float(step[0].abs().max()) == pytest.approx(3.0)
        torch.testing.assert_close(bounded_step[0], step[0] * (0.5 / 3.0))
        torch.testing.assert_close(bounded[1], free[1])  # a step under the bound is left as it is

    def test_a_normalized_step_moves_the_largest_entry_by_the_rate_whatever_the_weight(self, schedule):
        sampler = PartialDenoise(lambda x, t, c: torch.zeros_like(x), schedule, refine_steps=1, refine_rate=0.3,
                                 refine_dims=2, clip_x0=None, refine_mode="normalized")
        x = torch.randn(2, L, D, generator=torch.Generator().manual_seed(0))
        segment = torch.zeros(2, L, dtype=torch.bool)
        segment[:, 4:10] = True
        potential = lambda plan: 50.0 * plan[:, 9, 0] + 10.0 * plan[:, 9, 1] + plan[:, 2, 0]  # noqa: E731
        out = sampler.refine(x, segment, torch.tensor([2.0, 1e-4]), potential)
        expected = x.clone()
        expected[:, 9, 0] -= 0.3  # the largest gradient entry moves by the rate
        expected[:, 9, 1] -= 0.3 * 10.0 / 50.0  # the others in proportion; token 2 is off the segment
        torch.testing.assert_close(out, expected)

    def test_gripper_entries_keep_their_sampled_values(self, schedule):
        sampler = PartialDenoise(lambda x, t, c: torch.zeros_like(x), schedule, refine_steps=3, refine_dims=2)
        x = torch.randn(1, L, D)
        segment = torch.ones(1, L, dtype=torch.bool)
        out = sampler.refine(x, segment, torch.ones(1), _quadratic_potential(torch.full((D,), 2.0)))
        assert torch.equal(out[..., 2], x[..., 2]) and not torch.equal(out[..., :2], x[..., :2])

    @pytest.mark.parametrize("mode", ["smoothed", "normalized"])
    def test_refinement_lowers_the_potential_and_spares_the_prefix(self, schedule, mixture_eps, mode):
        target = torch.tensor([0.5, -0.5, 0.25])
        potential = _quadratic_potential(target)
        x = torch.randn(L, D, generator=torch.Generator().manual_seed(3))
        t = torch.full((L,), 500)
        t[:6] = 0
        outs = []
        for steps in (0, 4):
            sampler = PartialDenoise(mixture_eps(schedule, [-1.0, 1.0]), schedule, eta=0.0, refine_steps=steps,
                                     refine_dims=None, refine_mode=mode)
            outs.append(sampler(x, t, torch.zeros(1), [MetaAction(6, L - 6, 4, guidance=0.2)], potential_fn=potential,
                                prefix_len=6))
        plain, refined = outs
        assert float(potential(refined.x)[0]) < float(potential(plain.x)[0])
        assert torch.equal(refined.x[0, :6], x[:6])
        assert torch.equal(refined.x0_hat, refined.x)

    def test_bad_options_are_named(self, schedule):
        with pytest.raises(ValueError, match="refine_steps"):
            PartialDenoise(lambda x, t, c: x, schedule, refine_steps=-1)
        with pytest.raises(ValueError, match="refine_dims"):
            PartialDenoise(lambda x, t, c: x, schedule, refine_dims=0)
        with pytest.raises(ValueError, match="refine_max_step must be > 0"):
            PartialDenoise(lambda x, t, c: x, schedule, refine_max_step=0.0)
        with pytest.raises(ValueError, match="refine_mode must be 'smoothed' or 'normalized', got 'adam'"):
            PartialDenoise(lambda x, t, c: x, schedule, refine_mode="adam")
        with pytest.raises(ValueError, match="refine_max_step bounds smoothed steps"):
            PartialDenoise(lambda x, t, c: x, schedule, refine_mode="normalized", refine_max_step=0.1)


@pytest.mark.parametrize("stride, to_level, steps, rest", [(1, 500, 16, 16), (3, 500, 6, 6), (1, 510, 16, 17), (4, 510, 4, 5)])
def test_to_level_stops_the_segment_there_and_leaves_lower_tokens(schedule, stride, to_level, steps, rest):
    """Level 500 is grid point 16 of 32: from T, 16 grid points at stride 1, ceil(16 / 3) = 6 at stride 3.
    510 lies between grid points 16 (500) and 17 (531): the jump that would pass it lands on it, and from
    there to 0 is j(510) = 17 grid points, ceil(17 / s) steps."""
    sampler = PartialDenoise(_TinyEps(), schedule)
    t = torch.full((L,), 1000)
    t[:4] = 0
    t[16:20] = 250  # already below the level: they stay
    x = torch.randn(L, D, generator=torch.Generator().manual_seed(0))
    action = MetaAction(4, 20, stride, to_level=to_level)
    out = sampler(x, t, torch.zeros(C), [action], prefix_len=4)
    assert out.t[0, 4:16].tolist() == [to_level] * 12 and out.t[0, 20:].tolist() == [to_level] * 4
    assert torch.equal(out.t[0, 16:20], t[16:20]) and torch.equal(out.x[0, 16:20], x[16:20])
    assert torch.equal(out.x[0, :4], x[:4])
    assert out.nfe == steps == int(sampler.num_steps(t, [action], prefix_len=4))
    # the segment's tokens moved; a second edit brings them from the level to 0
    assert not torch.equal(out.x[0, 4:16], x[4:16])
    finish = MetaAction(4, 20, stride)
    assert int(sampler.num_steps(out.t[0], [finish], prefix_len=4)) == rest
    with pytest.raises(ValueError, match="to_level must be >= 0"):
        MetaAction(0, 8, 1, to_level=-1)
