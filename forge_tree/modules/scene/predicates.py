"""Differentiable relation predicates ``phi_r >= 0`` (zero iff the relation holds) and ``sat_r``.

All positions are world-frame metres, quaternions are ``wxyz`` (ManiSkill's convention). The table frame
is ManiSkill's tabletop frame: the table top is the plane ``z = 0``, the robot base stands at
``x = -0.615`` and faces ``+x``; seen from the robot, ``+y`` is *left*.

Each ``*_violation`` function broadcasts over leading dimensions and returns ``phi`` with the batch
shape. Hinges are ``relu``; norms use :func:`~forge_tree.modules.scene.collision.safe_norm`, so gradients stay
finite where a distance is zero.
"""
from __future__ import annotations

import torch
from torch import Tensor

from forge_tree.modules.scene.collision import safe_norm
from forge_tree.modules.robot.rotations import quaternion_multiply, quaternion_to_matrix

__all__ = [
    "aligned_rotation_violation",
    "aligned_with_violation",
    "approach_violation",
    "grasp_axis",
    "grasp_point",
    "push_point",
    "push_position",
    "push_weight",
    "grasped_violation",
    "in_violation",
    "inserted_violation",
    "insertion_depth",
    "left_of_violation",
    "near_violation",
    "on_top_violation",
    "released_violation",
    "satisfaction",
    "support_extent",
    "vertical_half_extent",
    "wall_violation",
]


def vertical_half_extent(rotation: Tensor, half_size: Tensor) -> Tensor:
    """Half height along world ``z`` of oriented boxes: ``sum_j |R[2, j]| * h_j`` (exact support).

    Examples:
        >>> vertical_half_extent(torch.eye(3), torch.tensor([0.1, 0.2, 0.3]))
        tensor(0.3000)
    """
    return (rotation[..., 2, :].abs() * half_size).sum(-1)


def support_extent(rotation: Tensor, half_size: Tensor, direction: Tensor) -> Tensor:
    """Half extent of oriented boxes along unit ``direction`` ``[..., 3]``: ``sum_j |R[:, j] . u| h_j``.

    The box's support: how far its surface reaches from its centre that way.

    Examples:
        >>> support_extent(torch.eye(3), torch.tensor([0.1, 0.2, 0.3]), torch.tensor([0.0, 1.0, 0.0]))
        tensor(0.2000)
    """
    return ((rotation * direction.unsqueeze(-1)).sum(-2).abs() * half_size).sum(-1)


def satisfaction(violation: Tensor, gamma: Tensor | float) -> Tensor:
    """Soft satisfaction ``sat = 2 * sigmoid(-gamma * phi)``, in ``(0, 1]``.

    The paper's ``sigmoid(-gamma * phi)`` is 0.5 at ``phi = 0``, so a relation that holds exactly
    would score half; doubling it maps the range of ``phi >= 0`` onto ``(0, 1]`` with ``sat = 1`` iff
    the relation holds, and keeps the ordering (``sat`` is strictly decreasing in ``phi``).

    Examples:
        >>> satisfaction(torch.tensor([0.0, 0.01, 0.05]), 100.0)
        tensor([1.0000, 0.5379, 0.0134])
    """
    return 2.0 * torch.sigmoid(-gamma * violation)


