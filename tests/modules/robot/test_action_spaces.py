import pytest
import torch

from forge_tree.modules.robot.action_spaces import EEDisplacements, JointTargets, action_space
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
