from __future__ import annotations

import math

import pytest
import torch

from forge_tree.modules.scene.collision import (
    capsule_box_distance,
    capsule_box_penalty,
    capsule_capsule_distance,
    capsule_table_distance,
    collision_penalty,
    point_box_signed_distance,
    safe_norm,
    segment_box_distance,
    segment_segment_distance,
)
from forge_tree.modules.robot.rotations import quaternion_to_matrix


def _t(*values, dtype=torch.float64):
    return torch.tensor(values, dtype=dtype)


def _dense_segment_distance(p0, p1, q0, q1, samples=301):
    s = torch.linspace(0, 1, samples, dtype=p0.dtype)
    a = p0[:, None, :] + s[None, :, None] * (p1 - p0)[:, None, :]
    b = q0[:, None, :] + s[None, :, None] * (q1 - q0)[:, None, :]
    return torch.cdist(a, b).amin((-1, -2))


def _random_rotation(n, generator):
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True))


class TestSegmentSegment:
    @pytest.mark.parametrize(
        "p0, p1, q0, q1, expected",
        [
            # perpendicular, crossing above each other's middle
            ((0, 0, 0), (1, 0, 0), (0.5, 1, -1), (0.5, 1, 1), 1.0),
            # parallel and overlapping: the offset
            ((0, 0, 0), (2, 0, 0), (1, 0.3, 0), (3, 0.3, 0), 0.3),
            # collinear with a gap between the ends
            ((0, 0, 0), (1, 0, 0), (1.5, 0, 0), (2.5, 0, 0), 0.5),
            # parallel, no overlap: end to end diagonal
            ((0, 0, 0), (1, 0, 0), (2, 1, 0), (3, 1, 0), math.sqrt(2.0)),
            # a point against a segment
            ((0.5, 0.4, 0), (0.5, 0.4, 0), (0, 0, 0), (1, 0, 0), 0.4),
            # a segment against a point beyond its end
            ((0, 0, 0), (1, 0, 0), (2, 0, 0), (2, 0, 0), 1.0),
            # two points
            ((0, 0, 0), (0, 0, 0), (0, 3, 4), (0, 3, 4), 5.0),
            # touching
            ((0, 0, 0), (1, 1, 1), (1, 1, 1), (2, 0, 5), 0.0),
        ],
    )
    def test_hand_computed(self, p0, p1, q0, q1, expected):
        d = segment_segment_distance(_t(*p0), _t(*p1), _t(*q0), _t(*q1))
        assert d.item() == pytest.approx(expected, abs=1e-9)

    def test_symmetric_in_its_arguments(self):
        g = torch.Generator().manual_seed(1)
        p0, p1, q0, q1 = torch.randn(4, 50, 3, generator=g, dtype=torch.float64)
        assert torch.allclose(segment_segment_distance(p0, p1, q0, q1), segment_segment_distance(q1, q0, p1, p0))

    def test_matches_brute_force_sampling(self):
        g = torch.Generator().manual_seed(0)
        p0, p1, q0, q1 = torch.randn(4, 64, 3, generator=g, dtype=torch.float64)
        exact = segment_segment_distance(p0, p1, q0, q1)
        brute = _dense_segment_distance(p0, p1, q0, q1)
        # Sampling can only overestimate, by at most half a sample spacing on each segment.
        assert (exact <= brute + 1e-9).all()
        assert (brute - exact).max() < 1e-2

    def test_parallel_and_nearly_parallel_are_finite_and_exact(self):
        p0, p1 = _t(0, 0, 0), _t(1, 0, 0)
        for tilt in (0.0, 1e-12, 1e-8, 1e-5):
            q0 = _t(0.25, 0.2, 0.0).requires_grad_()
            q1 = _t(1.25, 0.2, tilt).requires_grad_()
            d = segment_segment_distance(p0, p1, q0, q1)
            d.backward()
            assert d.item() == pytest.approx(0.2, abs=1e-5)
            assert torch.isfinite(q0.grad).all() and torch.isfinite(q1.grad).all()

    def test_zero_distance_has_finite_gradient(self):
        q0 = _t(0.5, -1, 0).requires_grad_()
        d = segment_segment_distance(_t(0, 0, 0), _t(1, 0, 0), q0, _t(0.5, 1, 0))
        d.backward()
        assert d.item() == 0.0
        assert torch.isfinite(q0.grad).all()

    def test_gradcheck(self):
        g = torch.Generator().manual_seed(3)
        p0, p1, q0, q1 = (x.requires_grad_() for x in torch.randn(4, 8, 3, generator=g, dtype=torch.float64))
        assert torch.autograd.gradcheck(segment_segment_distance, (p0, p1, q0, q1))

    def test_capsule_distance_subtracts_radii(self):
        d = capsule_capsule_distance(_t(0, 0, 0), _t(0, 0, 1), 0.1, _t(0.5, 0, 0), _t(0.5, 0, 1), 0.15)
        assert d.item() == pytest.approx(0.25)
        overlap = capsule_capsule_distance(_t(0, 0, 0), _t(0, 0, 1), 0.3, _t(0.5, 0, 0), _t(0.5, 0, 1), 0.3)
        assert overlap.item() == pytest.approx(-0.1)


