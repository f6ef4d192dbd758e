import pytest
import torch

from forge_tree.modules.robot.action_spaces import (
    EEDisplacements,
    EEPoseDisplacements,
    JointTargets,
    action_space,
    euler_xyz_matrix,
)
from forge_tree.modules.robot.kinematics import PandaKinematics

_READY = torch.tensor([0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.785])  # a grasp-ready Panda pose


@pytest.fixture(scope="module")
def kinematics():
    return PandaKinematics()


def _axes(kinematics, joints):
    rotation, _ = kinematics.frames(joints, ["panda_hand_tcp"])
    return rotation[..., 0, :, :]


def test_a_plan_of_displacements_moves_the_tcp_by_their_sum_and_keeps_its_orientation(kinematics):
    space = EEDisplacements(kinematics)
    plan = torch.tensor([[0.2, 0.0, 0.0, 1.0], [0.0, -0.3, 0.1, 1.0], [0.0, 0.0, -0.4, -1.0]])
    targets = space.joint_targets(plan, _READY)
    assert targets.shape == (3, 8)
    start = kinematics.tcp_position(_READY)
    # token k's TCP: the start plus 0.1 m times the displacements so far (hand-summed)
    expected = start + 0.1 * torch.tensor([[0.2, 0.0, 0.0], [0.2, -0.3, 0.1], [0.2, -0.3, -0.3]])
    assert torch.allclose(kinematics.tcp_position(targets), expected, atol=1e-3)
    turn = _axes(kinematics, targets) - _axes(kinematics, _READY)
    assert turn.abs().max() < 0.02
    assert torch.equal(targets[:, -1], plan[:, -1])  # the gripper command is copied


def test_displacements_past_the_limit_are_clipped_to_ten_centimetres(kinematics):
    space = EEDisplacements(kinematics)
    far = space.joint_targets(torch.tensor([[3.0, 0.0, 0.0, 1.0]]), _READY)
    moved = kinematics.tcp_position(far[0]) - kinematics.tcp_position(_READY)
    assert torch.allclose(moved, torch.tensor([0.1, 0.0, 0.0]), atol=2e-3)


def test_joint_targets_are_batched_and_carry_gradients_to_the_tokens(kinematics):
    space = EEDisplacements(kinematics)
    plans = torch.zeros(2, 3, 4, 4, requires_grad=True)  # [S, B, L, 4]
    targets = space.joint_targets(plans, _READY)
    assert targets.shape == (2, 3, 4, 8)
    kinematics.tcp_position(targets)[..., 0].sum().backward()
    assert plans.grad[..., 0].abs().min() > 0  # a displacement along x moves the TCP along x


def test_still_and_bounds_per_control_mode(kinematics):
    observation = torch.arange(48.0)
    joints = JointTargets(kinematics)
    assert joints.still(observation).tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.0]
    plan = torch.randn(5, 8)
    assert torch.equal(joints.joint_targets(plan, observation), plan)
    ee = action_space("pd_ee_delta_pos", kinematics)
    assert ee.still(observation).tolist() == [0.0] * 4
    low, high = ee.bounds()
    assert low.tolist() == [-1.0] * 4 and high.tolist() == [1.0] * 4
    with pytest.raises(ValueError, match="unsupported control_mode 'pd_joint_vel'"):
        action_space("pd_joint_vel", kinematics)
    with pytest.raises(ValueError, match="4-D actions"):
        ee.joint_targets(torch.zeros(3, 8), observation)


def test_a_pose_plan_without_turns_is_the_displacement_plan(kinematics):
    plan = torch.tensor([[0.2, 0.0, 0.0, 1.0], [0.0, -0.3, 0.1, 1.0], [0.0, 0.0, -0.4, -1.0]])
    turnless = torch.cat([plan[:, :3], torch.zeros(3, 3), plan[:, 3:]], dim=-1)
    pose = action_space("pd_ee_delta_pose", kinematics)
    assert pose.dim == 7 and pose.still(torch.arange(48.0)).tolist() == [0.0] * 7
    assert torch.allclose(pose.joint_targets(turnless, _READY), EEDisplacements(kinematics).joint_targets(plan, _READY))
    with pytest.raises(ValueError, match="pd_ee_delta_pose plans have 7-D actions"):
        pose.joint_targets(plan, _READY)


