from __future__ import annotations

import math

import pytest
import torch

from forge_tree.modules.scene.predicates import (
    aligned_rotation_violation,
    aligned_with_violation,
    approach_violation,
    grasp_axis,
    grasp_point,
    grasped_violation,
    released_violation,
    in_violation,
    inserted_violation,
    insertion_depth,
    left_of_violation,
    near_violation,
    on_top_violation,
    push_point,
    push_weight,
    satisfaction,
    support_extent,
    vertical_half_extent,
    wall_violation,
)
from forge_tree.modules.robot.rotations import quaternion_multiply, quaternion_to_matrix


def _t(*values):
    return torch.tensor(values, dtype=torch.float64)


def _about(axis, angle):
    axis = torch.as_tensor(axis, dtype=torch.float64)
    return torch.cat([_t(math.cos(angle / 2)), math.sin(angle / 2) * axis / axis.norm()])


H = _t(0.02)  # half height of a 4 cm cube


class TestOnTop:
    def test_exactly_stacked_holds(self):
        assert on_top_violation(_t(0.1, 0.2, 0.06), H, _t(0.1, 0.2, 0.02), H).item() == 0.0

    @pytest.mark.parametrize(
        "position_a, expected",
        [
            ((0.03, 0.0, 0.06), 0.01),  # 3 cm aside, 2 cm tolerated
            ((0.0, 0.0, 0.11), 0.04),  # floating 5 cm above, 1 cm tolerated
            ((0.0, 0.0, 0.03), 0.02),  # sunk 3 cm into B
            ((0.0, 0.04, 0.02), 0.02 + 0.03),  # beside B on the table: both terms
            ((0.015, 0.0, 0.065), 0.0),  # inside both tolerances
        ],
    )
    def test_hand_computed(self, position_a, expected):
        phi = on_top_violation(_t(*position_a), H, _t(0.0, 0.0, 0.02), H)
        assert phi.item() == pytest.approx(expected, abs=1e-12)

    def test_gradcheck(self):
        a = _t(0.05, 0.03, 0.09).requires_grad_()
        b = _t(0.0, 0.0, 0.02).requires_grad_()
        ha, hb = _t(0.02).requires_grad_(), _t(0.025).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, ha, b, hb: on_top_violation(a, ha, b, hb), (a, ha, b, hb))

    def test_vertical_extent_of_a_tipped_box(self):
        rotation = quaternion_to_matrix(_about((1, 0, 0), math.pi / 2))  # y and z swap
        assert vertical_half_extent(rotation, _t(0.01, 0.02, 0.03)).item() == pytest.approx(0.02)


class TestIn:
    def test_inside_holds_and_outside_is_the_distance_to_the_region(self):
        eye = torch.eye(3, dtype=torch.float64)
        half = _t(0.1, 0.1, 0.05)
        assert in_violation(_t(0.05, -0.05, 0.0), _t(0, 0, 0), eye, half).item() == 0.0
        assert in_violation(_t(0.13, 0.14, 0.0), _t(0, 0, 0), eye, half).item() == pytest.approx(0.05)
        assert in_violation(_t(0.05, 0.0, 0.0), _t(0, 0, 0), eye, half, margin=0.08).item() == pytest.approx(0.03)

    def test_region_follows_the_container_orientation(self):
        rotation = quaternion_to_matrix(_about((0, 0, 1), math.pi / 2))  # long axis now along y
        half = _t(0.2, 0.05, 0.05)
        assert in_violation(_t(0.0, 0.15, 0.0), _t(0, 0, 0), rotation, half).item() == 0.0
        assert in_violation(_t(0.15, 0.0, 0.0), _t(0, 0, 0), rotation, half).item() == pytest.approx(0.1)

    def test_gradcheck(self):
        a = _t(0.3, 0.12, -0.2).requires_grad_()
        b = _t(0.0, 0.01, 0.0).requires_grad_()
        half = _t(0.1, 0.1, 0.1).requires_grad_()
        rotation = quaternion_to_matrix(_about((1, 2, 3), 0.4))
        assert torch.autograd.gradcheck(lambda a, b, h: in_violation(a, b, rotation, h), (a, b, half))