def on_top_violation(
    position_a: Tensor,
    half_height_a: Tensor,
    position_b: Tensor,
    half_height_b: Tensor,
    *,
    horizontal_tolerance: float = 0.02,
    vertical_tolerance: float = 0.01,
) -> Tensor:
    """``phi_on(A, B)``: A rests on top of B.

    .. math::

        \\phi_{on}(A, B) = [\\, \\lVert p_A^{xy} - p_B^{xy} \\rVert - \\delta_\\perp \\,]_+
            + [\\, | (p_A^z - p_B^z) - (h_A + h_B) | - h_{tol} \\,]_+

    with ``h_A, h_B`` the half heights along world ``z`` (see :func:`vertical_half_extent`), so that
    ``h_A + h_B`` is the centre-to-centre height of A stacked on B. Our reading of the paper's equation:
    a horizontal offset beyond the tolerance ``delta_perp`` plus the vertical gap from the stacked
    height beyond ``h_tol``; the vertical term is two-sided, so both a floating A and an A sunk into B
    (or beside it, at B's level) violate the relation.

    Args:
        position_a, position_b: centres ``[..., 3]``.
        half_height_a, half_height_b: half heights ``[...]``.

    Keyword Args:
        horizontal_tolerance: ``delta_perp`` (m).
        vertical_tolerance: ``h_tol`` (m).

    Examples:
        >>> a, b = torch.tensor([0.03, 0.0, 0.06]), torch.tensor([0.0, 0.0, 0.02])
        >>> on_top_violation(a, torch.tensor(0.02), b, torch.tensor(0.02))  # 1 cm off, on height
        tensor(0.0100)
    """
    offset = position_a - position_b
    horizontal = safe_norm(offset[..., :2])
    vertical = offset[..., 2] - (half_height_a + half_height_b)
    return torch.relu(horizontal - horizontal_tolerance) + torch.relu(vertical.abs() - vertical_tolerance)


def in_violation(
    position_a: Tensor,
    position_b: Tensor,
    rotation_b: Tensor,
    half_size_b: Tensor,
    *,
    margin: float = 0.0,
) -> Tensor:
    """``phi_in(A, B)``: the centre of A lies inside B's box region.

    .. math:: \\phi_{in}(A, B) = \\lVert [\\, |R_B^\\top (p_A - p_B)| - (h_B - m) \\,]_+ \\rVert

    the distance from A's centre to B's region, a box aligned with B's own axes and shrunk by ``m``
    on every side (zero inside; a side thinner than ``2 m`` shrinks to B's mid-plane).

    Examples:
        >>> in_violation(torch.tensor([0.3, 0.0, 0.0]), torch.zeros(3), torch.eye(3), torch.full((3,), 0.1))
        tensor(0.2000)
    """
    local = ((position_a - position_b).unsqueeze(-2) @ rotation_b).squeeze(-2)
    return safe_norm(torch.relu(local.abs() - (half_size_b - margin).clamp_min(0.0)))


def inserted_violation(
    position_a: Tensor,
    rotation_a: Tensor,
    half_size_a: Tensor,
    position_b: Tensor,
    rotation_b: Tensor,
    half_size_b: Tensor,
    *,
    depth: float = 0.015,
    slack: float = 0.0,
) -> Tensor:
    """``phi_inserted(A, B)``: bar A has gone into hole B along B's axis, coaxially.

    B is a hole whose local ``x`` axis points into it, with half-opening ``h_B^y``, ``h_B^z``; A is a
    bar along its longest axis, of half-width ``w_A`` (its smallest half size). With ``e`` the end
    of A's long axis nearer B's centre and ``c`` A's centre, both in B's frame, and the clearance
    ``k = [h_B^{yz} - w_A]_+ + slack``:

    .. math:: \\phi = \\lVert \\big( [\\,|e_{yz}| - k\\,]_+,\\ [\\,|c_{yz}| - k\\,]_+ \\big) \\rVert + [-d - e_x]_+

    zero once the end is within ``depth`` of B's centre and end and centre lie within the clearance
    of B's axis: a bar that fits the hole only when coaxial to a few millimetres (PegInsertionSide:
    3 mm) is judged at that precision, which a ``near`` radius of centimetres is not. The axial
    and the depth parts add (rather than forming one norm) so that a gradient keeps a unit pull
    towards the axis while the end is still centimetres short: a bar off the axis cannot go in.

    Examples:
        >>> hole = (torch.zeros(3), torch.eye(3), torch.tensor([0.01, 0.023, 0.023]))
        >>> peg = (torch.eye(3), torch.tensor([0.1, 0.02, 0.02]))
        >>> inserted_violation(torch.tensor([-0.1, 0.0, 0.0]), *peg, *hole)  # end at the centre
        tensor(0.)
        >>> inserted_violation(torch.tensor([-0.2, 0.01, 0.0]), *peg, *hole)  # 10 cm short, 7 mm off axis
        tensor(0.0949)
    """
    end_local, centre_local = _bar_points(position_a, rotation_a, half_size_a, position_b, rotation_b)
    clearance = _clearance(half_size_a, half_size_b, slack)
    off_axis = torch.cat(
        [torch.relu(end_local[..., 1:].abs() - clearance), torch.relu(centre_local[..., 1:].abs() - clearance)], dim=-1
    )
    return safe_norm(off_axis) + torch.relu(-depth - end_local[..., 0])