class TestBox:
    def test_point_box_hand_computed(self):
        eye = torch.eye(3, dtype=torch.float64)
        half = _t(1.0, 2.0, 3.0)
        points = torch.stack([_t(3, 0, 0), _t(2, 3, 0), _t(0, 0, 0), _t(0.5, 0, 2.5)])
        d = point_box_signed_distance(points, torch.zeros(3, dtype=torch.float64), eye, half)
        assert torch.allclose(d, _t(2.0, math.sqrt(2.0), -1.0, -0.5))

    def test_point_box_rotated(self):
        c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
        rotation = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
        d = point_box_signed_distance(_t(2.0, 0, 0), _t(0, 0, 0), rotation, _t(0.5, 0.5, 0.5))
        assert d.item() == pytest.approx(2.0 - 0.5 * math.sqrt(2.0))

    def test_segment_box_matches_dense_sampling(self):
        g = torch.Generator().manual_seed(5)
        n = 64
        p0, p1 = torch.randn(2, n, 3, generator=g, dtype=torch.float64)
        center = 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64)
        half = 0.1 + 0.5 * torch.rand(n, 3, generator=g, dtype=torch.float64)
        rotation = _random_rotation(n, g)
        fast = segment_box_distance(p0, p1, center, rotation, half)
        s = torch.linspace(0, 1, 4001, dtype=torch.float64)[:, None, None]
        dense = point_box_signed_distance(p0 + s * (p1 - p0), center, rotation, half).amin(0)
        length = (p1 - p0).norm(dim=-1)
        assert (fast >= dense - 1e-4 * length).all()  # the dense minimum is itself an upper bound
        assert ((fast - dense) <= 1.3e-3 * length + 1e-9).all()
        assert (fast < 0).any() and (fast > 0).any()  # both penetrating and separate cases were drawn

    def test_segment_through_box_is_negative(self):
        eye = torch.eye(3, dtype=torch.float64)
        d = segment_box_distance(_t(-2, 0, 0), _t(2, 0, 0), _t(0, 0, 0), eye, _t(0.5, 0.3, 0.2))
        assert d.item() == pytest.approx(-0.2, abs=1e-6)

    def test_gradcheck_segment_box(self):
        g = torch.Generator().manual_seed(7)
        eye = torch.eye(3, dtype=torch.float64)
        # Segments passing an edge of the box: a smooth interior minimum along the segment.
        p0 = (_t(-1.0, 0.8, 0.9) + 0.01 * torch.randn(3, generator=g, dtype=torch.float64)).requires_grad_()
        p1 = (_t(1.0, 0.7, 0.8) + 0.01 * torch.randn(3, generator=g, dtype=torch.float64)).requires_grad_()
        center = _t(0.0, 0.0, 0.0).requires_grad_()
        half = _t(0.4, 0.5, 0.5).requires_grad_()

        def fn(p0, p1, center, half):
            return segment_box_distance(p0, p1, center, eye, half, iterations=70)

        assert torch.autograd.gradcheck(fn, (p0, p1, center, half))

    def test_capsule_box_subtracts_radius(self):
        eye = torch.eye(3)
        d = capsule_box_distance(
            torch.tensor([-2.0, 2.0, 0.0]), torch.tensor([2.0, 2.0, 0.0]), 0.25, torch.zeros(3), eye, torch.ones(3)
        )
        assert d.item() == pytest.approx(0.75, abs=1e-6)

    def test_batched_broadcast_shapes(self):
        start = torch.randn(5, 7, 1, 3)  # [B, links, 1, 3]
        end = torch.randn(5, 7, 1, 3)
        center = torch.randn(5, 1, 2, 3)  # [B, 1, objects, 3]
        rotation = torch.eye(3).expand(2, 3, 3)
        d = capsule_box_distance(start, end, torch.rand(7, 1), center, rotation, torch.full((2, 3), 0.1))
        assert d.shape == (5, 7, 2)