class TestWall:
    """The hole of TestInserted as a 10 cm deep channel: its face at x = -0.1, 3 mm of clearance."""

    PEG = _t(0.1, 0.02, 0.02)
    HOLE = _t(0.1, 0.023, 0.023)

    def _phi(self, position, *, peg_rotation=None, **options):
        eye = torch.eye(3, dtype=torch.float64)
        return wall_violation(
            _t(*position), eye if peg_rotation is None else peg_rotation, self.PEG,
            _t(0.0, 0.0, 0.0), eye, self.HOLE, **options,
        ).item()

    @pytest.mark.parametrize(
        "position, expected",
        [
            ((-0.3, 0.05, 0.0), 0.0),  # the end 10 cm before the face, far off the axis
            ((-0.15, 0.0, 0.002), 0.0),  # the end 5 cm into the hole, within the clearance
            ((-0.15, 0.01, 0.0), 0.007),  # the end 5 cm in, 7 mm beyond the clearance; the centre outside
            ((-0.201, 0.01, 0.0), 0.5 * 0.007),  # the end half-way up the 2 mm ramp before the face
            ((-0.203, 0.01, 0.0), 0.0),  # 3 mm before the face
            ((-0.05, 0.01, 0.0), 2 * 0.007),  # end and centre past the face, both 7 mm out
            ((-0.15, 0.01, 0.01), math.sqrt(2) * 0.007),  # out along y and z
        ],
    )
    def test_hand_computed(self, position, expected):
        assert self._phi(position) == pytest.approx(expected, abs=1e-12)

    def test_the_gradient_pulls_onto_the_axis_not_out_of_the_hole(self):
        position = _t(-0.201, 0.01, 0.0).requires_grad_()  # in the ramp, where phi rises along x
        eye = torch.eye(3, dtype=torch.float64)
        (gradient,) = torch.autograd.grad(wall_violation(position, eye, self.PEG, _t(0, 0, 0), eye, self.HOLE), position)
        assert gradient[0] == 0.0 and gradient[1] == pytest.approx(0.5)

    def test_slack_widens_the_clearance(self):
        assert self._phi((-0.15, 0.0035, 0.0)) > 0.0
        assert self._phi((-0.15, 0.0035, 0.0), slack=0.001) == 0.0

    def test_gradcheck(self):
        a = _t(-0.12, 0.012, -0.006).requires_grad_()  # the end past the face, the centre before its ramp
        rotation = quaternion_to_matrix(_about((0, 0, 1), 0.05))
        assert torch.autograd.gradcheck(
            lambda a: wall_violation(a, rotation, self.PEG, _t(0, 0, 0), torch.eye(3).double(), self.HOLE), (a,)
        )


class TestApproach:
    """TestWall's channel (face at x = -0.1, 3 mm of clearance), judged 1 cm before its face."""

    PEG = _t(0.1, 0.02, 0.02)
    HOLE = _t(0.1, 0.023, 0.023)

    def _phi(self, position, *, peg_rotation=None, **options):
        eye = torch.eye(3, dtype=torch.float64)
        return approach_violation(
            _t(*position), eye if peg_rotation is None else peg_rotation, self.PEG,
            _t(0.0, 0.0, 0.0), eye, self.HOLE, **options,
        ).item()

    @pytest.mark.parametrize(
        "position, expected",
        [
            ((-0.22, 0.01, 0.0), 0.0),  # the end 2 cm before the face, 7 mm beyond the clearance
            ((-0.205, 0.01, 0.0), 2 * 0.007),  # 5 mm before: end and centre both 7 mm out
            ((-0.211, 0.01, 0.0), 0.5 * 2 * 0.007),  # 11 mm before: half-way up the 2 mm ramp
            ((-0.205, 0.002, -0.003), 0.0),  # within the clearance
            ((-0.05, 0.01, 0.01), 2 * math.sqrt(2) * 0.007),  # past the face, out along y and z
        ],
    )
    def test_hand_computed(self, position, expected):
        assert self._phi(position) == pytest.approx(expected, abs=1e-12)

    def test_a_tilted_bar_is_not_lined_up(self):
        # the end 5 mm before the face on the axis, the centre 0.1 sin(0.1) aside: only the centre is out
        tilted = quaternion_to_matrix(_about((0, 0, 1), 0.1))
        end = (-0.105, 0.0, 0.0)
        centre = (end[0] - 0.1 * math.cos(0.1), -0.1 * math.sin(0.1), 0.0)
        assert self._phi(centre, peg_rotation=tilted) == pytest.approx(0.1 * math.sin(0.1) - 0.003, abs=1e-12)
        assert wall_violation(_t(*centre), tilted, self.PEG, _t(0, 0, 0), torch.eye(3).double(), self.HOLE) == 0.0

    def test_the_standoff_moves_the_judged_region(self):
        assert self._phi((-0.205, 0.01, 0.0), standoff=0.002) == 0.0  # 5 mm before, judged from 4 mm
        assert self._phi((-0.225, 0.01, 0.0), standoff=0.03) == pytest.approx(2 * 0.007)

    def test_the_gradient_pulls_onto_the_axis_not_back(self):
        position = _t(-0.211, 0.01, 0.0).requires_grad_()  # in the ramp
        eye = torch.eye(3, dtype=torch.float64)
        (gradient,) = torch.autograd.grad(
            approach_violation(position, eye, self.PEG, _t(0, 0, 0), eye, self.HOLE), position
        )
        assert gradient[0] == 0.0 and gradient[1] == pytest.approx(1.0) and gradient[2] == 0.0

    def test_gradcheck(self):
        a = _t(-0.203, 0.012, -0.006).requires_grad_()
        rotation = quaternion_to_matrix(_about((0, 0, 1), 0.05))
        assert torch.autograd.gradcheck(
            lambda a: approach_violation(a, rotation, self.PEG, _t(0, 0, 0), torch.eye(3).double(), self.HOLE), (a,)
        )


