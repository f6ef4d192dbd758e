import numpy as np
import pytest
import torch

from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.data.episode import episode_tcp_positions
from forge_tree.data.windows import WindowDataset


@pytest.fixture(scope="module")
def dataset(stackcube_demo_dir):
    return WindowDataset.from_path(stackcube_demo_dir, horizon=64)


def test_window_shapes(dataset, stackcube_episodes):
    w = dataset.windows
    n = sum(len(e) - 16 + 1 for e in stackcube_episodes)  # min_valid = L // 4
    assert w.batch_size == torch.Size([n])
    assert w["action"].shape == (n, 64, 8)
    assert w["observation"].shape == (n, 48)
    for key in ("stage_id", "stage_end", "valid", "phase"):
        assert w[key].shape == (n, 64)
    assert w["stage_goal"].shape == (n, 64, 3)
    assert w["final_goal"].shape == (n, 3)


def test_padding_and_masks_against_the_episode(dataset, stackcube_episodes):
    ep = stackcube_episodes[0]
    T = len(ep)
    last_start = T - 16  # the last window of episode 0 has exactly 16 real tokens
    w = dataset.windows[last_start]
    assert w["valid"].sum() == 16 and w["valid"][:16].all()
    raw = dataset.action_normalizer.denormalize(w["action"])
    clipped = torch.as_tensor(ep.actions).clamp(*dataset.action_normalizer.bounds())
    assert torch.allclose(raw[:16], clipped[last_start:], atol=1e-5)
    assert torch.allclose(raw[16:], clipped[-1].expand(48, -1), atol=1e-5)  # padding holds still
    assert not w["stage_end"][16:].any()  # no stage ends on padding
    tcp = episode_tcp_positions(ep)
    assert torch.allclose(w["final_goal"], torch.as_tensor(tcp[T]))


def test_stage_end_and_goals_hand_checked(dataset, stackcube_episodes):
    ep = stackcube_episodes[0]
    w = dataset.windows[0]
    ends = [s["end"] for s in ep.stages if s["end"] < 64]
    assert w["stage_end"].nonzero().squeeze(-1).tolist() == ends
    tcp = episode_tcp_positions(ep)
    first_end = ep.stages[0]["end"]
    assert torch.allclose(w["stage_goal"][0], torch.as_tensor(tcp[first_end + 1]))
    assert w["stage_id"][0] == 0 and w["stage_id"][first_end + 1] == 1
    assert torch.allclose(w["final_goal"], torch.as_tensor(tcp[64]))


def test_normalization_round_trip_and_stats_stored(dataset, stackcube_demo_dir):
    z = torch.randn(5, 8, generator=torch.Generator().manual_seed(0)).clamp(-2.9, 2.9)  # inside the clip
    x = z * dataset.action_normalizer.std + dataset.action_normalizer.mean
    z = dataset.action_normalizer.normalize(x)
    assert torch.allclose(dataset.action_normalizer.denormalize(z), x, atol=1e-5)
    stored = torch.load(stackcube_demo_dir / "normalization.pt", weights_only=True)
    again = Normalizer.from_state_dict(stored["action"])
    assert torch.equal(again.mean, dataset.action_normalizer.mean)
    assert torch.equal(again.std, dataset.action_normalizer.std)


def test_clip_at_three_sigma():
    norm = Normalizer(torch.zeros(2), torch.ones(2))
    assert norm.normalize(torch.tensor([5.0, -9.0])).tolist() == [3.0, -3.0]


def test_replay_buffer_and_reproducible_sampling(dataset):
    rb = dataset.replay_buffer(batch_size=8)
    assert rb.sample()["action"].shape == (8, 64, 8)
    a = dataset.sample(4, generator=torch.Generator().manual_seed(1))
    b = dataset.sample(4, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a["action"], b["action"])


