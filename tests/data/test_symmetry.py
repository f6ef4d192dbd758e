"""BaseYawSymmetry against hand computations and rotation matrices; YawAugmentation on sampled windows."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from forge_tree.data.episode import Episode
from forge_tree.data.symmetry import BaseYawSymmetry, StateLayout, YawAugmentation, turned_normalizers
from forge_tree.data.windows import WindowDataset
from forge_tree.modules.diffusion.normalizer import Normalizer
from forge_tree.modules.robot.rotations import quaternion_to_matrix

STACK = StateLayout.for_task("StackCube-v1")


def _ee(layout=STACK) -> BaseYawSymmetry:
    return BaseYawSymmetry(layout=layout, control_mode="pd_ee_delta_pos")


def _rz(a: float) -> torch.Tensor:
    return torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_stackcube_layout_by_hand():
    assert STACK == StateLayout(dim=48, joint=0, points=(18, 25, 32), vectors=(39, 42, 45), quaternions=(21, 28, 35))
    pick = StateLayout.for_task("PickCube-v1")
    assert (pick.dim, pick.points, pick.quaternions, pick.vectors) == (42, (19, 26, 29), (22, 32), (36, 39))


def test_unknown_entries_and_tasks_are_refused():
    with pytest.raises(ValueError, match="'peg_half_size'"):
        StateLayout.from_keys([("qpos", 9), ("peg_half_size", 3)])
    with pytest.raises(ValueError, match="no qpos"):
        StateLayout.from_keys([("tcp_pose", 7)])
    with pytest.raises(ValueError, match="PlugCharger-v1.*StackCube-v1"):
        StateLayout.for_task("PlugCharger-v1")
    with pytest.raises(ValueError, match="control_mode"):
        BaseYawSymmetry(layout=STACK, control_mode="pd_joint_delta_pos")


def test_points_vectors_and_joint_by_hand():
    sym, a = _ee(), math.pi / 2
    obs = torch.zeros(48)
    obs[0] = 0.1
    obs[18:21] = torch.tensor([0.0, 0.2, 0.3])  # 0.615 in front of the base, 0.2 to its left
    obs[39:42] = torch.tensor([1.0, 0.0, -0.5])
    obs[21:25] = torch.tensor([1.0, 0.0, 0.0, 0.0])
    out = sym.observation(obs, torch.tensor(a))
    assert out[0].item() == pytest.approx(0.1 + a)
    torch.testing.assert_close(out[18:21], torch.tensor([-0.615 - 0.2, 0.615, 0.3]), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[39:42], torch.tensor([0.0, 1.0, -0.5]), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[21:25], torch.tensor([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)]))
    torch.testing.assert_close(out[1:18], obs[1:18])  # other joints and every velocity stay


def test_quaternion_turn_is_a_left_rotation_about_z():
    sym = _ee()
    q = torch.nn.functional.normalize(torch.randn(6, 4, generator=torch.Generator().manual_seed(0)), dim=-1)
    for a in (0.3, -1.2):
        turned = quaternion_to_matrix(sym.quaternion(q, torch.tensor(a)))
        torch.testing.assert_close(turned, _rz(a) @ quaternion_to_matrix(q), atol=1e-6, rtol=0)
    back = sym.quaternion(sym.quaternion(q, torch.tensor(0.7)), torch.tensor(-0.7))
    torch.testing.assert_close(back, q, atol=1e-6, rtol=0)


def test_actions_per_control_mode():
    a = torch.tensor(0.4)
    ee = torch.tensor([0.3, -0.1, 0.2, -1.0])
    turned = _ee().action(ee, a)
    torch.testing.assert_close(turned[:3], _rz(0.4) @ ee[:3])
    assert turned[3] == -1.0
    joints = torch.arange(8, dtype=torch.float32) / 10
    absolute = BaseYawSymmetry(layout=STACK, control_mode="pd_joint_pos")
    relative = BaseYawSymmetry(layout=STACK, control_mode="pd_joint_pos", action_frame="relative")
    torch.testing.assert_close(absolute.action(joints, a), joints + torch.eye(8)[0] * 0.4)
    torch.testing.assert_close(relative.action(joints, a), joints)  # target and reference both turn
    torch.testing.assert_close(relative.joint_reference(joints, a), joints + torch.eye(8)[0] * 0.4)
    torch.testing.assert_close(_ee().joint_reference(joints, a), joints)


def _identity(dim: int) -> Normalizer:
    return Normalizer(torch.zeros(dim), torch.ones(dim), clip_sigma=None)


def test_augmentation_turns_each_window_by_one_angle_in_range():
    sym = _ee()
    aug = YawAugmentation(symmetry=sym, max_angle=0.25, observation_normalizer=_identity(48),
                          action_normalizer=_identity(4))
    gen = torch.Generator().manual_seed(1)
    batch = TensorDict({
        "observation": torch.randn(64, 2, 48, generator=gen),
        "action": torch.randn(64, 16, 4, generator=gen),
        "stage_goal": torch.randn(64, 16, 3, generator=gen),
        "final_goal": torch.randn(64, 3, generator=gen),
    }, [64])
    torch.manual_seed(5)
    out = aug(batch.clone())
    angle = out["observation"][:, 0, 0] - batch["observation"][:, 0, 0]  # the first joint moved by the turn
    assert angle.abs().max() <= 0.25 + 1e-6 and angle.abs().max() > 0.2 and angle.std() > 0.1
    a = angle[:, None]
    torch.testing.assert_close(out["observation"], sym.observation(batch["observation"], a), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["action"], sym.action(batch["action"], a), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["stage_goal"], sym.point(batch["stage_goal"], a), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["final_goal"], sym.point(batch["final_goal"], angle), atol=1e-5, rtol=0)
    torch.manual_seed(5)
    torch.testing.assert_close(aug(batch.clone())["action"], out["action"])  # reproducible under a seed
    with pytest.raises(ValueError, match="max_angle"):
        YawAugmentation(symmetry=sym, max_angle=0.0, observation_normalizer=_identity(48),
                        action_normalizer=_identity(4))


def test_turned_statistics_cover_the_turned_tcp():
    """The TCP points down with one yaw in every row: only turned statistics see its quaternion vary."""
    obs = torch.zeros(200, 48)
    obs[:, 21:25] = torch.tensor([0.0, 0.7071, 0.7071, 0.0])
    obs[:, 18:21] = torch.randn(200, 3, generator=torch.Generator().manual_seed(0)) * 0.05
    actions = torch.zeros(200, 4)
    act_norm, obs_norm = turned_normalizers(obs, actions, symmetry=_ee(), max_angle=0.3)
    assert ((obs_norm.std[22:24] > 0.03) & (obs_norm.std[22:24] < 0.1)).all()  # x and y swing by 0.7 sin(a / 2)
    turned = _ee().observation(obs, torch.full((200,), 0.3))
    assert (obs_norm.normalize(turned)[:, 21:25].abs() < 3).all()  # the largest turn is inside the clip


def _episode(env_id: str = "StackCube-v1", steps: int = 40) -> Episode:
    gen = np.random.default_rng(0)
    obs = gen.normal(size=(steps + 1, 48)).astype(np.float32) * 0.1
    obs[:, 21:25] = np.array([0.0, 0.7071, 0.7071, 0.0], dtype=np.float32)
    return Episode(
        actions=gen.uniform(-0.5, 0.5, size=(steps, 4)).astype(np.float32),
        observations=obs, success=np.zeros(steps, bool), stage_id=np.repeat([0, 1], steps // 2),
        tcp_pose=np.concatenate([obs[:, 18:25]], axis=1), env_id=env_id, control_mode="pd_ee_delta_pos", seed=0,
    )


def test_window_dataset_samples_turned_windows_and_keeps_its_own():
    ds = WindowDataset([_episode()], horizon=8, min_valid=2, observation_history=2, padding="hold",
                       yaw_augmentation=0.3)
    plain = WindowDataset([_episode()], horizon=8, min_valid=2, observation_history=2, padding="hold")
    assert plain.augmentation is None and ds.augmentation.max_angle == 0.3
    spread = ds.observation_normalizer.std[22:24]  # the TCP quaternion's x and y; constant without the turn
    assert ((spread > 0.03) & (spread < 0.1)).all() and not torch.allclose(plain.observation_normalizer.std[22:24], spread)
    stored = ds.windows["observation"].clone()
    torch.manual_seed(0)
    batch = ds.replay_buffer(batch_size=16).sample()
    raw = ds.observation_normalizer.denormalize(batch["observation"])
    assert not torch.isin(raw[:, -1, 0], ds.observation_normalizer.denormalize(stored)[:, -1, 0]).all()
    torch.testing.assert_close(ds.windows["observation"], stored)  # the stored windows never turn
    with pytest.raises(ValueError, match="yaw_augmentation"):
        WindowDataset([_episode()], horizon=8, min_valid=2, yaw_augmentation=-0.1)
    with pytest.raises(ValueError, match="no state layout for 'PegInsertionSide-v1'"):
        WindowDataset([_episode("PegInsertionSide-v1")], horizon=8, min_valid=2, yaw_augmentation=0.3)