class TestInsertionDepth:
    """TestWall's channel (face at x = -0.1): the depth is the bar's nearer end past the face."""

    PEG = _t(0.1, 0.02, 0.02)
    HOLE = _t(0.1, 0.023, 0.023)

    @pytest.mark.parametrize(
        "centre, expected",
        [
            ((-0.3, 0.0, 0.0), -0.1),  # the end 10 cm before the face
            ((-0.15, 0.01, 0.0), 0.05),  # 5 cm in, off the axis: depth is along the axis only
            ((0.12, 0.0, 0.0), 0.12),  # pushed through: the end nearer the centre is the back one
        ],
    )
    def test_hand_computed(self, centre, expected):
        eye = torch.eye(3, dtype=torch.float64)
        depth = insertion_depth(_t(*centre), eye, self.PEG, _t(0, 0, 0), eye, self.HOLE)
        assert depth.item() == pytest.approx(expected, abs=1e-12)

    def test_in_a_turned_hole(self):
        turned = quaternion_to_matrix(_about((0, 0, 1), math.pi / 2))  # the hole's axis along world y
        depth = insertion_depth(_t(0.0, -0.15, 0.0), turned, self.PEG, _t(0, 0, 0), turned, self.HOLE)
        assert depth.item() == pytest.approx(0.05, abs=1e-12)


