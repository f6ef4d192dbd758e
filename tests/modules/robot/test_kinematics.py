import numpy as np
import torch

from forge_tree.modules.robot.kinematics import PandaKinematics
from forge_tree.modules.scene.predicates import aligned_rotation_violation
from forge_tree.modules.robot.rotations import quaternion_to_matrix


def test_fk_matches_simulator_tcp_over_a_demo(stackcube_episodes):
    kin = PandaKinematics()
    ep = stackcube_episodes[0]
    qpos = torch.as_tensor(ep.observations[:, :7])  # state obs starts with the 9 robot joint positions
    with torch.no_grad():
        fk = kin.tcp_position(qpos).numpy()
    err = np.linalg.norm(fk - ep.tcp_pose[:, :3], axis=-1)
    assert err.max() < 1e-3, err.max()


def test_fk_orientation_matches_simulator_tcp_over_a_demo(stackcube_episodes):
    """The attach model turns held objects with this rotation, so it must be ManiSkill's TCP frame."""
    kin = PandaKinematics(dtype=torch.float64)
    ep = stackcube_episodes[0]
    qpos = torch.as_tensor(ep.observations[:, :7], dtype=torch.float64)
    with torch.no_grad():
        fk = kin.tcp_pose(qpos)[..., :3, :3]
    sim = quaternion_to_matrix(torch.as_tensor(ep.tcp_pose[:, 3:], dtype=torch.float64))
    angle = aligned_rotation_violation(fk, sim, axis=None, tolerance=0.0)
    assert angle.max() < 1e-3, angle.max()


def test_batched_shapes_and_gradients():
    kin = PandaKinematics(dtype=torch.float64)
    q = (torch.rand(3, 4, 8, dtype=torch.float64) - 0.5).requires_grad_()
    assert kin.tcp_position(q).shape == (3, 4, 3)
    start, end, radius = kin.link_capsules(q)
    assert start.shape == end.shape == (3, 4, radius.numel(), 3)
    # the hand capsule's segment ends one radius short of the TCP along the approach axis (z of the
    # TCP frame), so its cap reaches exactly the TCP
    tcp = kin.tcp_position(q)
    approach = kin.tcp_pose(q)[..., :3, 2]
    assert torch.allclose(end[..., -1, :] + radius[-1] * approach, tcp)
    assert torch.allclose((tcp - end[..., -1, :]).norm(dim=-1), radius[-1].expand(3, 4))
    torch.autograd.gradcheck(lambda x: kin.tcp_position(x), (q[:1, :1],))


def test_arm_geometry_is_one_pass_of_the_same_values():
    kin = PandaKinematics(dtype=torch.float64)
    q = torch.rand(2, 3, 8, dtype=torch.float64) - 0.5
    geometry = kin.arm_geometry(q)
    start, end, radius = kin.link_capsules(q)
    assert torch.allclose(geometry.tcp_position, kin.tcp_position(q))
    assert torch.allclose(geometry.tcp_rotation, kin.tcp_pose(q)[..., :3, :3])
    assert torch.equal(geometry.capsule_start, start) and torch.equal(geometry.capsule_end, end)
    assert torch.equal(geometry.capsule_radius, radius)


def test_hand_capsule_stops_at_the_fingertips_over_a_top_down_demo(stackcube_episodes):
    # over a whole top-down StackCube demo the lowest point of the hand capsule is the TCP: the
    # capsule never reaches below the fingertips, so it can be checked against the table
    kin = PandaKinematics()
    qpos = torch.as_tensor(stackcube_episodes[0].observations[:, :7])
    with torch.no_grad():
        start, end, radius = kin.link_capsules(qpos)
        tcp = kin.tcp_position(qpos)
    lowest = torch.minimum(start[:, -1, 2], end[:, -1, 2]) - radius[-1]
    assert torch.allclose(lowest, tcp[:, 2], atol=2e-3)


def test_zero_configuration_hand_computed():
    kin = PandaKinematics(base_position=(0.0, 0.0, 0.0))
    # q = 0: link7 at (0.088, 0, 1.033); the hand and TCP hang 0.107 + 0.1034 below it
    tcp = kin.tcp_position(torch.zeros(7))
    assert torch.allclose(tcp, torch.tensor([0.088, 0.0, 1.033 - 0.107 - 0.1034]), atol=1e-4)


def test_too_few_joints_named():
    import pytest

    with pytest.raises(ValueError, match="at least 7"):
        PandaKinematics().tcp_position(torch.zeros(2, 6))


def test_the_chain_product_equals_pytorch_kinematics_with_its_gradient():
    """Every frame of the hand-composed chain is pytorch-kinematics' own FK of the same URDF (float32 rounding)."""
    kin = PandaKinematics()
    low, high = kin.joint_limits
    q = (low + (high - low) * torch.rand(64, 7, generator=torch.Generator().manual_seed(0))).requires_grad_(True)
    rotation, position = kin.frames(q)
    reference = kin._chain.forward_kinematics(q, end_only=False)
    expected = torch.stack([reference[name].get_matrix() for name in kin._frame_names], dim=-3)
    torch.testing.assert_close(rotation, expected[..., :3, :3], rtol=0.0, atol=1e-6)
    torch.testing.assert_close(position, expected[..., :3, 3], rtol=0.0, atol=1e-6)
    (mine,) = torch.autograd.grad(rotation.sum() + 3 * position.sum(), q)
    (theirs,) = torch.autograd.grad(expected[..., :3, :3].sum() + 3 * expected[..., :3, 3].sum(), q)
    torch.testing.assert_close(mine, theirs, rtol=0.0, atol=1e-5)
    pose = kin.tcp_pose(q)
    torch.testing.assert_close(pose[..., :3, 3], kin.tcp_position(q))
    assert torch.equal(pose[..., 3, :], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(64, 4))