def test_table_distance_uses_the_lowest_end():
    start = torch.tensor([[0.0, 0.0, 0.3], [0.0, 0.0, -0.1]])
    end = torch.tensor([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2]])
    d = capsule_table_distance(start, end, 0.05)
    assert torch.allclose(d, torch.tensor([0.05, -0.15]))


def test_penalty_is_zero_beyond_the_margin_and_grows_inside():
    distance = torch.tensor([0.2, 0.02, 0.01, 0.0, -0.01], requires_grad=True)
    penalty = collision_penalty(distance, 0.02)
    assert penalty[:2].eq(0).all()
    assert (penalty[2:].diff() > 0).all()
    penalty.sum().backward()
    assert distance.grad[0] == 0 and (distance.grad[2:] < 0).all()


def test_safe_norm_matches_norm_away_from_zero():
    x = torch.randn(10, 3, dtype=torch.float64)
    assert torch.allclose(safe_norm(x), x.norm(dim=-1))


def test_penalty_with_broad_phase_matches_the_full_computation():
    g = torch.Generator().manual_seed(11)
    p0, p1 = torch.randn(2, 40, 6, 1, 3, generator=g, dtype=torch.float64)
    center = torch.randn(40, 1, 3, 3, generator=g, dtype=torch.float64)
    rotation = _random_rotation(3, g)
    half = 0.05 + 0.3 * torch.rand(3, 3, generator=g, dtype=torch.float64)
    radius = 0.1 * torch.rand(6, 1, generator=g, dtype=torch.float64)
    p0.requires_grad_()
    full = collision_penalty(capsule_box_distance(p0, p1, radius, center, rotation, half), 0.05)
    fast = capsule_box_penalty(p0, p1, radius, center, rotation, half, 0.05)
    assert fast.shape == full.shape == (40, 6, 3)
    assert (full > 0).any() and (full == 0).any()
    assert torch.allclose(fast, full)
    (grad_full,) = torch.autograd.grad(full.sum(), p0)
    (grad_fast,) = torch.autograd.grad(fast.sum(), p0)
    assert torch.allclose(grad_fast, grad_full)


def test_penalty_of_pairs_all_beyond_the_margin_is_zero_in_the_full_shape():
    p0 = torch.tensor([[5.0, 0.0, 0.0], [0.0, 5.0, 0.0]], dtype=torch.float64).unsqueeze(-2)  # [2, 1, 3]
    p1 = p0 + 0.1
    center = torch.zeros(3, 3, dtype=torch.float64)  # three boxes at the origin
    half = torch.full((3, 3), 0.1, dtype=torch.float64)
    rotation = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    fast = capsule_box_penalty(p0, p1, 0.05, center, rotation, half, 0.1)
    full = collision_penalty(capsule_box_distance(p0, p1, 0.05, center, rotation, half), 0.1)
    assert fast.shape == full.shape == (2, 3)
    assert torch.equal(fast, full) and not fast.any()
