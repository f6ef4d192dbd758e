from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.diffusion.loss import DiffusionForcingLoss
from forge_tree.modules.diffusion.transformer import DiffusionHead
from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.diffusion.schedules import CosineSchedule

REST = torch.tensor(
    [0.0, math.pi / 8, 0.0, -5 * math.pi / 8, 0.0, 3 * math.pi / 4, math.pi / 4, 0.015]
)


@pytest.fixture(scope="module")
def kinematics() -> PandaKinematics:
    return PandaKinematics()


@pytest.fixture(scope="module")
def normalizer() -> Normalizer:
    return Normalizer(REST, torch.tensor([0.3] * 7 + [0.025]))


def _head(num_stages: int = 0) -> DiffusionHead:
    torch.manual_seed(0)
    return DiffusionHead(
        context_dim=5, horizon=8, width=32, depth=1, num_heads=2, num_stages=num_stages
    )


def _batch(seed: int = 0) -> TensorDict:
    """Two windows of 8 tokens; the second has 3 padding tokens. Stages: [0,0,0,1,1,1,2,2]."""
    gen = torch.Generator().manual_seed(seed)
    B, L = 2, 8
    stage_id = torch.tensor([0, 0, 0, 1, 1, 1, 2, 2]).expand(B, L).clone()
    stage_end = torch.tensor([0, 0, 1, 0, 0, 1, 0, 1], dtype=torch.bool).expand(B, L).clone()
    valid = torch.ones(B, L, dtype=torch.bool)
    valid[1, 5:] = False
    return TensorDict(
        action=torch.randn(B, L, 8, generator=gen).clamp(-3, 3),
        context=torch.randn(B, 5, generator=gen),
        stage_id=stage_id,
        stage_end=stage_end,
        stage_goal=torch.randn(B, L, 3, generator=gen) * 0.1 + torch.tensor([0.0, 0.0, 0.3]),
        final_goal=torch.randn(B, 3, generator=gen) * 0.1 + torch.tensor([0.0, 0.0, 0.3]),
        valid=valid,
        batch_size=[B],
    )


def _loss(normalizer, kinematics, **kw) -> DiffusionForcingLoss:
    return DiffusionForcingLoss(_head(), action_normalizer=normalizer, kinematics=kinematics, **kw)


def test_terms_match_a_hand_computation(normalizer, kinematics):
    loss = _loss(normalizer, kinematics, clip_x0=None)
    td = _batch()
    timestep = torch.tensor([[0, 0, 0, 700, 700, 700, 0, 0], [450, 450, 450, 0, 0, 0, 0, 0]])
    noise = torch.randn(2, 8, 8, generator=torch.Generator().manual_seed(5))
    out = loss.loss_terms(td, timestep, noise)

    abar = CosineSchedule().alphas_cumprod
    x0, valid = td["action"], td["valid"]
    x0 = torch.where(valid[..., None], x0, 0.0)
    noise = torch.where(valid[..., None], noise, 0.0)
    a = abar[timestep].float()[..., None]
    x_t = a.sqrt() * x0 + (1 - a).sqrt() * noise
    with torch.no_grad():
        eps = loss.head(x_t, timestep, td["context"], valid=valid)
    x0_hat = (x_t - (1 - a).sqrt() * eps) / a.sqrt()

    noise_terms, traj_terms, smooth_terms, eot_terms, stage_sums = [], [], [], [], []
    for b in range(2):
        n_valid = int(valid[b].sum())
        for i in range(n_valid):
            traj_terms.append(((x0_hat[b, i] - x0[b, i]) ** 2).mean())
            if timestep[b, i] > 0:
                noise_terms.append(((eps[b, i] - noise[b, i]) ** 2).mean())
            if 1 <= i <= n_valid - 2:
                acc = x0_hat[b, i + 1] - 2 * x0_hat[b, i] + x0_hat[b, i - 1]
                smooth_terms.append((acc**2).sum())
        pos_last = kinematics.tcp_position(normalizer.denormalize(x0_hat[b, n_valid - 1]))
        eot_terms.append(((pos_last - td["final_goal"][b]) ** 2).sum())
        s = torch.zeros(())
        for i in range(n_valid):
            if td["stage_end"][b, i]:
                pos = kinematics.tcp_position(normalizer.denormalize(x0_hat[b, i]))
                s = s + ((pos - td["stage_goal"][b, i]) ** 2).sum()
        stage_sums.append(s)

    expected = {
        "loss_noise": 1.0 * torch.stack(noise_terms).mean(),
        "loss_traj": 1.0 * torch.stack(traj_terms).mean(),
        "loss_smooth": 0.1 * torch.stack(smooth_terms).mean(),
        "loss_eot": 5.0 * torch.stack(eot_terms).mean(),
        "loss_stage": 3.0 * torch.stack(stage_sums).mean(),
    }
    assert sorted(out.keys()) == sorted(expected)
    for key, value in expected.items():
        torch.testing.assert_close(out[key], value, rtol=1e-4, atol=1e-6, msg=key)
    # the geometric terms are not trivially zero on this batch
    assert all(out[k] > 1e-4 for k in expected)


