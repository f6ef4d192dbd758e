"""Differentiable distances between capsules, oriented boxes and the table plane.

Every function broadcasts over leading dimensions and is differentiable almost everywhere: closest-point
parameters are found first and the distance is then evaluated at them, so gradients follow the envelope
theorem (the derivative of a minimum is the derivative of the objective at the minimiser). Norms use
:func:`safe_norm`, whose gradient is zero (not NaN) at the origin.

Distances are *signed surface gaps* where that makes sense: positive when apart, negative when the
shapes overlap (penetration depth for boxes, ``-(r_a + r_b - d)`` for capsules).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "capsule_box_distance",
    "capsule_box_penalty",
    "capsule_capsule_distance",
    "capsule_table_distance",
    "collision_penalty",
    "point_box_signed_distance",
    "safe_norm",
    "segment_box_distance",
    "segment_segment_distance",
]

_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0


def safe_norm(x: Tensor, *, dim: int = -1, eps: float = 1e-12) -> Tensor:
    """Euclidean norm along ``dim`` with a zero (finite) gradient at ``x = 0``.

    Examples:
        >>> x = torch.zeros(3, requires_grad=True)
        >>> safe_norm(x).backward()
        >>> x.grad
        tensor([0., 0., 0.])
    """
    squared = (x * x).sum(dim)
    positive = squared > eps
    return torch.where(positive, squared.clamp_min(eps).sqrt(), 0.0)


def _safe_divide(num: Tensor, den: Tensor, valid: Tensor) -> Tensor:
    # torch.where alone would still back-propagate the inf/NaN of the masked-out branch.
    return num / torch.where(valid, den, torch.ones_like(den))


def segment_segment_distance(
    p0: Tensor, p1: Tensor, q0: Tensor, q1: Tensor, *, eps: float = 1e-12
) -> Tensor:
    """Closest distance between segments ``[p0, p1]`` and ``[q0, q1]``.

    The closed form of Ericson, *Real-Time Collision Detection* (2005), section 5.1.9, vectorised with
    ``torch.where``. Degenerate segments (points) and parallel segments take the dedicated branches, so
    the result and its gradient stay finite everywhere.

    Args:
        p0, p1: end points of the first segment, ``[..., 3]``.
        q0, q1: end points of the second segment, ``[..., 3]``.

    Keyword Args:
        eps: squared length under which a segment counts as a point; relative threshold on the
            determinant under which two segments count as parallel.

    Returns:
        Distances ``[...]`` (broadcast shape of the inputs without the last dimension).

    Examples:
        >>> p0, p1 = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> q0, q1 = torch.tensor([0.5, 1.0, -1.0]), torch.tensor([0.5, 1.0, 1.0])
        >>> segment_segment_distance(p0, p1, q0, q1)
        tensor(1.)
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    p_is_segment = a > eps
    q_is_segment = e > eps

    denom = a * e - b * b
    not_parallel = denom > eps * a * e
    s_general = _safe_divide(b * f - c * e, denom, not_parallel & p_is_segment & q_is_segment)
    s_general = torch.where(not_parallel, s_general, torch.zeros_like(s_general)).clamp(0.0, 1.0)
    t_general = _safe_divide(b * s_general + f, e, q_is_segment)
    # Re-clamp t, then recompute s for the clamped t (the step that makes parallel segments exact).
    s_at_t0 = _safe_divide(-c, a, p_is_segment).clamp(0.0, 1.0)
    s_at_t1 = _safe_divide(b - c, a, p_is_segment).clamp(0.0, 1.0)
    s = torch.where(t_general < 0, s_at_t0, torch.where(t_general > 1, s_at_t1, s_general))
    t = t_general.clamp(0.0, 1.0)

    # A point against a segment (or a point).
    t_point_p = _safe_divide(f, e, q_is_segment).clamp(0.0, 1.0)
    s = torch.where(p_is_segment, s, torch.zeros_like(s))
    t = torch.where(p_is_segment, t, t_point_p)
    s = torch.where(q_is_segment | ~p_is_segment, s, s_at_t0)
    t = torch.where(q_is_segment, t, torch.zeros_like(t))

    closest_p = p0 + s.unsqueeze(-1) * d1
    closest_q = q0 + t.unsqueeze(-1) * d2
    return safe_norm(closest_p - closest_q)