def _bar_points(
    position_a: Tensor, rotation_a: Tensor, half_size_a: Tensor, position_b: Tensor, rotation_b: Tensor
) -> tuple[Tensor, Tensor]:
    """Bar A's end nearer B's centre and its centre, both in B's frame."""
    axis = _along_longest(rotation_a, half_size_a, half_size_a.max(-1, keepdim=True).values)
    ahead, behind = position_a + axis, position_a - axis
    nearer = (ahead - position_b).square().sum(-1, keepdim=True) <= (behind - position_b).square().sum(-1, keepdim=True)
    end = torch.where(nearer, ahead, behind)

    def local(point: Tensor) -> Tensor:
        return ((point - position_b).unsqueeze(-2) @ rotation_b).squeeze(-2)

    return local(end), local(position_a)


def _clearance(half_size_a: Tensor, half_size_b: Tensor, slack: float) -> Tensor:
    return (half_size_b[..., 1:] - half_size_a.min(-1, keepdim=True).values).clamp_min(0.0) + slack


def wall_violation(
    position_a: Tensor,
    rotation_a: Tensor,
    half_size_a: Tensor,
    position_b: Tensor,
    rotation_b: Tensor,
    half_size_b: Tensor,
    *,
    ramp: float = 0.002,
    slack: float = 0.0,
) -> Tensor:
    """``phi_wall(A, B)``: how far bar A has been pushed into the wall around hole B.

    B is a channel along its local ``x`` axis, ``h_B^x`` deep on either side of its centre, so the
    face it is entered from lies at ``x = -h_B^x``; outside the clearance ``k`` of
    :func:`inserted_violation` that face is wall. For the end ``e`` of A nearer B's centre and A's
    centre ``c`` (B's frame),

    .. math:: \\phi = \\sum_{p \\in \\{e, c\\}} s(p_x)\\, \\lVert [\\,|p_{yz}| - k\\,]_+ \\rVert,
        \\qquad s(x) = \\mathrm{clip}\\big((x + h_B^x + \\text{ramp}) / \\text{ramp},\\ 0,\\ 1\\big):

    zero for a bar that reaches the face on the axis, growing with the off-axis error of every point
    at or past the face (``ramp`` before it, the weight rises from 0 to 1; a motion-planner demo
    brings the peg's end within 5 mm of the face still 12 mm off the axis, then lines it up). The
    weight ``s`` carries no gradient: ``phi``'s gradient moves points onto the axis, never back out
    of the hole (which would lower ``phi`` as well, and undo the insertion). :func:`inserted_violation`
    judges only where the bar ends, so a plan can end in the hole after sweeping through the wall
    sideways; a simulated peg stops at the face instead (PegInsertionSide: ``benchmarks/
    peg_guidance.py --execute``). Summed over a plan's tokens, this tells such plans apart. The
    wall is taken to extend without bound around the hole (ManiSkill's box is as wide as it is deep).

    Examples:
        >>> hole = (torch.zeros(3), torch.eye(3), torch.tensor([0.1, 0.023, 0.023]))
        >>> peg = (torch.eye(3), torch.tensor([0.1, 0.02, 0.02]))
        >>> wall_violation(torch.tensor([-0.3, 0.01, 0.0]), *peg, *hole)  # 10 cm before the face
        tensor(0.)
        >>> wall_violation(torch.tensor([-0.15, 0.0, 0.0]), *peg, *hole)  # entering on the axis
        tensor(0.)
        >>> wall_violation(torch.tensor([-0.15, 0.01, 0.0]), *peg, *hole)  # end 5 cm in, 7 mm off axis
        tensor(0.0070)
    """
    end_local, centre_local = _bar_points(position_a, rotation_a, half_size_a, position_b, rotation_b)
    clearance = _clearance(half_size_a, half_size_b, slack)
    face = -half_size_b[..., 0]
    total = end_local.new_zeros(end_local.shape[:-1])
    for point in (end_local, centre_local):
        past = ((point[..., 0] - face + ramp) / ramp).clamp(0.0, 1.0).detach()
        total = total + past * safe_norm(torch.relu(point[..., 1:].abs() - clearance))
    return total