class TestInserted:
    PEG = _t(0.1, 0.02, 0.02)  # PegInsertionSide: half length, half width, half width
    HOLE = _t(0.01, 0.023, 0.023)  # the hole: 3 mm of clearance around the peg

    def _phi(self, position, *, peg_rotation=None, hole_rotation=None, hole=(0.0, 0.0, 0.0), **options):
        eye = torch.eye(3, dtype=torch.float64)
        return inserted_violation(
            _t(*position), eye if peg_rotation is None else peg_rotation, self.PEG,
            _t(*hole), eye if hole_rotation is None else hole_rotation, self.HOLE, **options,
        ).item()

    @pytest.mark.parametrize(
        "position, expected",
        [
            ((-0.1, 0.0, 0.0), 0.0),  # the end at the hole's centre, coaxial
            ((-0.112, 0.002, -0.002), 0.0),  # 1.2 cm short and 2 mm off axis: within depth and clearance
            ((-0.2, 0.0, 0.0), 0.085),  # 10 cm short: only the depth, 0.1 - 0.015
            ((-0.1, 0.01, 0.0), math.sqrt(2) * 0.007),  # inserted but 1 cm off axis: end and centre 7 mm out
            ((-0.2, 0.01, 0.0), math.sqrt(2) * 0.007 + 0.085),  # the two parts add
        ],
    )
    def test_hand_computed(self, position, expected):
        assert self._phi(position) == pytest.approx(expected, abs=1e-12)

    def test_the_end_nearer_the_hole_leads(self):
        flipped = quaternion_to_matrix(_about((0, 0, 1), math.pi))  # the peg's +x now points away
        assert self._phi((-0.1, 0.0, 0.0), peg_rotation=flipped) == 0.0
        assert self._phi((0.1, 0.0, 0.0)) == 0.0  # from the other side, the other end

    def test_a_tilted_peg_is_off_axis_at_its_centre(self):
        tilted = quaternion_to_matrix(_about((0, 0, 1), 0.1))  # end at the hole, centre 1 cm aside
        end_at_centre = (-0.1 * math.cos(0.1), -0.1 * math.sin(0.1), 0.0)
        assert self._phi(end_at_centre, peg_rotation=tilted) == pytest.approx(0.1 * math.sin(0.1) - 0.003)

    def test_slack_widens_the_clearance(self):
        assert self._phi((-0.1, 0.0035, 0.0)) > 0.0
        assert self._phi((-0.1, 0.0035, 0.0), slack=0.001) == 0.0

    def test_the_hole_axis_follows_its_orientation(self):
        turned = quaternion_to_matrix(_about((0, 0, 1), math.pi / 2))  # the hole's x axis along world +y
        peg = quaternion_to_matrix(_about((0, 0, 1), math.pi / 2))
        assert self._phi((0.0, -0.1, 0.0), peg_rotation=peg, hole_rotation=turned) == 0.0
        assert self._phi((0.0, -0.2, 0.0), peg_rotation=peg, hole_rotation=turned) == pytest.approx(0.085)

    def test_gradcheck(self):
        a = _t(-0.18, 0.01, -0.006).requires_grad_()
        b = _t(0.0, 0.002, 0.001).requires_grad_()
        rotation_a = quaternion_to_matrix(_about((1, 2, 3), 0.05))
        rotation_b = quaternion_to_matrix(_about((0, 0, 1), 0.3))
        assert torch.autograd.gradcheck(
            lambda a, b: inserted_violation(a, rotation_a, self.PEG, b, rotation_b, self.HOLE), (a, b)
        )


class TestLeftOf:
    def test_plus_y_is_left(self):
        assert left_of_violation(_t(0, 0.2, 0), _t(0, 0.1, 0)).item() == 0.0
        assert left_of_violation(_t(0, 0.1, 0), _t(0, 0.2, 0)).item() == pytest.approx(0.1)
        assert left_of_violation(_t(0, 0.2, 0), _t(0, 0.1, 0), margin=0.15).item() == pytest.approx(0.05)

    def test_gradcheck(self):
        a, b = _t(0.1, 0.0, 0.0).requires_grad_(), _t(0.0, 0.1, 0.3).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, b: left_of_violation(a, b, margin=0.02), (a, b))


class TestAlignedWith:
    def test_axis_angle(self):
        identity = _t(1, 0, 0, 0)
        tilted = _about((1, 0, 0), 0.5)
        assert aligned_with_violation(identity, identity).item() == 0.0
        assert aligned_with_violation(identity, tilted, tolerance=0.1).item() == pytest.approx(0.4)
        # a yaw leaves the z axes aligned
        assert aligned_with_violation(identity, _about((0, 0, 1), 1.0)).item() == 0.0

    def test_symmetric_axes(self):
        flipped = _about((1, 0, 0), math.pi)
        identity = _t(1, 0, 0, 0)
        assert aligned_with_violation(identity, flipped, tolerance=0.0).item() == pytest.approx(0.0, abs=1e-7)
        directed = aligned_with_violation(identity, flipped, symmetric=False, tolerance=0.0)
        assert directed.item() == pytest.approx(math.pi)

    def test_whole_rotation_angle(self):
        q = _about((1, 2, 3), 0.3)
        r = quaternion_multiply(q, _about((0, 0, 1), 0.7))
        assert aligned_with_violation(q, r, axis=None, tolerance=0.0).item() == pytest.approx(0.7)
        assert aligned_with_violation(q, -r, axis=None, tolerance=0.0).item() == pytest.approx(0.7)  # double cover

    def test_gradcheck(self):
        q = _about((1, 2, 3), 0.3).requires_grad_()
        r = _about((3, -1, 2), 1.1).requires_grad_()
        assert torch.autograd.gradcheck(lambda q, r: aligned_with_violation(q, r, tolerance=0.01), (q, r))
        assert torch.autograd.gradcheck(lambda q, r: aligned_with_violation(q, r, axis=None, tolerance=0.01), (q, r))

    def test_aligned_gradient_is_finite(self):
        q = _t(1, 0, 0, 0).requires_grad_()
        aligned_with_violation(q, _t(1, 0, 0, 0), tolerance=0.0).backward()
        assert torch.isfinite(q.grad).all()

    @pytest.mark.parametrize("axis", [0, 2, None])
    def test_rotation_matrices_give_the_quaternion_angle(self, axis):
        pairs = [(_about((1, 2, 3), 0.3), _about((3, -1, 2), 1.1)), (_t(1, 0, 0, 0), _about((0, 1, 0), 3.0))]
        for q, r in pairs:
            expected = aligned_with_violation(q, r, axis=axis, tolerance=0.0)
            got = aligned_rotation_violation(quaternion_to_matrix(q), quaternion_to_matrix(r), axis=axis, tolerance=0.0)
            assert got.item() == pytest.approx(expected.item(), abs=1e-6)

    def test_rotation_form_gradcheck(self):
        q = _about((1, 2, 3), 0.3).requires_grad_()
        r = _about((3, -1, 2), 1.1).requires_grad_()

        def whole(q, r):
            q, r = quaternion_to_matrix(q), quaternion_to_matrix(r)
            return aligned_rotation_violation(q, r, axis=None, tolerance=0.01)

        assert torch.autograd.gradcheck(whole, (q, r))


