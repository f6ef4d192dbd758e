from __future__ import annotations

import math

import pytest
import torch

from forge_tree.modules.scene.attach import attach_rollout, gripper_closed, gripper_switches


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


def _about_z(angle):
    c, s = torch.cos(torch.tensor(angle, dtype=torch.float64)), torch.sin(torch.tensor(angle, dtype=torch.float64))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


class TestRigidAttach:
    """With the TCP's orientations a held object moves rigidly with the TCP frame."""

    tcp = _path([0.0, 0.0, 0.1], [0.0, 0.0, 0.02], [0.0, 0.0, 0.02], [0.1, 0.0, 0.2], [0.1, 0.0, 0.2])
    closed = torch.tensor([False, False, True, True, True])
    bar = _path([0.05, 0.0, 0.02])  # caught 5 cm along +x of the TCP
    eye = torch.eye(3, dtype=torch.float64)

    def _turning(self, *angles):
        return torch.stack([_about_z(a) for a in angles])

    def test_a_constant_tcp_orientation_gives_the_translation_rollout(self):
        frame = _about_z(0.7)
        plain = attach_rollout(self.tcp, self.closed, CUBES)
        rigid = attach_rollout(
            self.tcp, self.closed, CUBES, tcp_rotation=frame.expand(5, 3, 3), object_rotation=self.eye.expand(2, 3, 3)
        )
        assert torch.equal(plain.held, rigid.held)
        torch.testing.assert_close(plain.object_position, rigid.object_position)
        torch.testing.assert_close(rigid.object_rotation, self.eye.expand(5, 2, 3, 3))
        assert plain.object_rotation is None

    def test_a_wrist_turn_swings_and_turns_the_object_hand_computed(self):
        rotation = self._turning(0.0, 0.0, 0.0, math.pi / 2, math.pi)
        out = attach_rollout(
            self.tcp, self.closed, self.bar, grasp_radius=0.06, tcp_rotation=rotation,
            object_rotation=self.eye.expand(1, 3, 3),
        )
        assert out.held[2:, 0].all()
        # +x of the TCP frame turned to +y, then to -x: the bar's centre follows, 5 cm from the TCP
        torch.testing.assert_close(out.object_position[3, 0], _path(0.1, 0.05, 0.2))
        torch.testing.assert_close(out.object_position[4, 0], _path(0.05, 0.0, 0.2))
        torch.testing.assert_close(out.object_rotation[3, 0], _about_z(math.pi / 2))
        torch.testing.assert_close(out.object_rotation[4, 0], _about_z(math.pi))

    def test_the_turn_is_relative_to_the_grasp_and_kept_after_release(self):
        # caught with the TCP already turned: only the turn after the grasp turns the object
        rotation = self._turning(0.3, 0.3, 0.3, 0.3 + math.pi / 2, 0.3 + math.pi / 2)
        closed = torch.tensor([False, False, True, True, False])
        out = attach_rollout(
            self.tcp, closed, CUBES[:1], tcp_rotation=rotation, object_rotation=_about_z(-0.2).expand(1, 3, 3)
        )
        torch.testing.assert_close(out.object_rotation[3, 0], _about_z(-0.2 + math.pi / 2))
        assert not out.held[4, 0]
        torch.testing.assert_close(out.object_rotation[4, 0], out.object_rotation[3, 0])
        torch.testing.assert_close(out.object_position[4, 0], out.object_position[3, 0])

    def test_an_object_held_before_the_plan_keeps_its_pose_in_the_starting_tcp_frame(self):
        start = _about_z(0.4)
        tcp = _path([0.0, 0.0, 0.03], [0.1, 0.0, 0.2])
        rotation = torch.stack([start, _about_z(0.4 + math.pi / 2)])
        out = attach_rollout(
            tcp, torch.tensor([True, True]), self.bar, held=torch.tensor([True]), tcp_start=_path(0.0, 0.0, 0.02),
            tcp_rotation=rotation, object_rotation=self.eye.expand(1, 3, 3), tcp_rotation_start=start,
        )
        torch.testing.assert_close(out.object_position[0, 0], _path(0.05, 0.0, 0.03))
        torch.testing.assert_close(out.object_position[1, 0], _path(0.1, 0.05, 0.2))
        torch.testing.assert_close(out.object_rotation[1, 0], _about_z(math.pi / 2))

    def test_missing_orientations_are_named(self):
        with pytest.raises(ValueError, match="object_rotation"):
            attach_rollout(self.tcp, self.closed, CUBES, tcp_rotation=self.eye.expand(5, 3, 3))
        with pytest.raises(ValueError, match="tcp_rotation_start"):
            attach_rollout(
                self.tcp, self.closed, CUBES, held=torch.tensor([True, False]), tcp_start=self.tcp[0],
                tcp_rotation=self.eye.expand(5, 3, 3), object_rotation=self.eye.expand(2, 3, 3),
            )

    def test_pose_is_differentiable_in_the_tcp_pose(self):
        def held_pose(tcp, angle):
            c, s = torch.cos(angle), torch.sin(angle)
            zero, one = torch.zeros_like(angle), torch.ones_like(angle)
            turn = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).reshape(-1, 3, 3)
            rotation = torch.cat([self.eye.expand(3, 3, 3), turn])
            out = attach_rollout(
                tcp, self.closed, self.bar, grasp_radius=0.06, tcp_rotation=rotation,
                object_rotation=self.eye.expand(1, 3, 3),
            )
            return out.object_position[-1, 0], out.object_rotation[-1, 0]

        tcp = self.tcp.clone().requires_grad_()
        angle = torch.tensor([0.4, 0.9], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(held_pose, (tcp, angle))


class TestDrag:
    """A closed gripper holding nothing drags the object it presses on (StackPyramid's push)."""

    # closed from the start; pressed on cube 0 (1 cm above its centre), slid 5 cm in x then 3 cm in
    # y, lifted, then swept back low over where the cube was
    tcp = _path(
        [0.005, 0.0, 0.03], [0.055, 0.0, 0.03], [0.055, 0.03, 0.03], [0.055, 0.03, 0.10], [0.0, 0.0, 0.03]
    )
    closed = torch.ones(5, dtype=torch.bool)

    def test_off_by_default(self):
        out = attach_rollout(self.tcp, self.closed, CUBES, was_closed=True)
        assert out.dragged is None
        assert torch.equal(out.object_position, CUBES.expand(5, 2, 3))

    def test_the_cube_follows_the_tcp_horizontally_with_the_press_offset_and_stays_when_it_lifts(self):
        out = attach_rollout(self.tcp, self.closed, CUBES, was_closed=True, drag_height=0.03)
        assert torch.equal(out.dragged[:, 0], torch.tensor([True, True, True, False, False]))
        assert not out.dragged[:, 1].any() and not out.held.any()
        # offset frozen on the first token: the cube's centre 5 mm behind the TCP in x
        expected = _path([0.0, 0.0, 0.02], [0.05, 0.0, 0.02], [0.05, 0.03, 0.02], [0.05, 0.03, 0.02], [0.05, 0.03, 0.02])
        torch.testing.assert_close(out.object_position[:, 0], expected)
        assert torch.equal(out.object_position[:, 1], CUBES[1].expand(5, 3))

    def test_a_tcp_out_of_the_radius_or_too_high_drags_nothing(self):
        beside = self.tcp + torch.tensor([0.0, 0.025, 0.0], dtype=torch.float64)
        assert not attach_rollout(beside, self.closed, CUBES, was_closed=True, drag_height=0.03).dragged.any()
        above = self.tcp + torch.tensor([0.0, 0.0, 0.02], dtype=torch.float64)
        assert not attach_rollout(above, self.closed, CUBES, was_closed=True, drag_height=0.03).dragged.any()

    def test_an_open_or_holding_gripper_drags_nothing(self):
        opened = attach_rollout(self.tcp, ~self.closed, CUBES, drag_height=0.03)
        assert not opened.dragged.any()
        holding = attach_rollout(
            self.tcp, self.closed, CUBES, held=torch.tensor([False, True]), tcp_start=_path(0.2, 0.0, 0.03),
            drag_height=0.03,
        )
        assert not holding.dragged.any() and holding.held[:, 1].all()

    def test_opening_lets_go(self):
        closed = torch.tensor([True, True, False, False, False])
        out = attach_rollout(self.tcp, closed, CUBES, was_closed=True, drag_height=0.03)
        assert torch.equal(out.dragged[:, 0], torch.tensor([True, True, False, False, False]))
        torch.testing.assert_close(out.object_position[-1, 0], _path(0.05, 0.0, 0.02))

    def test_the_rigid_rollout_drags_as_the_translating_one_does(self):
        eye = torch.eye(3, dtype=torch.float64)
        rigid = attach_rollout(
            self.tcp, self.closed, CUBES, was_closed=True, drag_height=0.03,
            tcp_rotation=eye.expand(5, 3, 3), object_rotation=eye.expand(2, 3, 3),
        )
        plain = attach_rollout(self.tcp, self.closed, CUBES, was_closed=True, drag_height=0.03)
        torch.testing.assert_close(rigid.object_position, plain.object_position)
        assert torch.equal(rigid.dragged, plain.dragged)
        torch.testing.assert_close(rigid.object_rotation, eye.expand(5, 2, 3, 3))

    def test_gradients_reach_the_tcp_path(self):
        tcp = self.tcp.clone().requires_grad_(True)
        out = attach_rollout(tcp, self.closed, CUBES, was_closed=True, drag_height=0.03)
        out.object_position[-1, 0, 0].backward()
        # the cube's final x: the TCP's x on the last dragged token (2) plus the offset frozen on token 0
        expected = torch.zeros_like(tcp)
        expected[2, 0], expected[0, 0] = 1.0, -1.0
        torch.testing.assert_close(tcp.grad, expected)

    def test_a_batch_drags_independently(self):
        tcp = torch.stack([self.tcp, self.tcp + torch.tensor([0.0, 0.0, 0.05], dtype=torch.float64)])
        out = attach_rollout(tcp, self.closed, CUBES, was_closed=True, drag_height=0.03)
        assert out.dragged[0, :3, 0].all() and not out.dragged[1].any()

    @pytest.mark.parametrize("options", [{"drag_height": -0.01}, {"drag_height": 0.03, "drag_radius": 0.0}])
    def test_bad_drag_options_are_refused(self, options):
        with pytest.raises(ValueError, match="drag"):
            attach_rollout(self.tcp, self.closed, CUBES, **options)


def _rotations(*shape: int, generator: torch.Generator) -> torch.Tensor:
    q = torch.randn(*shape, 4, generator=generator)
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*shape, 3, 3)