def test_terms_are_weighted_by_their_coefficients(normalizer, kinematics):
    td = _batch()
    timestep = torch.tensor([[0, 0, 0, 700, 700, 700, 0, 0], [450, 450, 450, 0, 0, 0, 0, 0]])
    noise = torch.randn(2, 8, 8)
    base = _loss(normalizer, kinematics).loss_terms(td, timestep, noise)
    coefs = dict(noise_coef=2.0, eot_coef=1.0, stage_coef=6.0, traj_coef=0.5, smooth_coef=1.0)
    scaled = _loss(normalizer, kinematics, **coefs).loss_terms(td, timestep, noise)
    for (name, coef), default in zip(coefs.items(), (1.0, 5.0, 3.0, 1.0, 0.1)):
        key = "loss_" + name[: -len("_coef")]
        torch.testing.assert_close(scaled[key], base[key] * coef / default, msg=key)


def test_padding_is_excluded_from_every_term(normalizer, kinematics):
    loss = _loss(normalizer, kinematics)
    td = _batch()
    pad = ~td["valid"]
    other = td.clone()
    other["action"][pad] = float("nan")
    other["stage_goal"][pad] = 123.0
    other["stage_end"][pad] = True
    other["stage_id"][pad] = 7
    for mode in ("stage", "random_all", "full_sequence", "mixed"):
        loss.timestep_mode = mode
        loss.generator = torch.Generator().manual_seed(11)
        a = loss(td)
        loss.generator = torch.Generator().manual_seed(11)
        b = loss(other)
        for key in loss.out_keys:
            assert torch.equal(a[key], b[key]), (mode, key)


def _stage_masks(stage_id, valid, t):
    """For each window: the set of stages whose tokens are noised, and whether it is whole."""
    result = []
    for b in range(t.shape[0]):
        noised = set(stage_id[b][(t[b] > 0) & valid[b]].tolist())
        whole = all(bool((t[b][(stage_id[b] == s) & valid[b]] > 0).all()) for s in noised)
        result.append((noised, whole))
    return result


@pytest.mark.parametrize("mode", ["stage", "mixed"])
def test_stage_modes_noise_one_or_two_whole_stages_at_one_level(normalizer, kinematics, mode):
    loss = _loss(
        normalizer, kinematics, timestep_mode=mode, generator=torch.Generator().manual_seed(0)
    )
    B, L = 400, 12
    stage_id = torch.tensor([0] * 3 + [1] * 4 + [2] * 5).expand(B, L)
    valid = torch.ones(B, L, dtype=torch.bool)
    valid[::2, 9:] = False
    t = loss.sample_timesteps(stage_id, valid)
    assert t.dtype == torch.long and (t[~valid] == 0).all()
    counts = []
    levels = []
    for b, (noised, whole) in enumerate(_stage_masks(stage_id, valid, t)):
        assert whole and 1 <= len(noised) <= 2
        counts.append(len(noised))
        level = t[b][t[b] > 0].unique()
        assert level.numel() == 1
        levels.append(int(level))
    assert set(counts) == {1, 2}
    levels = torch.tensor(levels)
    if mode == "stage":
        assert levels.min() >= 400 and levels.max() <= 900
        assert levels.min() < 450 and levels.max() > 850
    else:
        assert levels.min() >= 1 and levels.max() <= 1000
        low = (levels < 400).float().mean()
        assert 0.4 < low < 0.6 and levels.max() > 900


