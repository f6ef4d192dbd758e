from __future__ import annotations

from dataclasses import asdict

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.diffusion.transformer import (
    DiffusionHead,
    DiffusionHeadConfig,
    DiffusionHeadModule,
    timestep_embedding,
)


def _mixing_head(**kw) -> DiffusionHead:
    """A head whose FiLM gates are non-zero, so attention actually mixes tokens."""
    torch.manual_seed(0)
    head = DiffusionHead(context_dim=6, horizon=16, width=32, depth=2, num_heads=4, **kw)
    for block in head.blocks:
        torch.nn.init.normal_(block.film[-1].weight, std=0.2)
        torch.nn.init.normal_(block.film[-1].bias, std=0.2)
    return head.eval()


def _inputs(batch=2, length=16, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return (
        torch.randn(batch, length, 8, generator=gen),
        torch.randint(0, 1001, (batch, length), generator=gen),
        torch.randn(batch, 6, generator=gen),
    )


def test_defaults_match_the_contract():
    head = DiffusionHead(context_dim=10)
    c = head.config
    assert (c.action_dim, c.horizon, c.width, c.depth, c.num_heads, c.num_stages) == (
        8,
        64,
        128,
        4,
        4,
        0,
    )
    eps = head(torch.randn(2, 64, 8), torch.randint(0, 1001, (2, 64)), torch.randn(2, 10))
    assert eps.shape == (2, 64, 8)


def test_output_depends_on_each_conditioning_input():
    head = _mixing_head(num_stages=3)
    x, t, c = _inputs()
    sid = torch.zeros(2, 16, dtype=torch.long)
    with torch.no_grad():
        base = head(x, t, c, sid)
        t2 = t.clone()
        t2[0, 3] = (t2[0, 3] + 500) % 1001
        assert not torch.allclose(head(x, t2, c, sid)[0, 3], base[0, 3])
        assert not torch.allclose(head(x, t, c + 1, sid), base)
        assert not torch.allclose(head(x, t, c, sid + 1), base)
        # batch elements are independent
        x2 = x.clone()
        x2[1] += 1
        assert torch.equal(head(x2, t, c, sid)[0], base[0])


def test_padding_never_reaches_valid_tokens():
    head = _mixing_head()
    x, t, c = _inputs()
    valid = torch.ones(2, 16, dtype=torch.bool)
    valid[:, 11:] = False
    x2 = x.clone()
    x2[:, 11:] = torch.randn(2, 5, 8) * 100
    with torch.no_grad():
        out = head(x, t, c, valid=valid)
        out2 = head(x2, t, c, valid=valid)
        torch.testing.assert_close(out2[valid], out[valid], atol=1e-6, rtol=0)
        # control: without the mask the padding does leak through attention
        assert not torch.allclose(head(x2, t, c)[valid], head(x, t, c)[valid], atol=1e-4)
        # a window with no valid token still gives finite output
        none = torch.zeros(2, 16, dtype=torch.bool)
        assert torch.isfinite(head(x, t, c, valid=none)).all()


def test_config_roundtrip_rebuilds_an_identical_model():
    head = _mixing_head(num_stages=2)
    config = asdict(head.config)
    assert all(isinstance(v, (int, float)) for v in config.values())
    clone = DiffusionHead.from_config(config)
    clone.load_state_dict(head.state_dict())
    x, t, c = _inputs()
    sid = torch.ones(2, 16, dtype=torch.long)
    with torch.no_grad():
        assert torch.equal(clone.eval()(x, t, c, sid), head(x, t, c, sid))
    with pytest.raises(ValueError, match="colour"):
        DiffusionHeadConfig.from_dict({**config, "colour": 1})


def test_errors_explain_themselves():
    head = DiffusionHead(context_dim=6, horizon=8, width=32, depth=1, num_heads=2, num_stages=2)
    x, t, c = _inputs(length=8)
    with pytest.raises(ValueError, match="stage_id"):
        head(x, t, c)
    x, t, c = _inputs(length=16)
    with pytest.raises(ValueError, match="horizon 8"):
        head(x, t, c, torch.zeros(2, 16, dtype=torch.long))
    with pytest.raises(ValueError, match="divisible"):
        DiffusionHead(context_dim=6, width=30, num_heads=4)


def test_every_parameter_gets_a_gradient():
    head = _mixing_head(num_stages=2).train()
    x, t, c = _inputs()
    head(x, t, c, torch.ones(2, 16, dtype=torch.long)).pow(2).mean().backward()
    missing = [
        n for n, p in head.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0
    ]
    assert not missing


def test_timestep_embedding_distinguishes_levels():
    emb = timestep_embedding(torch.arange(1001), 32)
    assert emb.shape == (1001, 32)
    dist = torch.cdist(emb, emb) + torch.eye(1001) * 1e3
    assert dist.min() > 1e-3


def test_tensordict_module_and_set_keys():
    head = _mixing_head(num_stages=2)
    module = DiffusionHeadModule(head)
    assert module.in_keys == ["action_noisy", "timestep", "context", "stage_id"]
    x, t, c = _inputs()
    sid = torch.zeros(2, 16, dtype=torch.long)
    td = TensorDict(action_noisy=x, timestep=t, context=c, stage_id=sid, batch_size=[2])
    with torch.no_grad():
        torch.testing.assert_close(module(td)["eps"], head(x, t, c, sid))
        module.set_keys(eps="eps_pred", context="ctx")
        td2 = TensorDict(action_noisy=x, timestep=t, ctx=c, stage_id=sid, batch_size=[2])
        assert module.out_keys == ["eps_pred"]
        torch.testing.assert_close(module(td2)["eps_pred"], head(x, t, c, sid))
    with pytest.raises(ValueError, match="accepted"):
        module.set_keys(bogus="x")