def capsule_capsule_distance(
    a0: Tensor, a1: Tensor, radius_a: Tensor | float, b0: Tensor, b1: Tensor, radius_b: Tensor | float
) -> Tensor:
    """Signed surface gap between two capsules (negative when they overlap).

    Examples:
        >>> a0, a1 = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
        >>> b0, b1 = torch.tensor([0.5, 0.0, 0.0]), torch.tensor([0.5, 0.0, 1.0])
        >>> capsule_capsule_distance(a0, a1, 0.1, b0, b1, 0.1)
        tensor(0.3000)
    """
    return segment_segment_distance(a0, a1, b0, b1) - radius_a - radius_b


def _box_frame(points: Tensor, center: Tensor, rotation: Tensor) -> Tensor:
    # R^T (p - c) written as a row vector times R.
    return ((points - center).unsqueeze(-2) @ rotation).squeeze(-2)


def _local_box_sdf(local: Tensor, half_size: Tensor) -> Tensor:
    q = local.abs() - half_size
    outside = safe_norm(q.clamp_min(0.0))
    inside = q.max(-1).values.clamp_max(0.0)
    return outside + inside


def point_box_signed_distance(
    points: Tensor, center: Tensor, rotation: Tensor, half_size: Tensor
) -> Tensor:
    """Exact signed distance from points to oriented boxes (negative inside).

    Args:
        points: ``[..., 3]``.
        center: box centres ``[..., 3]``.
        rotation: box-to-world rotation matrices ``[..., 3, 3]``.
        half_size: half extents along the box axes ``[..., 3]``.

    Examples:
        >>> eye = torch.eye(3)
        >>> point_box_signed_distance(torch.tensor([2.0, 0.0, 0.0]), torch.zeros(3), eye, torch.ones(3))
        tensor(1.)
        >>> point_box_signed_distance(torch.zeros(3), torch.zeros(3), eye, torch.ones(3))
        tensor(-1.)
    """
    return _local_box_sdf(_box_frame(points, center, rotation), half_size)


def segment_box_distance(
    p0: Tensor,
    p1: Tensor,
    center: Tensor,
    rotation: Tensor,
    half_size: Tensor,
    *,
    iterations: int = 14,
) -> Tensor:
    """Signed distance from segments to oriented boxes (negative when the segment enters the box).

    The signed distance of a convex set is a convex function of space, hence a convex function of the
    segment parameter ``s`` in ``[0, 1]``. A golden-section search over ``s`` (no gradient) finds the
    minimiser; the distance is then evaluated there (and at both end points) with gradient. After
    ``iterations`` steps ``s`` is known to ``0.618 ** iterations`` of the segment length, and as the
    signed distance is 1-Lipschitz the result overestimates the true distance by at most that many
    segment lengths (14 steps: 1.2e-3 of the length, e.g. 0.2 mm for a 15 cm link).

    Args:
        p0, p1: segment end points ``[..., 3]``.
        center, rotation, half_size: the boxes, as in :func:`point_box_signed_distance`.

    Keyword Args:
        iterations: golden-section steps.

    Examples:
        >>> p0, p1 = torch.tensor([-2.0, 2.0, 0.0]), torch.tensor([2.0, 2.0, 0.0])
        >>> d = segment_box_distance(p0, p1, torch.zeros(3), torch.eye(3), torch.ones(3))
        >>> round(d.item(), 4)
        1.0
    """
    local0 = _box_frame(p0, center, rotation)
    local1 = _box_frame(p1, center, rotation)
    direction = local1 - local0

    def sdf_at(s: Tensor) -> Tensor:
        return _local_box_sdf(local0 + s.unsqueeze(-1) * direction, half_size)

    with torch.no_grad():
        shape = torch.broadcast_shapes(direction.shape, half_size.shape)[:-1]
        lo = direction.new_zeros(shape)
        hi = direction.new_ones(shape)
        x_c = hi - _INV_PHI * (hi - lo)
        x_d = lo + _INV_PHI * (hi - lo)
        f_c, f_d = sdf_at(x_c), sdf_at(x_d)
        for _ in range(iterations):
            left = f_c < f_d
            hi = torch.where(left, x_d, hi)
            lo = torch.where(left, lo, x_c)
            x_new = torch.where(left, hi - _INV_PHI * (hi - lo), lo + _INV_PHI * (hi - lo))
            f_new = sdf_at(x_new)
            x_c, x_d, f_c, f_d = (
                torch.where(left, x_new, x_d),
                torch.where(left, x_c, x_new),
                torch.where(left, f_new, f_d),
                torch.where(left, f_c, f_new),
            )
        s_star = 0.5 * (lo + hi)
    candidates = torch.stack(
        [_local_box_sdf(local0, half_size).expand(shape), _local_box_sdf(local1, half_size).expand(shape),
         sdf_at(s_star)],
        dim=-1,
    )
    return candidates.min(-1).values


