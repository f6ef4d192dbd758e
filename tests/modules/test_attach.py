from __future__ import annotations

import torch

from forge_tree.modules.attach import attach_rollout, gripper_closed, gripper_switches


def _path(*points):
    return torch.tensor(points, dtype=torch.float64)


CUBES = _path([0.0, 0.0, 0.02], [0.2, 0.0, 0.02])


def test_object_follows_the_tcp_while_closed_and_stays_after_release():
    tcp = _path(
        [0.0, 0.0, 0.10], [0.0, 0.0, 0.03], [0.0, 0.0, 0.03], [0.1, 0.1, 0.2], [0.1, 0.1, 0.05], [0.1, 0.1, 0.3]
    )
    closed = torch.tensor([False, False, True, True, False, False])
    out = attach_rollout(tcp, closed, CUBES)
    offset = CUBES[0] - tcp[2]
    assert torch.equal(out.held[:, 0], torch.tensor([False, False, True, True, False, False]))
    assert torch.allclose(out.object_position[3, 0], tcp[3] + offset)
    assert torch.allclose(out.object_position[-1, 0], tcp[3] + offset)  # released on token 4, left there
    assert torch.equal(out.object_position[:, 1], CUBES[1].expand(6, 3))  # the other cube never moves
    assert not out.held[:, 1].any()


def test_closing_out_of_reach_catches_nothing():
    tcp = _path([0.0, 0.0, 0.2], [0.0, 0.0, 0.2], [0.1, 0.0, 0.3])
    out = attach_rollout(tcp, torch.tensor([False, True, True]), CUBES, grasp_radius=0.03)
    assert not out.held.any()
    assert torch.equal(out.object_position, CUBES.expand(3, 2, 3))


def test_the_nearest_object_is_caught():
    close_pair = _path([0.0, 0.0, 0.02], [0.0, 0.02, 0.02])
    tcp = _path([0.0, 0.015, 0.02], [0.0, 0.015, 0.02], [0.0, 0.015, 0.2])
    out = attach_rollout(tcp, torch.tensor([False, True, True]), close_pair, grasp_radius=0.05)
    assert torch.equal(out.held[-1], torch.tensor([False, True]))


def test_staying_closed_does_not_grasp_what_the_gripper_reaches_later():
    tcp = _path([0.0, 0.0, 0.2], [0.0, 0.0, 0.02], [0.0, 0.0, 0.2])
    out = attach_rollout(tcp, torch.tensor([True, True, True]), CUBES, was_closed=True)
    assert not out.held.any()


def test_an_object_held_before_the_plan_moves_with_the_offset_from_the_start():
    tcp_start = _path(0.0, 0.0, 0.03)
    tcp = _path([0.0, 0.0, 0.1], [0.05, 0.0, 0.2])
    out = attach_rollout(
        tcp, torch.tensor([True, True]), CUBES, held=torch.tensor([True, False]), tcp_start=tcp_start
    )
    assert torch.allclose(out.object_position[-1, 0], tcp[-1] + (CUBES[0] - tcp_start))


def test_positions_are_differentiable_in_the_tcp():
    tcp = _path([0.0, 0.0, 0.03], [0.0, 0.0, 0.03], [0.1, 0.0, 0.2]).requires_grad_()
    out = attach_rollout(tcp, torch.tensor([False, True, True]), CUBES)
    out.object_position[-1, 0, 0].backward()
    # carried: p_cube + (tcp_last - tcp_close), the offset frozen at the closing token
    assert torch.allclose(tcp.grad[:, 0], torch.tensor([0.0, -1.0, 1.0], dtype=torch.float64))


def test_batched_plans_are_independent():
    tcp = _path([0.0, 0.0, 0.03], [0.0, 0.0, 0.03], [0.1, 0.0, 0.2]).expand(2, 3, 3)
    closed = torch.tensor([[False, True, True], [False, False, False]])
    out = attach_rollout(tcp, closed, CUBES)
    assert out.object_position.shape == (2, 3, 2, 3)
    assert out.held[0, -1, 0] and not out.held[1].any()


def test_gripper_closed_and_switches():
    gripper = torch.tensor([1.0, 0.3, -0.2, -1.0, 1.0])
    assert torch.equal(gripper_closed(gripper), torch.tensor([False, False, True, True, False]))
    assert torch.equal(gripper_switches(gripper), torch.tensor([False, False, True, False, True]))
    assert torch.equal(gripper_switches(gripper, was_closed=True), torch.tensor([True, False, True, False, True]))


def test_a_peg_closed_on_near_its_end_is_caught_with_its_grasp_axis():
    peg = _path([0.0, 0.0, 0.02])  # 20 cm long along x: half grasp segment 8 cm
    axis = _path([0.08, 0.0, 0.0])
    tcp = _path([0.07, 0.0, 0.10], [0.07, 0.0, 0.02], [0.07, 0.0, 0.02], [0.07, 0.1, 0.2])
    closed = torch.tensor([False, False, True, True])
    by_centre = attach_rollout(tcp, closed, peg, grasp_radius=0.03)
    assert not by_centre.held.any()  # the centre is 7 cm from the TCP
    by_segment = attach_rollout(tcp, closed, peg, grasp_radius=0.03, grasp_axis=axis)
    assert torch.equal(by_segment.held[:, 0], torch.tensor([False, False, True, True]))
    assert torch.allclose(by_segment.object_position[-1, 0], _path([0.0, 0.1, 0.2]))  # the centre's offset kept


def test_a_zero_grasp_axis_changes_nothing():
    tcp = _path([0.0, 0.0, 0.10], [0.01, 0.0, 0.03], [0.01, 0.0, 0.03], [0.1, 0.1, 0.2])
    closed = torch.tensor([False, False, True, True])
    plain = attach_rollout(tcp, closed, CUBES)
    zero = attach_rollout(tcp, closed, CUBES, grasp_axis=torch.zeros_like(CUBES))
    assert plain.held[:, 0].any()
    assert torch.equal(plain.held, zero.held) and torch.equal(plain.object_position, zero.object_position)
