from __future__ import annotations

import random
from dataclasses import asdict

import numpy as np
import pytest
import torch

from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.training.checkpoint import (
    ConfigMismatchError,
    capture_rng_state,
    check_config_match,
    checkpoint_path,
    ema_decay,
    export_inference_checkpoint,
    latest_checkpoint,
    load_checkpoint,
    load_diffusion_head,
    make_ema,
    restore_rng_state,
    save_checkpoint,
)
from forge_tree.training.optim import WarmupCosine, make_optimizer, make_scheduler


def _draws():
    return torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)]


def test_rng_state_roundtrip_through_a_weights_only_file(tmp_path):
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.randn()  # leaves a cached gaussian in NumPy's state
    state = capture_rng_state()
    expected = _draws()
    _draws()
    path = save_checkpoint(tmp_path / "rng.pt", {"rng": state})
    restore_rng_state(load_checkpoint(path)["rng"])
    got = _draws()
    assert torch.equal(got[0], expected[0])
    assert np.array_equal(got[1], expected[1])
    assert got[2] == expected[2]


def test_full_training_state_loads_with_weights_only(tmp_path):
    head = DiffusionHead(context_dim=3, horizon=8, width=16, depth=1, num_heads=2)
    ema = make_ema(head)
    opt = make_optimizer(head)
    sched = make_scheduler(opt, warmup_steps=2, total_steps=10)
    head(torch.randn(2, 8, 8), torch.randint(0, 1001, (2, 8)), torch.randn(2, 3)).sum().backward()
    opt.step()
    sched.step()
    ema.update_parameters(head)
    state = {
        "step": 1,
        "model": head.state_dict(),
        "model_config": asdict(head.config),
        "ema": ema.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "rng": capture_rng_state(),
        "config": {"train": {"lr": 3e-4, "betas": [0.9, 0.999]}, "name": "x", "none": None},
    }
    path = save_checkpoint(checkpoint_path(tmp_path, 1), state)
    ckpt = load_checkpoint(path)
    clone = DiffusionHead.from_config(ckpt["model_config"])
    clone.load_state_dict(ckpt["model"])
    opt2 = make_optimizer(clone)
    opt2.load_state_dict(ckpt["optimizer"])
    sched2 = make_scheduler(opt2, warmup_steps=2, total_steps=10)
    sched2.load_state_dict(ckpt["scheduler"])
    assert sched2.get_last_lr() == sched.get_last_lr()
    ema2 = make_ema(clone)
    ema2.load_state_dict(ckpt["ema"])
    assert int(ema2.n_averaged) == 1
    assert ckpt["config"]["train"]["betas"] == [0.9, 0.999]
    assert [p.name for p in tmp_path.iterdir()] == [path.name], "no temporary file left behind"


def test_save_is_atomic_when_serialisation_fails(tmp_path):
    path = save_checkpoint(tmp_path / "step_000000001.pt", {"step": 1})

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        save_checkpoint(path, {"step": 2, "bad": Unpicklable()})
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_code_carrying_files_are_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"version": 1, "obj": WarmupCosine(1, 2)}, path)
    with pytest.raises(Exception, match="weights_only|Unsupported global"):
        load_checkpoint(path)


def test_latest_checkpoint_orders_by_step(tmp_path):
    assert latest_checkpoint(tmp_path) is None
    for step in (5, 40, 300):
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step})
    (tmp_path / ".step_000000999.pt.abc.tmp").write_bytes(b"partial")
    assert latest_checkpoint(tmp_path).name == "step_000000300.pt"


def test_config_mismatch_names_every_field():
    saved = {"width": 128, "depth": 4, "num_heads": 4, "horizon": 64}
    with pytest.raises(ConfigMismatchError) as err:
        check_config_match(saved, {"width": 64, "depth": 4, "num_heads": 2, "horizon": 64})
    message = str(err.value)
    assert "width (checkpoint 128, requested 64)" in message
    assert "num_heads (checkpoint 4, requested 2)" in message
    assert "depth" not in message and "horizon" not in message
    check_config_match(saved, dict(saved))