class TestGraspSegment:
    def test_a_cube_is_grasped_at_its_centre_bit_for_bit(self):
        rotation = quaternion_to_matrix(torch.nn.functional.normalize(torch.randn(5, 4, dtype=torch.float64), dim=-1))
        axis = grasp_axis(rotation, torch.full((5, 3), 0.02, dtype=torch.float64))
        assert torch.equal(axis, torch.zeros_like(axis))
        centre = torch.randn(5, 3, dtype=torch.float64)
        assert torch.equal(grasp_point(centre, axis, torch.randn(5, 3, dtype=torch.float64)), centre)

    def test_a_peg_is_grasped_along_its_length_up_to_one_radius_from_its_ends(self):
        yaw = quaternion_to_matrix(_t(math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)))  # x -> y
        axis = grasp_axis(yaw, _t(0.1, 0.02, 0.02))
        assert torch.allclose(axis.abs(), _t(0.0, 0.08, 0.0), atol=1e-12)
        peg = _t(0.3, 0.0, 0.02)
        near_end = grasp_point(peg, axis, _t(0.31, 0.07, 0.05))
        assert torch.allclose(near_end, _t(0.3, 0.07, 0.02))
        beyond = grasp_point(peg, axis, _t(0.3, -0.5, 0.02))  # clamped to the segment's end
        assert torch.allclose(beyond, _t(0.3, -0.08, 0.02))

    def test_gradcheck(self):
        peg, tcp = _t(0.0, 0.01, 0.02).requires_grad_(), _t(0.05, 0.0, 0.1).requires_grad_()
        axis = _t(0.08, 0.0, 0.0)
        assert torch.autograd.gradcheck(lambda p, t: grasp_point(p, axis, t), (peg, tcp))


class TestGrasped:
    def test_needs_near_and_closed(self):
        cube, width = _t(0.0, 0.0, 0.02), 0.05
        assert grasped_violation(cube, _t(0.0, 0.0, 0.03), _t(0.04), width).item() == 0.0
        assert grasped_violation(cube, _t(0.0, 0.0, 0.03), _t(0.08), width).item() == pytest.approx(0.03)
        assert grasped_violation(cube, _t(0.0, 0.0, 0.12), _t(0.04), width).item() == pytest.approx(0.07)

    def test_gradcheck(self):
        a, tcp = _t(0.0, 0.01, 0.02).requires_grad_(), _t(0.05, 0.0, 0.1).requires_grad_()
        opening = _t(0.07).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, t, o: grasped_violation(a, t, o, 0.05), (a, tcp, opening))


