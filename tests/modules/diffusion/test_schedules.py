from __future__ import annotations

import math

import pytest
import torch

from forge_tree.modules.diffusion.schedules import CosineSchedule


@pytest.fixture(scope="module")
def schedule() -> CosineSchedule:
    return CosineSchedule()


def test_alphas_cumprod_shape_and_ends(schedule):
    abar = schedule.alphas_cumprod
    assert abar.shape == (1001,)
    assert abar[0].item() == 1.0
    assert (abar[1:] < abar[:-1]).all(), "abar must decrease strictly"
    assert 0 < abar[-1].item() < 1e-6
    # the cosine formula at mid-schedule, where beta clipping does not act
    f = lambda t: math.cos((t / 1000 + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    assert abar[500].item() == pytest.approx(f(500) / f(0), rel=1e-9)


def test_q_sample_then_predict_x0_recovers_x0(schedule):
    gen = torch.Generator().manual_seed(0)
    x0 = torch.randn(4, 1001, 8, generator=gen, dtype=torch.float64)
    noise = torch.randn(4, 1001, 8, generator=gen, dtype=torch.float64)
    t = torch.arange(1001).expand(4, 1001)
    x_t = schedule.q_sample(x0, t, noise)
    torch.testing.assert_close(schedule.predict_x0(x_t, t, noise), x0, atol=1e-9, rtol=0)
    # float32 to float tolerance where 1/sqrt(abar) does not amplify rounding by > 10x
    x0f, nf = x0.float(), noise.float()
    x_tf = schedule.q_sample(x0f, t, nf)
    torch.testing.assert_close(
        schedule.predict_x0(x_tf, t, nf)[:, :800], x0f[:, :800], atol=1e-5, rtol=0
    )
    # and eps from (x_t, x0) is the true noise wherever t > 0
    torch.testing.assert_close(
        schedule.predict_eps(x_t, t, x0)[:, 1:], noise[:, 1:], atol=1e-9, rtol=0
    )


def test_level_zero_is_clean(schedule):
    x0 = torch.randn(2, 5, 8)
    noise = torch.randn(2, 5, 8)
    t = torch.zeros(2, 5, dtype=torch.long)
    assert torch.equal(schedule.q_sample(x0, t, noise), x0)
    assert torch.equal(schedule.predict_eps(x0, t, x0), torch.zeros_like(x0))


@pytest.mark.parametrize("step", ["ddim", "ddim_eta", "renoise"])
def test_unchanged_levels_are_bit_identical(schedule, step):
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(3, 16, 8, generator=gen) * 5  # large values: clip_x0 would change them
    eps = torch.randn(3, 16, 8, generator=gen)
    t_from = torch.randint(0, 1001, (3, 16), generator=gen)
    t_to = (t_from - 200).clamp_min(0)
    keep = torch.rand(3, 16, generator=gen) < 0.5
    t_to = torch.where(keep, t_from, t_to)
    keep = t_to == t_from
    if step == "ddim":
        out = schedule.ddim_step(x, eps, t_from, t_to)
    elif step == "ddim_eta":
        out = schedule.ddim_step(x, eps, t_from, t_to, eta=1.0, generator=gen)
    else:
        out = schedule.renoise_step(x, eps, t_from, t_to, generator=gen)
    assert torch.equal(out[keep], x[keep])
    assert not torch.equal(out[~keep], x[~keep])


def test_ddim_to_zero_returns_x0_hat(schedule):
    x0 = torch.randn(2, 8, 8).clamp(-2.5, 2.5)
    noise = torch.randn(2, 8, 8)
    t = torch.full((2, 8), 600)
    x_t = schedule.q_sample(x0, t, noise)
    zeros = torch.zeros_like(t)
    torch.testing.assert_close(schedule.ddim_step(x_t, noise, t, zeros), x0, atol=1e-5, rtol=0)
    torch.testing.assert_close(schedule.renoise_step(x_t, noise, t, zeros), x0, atol=1e-5, rtol=0)


def test_deterministic_ddim_with_true_noise_stays_on_trajectory(schedule):
    # with the exact noise, an eta=0 step lands on q_sample(x0, t_to, noise)
    x0 = torch.randn(2, 8, 8, dtype=torch.float64).clamp(-2.5, 2.5)
    noise = torch.randn(2, 8, 8, dtype=torch.float64)
    t_from = torch.randint(300, 1001, (2, 8))
    t_to = t_from - torch.randint(1, 300, (2, 8))
    x_t = schedule.q_sample(x0, t_from, noise)
    out = schedule.ddim_step(x_t, noise, t_from, t_to, clip_x0=None)
    torch.testing.assert_close(out, schedule.q_sample(x0, t_to, noise), atol=1e-9, rtol=0)


def test_temperature_scales_the_stochastic_term(schedule):
    x = torch.randn(1, 4, 8)
    eps = torch.randn(1, 4, 8)
    t_from = torch.full((1, 4), 800)
    t_to = torch.full((1, 4), 600)

    def run(temperature, eta=1.0):
        gen = torch.Generator().manual_seed(3)
        return schedule.ddim_step(
            x, eps, t_from, t_to, eta=eta, temperature=temperature, generator=gen
        )

    base = run(0.0)
    assert not torch.allclose(run(1.0), base)
    torch.testing.assert_close(run(2.0) - base, 2 * (run(1.0) - base), atol=1e-5, rtol=0)
    assert torch.equal(run(0.3, eta=0.0), run(1.7, eta=0.0))

    def renoise(temperature):
        gen = torch.Generator().manual_seed(3)
        return schedule.renoise_step(x, eps, t_from, t_to, temperature=temperature, generator=gen)

    r0 = renoise(0.0)
    torch.testing.assert_close(renoise(0.5) - r0, 0.5 * (renoise(1.0) - r0), atol=1e-6, rtol=0)


def test_clip_x0(schedule):
    x = torch.full((1, 2, 8), 10.0)
    eps = torch.zeros(1, 2, 8)
    t = torch.full((1, 2), 100)
    assert schedule.predict_x0(x, t, eps, clip_x0=3.0).max().item() == 3.0
    assert schedule.predict_x0(x, t, eps).max().item() > 3.0
    out = schedule.ddim_step(x, eps, t, torch.zeros_like(t))
    assert out.max().item() == 3.0


def test_invalid_levels_raise(schedule):
    x = torch.zeros(1, 2, 8)
    with pytest.raises(ValueError, match=r"\[0, 1000\]"):
        schedule.q_sample(x, torch.tensor([[0, 1001]]), x)
    with pytest.raises(TypeError, match="integer"):
        schedule.q_sample(x, torch.tensor([[0.0, 1.0]]), x)
    with pytest.raises(ValueError, match="t_to must be <= t_from"):
        schedule.ddim_step(x, x, torch.tensor([[5, 5]]), torch.tensor([[4, 6]]))