@pytest.mark.parametrize("mode", ["stage", "mixed"])
def test_noisy_future_puts_the_tokens_after_the_noised_stages_at_a_higher_level(normalizer, kinematics, mode):
    loss = _loss(
        normalizer, kinematics, timestep_mode=mode, noisy_future=True, generator=torch.Generator().manual_seed(1)
    )
    B, L = 400, 12
    stage_id = torch.tensor([0] * 3 + [1] * 4 + [2] * 5).expand(B, L)
    valid = torch.ones(B, L, dtype=torch.bool)
    valid[::2, 9:] = False
    t = loss.sample_timesteps(stage_id, valid)
    assert (t[~valid] == 0).all()
    saw_future = saw_clean_past = 0
    for b in range(B):
        row, sid = t[b][valid[b]], stage_id[b][valid[b]]
        assert (row[1:] >= row[:-1]).all()  # clean past, then the segment's level, then the noisier future
        for s in sid.unique():
            assert row[sid == s].unique().numel() == 1  # whole stages
        levels = row[row > 0].unique()
        assert 1 <= levels.numel() <= 2
        first_noised = int(sid[row > 0][0])
        chosen = sid[row == levels[0]].unique()
        assert chosen.tolist() == list(range(first_noised, first_noised + chosen.numel()))
        assert chosen.numel() <= 2 or levels.numel() == 1  # (the future's level may equal the segment's)
        saw_future += int(levels.numel() == 2)
        saw_clean_past += int((row == 0).any())
    assert saw_future > 50 and saw_clean_past > 50


def test_noisy_future_off_keeps_the_paper_pattern(normalizer, kinematics):
    on = _loss(normalizer, kinematics, generator=torch.Generator().manual_seed(0))
    assert not on.noisy_future


def test_random_all_and_full_sequence_patterns(normalizer, kinematics):
    B, L = 200, 16
    stage_id = torch.zeros(B, L, dtype=torch.long)
    valid = torch.ones(B, L, dtype=torch.bool)
    valid[:, 12:] = False
    gen = torch.Generator().manual_seed(0)
    t = _loss(normalizer, kinematics, timestep_mode="random_all", generator=gen).sample_timesteps(
        stage_id, valid
    )
    assert (t[valid] >= 1).all() and (t[valid] <= 1000).all() and (t[~valid] == 0).all()
    assert (t[:, :12].unique(dim=1).shape[1]) > 1 and all(
        row[:12].unique().numel() > 6 for row in t
    )
    assert t.min() == 0 and t[valid].min() < 30 and t.max() > 970
    loss = _loss(normalizer, kinematics, timestep_mode="full_sequence", generator=gen)
    t = loss.sample_timesteps(stage_id, valid)
    assert all(row[:12].unique().numel() == 1 for row in t) and (t[~valid] == 0).all()
    assert (t[:, 0] >= 1).all() and t[:, 0].min() < 30 and t[:, 0].max() > 970


def test_full_sequence_is_noise_mse_only():
    loss = DiffusionForcingLoss(_head(), timestep_mode="full_sequence")
    out = loss(_batch())
    assert out["loss_noise"] > 0
    for key in ("loss_eot", "loss_stage", "loss_traj", "loss_smooth"):
        assert out[key].item() == 0.0


def test_forward_uses_a_given_timestep_entry(normalizer, kinematics):
    loss = _loss(normalizer, kinematics, generator=torch.Generator().manual_seed(3))
    td = _batch()
    td["timestep"] = torch.zeros(2, 8, dtype=torch.long)
    out = loss(td)
    # all tokens clean: nothing to denoise, x0_hat == x0
    assert out["loss_noise"].item() == 0.0 and out["loss_traj"].item() == 0.0