class TestReleased:
    def test_is_the_negation_of_grasped(self):
        cube, width = _t(0.0, 0.0, 0.02), 0.05
        cases = [(_t(0.0, 0.0, 0.03), _t(0.04)), (_t(0.0, 0.0, 0.03), _t(0.08)), (_t(0.0, 0.0, 0.12), _t(0.04)),
                 (_t(0.0, 0.0, 0.12), _t(0.08)), (_t(0.0, 0.0, 0.04), _t(0.045))]
        for tcp, opening in cases:
            held = grasped_violation(cube, tcp, opening, width).item() == 0.0
            released = released_violation(cube, tcp, opening, width).item() == 0.0
            assert held != released, (tcp, opening)
        # closed on the cube: the smaller of "open 1 cm more" and "move 1 cm away" (0.03 reach)
        assert released_violation(cube, _t(0.0, 0.0, 0.04), _t(0.04), width).item() == pytest.approx(0.01)

    def test_gradcheck(self):
        a, tcp = _t(0.0, 0.01, 0.02).requires_grad_(), _t(0.0, 0.0, 0.03).requires_grad_()
        opening = _t(0.045).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, t, o: released_violation(a, t, o, 0.05), (a, tcp, opening))


class TestNear:
    def test_hand_computed(self):
        assert near_violation(_t(0.01, 0, 0), _t(0, 0, 0)).item() == 0.0
        assert near_violation(_t(0.0, 0.3, 0.4), _t(0, 0, 0), radius=0.1).item() == pytest.approx(0.4)

    def test_gradcheck(self):
        a, b = _t(0.1, 0.2, 0.0).requires_grad_(), _t(0.0, 0.0, 0.3).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, b: near_violation(a, b), (a, b))


class TestPushPoint:
    CUBE = _t(0.02, 0.02, 0.02)

    def test_behind_the_box_at_its_height_for_a_goal_on_the_table(self):
        point, weight = push_point(_t(0.1, 0.0, 0.02), torch.eye(3, dtype=torch.float64), self.CUBE,
                                   _t(0.1, 0.3, 0.001), standoff=0.005)
        assert torch.allclose(point, _t(0.1, -0.025, 0.02)) and weight.item() == 1.0

    def test_a_turned_box_reaches_further_along_its_diagonal(self):
        turned = quaternion_to_matrix(_about((0, 0, 1), math.pi / 4))
        # the cube's corner points at the goal: its support along x is 2 cm * sqrt(2)
        assert support_extent(turned, self.CUBE, _t(1.0, 0.0, 0.0)).item() == pytest.approx(0.02 * math.sqrt(2))
        point, _ = push_point(_t(0.0, 0.0, 0.02), turned, self.CUBE, _t(0.2, 0.0, 0.02), standoff=0.0)
        assert torch.allclose(point, _t(-0.02 * math.sqrt(2), 0.0, 0.02))

    def test_weight_falls_to_zero_over_one_half_height_above_the_centre(self):
        weights = [push_point(_t(0.0, 0.0, 0.02), torch.eye(3, dtype=torch.float64), self.CUBE,
                              _t(0.2, 0.0, 0.02 + dz))[1].item() for dz in (-0.05, 0.0, 0.01, 0.02, 0.2)]
        assert weights == pytest.approx([1.0, 1.0, 0.5, 0.0, 0.0])
        alone = [push_weight(_t(0.0, 0.0, 0.02), torch.eye(3, dtype=torch.float64), self.CUBE,
                             _t(0.2, 0.0, 0.02 + dz)).item() for dz in (-0.05, 0.0, 0.01, 0.02, 0.2)]
        assert alone == weights

    def test_gradcheck(self):
        position, target = _t(0.0, 0.05, 0.02).requires_grad_(), _t(0.2, 0.1, 0.03).requires_grad_()
        rotation = quaternion_to_matrix(_about((0, 0, 1), 0.3))
        assert torch.autograd.gradcheck(lambda p, t: push_point(p, rotation, self.CUBE, t), (position, target))


class TestSatisfaction:
    def test_one_at_zero_and_strictly_decreasing(self):
        phi = torch.linspace(0.0, 0.2, 201, dtype=torch.float64)
        sat = satisfaction(phi, 100.0)
        assert sat[0].item() == 1.0
        assert (sat.diff() < 0).all()
        assert ((sat > 0) & (sat <= 1)).all()

    def test_sharper_gamma_is_stricter(self):
        phi = _t(0.01)
        assert satisfaction(phi, 200.0) < satisfaction(phi, 50.0)

    def test_gradcheck(self):
        phi = _t(0.0, 0.01, 0.3).requires_grad_()
        assert torch.autograd.gradcheck(lambda p: satisfaction(p, 20.0), (phi,))