@pytest.mark.parametrize("seed", range(40))
def test_grasp_by_grasp_is_the_token_by_token_rule_bit_for_bit(seed):
    """Random plans (flickering grippers, several objects, grasp segments, held objects, turning wrists):
    the per-grasp rollout gives the token-by-token rule's poses and holds exactly, and its gradient."""
    g = torch.Generator().manual_seed(seed)
    batch, length, n = 4, int(torch.randint(1, 40, (1,), generator=g)), int(torch.randint(1, 4, (1,), generator=g))
    objects = 0.05 * torch.randn(batch, n, 3, generator=g)
    near = objects[:, :1] * (torch.rand(batch, length, 1, generator=g) > 0.5)
    tcp = (0.015 * torch.randn(batch, length, 3, generator=g).cumsum(-2) + near).requires_grad_(True)
    closed = torch.rand(batch, length, generator=g) < torch.rand(batch, 1, generator=g)
    options = {}
    if seed % 3 == 0:
        options["grasp_axis"] = 0.03 * torch.randn(batch, n, 3, generator=g)
    if seed % 2 == 0:
        options.update(tcp_rotation=_rotations(batch, length, generator=g),
                       object_rotation=_rotations(batch, n, generator=g))
    if seed % 5 == 0:
        held = torch.zeros(batch, n, dtype=torch.bool)
        held[:, 0] = torch.rand(batch, generator=g) < 0.6
        was_closed = held.any(-1) | (torch.rand(batch, generator=g) < 0.3)
        options.update(held=held, tcp_start=objects[:, 0] + 0.01, was_closed=was_closed)
        if "tcp_rotation" in options:
            options["tcp_rotation_start"] = _rotations(batch, generator=g)
    elif seed % 7 == 0:
        options["was_closed"] = torch.rand(batch, generator=g) < 0.5
    fast = attach_rollout(tcp, closed, objects, grasp_radius=0.06, **options)
    slow = attach_rollout(tcp, closed, objects, grasp_radius=0.06, sequential=True, **options)
    assert torch.equal(fast.held, slow.held) and torch.equal(fast.object_position, slow.object_position)
    assert (fast.object_rotation is None) == (slow.object_rotation is None)
    if fast.object_rotation is not None:
        assert torch.equal(fast.object_rotation, slow.object_rotation)
    weights = torch.randn(fast.object_position.shape, generator=g)
    (a,) = torch.autograd.grad((fast.object_position * weights).sum(), tcp)
    (b,) = torch.autograd.grad((slow.object_position * weights).sum(), tcp)
    torch.testing.assert_close(a, b, rtol=0.0, atol=1e-5)  # the same terms, summed in another order