def capsule_box_distance(
    p0: Tensor,
    p1: Tensor,
    radius: Tensor | float,
    center: Tensor,
    rotation: Tensor,
    half_size: Tensor,
    *,
    iterations: int = 14,
) -> Tensor:
    """Signed surface gap between capsules and oriented boxes, see :func:`segment_box_distance`.

    Examples:
        >>> p0, p1 = torch.tensor([-2.0, 2.0, 0.0]), torch.tensor([2.0, 2.0, 0.0])
        >>> d = capsule_box_distance(p0, p1, 0.5, torch.zeros(3), torch.eye(3), torch.ones(3))
        >>> round(d.item(), 4)
        0.5
    """
    return segment_box_distance(p0, p1, center, rotation, half_size, iterations=iterations) - radius


def capsule_box_penalty(
    p0: Tensor,
    p1: Tensor,
    radius: Tensor | float,
    center: Tensor,
    rotation: Tensor,
    half_size: Tensor,
    margin: float,
    *,
    iterations: int = 14,
) -> Tensor:
    """``collision_penalty(capsule_box_distance(...), margin)``, computed only where it can be non-zero.

    A broad phase bounds the gap from below by the distance between bounding spheres (the capsule's
    around its segment midpoint, the box's around its centre); only pairs whose bound is under
    ``margin`` get the golden-section search, the others score exactly zero. Same arguments and
    result as the composition, usually several times faster as most link-object pairs are far apart.

    Examples:
        >>> p0 = torch.tensor([[-2.0, 1.2, 0.0], [-2.0, 9.0, 0.0]])  # 0.1 m from the box, and far
        >>> p1 = torch.tensor([[2.0, 1.2, 0.0], [2.0, 9.0, 0.0]])
        >>> penalty = capsule_box_penalty(p0, p1, 0.1, torch.zeros(3), torch.eye(3), torch.ones(3), 0.2)
        >>> torch.allclose(penalty, torch.tensor([0.01, 0.0]))
        True
    """
    radius = torch.as_tensor(radius, dtype=p0.dtype, device=p0.device)
    shape = torch.broadcast_shapes(
        p0.shape[:-1], p1.shape[:-1], radius.shape, center.shape[:-1], rotation.shape[:-2],
        half_size.shape[:-1],
    )
    with torch.no_grad():
        midpoint = 0.5 * (p0 + p1)
        reach = 0.5 * (p1 - p0).norm(dim=-1) + radius + half_size.norm(dim=-1)
        candidate = ((midpoint - center).norm(dim=-1) - reach < margin).expand(shape)
        index = candidate.nonzero(as_tuple=True)
    if index[0].numel() == 0:  # every pair is far: skip the search's per-call overhead (one pose, per step)
        return p0.new_zeros(shape)

    def pick(x: Tensor, feature_ndim: int) -> Tensor:
        return x.expand(*shape, *x.shape[x.dim() - feature_ndim :])[index]

    gap = capsule_box_distance(
        pick(p0, 1), pick(p1, 1), pick(radius, 0), pick(center, 1), pick(rotation, 2), pick(half_size, 1),
        iterations=iterations,
    )
    return p0.new_zeros(shape).index_put(index, collision_penalty(gap, margin))


def capsule_table_distance(p0: Tensor, p1: Tensor, radius: Tensor | float, *, height: float = 0.0) -> Tensor:
    """Signed gap between capsules and the table, the half-space ``z <= height`` (exact).

    Examples:
        >>> capsule_table_distance(torch.tensor([0.0, 0.0, 0.3]), torch.tensor([0.0, 0.0, 0.1]), 0.05)
        tensor(0.0500)
    """
    return torch.minimum(p0[..., 2], p1[..., 2]) - height - radius


def collision_penalty(distance: Tensor, margin: Tensor | float = 0.0) -> Tensor:
    """Hinge-squared penalty ``relu(margin - distance) ** 2``: zero beyond the margin, C1 everywhere.

    Examples:
        >>> collision_penalty(torch.tensor([0.05, 0.0, -0.01]), 0.01) * 1e4
        tensor([0., 1., 4.])
    """
    return torch.relu(margin - distance).square()