def approach_violation(
    position_a: Tensor,
    rotation_a: Tensor,
    half_size_a: Tensor,
    position_b: Tensor,
    rotation_b: Tensor,
    half_size_b: Tensor,
    *,
    standoff: float = 0.01,
    ramp: float = 0.002,
    slack: float = 0.0,
) -> Tensor:
    """``phi_approach(A, B)``: bar A is off hole B's axis when its end comes near B's face.

    The motion planner's pre-insertion pose (ManiSkill's ``peg_insertion_side`` solution): the peg
    on the hole's axis, its end ``standoff`` before the face; only then does it push. With ``e``,
    ``c``, ``k`` and the face ``x = -h_B^x`` as in :func:`wall_violation`,

    .. math:: \\phi = s(e_x) \\big( \\lVert [\\,|e_{yz}| - k\\,]_+ \\rVert
        + \\lVert [\\,|c_{yz}| - k\\,]_+ \\rVert \\big), \\qquad
        s(x) = \\mathrm{clip}\\big((x + h_B^x + \\text{standoff} + \\text{ramp}) / \\text{ramp},\\ 0,\\ 1\\big):

    once the end is within ``standoff`` of the face (or past it), end and centre must both lie on
    the axis, so the bar is lined up, not only its end (ManiSkill's dense reward pulls both onto the
    goal's axis for the same reason). :func:`wall_violation` judges each point only once it is past
    the face, where a simulated peg already stops; this judges the approach, the tokens a plan can
    still correct. As there, the gate ``s`` carries no gradient. A motion-planner demo is not zero
    everywhere: it first comes 5 mm short of the face a centimetre off the axis, backs off and lines
    up (tests/envs/test_scenes.py).

    Examples:
        >>> hole = (torch.zeros(3), torch.eye(3), torch.tensor([0.1, 0.023, 0.023]))
        >>> peg = (torch.eye(3), torch.tensor([0.1, 0.02, 0.02]))
        >>> approach_violation(torch.tensor([-0.22, 0.01, 0.0]), *peg, *hole)  # the end 2 cm before the face
        tensor(0.)
        >>> approach_violation(torch.tensor([-0.205, 0.01, 0.0]), *peg, *hole)  # 5 mm before, 7 mm off
        tensor(0.0140)
    """
    end_local, centre_local = _bar_points(position_a, rotation_a, half_size_a, position_b, rotation_b)
    clearance = _clearance(half_size_a, half_size_b, slack)
    face = -half_size_b[..., 0]
    near = ((end_local[..., 0] - face + standoff + ramp) / ramp).clamp(0.0, 1.0).detach()
    off_axis = safe_norm(torch.relu(end_local[..., 1:].abs() - clearance)) + safe_norm(
        torch.relu(centre_local[..., 1:].abs() - clearance)
    )
    return near * off_axis


def insertion_depth(
    position_a: Tensor,
    rotation_a: Tensor,
    half_size_a: Tensor,
    position_b: Tensor,
    rotation_b: Tensor,
    half_size_b: Tensor,
) -> Tensor:
    """``d(A, B) = e_x + h_B^x``: how far bar A's end is past hole B's face (m; negative before it).

    ``e`` is the end of A nearer B's centre in B's frame, and the face lies at ``x = -h_B^x``, as in
    :func:`wall_violation`. The evaluation reports it as how far a peg went in.

    Examples:
        >>> hole = (torch.zeros(3), torch.eye(3), torch.tensor([0.1, 0.023, 0.023]))
        >>> peg = (torch.eye(3), torch.tensor([0.1, 0.02, 0.02]))
        >>> insertion_depth(torch.tensor([-0.15, 0.0, 0.0]), *peg, *hole)  # the end 5 cm in
        tensor(0.0500)
    """
    end_local, _ = _bar_points(position_a, rotation_a, half_size_a, position_b, rotation_b)
    return end_local[..., 0] + half_size_b[..., 0]