def test_warmup_cosine_schedule_values():
    f = WarmupCosine(4, 14, min_ratio=0.1)
    assert [f(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert f(9) == pytest.approx(0.55)
    assert f(14) == pytest.approx(0.1) and f(100) == pytest.approx(0.1)


def test_weight_decay_skips_biases_positions_and_embeddings():
    head = DiffusionHead(context_dim=3, horizon=8, width=16, depth=1, num_heads=2, num_stages=2)
    opt = make_optimizer(head, weight_decay=0.05)
    decayed = {id(p) for p in opt.param_groups[0]["params"]}
    names = {n for n, p in head.named_parameters() if id(p) in decayed}
    assert "position" not in names and "stage_embedding.weight" not in names
    assert "input_proj.weight" in names and "input_proj.bias" not in names
    assert opt.defaults["betas"] == (0.9, 0.999)


def test_load_diffusion_head_uses_ema_weights_and_checks_the_config(tmp_path):
    head = DiffusionHead(context_dim=3, horizon=8, width=16, depth=1, num_heads=2)
    ema = make_ema(head, decay=0.5)
    ema.update_parameters(head)
    with torch.no_grad():
        for p in head.parameters():
            p.add_(1.0)
    ema.update_parameters(head)  # EMA moves 1 - ema_decay(1) of the way (its warm-up caps decay at 0.5)
    path = save_checkpoint(
        tmp_path / "c.pt",
        {"model": head.state_dict(), "ema": ema.state_dict(), "model_config": asdict(head.config)},
    )
    raw, _ = load_diffusion_head(path, use_ema=False)
    averaged, ckpt = load_diffusion_head(path)
    assert not averaged.training
    torch.testing.assert_close(raw.input_proj.weight, head.input_proj.weight)
    torch.testing.assert_close(averaged.input_proj.weight, head.input_proj.weight - ema_decay(1, decay=0.5))
    with pytest.raises(ConfigMismatchError, match=r"depth \(checkpoint 1, requested 2\)"):
        load_diffusion_head(path, expected_config={**ckpt["model_config"], "depth": 2})


def test_a_float16_export_halves_the_weights_and_loads_back_as_float32(tmp_path):
    from forge_tree.modules.diffusion.unet import UNetHead

    head = UNetHead(context_dim=6, horizon=8, widths=(16, 32))
    ema = make_ema(head)
    ema.update_parameters(head)
    src = save_checkpoint(
        tmp_path / "step.pt",
        {"model": head.state_dict(), "ema": ema.state_dict(), "model_config": {"kind": "unet", **asdict(head.config)}},
    )
    full = export_inference_checkpoint(src, tmp_path / "f32.pt")
    half = export_inference_checkpoint(src, tmp_path / "f16.pt", weights_dtype=torch.float16)
    assert load_checkpoint(half)["model"]["final.1.weight"].dtype == torch.float16
    assert half.stat().st_size < 0.6 * full.stat().st_size
    a, _ = load_diffusion_head(full)
    b, _ = load_diffusion_head(half)
    assert b.final[1].weight.dtype == torch.float32
    x, t, c = torch.randn(4, 8, 8), torch.randint(0, 1001, (4, 8)), torch.randn(4, 6)
    with torch.no_grad():
        torch.testing.assert_close(b(x, t, c), a(x, t, c), atol=5e-3, rtol=5e-3)
    with pytest.raises(ValueError, match="weights_dtype must be a floating-point dtype"):
        export_inference_checkpoint(src, tmp_path / "i.pt", weights_dtype=torch.int8)


def test_the_ema_warm_up_forgets_the_initialisation():
    """A weight that jumps from 0 to 1 after the first update: the EMA keeps prod(decay_n) of the 0."""
    model = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        model.weight.zero_()
    ema = make_ema(model, decay=0.999)
    ema.update_parameters(model)
    with torch.no_grad():
        model.weight.fill_(1.0)
    kept = 1.0
    for n in range(1, 2001):
        ema.update_parameters(model)
        kept *= ema_decay(n, decay=0.999)
    assert ema.module.weight.item() == pytest.approx(1.0 - kept, abs=1e-5)
    assert kept < 1e-4 and 0.999**2000 > 0.13  # a fixed decay would still hold 13.5% of the initialisation
    assert ema_decay(1, decay=0.999) == pytest.approx(1 - 2**-0.75) and ema_decay(10**6) == 0.999


def test_a_bad_checkpoint_file_is_named(tmp_path):
    from forge_tree.training.checkpoint import CheckpointFileError, load_diffusion_head, save_checkpoint

    good = save_checkpoint(tmp_path / "step_000000001.pt", {"step": 1})
    with pytest.raises(FileNotFoundError, match=f"No checkpoint file at {tmp_path / 'nothere.pt'}"):
        load_checkpoint(tmp_path / "nothere.pt")
    with pytest.raises(CheckpointFileError, match=f"{tmp_path} is a directory.*newest checkpoint is {good}"):
        load_checkpoint(tmp_path)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    for bad in (truncated, text):
        with pytest.raises(CheckpointFileError, match=f"{bad} .* bytes. is truncated or not a torch checkpoint"):
            load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.ones(2)}, other)
    foreign = rf"{other} is not a forge-tree checkpoint: it holds a dict of \['weights'\]"
    with pytest.raises(CheckpointFileError, match=foreign):
        load_checkpoint(other)
    with pytest.raises(CheckpointFileError, match=f"{good} is a checkpoint but not of a diffusion head"):
        load_diffusion_head(good)
    evil = tmp_path / "evil.pt"
    torch.save({"version": 1, "obj": WarmupCosine(1, 2)}, evil)
    with pytest.raises(CheckpointFileError, match=f"{evil} holds Python objects.*Unsupported global"):
        load_checkpoint(evil)