def test_too_short_dataset_explains_minimum(stackcube_episodes):
    ep = stackcube_episodes[0]
    short = type(ep)(**{**ep.__dict__, "actions": ep.actions[:5], "observations": ep.observations[:6],
                        "success": ep.success[:5], "stage_id": ep.stage_id[:5], "phase": ep.phase[:5],
                        "tcp_pose": ep.tcp_pose[:6], "scene": None})
    with pytest.raises(ValueError, match="min_valid=16"):
        WindowDataset([short], horizon=64)


def test_episode_without_labels_points_to_parser(stackcube_episodes):
    ep = stackcube_episodes[0]
    bare = type(ep)(**{**ep.__dict__, "stage_id": None, "phase": None})
    with pytest.raises(ValueError, match="label_missing=True"):
        WindowDataset([bare], horizon=64)


def test_fk_fallback_when_no_tcp_recorded(stackcube_episodes):
    ep = stackcube_episodes[0]
    bare = type(ep)(**{**ep.__dict__, "tcp_pose": None})
    assert np.abs(episode_tcp_positions(bare) - ep.tcp_pose[:, :3]).max() < 1e-3


def test_relative_frame_tokens_are_targets_minus_the_first_joint_positions(dataset, stackcube_demo_dir):
    relative = WindowDataset.from_path(stackcube_demo_dir, horizon=64, action_frame="relative")
    assert relative.action_frame == "relative"
    w, a = relative.windows, dataset.windows
    raw_obs = dataset.observation_normalizer.denormalize(w["observation"][:50])
    torch.testing.assert_close(w["action_reference"][:50, :7], raw_obs[:, :7], atol=1e-4, rtol=0)
    assert (w["action_reference"][:, 7] == 0).all()  # the gripper command stays absolute
    back = relative.action_normalizer.denormalize(w["action"]) + w["action_reference"].unsqueeze(1)
    absolute = dataset.action_normalizer.denormalize(a["action"])
    # equal wherever neither frame clipped the token at 3 sigma
    unclipped = (w["action"].abs() < 2.999) & (a["action"].abs() < 2.999) & w["valid"].unsqueeze(-1)
    assert unclipped.expand_as(w["action"])[w["valid"]].float().mean() > 0.95
    torch.testing.assert_close(back[unclipped], absolute[unclipped], atol=1e-4, rtol=0)
    # relative statistics are those of the valid window tokens
    valid_tokens = relative.action_normalizer.denormalize(w["action"])[w["valid"]]
    assert valid_tokens[:, :7].mean(0).abs().max() < 0.1
    with pytest.raises(ValueError, match="action_frame"):
        WindowDataset.from_path(stackcube_demo_dir, horizon=64, action_frame="delta")


