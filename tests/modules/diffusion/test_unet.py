from __future__ import annotations

import pytest
import torch

from forge_tree.modules.diffusion.heads import HEAD_KINDS, build_head, head_config
from forge_tree.modules.diffusion.schedules import CosineSchedule
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.diffusion.unet import UNetHead


def _head(**kw) -> UNetHead:
    torch.manual_seed(0)
    return UNetHead(context_dim=6, horizon=16, widths=(16, 32, 64), **kw).eval()


def _inputs(batch=2, length=16, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return (
        torch.randn(batch, length, 8, generator=gen),
        torch.randint(0, 1001, (batch, length), generator=gen),
        torch.randn(batch, 6, generator=gen),
    )


def test_the_default_widths_are_diffusion_policys_backbone():
    head = UNetHead(context_dim=96)  # two 48-D StackCube observations
    assert head.config.widths == (64, 128, 256) and head.config.horizon == 16
    assert 4.3e6 < sum(p.numel() for p in head.parameters()) < 4.6e6  # ManiSkill's baseline: about 4.4M


@pytest.mark.parametrize("horizon, widths", [(16, (16, 32, 64)), (8, (16, 32)), (12, (16,)), (32, (8, 16, 32, 64))])
def test_shapes_over_horizons_and_depths(horizon, widths):
    head = UNetHead(context_dim=6, horizon=horizon, widths=widths)
    x, t, c = _inputs(batch=3, length=horizon)
    assert head(x, t, c).shape == (3, horizon, 8)


def test_output_depends_on_the_context_and_on_each_tokens_level():
    head = _head()
    x, t, c = _inputs()
    with torch.no_grad():
        base = head(x, t, c)
        assert not torch.allclose(head(x, t, c + 1), base)
        late = t.clone()
        late[0, 12] = (late[0, 12] + 500) % 1001
        moved = head(x, late, c)
    # a level is local conditioning: the changed token moves most, the other batch row not at all
    assert torch.equal(moved[1], base[1])
    change = (moved[0] - base[0]).abs().sum(-1)
    assert change[12] > 0 and change.argmax() >= 8


def test_stage_embedding_conditions_the_output_and_is_required():
    head = _head(num_stages=3)
    x, t, c = _inputs()
    with torch.no_grad():
        a = head(x, t, c, torch.zeros(2, 16, dtype=torch.long))
        b = head(x, t, c, torch.full((2, 16), 2, dtype=torch.long))
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="needs stage_id"):
        head(x, t, c)


def test_padding_never_reaches_valid_tokens():
    head = _head()
    x, t, c = _inputs()
    valid = torch.ones(2, 16, dtype=torch.bool)
    valid[:, 11:] = False
    other = x.clone()
    other[:, 11:] = 100 * torch.randn_like(other[:, 11:])
    with torch.no_grad():
        assert torch.equal(head(x, t, c, valid=valid)[:, :11], head(other, t, c, valid=valid)[:, :11])


def test_a_batch_row_is_independent_of_the_others():
    head = _head()
    x, t, c = _inputs(batch=3)
    with torch.no_grad():
        torch.testing.assert_close(head(x, t, c)[1:2], head(x[1:2], t[1:2], c[1:2]))


@pytest.mark.parametrize(
    "options, message",
    [
        ({"horizon": 10}, "multiple of 4"),
        ({"widths": (16, 30)}, "divisible by groups"),
        ({"kernel_size": 4}, "odd"),
        ({"widths": ()}, "at least one resolution"),
    ],
)
def test_bad_shapes_are_refused_by_name(options, message):
    with pytest.raises(ValueError, match=message):
        UNetHead(context_dim=6, **{"horizon": 16, "widths": (16, 32, 64), **options})


def test_a_window_of_another_length_is_refused():
    x, t, c = _inputs(length=8)
    with pytest.raises(ValueError, match="exactly 16 tokens, got 8"):
        _head()(x, t, c)


@pytest.mark.parametrize("kind", sorted(HEAD_KINDS))
def test_build_head_round_trips_every_kind(kind):
    config = {"kind": kind, "context_dim": 6, "horizon": 16}
    config.update({"widths": [16, 32]} if kind == "unet" else {"width": 32, "depth": 1, "num_heads": 2})
    head = build_head(config)
    again = build_head(head_config(head))
    assert type(again) is HEAD_KINDS[kind] and again.config == head.config
    again.load_state_dict(head.state_dict())  # the same parameters, name for name


def test_a_config_without_kind_is_a_transformer_and_an_unknown_kind_is_named():
    assert isinstance(build_head({"context_dim": 6, "horizon": 16, "width": 32, "depth": 1, "num_heads": 2}), DiffusionHead)
    with pytest.raises(ValueError, match="unknown head kind 'mlp'"):
        build_head({"kind": "mlp", "context_dim": 6})


def test_it_learns_the_noise_of_a_fixed_window():
    """Trained on one clean window, the eps error on it falls well below the untrained one."""
    torch.manual_seed(0)
    head = UNetHead(context_dim=6, horizon=16, widths=(16, 32))
    schedule = CosineSchedule()
    x0 = torch.linspace(-1, 1, 16).unsqueeze(-1).expand(16, 8).unsqueeze(0).repeat(32, 1, 1)
    c = torch.ones(32, 6)
    gen = torch.Generator().manual_seed(1)

    def loss() -> torch.Tensor:
        t = torch.randint(100, 1001, (32, 1), generator=gen).expand(32, 16)
        eps = torch.randn(x0.shape, generator=gen)
        abar = schedule.alphas_cumprod[t].unsqueeze(-1).float()
        x_t = abar.sqrt() * x0 + (1 - abar).sqrt() * eps
        return (head(x_t, t, c) - eps).pow(2).mean()

    with torch.no_grad():
        before = sum(loss() for _ in range(8)) / 8
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    for _ in range(100):
        opt.zero_grad()
        loss().backward()
        opt.step()
    with torch.no_grad():
        after = sum(loss() for _ in range(8)) / 8
    assert after < 0.5 * before


def test_one_level_per_window_takes_the_shared_conditioning_and_gives_the_per_token_result():
    head = _head()
    x, t, c = _inputs(batch=2)
    t[0] = 321  # row 0: one level for its window; row 1 keeps per-token levels, so the batch goes per token
    with torch.no_grad():
        per_token = head(x, t, c)[0]
        shared = head(x[:1], t[:1], c[:1])[0]  # every row one level: the conditioning is computed once per row
    torch.testing.assert_close(shared, per_token, atol=1e-5, rtol=1e-5)