def left_of_violation(position_a: Tensor, position_b: Tensor, *, margin: float = 0.0) -> Tensor:
    """``phi_left(A, B) = [p_B^y + margin - p_A^y]_+``: A is left of B (``+y``, seen from the robot).

    Examples:
        >>> left_of_violation(torch.tensor([0.0, 0.1, 0.0]), torch.tensor([0.0, 0.15, 0.0]), margin=0.05)
        tensor(0.1000)
    """
    return torch.relu(position_b[..., 1] + margin - position_a[..., 1])


def aligned_with_violation(
    orientation_a: Tensor,
    orientation_b: Tensor,
    *,
    axis: int | None = 2,
    symmetric: bool = True,
    tolerance: float = 0.05,
) -> Tensor:
    """``phi_align(A, B) = [theta - theta_tol]_+``: orientations agree, ``theta`` in radians.

    With ``axis = k``, ``theta`` is the angle between the ``k``-th body axes of A and B,
    ``atan2(|u x v|, u . v)`` (``|u . v|`` when ``symmetric``, so opposite axes count as aligned, as
    for a peg in a hole). With ``axis = None``, ``theta`` is the angle of the relative rotation
    ``q_A^* q_B``, ``2 atan2(|vec|, |w|)``. Both forms avoid ``acos`` and its infinite slope at 1.

    Args:
        orientation_a, orientation_b: ``wxyz`` quaternions ``[..., 4]``.

    Examples:
        >>> q = torch.tensor([1.0, 0.0, 0.0, 0.0])
        >>> r = torch.tensor([0.9238795, 0.3826834, 0.0, 0.0])  # 45 degrees about x
        >>> aligned_with_violation(q, r, tolerance=0.0)
        tensor(0.7854)
    """
    if axis is None:
        a = orientation_a / safe_norm(orientation_a).unsqueeze(-1)
        b = orientation_b / safe_norm(orientation_b).unsqueeze(-1)
        conjugate_a = torch.cat([a[..., :1], -a[..., 1:]], dim=-1)
        relative = quaternion_multiply(conjugate_a, b)
        theta = 2.0 * torch.atan2(safe_norm(relative[..., 1:]), relative[..., 0].abs())
        return torch.relu(theta - tolerance)
    return aligned_rotation_violation(
        quaternion_to_matrix(orientation_a),
        quaternion_to_matrix(orientation_b),
        axis=axis,
        symmetric=symmetric,
        tolerance=tolerance,
    )