def _counting_episode(length: int = 30, seed: int = 0):
    """An episode whose observation t is t in every entry, with two stages."""
    from forge_tree.data.episode import Episode

    obs = np.repeat(np.arange(length + 1, dtype=np.float32)[:, None], 48, axis=1)
    actions = np.zeros((length, 8), dtype=np.float32)
    actions[:, :7] = np.linspace(0, 1, length, dtype=np.float32)[:, None]
    actions[:, 7] = np.where(np.arange(length) < length // 2, 1.0, -1.0)
    stage = (np.arange(length) >= length // 2).astype(np.int64)
    tcp = np.zeros((length + 1, 7), dtype=np.float32)
    return Episode(actions=actions, observations=obs, success=np.zeros(length, bool), stage_id=stage,
                   phase=stage.copy(), tcp_pose=tcp, env_id="StackCube-v1", seed=seed)


def test_observation_history_stacks_the_past_oldest_first_repeating_the_first():
    ep = _counting_episode()
    ds = WindowDataset([ep], horizon=8, min_valid=2, observation_history=3)
    raw = ds.observation_normalizer.denormalize(ds.windows["observation"])  # [W, 3, 48]
    assert raw.shape == (29, 3, 48)
    first_entry = raw[..., 0].round()
    assert first_entry[0].tolist() == [0, 0, 0]
    assert first_entry[1].tolist() == [0, 0, 1]
    assert first_entry[5].tolist() == [3, 4, 5]
    # the newest frame is the one a history-free dataset gives; the action reference reads it
    flat = WindowDataset([ep], horizon=8, min_valid=2)
    torch.testing.assert_close(ds.windows["observation"][:, -1], flat.windows["observation"])
    assert ds.observation_dim == 48 and ds.observation_history == 3
    with pytest.raises(ValueError, match="observation_history must be >= 1"):
        WindowDataset([ep], horizon=8, observation_history=0)


def test_max_episodes_keeps_the_lowest_seeds(tmp_path):
    from forge_tree.data.trajectories import write_trajectories

    episodes = [_counting_episode(length=20 + s, seed=s) for s in (3, 1, 2)]
    write_trajectories(tmp_path / "demos.h5", episodes, env_id="StackCube-v1")
    two = WindowDataset.from_path(tmp_path, horizon=8, min_valid=2, max_episodes=2)
    assert two.num_episodes == 2 and len(two) == (21 - 1) + (22 - 1)  # seeds 1 and 2
    with pytest.raises(ValueError, match="max_episodes=4, but .* holds 3 episodes"):
        WindowDataset.from_path(tmp_path, horizon=8, max_episodes=4)


def test_hold_padding_trains_the_held_last_action_and_keeps_stage_ends_real():
    ep = _counting_episode()
    T = len(ep)
    masked = WindowDataset([ep], horizon=8, min_valid=2, action_frame="relative")
    held = WindowDataset([ep], horizon=8, min_valid=2, action_frame="relative", padding="hold")
    assert held.padding == "hold" and len(held) == len(masked) == T - 1
    assert held.windows["valid"].all()
    assert not masked.windows["valid"][-1, 2:].any()  # the last window: 2 real tokens, 6 masked
    # the same raw tokens either way; padding repeats the last target, relative to the window's start
    a = held.action_normalizer.denormalize(held.windows["action"][-1])
    ref = held.windows["action_reference"][-1]
    last = torch.as_tensor(ep.actions[-1]).float() - ref
    torch.testing.assert_close(a[2:], last.expand(6, -1), atol=1e-4, rtol=0)
    torch.testing.assert_close(held.windows["stage_end"], masked.windows["stage_end"])
    assert held.windows["stage_end"][-1].tolist() == [False, True] + [False] * 6
    with pytest.raises(ValueError, match=r"padding must be one of \['masked', 'hold'\], got 'zeros'"):
        WindowDataset([ep], horizon=8, padding="zeros")


def _displacement_episode(length: int = 12):
    from forge_tree.data.episode import Episode

    actions = np.full((length, 4), 0.1, dtype=np.float32)
    actions[:, 3] = np.where(np.arange(length) < length // 2, 1.0, -1.0)
    obs = np.random.default_rng(0).normal(size=(length + 1, 48)).astype(np.float32)
    stage = (np.arange(length) >= length // 2).astype(np.int64)
    return Episode(actions=actions, observations=obs, success=np.zeros(length, bool), stage_id=stage,
                   phase=stage.copy(), tcp_pose=np.zeros((length + 1, 7), np.float32), env_id="StackCube-v1",
                   control_mode="pd_ee_delta_pos", seed=0)


def test_hold_padding_of_displacements_is_zero_with_the_last_gripper_command():
    ep = _displacement_episode()
    held = WindowDataset([ep], horizon=8, min_valid=2, padding="hold")
    last = held.action_normalizer.denormalize(held.windows["action"][-1])  # 2 real tokens, then 6 held
    torch.testing.assert_close(last[:2], torch.as_tensor(ep.actions[-2:]), atol=1e-5, rtol=0)
    torch.testing.assert_close(last[2:], torch.tensor([0.0, 0.0, 0.0, -1.0]).expand(6, 4), atol=1e-5, rtol=0)