def test_gradients_reach_the_head(normalizer, kinematics):
    loss = _loss(normalizer, kinematics, generator=torch.Generator().manual_seed(0))
    out = loss(_batch())
    sum(out.values()).backward()
    grads = [p.grad for p in loss.head.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("key", ["action", "context", "final_goal", "stage_goal"])
def test_non_finite_batch_names_the_key(normalizer, kinematics, key):
    loss = _loss(normalizer, kinematics)
    td = _batch()
    value = td[key].clone()
    if key == "stage_goal":
        value[0, 2] = float("inf")  # a valid stage end
    else:
        value.view(-1)[0] = float("nan")
    td[key] = value
    with pytest.raises(ValueError, match=f"'{key}'"):
        loss(td)


def test_set_keys_and_in_out_keys(normalizer, kinematics):
    loss = _loss(normalizer, kinematics)
    assert loss.out_keys == ["loss_noise", "loss_eot", "loss_stage", "loss_traj", "loss_smooth"]
    loss.set_keys(action="joints", valid="mask")
    assert "joints" in loss.in_keys and "mask" in loss.in_keys
    td = _batch()
    td.rename_key_("action", "joints")
    td.rename_key_("valid", "mask")
    assert torch.isfinite(loss(td)["loss_noise"])
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(bogus="x")


def test_constructor_validation(normalizer):
    with pytest.raises(ValueError, match="timestep_mode"):
        DiffusionForcingLoss(_head(), action_normalizer=normalizer, timestep_mode="nope")
    with pytest.raises(ValueError, match="action_normalizer"):
        DiffusionForcingLoss(_head())
    with pytest.raises(ValueError, match="stage_levels"):
        DiffusionForcingLoss(_head(), action_normalizer=normalizer, stage_levels=(900, 400))


def test_stage_embedding_head_reads_stage_id(normalizer, kinematics):
    loss = DiffusionForcingLoss(
        _head(num_stages=3), action_normalizer=normalizer, kinematics=kinematics
    )
    td = _batch()
    t = torch.full((2, 8), 500)
    noise = torch.randn(2, 8, 8)
    a = loss.loss_terms(td, t, noise)
    td["stage_id"] = (td["stage_id"] + 1) % 3
    b = loss.loss_terms(td, t, noise)
    assert not torch.equal(a["loss_noise"], b["loss_noise"])


def test_context_encoder_fills_a_missing_context(normalizer, kinematics):
    from forge_tree.modules.diffusion.encoders import ContextEncoderModule, StateEncoder

    loss = _loss(normalizer, kinematics, context_encoder=ContextEncoderModule(StateEncoder(5)))
    td = _batch()
    td["observation"] = td.pop("context")
    t = torch.full((2, 8), 500)
    noise = torch.randn(2, 8, 8)
    with_encoder = loss.loss_terms(td, t, noise)
    plain = _loss(normalizer, kinematics).loss_terms(_batch(), t, noise)
    torch.testing.assert_close(with_encoder["loss_noise"], plain["loss_noise"])
    assert "context" not in td.keys()
    with pytest.raises(KeyError, match="context"):
        _loss(normalizer, kinematics).loss_terms(td, t, noise)


def test_relative_tokens_add_the_reference_back_before_fk(normalizer, kinematics):
    """Relative tokens with per-window references give, window by window, the terms of absolute
    tokens whose normalizer mean is shifted by that window's reference."""
    batch = _batch(3)
    gen = torch.Generator().manual_seed(4)
    reference = torch.cat([torch.randn(2, 7, generator=gen) * 0.2, torch.zeros(2, 1)], dim=-1)
    batch["action_reference"] = reference
    timestep = torch.randint(1, 1000, (2, 8), generator=gen)
    noise = torch.randn(2, 8, 8, generator=gen)
    relative = _loss(normalizer, kinematics, relative_actions=True)
    assert "action_reference" in relative.in_keys
    both = relative.loss_terms(batch, timestep, noise)
    rows = []
    for i in range(2):
        shifted = Normalizer(normalizer.mean + reference[i], normalizer.std, clip_sigma=None)
        rows.append(_loss(shifted, kinematics).loss_terms(batch[i : i + 1], timestep[i : i + 1], noise[i : i + 1]))
    for key in ("loss_eot", "loss_stage"):
        expected = (rows[0][key] + rows[1][key]) / 2
        torch.testing.assert_close(both[key], expected)
    absolute = _loss(normalizer, kinematics).loss_terms(batch, timestep, noise)
    assert not torch.allclose(absolute["loss_eot"], both["loss_eot"])  # the reference matters
    torch.testing.assert_close(absolute["loss_noise"], both["loss_noise"])


def test_smooth_gripper_false_leaves_the_gripper_step_out_of_the_smoothness_term(normalizer, kinematics):
    batch = _batch(5)
    action = torch.zeros(2, 8, 8)
    action[:, 4:, 7] = 2.0  # the gripper switches once; the joints hold still
    batch["action"] = action
    clean = torch.zeros(2, 8, dtype=torch.long)  # level 0: x0_hat is the clean token, whatever eps is
    noise = torch.zeros(2, 8, 8)
    with_gripper = _loss(normalizer, kinematics, timestep_mode="mixed").loss_terms(batch, clean, noise)
    without = _loss(normalizer, kinematics, timestep_mode="mixed", smooth_gripper=False).loss_terms(batch, clean, noise)
    # the step gives second differences +2 and -2 (squares 4 + 4) on triples (2,3,4) and (3,4,5); window 1
    # is padding from token 5, so only its first triple counts: (8 + 4) / valid triples, weighted by 0.1
    triples = (batch["valid"][:, 2:] & batch["valid"][:, 1:-1] & batch["valid"][:, :-2]).sum()
    torch.testing.assert_close(with_gripper["loss_smooth"], torch.tensor(0.1 * (8.0 + 4.0) / float(triples)))
    assert float(without["loss_smooth"]) == 0.0
    torch.testing.assert_close(with_gripper["loss_traj"], without["loss_traj"])