def aligned_rotation_violation(
    rotation_a: Tensor,
    rotation_b: Tensor,
    *,
    axis: int | None = 2,
    symmetric: bool = True,
    tolerance: float = 0.05,
) -> Tensor:
    """:func:`aligned_with_violation` of orientations given as rotation matrices ``[..., 3, 3]``.

    With ``axis = None``, ``theta`` is the angle of ``R_A^T R_B``: ``atan2(|vee(M - M^T)| / 2,
    (tr M - 1) / 2)``, the same angle as the quaternion form.

    Examples:
        >>> quarter = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # 90 deg about x
        >>> aligned_rotation_violation(torch.eye(3), quarter, axis=None, tolerance=0.0)
        tensor(1.5708)
        >>> aligned_rotation_violation(torch.eye(3), quarter, axis=0, tolerance=0.0)  # x is kept
        tensor(0.)
    """
    if axis is None:
        relative = rotation_a.transpose(-1, -2) @ rotation_b
        skew = relative - relative.transpose(-1, -2)
        sine = safe_norm(torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1)) / 2.0
        cosine = (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
        theta = torch.atan2(sine, cosine)
    else:
        u = rotation_a[..., :, axis]
        v = rotation_b[..., :, axis]
        cosine = (u * v).sum(-1)
        if symmetric:
            cosine = cosine.abs()
        theta = torch.atan2(safe_norm(torch.linalg.cross(u, v, dim=-1)), cosine)
    return torch.relu(theta - tolerance)


def grasp_axis(rotation: Tensor, half_size: Tensor) -> Tensor:
    """Half of each box's grasp segment, ``[..., 3]`` in world coordinates.

    The segment runs along the box's longest axis and ends one thinnest half-extent short of the
    box's faces: where a parallel gripper can close on the box with its fingers inside it. A cube's
    segment is its centre (the vector is exactly zero); a peg's runs along its length, so a grasp
    near its end is a grasp of the peg.

    Examples:
        >>> grasp_axis(torch.eye(3), torch.tensor([0.1, 0.02, 0.02]))
        tensor([0.0800, 0.0000, 0.0000])
        >>> grasp_axis(torch.eye(3), torch.full((3,), 0.02))
        tensor([0., 0., 0.])
    """
    longest = half_size.argmax(-1, keepdim=True)
    return _along_longest(rotation, half_size, half_size.gather(-1, longest) - half_size.min(-1, keepdim=True).values)


def _along_longest(rotation: Tensor, half_size: Tensor, length: Tensor) -> Tensor:
    """``length [..., 1]`` along each box's longest axis, ``[..., 3]`` in world coordinates."""
    local = torch.zeros_like(half_size).scatter(-1, half_size.argmax(-1, keepdim=True), length)
    return (rotation @ local.unsqueeze(-1)).squeeze(-1)


def grasp_point(position: Tensor, axis: Tensor, tcp_position: Tensor) -> Tensor:
    """The point of each object's grasp segment ``position +- axis`` nearest to the TCP, ``[..., 3]``.

    With a zero ``axis`` (a cube) this is ``position`` itself, bit for bit.

    Examples:
        >>> peg, axis = torch.tensor([0.0, 0.0, 0.02]), torch.tensor([0.08, 0.0, 0.0])
        >>> grasp_point(peg, axis, torch.tensor([0.06, 0.01, 0.02]))  # near the peg's end
        tensor([0.0600, 0.0000, 0.0200])
    """
    along = ((tcp_position - position) * axis).sum(-1) / axis.square().sum(-1).clamp_min(1e-12)
    return position + along.clamp(-1.0, 1.0).unsqueeze(-1) * axis


def push_point(
    position: Tensor,
    rotation: Tensor,
    half_size: Tensor,
    target: Tensor,
    *,
    standoff: float = 0.005,
) -> tuple[Tensor, Tensor]:
    """Where a TCP pushes a box along the table toward ``target``, and how much the move is a push.

    The point lies on the box's far side from ``target`` in the horizontal plane, at the box's
    centre height, ``standoff`` beyond its face (ManiSkill's PushCube reward reaches 5 mm beyond
    the cube's face). The weight ``w = clamp(1 - dz / h, 0, 1)``, with ``dz`` the target's height
    above the centre and ``h`` the box's half height, is 1 for a target no higher than the centre
    (the box only slides there) and 0 for one a half height above it or more (it has to be
    lifted, so grasped).

    Args:
        position, rotation, half_size: the boxes, ``[..., 3]``, ``[..., 3, 3]``, ``[..., 3]``.
        target: ``[..., 3]`` where each box should go.

    Returns:
        ``(point [..., 3], weight [...])``.

    Examples:
        >>> cube, goal = torch.tensor([0.0, 0.0, 0.02]), torch.tensor([0.2, 0.0, 0.001])
        >>> point, weight = push_point(cube, torch.eye(3), torch.full((3,), 0.02), goal)
        >>> point, weight  # behind the cube, 2 cm + 5 mm from its centre
        (tensor([-0.0250,  0.0000,  0.0200]), tensor(1.))
    """
    point = push_position(position, rotation, half_size, target, standoff=standoff)
    return point, push_weight(position, rotation, half_size, target)


def push_position(
    position: Tensor, rotation: Tensor, half_size: Tensor, target: Tensor, *, standoff: float = 0.005
) -> Tensor:
    """:func:`push_point`'s point ``[..., 3]`` alone, for a caller that has the weight already.

    Examples:
        >>> cube, goal = torch.tensor([0.0, 0.0, 0.02]), torch.tensor([0.0, 0.2, 0.001])
        >>> push_position(cube, torch.eye(3), torch.full((3,), 0.02), goal)
        tensor([ 0.0000, -0.0250,  0.0200])
    """
    offset = target - position
    flat = torch.nn.functional.pad(offset[..., :2], (0, 1))  # the horizontal part, z = 0
    direction = flat / safe_norm(flat).clamp_min(1e-6).unsqueeze(-1)
    reach = support_extent(rotation, half_size, direction) + standoff
    return position - reach.unsqueeze(-1) * direction


def push_weight(position: Tensor, rotation: Tensor, half_size: Tensor, target: Tensor) -> Tensor:
    """How much moving a box to ``target`` is a push: :func:`push_point`'s weight ``[...]``, alone.

    ``clamp(1 - dz / h, 0, 1)`` with ``dz`` the target's height above the box's centre and ``h`` its
    half height: cheaper than the point, so a caller can skip the point where every weight is 0.

    Examples:
        >>> cube = torch.tensor([0.0, 0.0, 0.02])
        >>> push_weight(cube, torch.eye(3), torch.full((3,), 0.02), torch.tensor([0.1, 0.0, 0.03]))
        tensor(0.5000)
    """
    height = vertical_half_extent(rotation, half_size)
    return (1.0 - (target[..., 2] - position[..., 2]) / height.clamp_min(1e-6)).clamp(0.0, 1.0)


def grasped_violation(
    position_a: Tensor,
    tcp_position: Tensor,
    gripper_opening: Tensor,
    closed_width: Tensor | float,
    *,
    radius: float = 0.03,
) -> Tensor:
    """``phi_grasp(A) = [|p_A - p_tcp| - r]_+ + [opening - w_closed(A)]_+``: A is held.

    A is near the TCP and the finger gap is no wider than A when closed on it; ``closed_width`` is
    supplied by the caller (the scene graph uses A's thinnest extent plus a slack).

    Examples:
        >>> a, tcp = torch.tensor([0.0, 0.0, 0.02]), torch.tensor([0.0, 0.0, 0.03])
        >>> grasped_violation(a, tcp, torch.tensor(0.08), 0.05)  # near, but the gripper is open
        tensor(0.0300)
    """
    distance = safe_norm(position_a - tcp_position)
    return torch.relu(distance - radius) + torch.relu(gripper_opening - closed_width)


def released_violation(
    position_a: Tensor,
    tcp_position: Tensor,
    gripper_opening: Tensor,
    closed_width: Tensor | float,
    *,
    radius: float = 0.03,
) -> Tensor:
    """``phi_release(A) = min([r - |p_A - p_tcp|]_+, [w_closed(A) - opening]_+)``: A is not held.

    The negation of :func:`grasped_violation` with the same ``radius`` and ``closed_width``: zero as
    soon as A is out of the gripper's reach *or* the fingers are open wider than A, so a relation
    set can ask for an object to be let go (ManiSkill's stacking tasks count a cube as placed only
    once the gripper releases it). The minimum of two hinges is differentiable almost everywhere.

    Examples:
        >>> a, tcp = torch.tensor([0.0, 0.0, 0.02]), torch.tensor([0.0, 0.0, 0.03])
        >>> released_violation(a, tcp, torch.tensor(0.04), 0.05)  # closed on A: open 1 cm more
        tensor(0.0100)
        >>> released_violation(a, tcp, torch.tensor(0.08), 0.05)
        tensor(0.)
    """
    distance = safe_norm(position_a - tcp_position)
    return torch.minimum(torch.relu(radius - distance), torch.relu(closed_width - gripper_opening))


def near_violation(position_a: Tensor, position_b: Tensor, *, radius: float = 0.025) -> Tensor:
    """``phi_near(A, B) = [|p_A - p_B| - r]_+``: A is within ``r`` of B.

    Examples:
        >>> near_violation(torch.tensor([0.1, 0.0, 0.0]), torch.zeros(3), radius=0.025)
        tensor(0.0750)
    """
    return torch.relu(safe_norm(position_a - position_b) - radius)