def test_turns_rotate_the_tcp_about_the_root_axes_as_maniskill_reads_them(kinematics):
    """Two tokens turning 0.05 rad about x, then a clipped turn (norm 2) about y: R_target = Ry(-0.1) Rx(-0.1) R,
    from ManiSkill's -rot_limit per unit and its norm clip."""
    from mani_skill.utils.geometry.rotation_conversions import euler_angles_to_matrix

    space = EEPoseDisplacements(kinematics)
    plan = torch.tensor([[0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0]] * 2 + [[0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 1.0]])
    targets = space.joint_targets(plan, _READY)
    start = _axes(kinematics, _READY)
    expected = euler_angles_to_matrix(torch.tensor([0.0, -0.1, 0.0]), "XYZ") @ euler_angles_to_matrix(
        torch.tensor([-0.1, 0.0, 0.0]), "XYZ") @ start
    assert torch.allclose(_axes(kinematics, targets[-1]), expected, atol=3e-3)
    assert torch.allclose(kinematics.tcp_position(targets[-1]), kinematics.tcp_position(_READY), atol=2e-3)
    angles = torch.randn(5, 3)
    assert torch.allclose(euler_xyz_matrix(angles), euler_angles_to_matrix(angles, "XYZ"), atol=1e-6)


def test_turn_tokens_carry_gradients_to_the_tcp_orientation(kinematics):
    space = EEPoseDisplacements(kinematics)
    plan = torch.zeros(2, 7, requires_grad=True)
    _axes(kinematics, space.joint_targets(plan, _READY))[..., 0, 1].sum().backward()  # the x axis's y entry
    assert plan.grad[:, 5].abs().min() > 0  # a turn about z moves it


def test_solving_all_tokens_at_once_lands_each_on_its_goal_as_solving_them_one_by_one_does(kinematics):
    """A 16-token arc of 2-3 cm steps: with knots every 8 tokens every TCP is within 1 mm of the start plus
    0.1 m times the displacements so far, the orientation kept, and the joints are those of a solve at
    every token (knot_spacing=1, the arm walked token by token) to 0.05 rad: the arm is redundant, and
    after 40 cm of arc the two solves hold the same TCP with the elbow about 0.03 rad apart."""
    angle = torch.linspace(0, 3.0, 16)
    plan = torch.stack([0.25 * angle.cos(), 0.25 * angle.sin(), torch.full((16,), -0.15), torch.ones(16)], dim=-1)
    targets = EEDisplacements(kinematics).joint_targets(plan, _READY)
    expected = kinematics.tcp_position(_READY) + 0.1 * plan[:, :3].cumsum(0)
    assert (kinematics.tcp_position(targets) - expected).norm(dim=-1).max() < 1e-3
    assert (_axes(kinematics, targets) - _axes(kinematics, _READY)).abs().max() < 0.01
    walked = EEDisplacements(kinematics, knot_spacing=1).joint_targets(plan, _READY)
    assert (targets - walked).abs().max() < 0.05
    with pytest.raises(ValueError, match="knot_spacing must be >= 1"):
        EEDisplacements(kinematics, knot_spacing=0)


def test_the_gradient_of_the_tcp_path_is_the_displacements_sum(kinematics):
    """TCP_k = TCP_0 + 0.1 sum_{j <= k} a_j, so dTCP_k / da_j is 0.1 I for j <= k and 0 after: the
    implicit derivative of the solved joints gives it to 1e-3 (a hand computation, no finite differences)."""
    plan = torch.tensor([[0.2, 0.1, -0.1, 1.0], [0.1, -0.2, 0.0, 1.0], [0.0, 0.2, 0.1, -1.0]])

    def tcp_path(displacements):
        return kinematics.tcp_position(EEDisplacements(kinematics).joint_targets(
            torch.cat([displacements, plan[:, 3:]], dim=-1), _READY))

    jacobian = torch.autograd.functional.jacobian(tcp_path, plan[:, :3])  # [3 tokens, 3, 3 tokens, 3]
    expected = torch.zeros(3, 3, 3, 3)
    for k in range(3):
        for j in range(k + 1):
            expected[k, :, j, :] = 0.1 * torch.eye(3)
    assert (jacobian - expected).abs().max() < 1e-3
