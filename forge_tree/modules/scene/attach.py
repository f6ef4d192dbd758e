"""Attach model: where the objects go when a plan closes the gripper on them.

A plan is judged on its *final* state, so an object must follow the TCP while the plan holds it. The
rule, applied token by token:

- the gripper is *closed* on tokens whose gripper command is below ``closed_threshold`` (``pd_joint_pos``
  commands the gripper in ManiSkill's normalized range: 1 open, -1 closed);
- on a closing token (closed now, open on the token before), the object nearest to the TCP is
  attached if its centre (with ``grasp_axis``: its grasp segment, so a peg held near its end counts)
  lies within ``grasp_radius``; the offset of its centre from the TCP is frozen there;
- while closed, an attached object moves rigidly with the TCP: with the TCP's orientations (from
  forward kinematics) its offset and relative rotation are frozen in the TCP frame, so turning the
  wrist turns the object and swings a long one held near its end; without them it sits at
  ``tcp + offset`` and keeps its orientation;
- on an opening token it is released and stays where it was let go (no drop to a support: the
  vertical tolerance of ``on_top`` absorbs a low release);
- with ``drag_height > 0``, a gripper that is closed and holds nothing *drags* an object it presses
  on: while the TCP is within ``drag_radius`` of the object's centre horizontally and less than
  ``drag_height`` above it, the object's centre follows the TCP horizontally with the offset frozen
  when the press began, its height and orientation kept. It is let go when the TCP lifts or the
  gripper opens. ManiSkill's StackPyramid solution moves cubeA next to cubeB that way, with the
  closed fingers on the cube's top (the TCP 2.9 cm above its centre in the demonstrations).

Poses of attached objects are differentiable functions of the TCP poses (through the offset and the
current TCP); the attach decisions themselves are discrete.

Without the drag, the rollout is computed per *grasp* rather than per token: an object moves only while
it is held, and only one can be caught per closed interval of the gripper, so each closing token decides
its catch from the objects' rest positions, and every token then reads its object poses from the grasp
it lies in (a handful of grasps for a plan's 16 to 64 tokens, so few operations and a short backward
pass). It computes the same formulas as the token-by-token rule (``sequential=True``), which the drag
needs.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from forge_tree.modules.scene.predicates import grasp_point

__all__ = ["AttachRollout", "attach_rollout", "gripper_closed", "gripper_switches"]


class AttachRollout(NamedTuple):
    """Per-token object positions of a plan under the attach model.

    Attributes:
        object_position: ``[..., L, N, 3]`` object centres after each token.
        held: ``[..., L, N]`` bool, True while an object is attached.
        object_rotation: ``[..., L, N, 3, 3]`` object orientations after each token; ``None`` when
            the rollout was given no TCP orientations (objects keep theirs).
        dragged: ``[..., L, N]`` bool, True while a closed, empty gripper drags an object (``None``
            when dragging is off).
    """

    object_position: Tensor
    held: Tensor
    object_rotation: Tensor | None = None
    dragged: Tensor | None = None


def gripper_closed(gripper: Tensor, *, threshold: float = 0.0) -> Tensor:
    """Closed mask of gripper commands (``pd_joint_pos``: 1 open, -1 closed).

    Examples:
        >>> gripper_closed(torch.tensor([1.0, 0.2, -0.5, -1.0]))
        tensor([False, False,  True,  True])
    """
    return gripper < threshold


def gripper_switches(
    gripper: Tensor, *, threshold: float = 0.0, was_closed: Tensor | bool = False
) -> Tensor:
    """``[..., L]`` bool, True on tokens where the gripper opens or closes (a stage boundary).

    Args:
        gripper: gripper commands ``[..., L]``.

    Keyword Args:
        threshold: closed below this command.
        was_closed: state before the first token.

    Examples:
        >>> gripper_switches(torch.tensor([1.0, 1.0, -1.0, -1.0, 1.0]))
        tensor([False, False,  True, False,  True])
    """
    closed = gripper_closed(gripper, threshold=threshold)
    before = torch.as_tensor(was_closed, device=closed.device).expand(closed.shape[:-1]).unsqueeze(-1)
    previous = torch.cat([before, closed[..., :-1]], dim=-1)
    return closed != previous


def attach_rollout(
    tcp_position: Tensor,
    closed: Tensor,
    object_position: Tensor,
    *,
    grasp_radius: float = 0.03,
    grasp_axis: Tensor | None = None,
    held: Tensor | None = None,
    tcp_start: Tensor | None = None,
    was_closed: Tensor | bool | None = None,
    tcp_rotation: Tensor | None = None,
    object_rotation: Tensor | None = None,
    tcp_rotation_start: Tensor | None = None,
    drag_radius: float = 0.02,
    drag_height: float = 0.0,
    sequential: bool = False,
) -> AttachRollout:
    """Roll the attach model along a plan.

    Args:
        tcp_position: ``[..., L, 3]`` TCP positions of the plan's tokens.
        closed: ``[..., L]`` bool gripper state per token (see :func:`gripper_closed`).
        object_position: ``[..., N, 3]`` object centres before the first token (broadcast to the
            plan's batch).

    Keyword Args:
        grasp_radius: an object is caught on a closing token if its centre is this close to the TCP.
        grasp_axis: ``[..., N, 3]`` half grasp segments (:func:`~forge_tree.modules.scene.predicates.grasp_axis`):
            the distance is then to the segment's nearest point, so a long object held near its end is
            caught. Default: the centres.
        held: ``[..., N]`` bool, objects already held before the first token (offsets from
            ``tcp_start``). At most one should be True.
        tcp_start: ``[..., 3]`` TCP position before the first token; required with ``held``.
        was_closed: gripper state before the first token; defaults to ``held.any(-1)``.
        tcp_rotation: ``[..., L, 3, 3]`` TCP-to-world rotations of the plan's tokens: attached
            objects then move rigidly with the TCP (needs ``object_rotation``).
        object_rotation: ``[..., N, 3, 3]`` object orientations before the first token.
        tcp_rotation_start: ``[..., 3, 3]`` TCP orientation before the first token; required with
            ``tcp_rotation`` and ``held``.
        drag_radius: a closed, empty gripper drags an object whose centre is this close to the TCP
            horizontally (m).
        drag_height: ... and less than this below the TCP (m); ``0`` turns dragging off.
        sequential: apply the rule token by token (what the drag always does) instead of grasp by
            grasp; the same values either way.

    Returns:
        An :class:`AttachRollout`.

    Examples:
        >>> tcp = torch.tensor([[0.0, 0.0, 0.10], [0.0, 0.0, 0.02], [0.0, 0.0, 0.02], [0.1, 0.0, 0.2]])
        >>> closed = torch.tensor([False, False, True, True])
        >>> cube = torch.tensor([[0.0, 0.0, 0.02]])
        >>> rollout = attach_rollout(tcp, closed, cube)
        >>> rollout.object_position[-1, 0]  # carried along to the last TCP position
        tensor([0.1000, 0.0000, 0.2000])
        >>> quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
        >>> turn = torch.stack([torch.eye(3), torch.eye(3), torch.eye(3), quarter])
        >>> bar = torch.tensor([[0.05, 0.0, 0.02]])  # caught 5 cm along x from the TCP
        >>> turned = attach_rollout(tcp, closed, bar, grasp_radius=0.06, tcp_rotation=turn,
        ...     object_rotation=torch.eye(3).expand(1, 3, 3))
        >>> turned.object_position[-1, 0]  # swung round to +y of the last TCP position
        tensor([0.1000, 0.0500, 0.2000])
        >>> press = torch.tensor([[0.0, 0.0, 0.05], [0.1, 0.0, 0.05], [0.1, 0.0, 0.2], [0.3, 0.0, 0.2]])
        >>> dragged = attach_rollout(press, torch.ones(4, dtype=torch.bool), cube, was_closed=True,
        ...     drag_height=0.04)
        >>> dragged.object_position[-1, 0]  # slid 10 cm with the closed fingers, left when they lifted
        tensor([0.1000, 0.0000, 0.0200])
    """
    batch = torch.broadcast_shapes(tcp_position.shape[:-2], closed.shape[:-1], object_position.shape[:-2])
    length = tcp_position.shape[-2]
    num_objects = object_position.shape[-2]
    tcp_position = tcp_position.expand(*batch, length, 3)
    closed = closed.expand(*batch, length)
    position = object_position.expand(*batch, num_objects, 3)
    if held is None:
        attached = torch.zeros(*batch, num_objects, dtype=torch.bool, device=position.device)
        offset = torch.zeros_like(position)
    else:
        if tcp_start is None:
            raise ValueError("attach_rollout: `held` needs `tcp_start`, the TCP the offsets refer to")
        attached = held.expand(*batch, num_objects)
        offset = torch.where(
            attached.unsqueeze(-1), position - tcp_start.unsqueeze(-2), torch.zeros_like(position)
        )
    if was_closed is None:
        previous_closed = attached.any(-1)
    else:
        previous_closed = torch.as_tensor(was_closed, device=closed.device).expand(batch)
    if drag_height < 0.0 or drag_radius <= 0.0:
        raise ValueError(
            f"attach_rollout: drag_height must be >= 0 and drag_radius > 0, got {drag_height} and {drag_radius}"
        )
    drag = _Drag(drag_radius, drag_height, position) if drag_height > 0.0 else None
    # a held object with an open gripper before the first token: a closing first token may catch a
    # second object beside it, which only the token-by-token rule handles
    per_grasp = not sequential and drag is None and not bool((attached.any(-1) & ~previous_closed).any())
    if tcp_rotation is None and per_grasp:
        return _grasp_rollout(
            tcp_position, closed, position, attached, offset, previous_closed, grasp_radius, grasp_axis
        )
    if tcp_rotation is None:
        return _translate_rollout(
            tcp_position, closed, position, attached, offset, previous_closed, grasp_radius, grasp_axis, drag
        )
    if object_rotation is None:
        raise ValueError("attach_rollout: `tcp_rotation` needs `object_rotation`, the objects' orientations")
    if held is not None and tcp_rotation_start is None:
        raise ValueError("attach_rollout: `held` with `tcp_rotation` needs `tcp_rotation_start`")
    tcp_rotation = tcp_rotation.expand(*batch, length, 3, 3)
    rotation = object_rotation.expand(*batch, num_objects, 3, 3)
    if held is None:
        local, relative = offset, rotation
    else:
        start = tcp_rotation_start.expand(*batch, 3, 3).unsqueeze(-3)
        local = _to_frame(start, offset)
        relative = torch.where(attached[..., None, None], start.transpose(-1, -2) @ rotation, rotation)
    if per_grasp:
        return _grasp_rollout(
            tcp_position, closed, position, attached, local, previous_closed, grasp_radius, grasp_axis,
            tcp_rotation=tcp_rotation, rotation=rotation, relative=relative,
        )

    positions, rotations, helds = [], [], []
    for t in range(length):
        tcp = tcp_position[..., t, :]
        frame = tcp_rotation[..., t, :, :].unsqueeze(-3)  # [..., 1, 3, 3] against N objects
        now_closed = closed[..., t]
        attached = attached & now_closed.unsqueeze(-1)
        caught = _catch(position, tcp, now_closed & ~previous_closed, grasp_radius, grasp_axis)
        local = torch.where(caught.unsqueeze(-1), _to_frame(frame, position - tcp.unsqueeze(-2)), local)
        relative = torch.where(caught[..., None, None], frame.transpose(-1, -2) @ rotation, relative)
        attached = attached | caught
        position = torch.where(attached.unsqueeze(-1), tcp.unsqueeze(-2) + _from_frame(frame, local), position)
        rotation = torch.where(attached[..., None, None], frame @ relative, rotation)
        if drag is not None:
            position = drag.step(position, tcp, now_closed & ~attached.any(-1))
        positions.append(position)
        rotations.append(rotation)
        helds.append(attached)
        previous_closed = now_closed
    return AttachRollout(
        torch.stack(positions, dim=-3),
        torch.stack(helds, dim=-2),
        torch.stack(rotations, dim=-4),
        None if drag is None else drag.history(),
    )


def _to_frame(frame: Tensor, vector: Tensor) -> Tensor:
    """World vectors ``[..., N, 3]`` in the frame ``[..., 1, 3, 3]`` (``R^T v``)."""
    return (vector.unsqueeze(-2) @ frame).squeeze(-2)


def _from_frame(frame: Tensor, vector: Tensor) -> Tensor:
    """Frame vectors ``[..., N, 3]`` in the world (``R v``)."""
    return (frame @ vector.unsqueeze(-1)).squeeze(-1)


def _catch(
    position: Tensor, tcp: Tensor, closing: Tensor, grasp_radius: float, grasp_axis: Tensor | None
) -> Tensor:
    """``[..., N]`` one-hot: the nearest object within reach on a closing token."""
    with torch.no_grad():
        reach_point = position if grasp_axis is None else grasp_point(position, grasp_axis, tcp.unsqueeze(-2))
        distance = (reach_point - tcp.unsqueeze(-2)).norm(dim=-1)
        return _nearest(distance, closing.unsqueeze(-1) & (distance < grasp_radius))


def _nearest(distance: Tensor, reachable: Tensor) -> Tensor:
    """``[..., N]`` one-hot of the least ``distance`` among the ``reachable`` objects (none: all False)."""
    nearest = torch.where(reachable, distance, torch.full_like(distance, float("inf"))).argmin(-1)
    return reachable & (torch.arange(distance.shape[-1], device=distance.device) == nearest.unsqueeze(-1))


class _Drag:
    """Per-token state of the drag rule: which object a closed, empty gripper drags, at what offset."""

    def __init__(self, radius: float, height: float, position: Tensor) -> None:
        self.radius, self.height = radius, height
        self.dragged = torch.zeros(position.shape[:-1], dtype=torch.bool, device=position.device)
        self.offset = torch.zeros_like(position[..., :2])
        self.steps: list[Tensor] = []

    def step(self, position: Tensor, tcp: Tensor, free: Tensor) -> Tensor:
        """Objects after one token, ``free`` ``[...]`` where the gripper is closed on nothing."""
        tcp = tcp.unsqueeze(-2)
        with torch.no_grad():
            horizontal = (position[..., :2] - tcp[..., :2]).norm(dim=-1)
            pressed = free.unsqueeze(-1) & (tcp[..., 2] - position[..., 2] < self.height)
            keep = self.dragged & pressed
            start = _nearest(horizontal, pressed & (horizontal < self.radius) & ~keep.any(-1, keepdim=True))
        self.offset = torch.where(start.unsqueeze(-1), position[..., :2] - tcp[..., :2], self.offset)
        self.dragged = keep | start
        moved = torch.cat([tcp[..., :2].expand_as(self.offset) + self.offset, position[..., 2:]], dim=-1)
        self.steps.append(self.dragged)
        return torch.where(self.dragged.unsqueeze(-1), moved, position)

    def history(self) -> Tensor:
        """``[..., L, N]`` the dragged flags of every token so far."""
        return torch.stack(self.steps, dim=-2)


def _translate_rollout(
    tcp_position: Tensor,
    closed: Tensor,
    position: Tensor,
    attached: Tensor,
    offset: Tensor,
    previous_closed: Tensor,
    grasp_radius: float,
    grasp_axis: Tensor | None,
    drag: _Drag | None,
) -> AttachRollout:
    """The rollout without TCP orientations: held objects translate with the TCP."""
    positions, helds = [], []
    for t in range(tcp_position.shape[-2]):
        tcp = tcp_position[..., t, :]
        now_closed = closed[..., t]
        attached = attached & now_closed.unsqueeze(-1)
        caught = _catch(position, tcp, now_closed & ~previous_closed, grasp_radius, grasp_axis)
        offset = torch.where(caught.unsqueeze(-1), position - tcp.unsqueeze(-2), offset)
        attached = attached | caught
        position = torch.where(attached.unsqueeze(-1), tcp.unsqueeze(-2) + offset, position)
        if drag is not None:
            position = drag.step(position, tcp, now_closed & ~attached.any(-1))
        positions.append(position)
        helds.append(attached)
        previous_closed = now_closed
    return AttachRollout(
        torch.stack(positions, dim=-3), torch.stack(helds, dim=-2), None, None if drag is None else drag.history()
    )


def _grasp_rollout(
    tcp_position: Tensor,
    closed: Tensor,
    position: Tensor,
    attached: Tensor,
    local: Tensor,
    previous_closed: Tensor,
    grasp_radius: float,
    grasp_axis: Tensor | None,
    *,
    tcp_rotation: Tensor | None = None,
    rotation: Tensor | None = None,
    relative: Tensor | None = None,
) -> AttachRollout:
    """The rollout grasp by grasp (module docstring): the token-by-token rule's values, few operations.

    Grasp 0 holds what is held before the first token (``attached``, its offset ``local`` in the TCP
    frame where ``tcp_rotation`` is given, in the world otherwise) for as long as the gripper stays
    closed from there; grasp ``k >= 1`` starts at the ``k``-th closing token, catches the nearest
    object in reach at its rest position, and ends when the gripper opens, leaving the object at its
    last held pose. Token ``t`` of grasp ``e(t)`` (the closing tokens so far) holds that grasp's
    object if the gripper is closed there; every other object is at rest: where grasp ``e(t)`` found
    it (closed) or left it (open).
    """
    batch, length, num_objects = tcp_position.shape[:-2], tcp_position.shape[-2], position.shape[-2]
    turns = tcp_rotation is not None
    flat = lambda x, tail: x.reshape(-1, *x.shape[len(batch):]) if tail else x.reshape(-1)  # noqa: E731
    tcp, shut, rest = flat(tcp_position, True), flat(closed, True), flat(position, True)
    held, offset = flat(attached, True), flat(local, True)
    frames = flat(tcp_rotation, True) if turns else None
    rest_rotation = flat(rotation, True) if turns else None
    grasped_rotation = flat(relative, True) if turns else None
    axis = None if grasp_axis is None else flat(grasp_axis.expand(*batch, num_objects, 3), True)
    size = tcp.shape[0]
    rows = torch.arange(size, device=tcp.device)
    tokens = torch.arange(length, device=tcp.device)
    before = torch.cat([flat(previous_closed, False).unsqueeze(-1), shut[:, :-1]], dim=-1)
    closing = shut & ~before
    grasp = closing.long().cumsum(-1)  # [B, L]: the grasp each token lies in
    grasps = int(grasp[:, -1].max()) + 1 if length else 1
    # each grasp's first and last closed token (-1: an empty grasp 0, a missing later one)
    marked = torch.where(shut, tokens, torch.full_like(tokens, -1)).expand(size, length)
    last = torch.full((size, grasps), -1, dtype=torch.long, device=tcp.device).scatter_reduce(
        1, grasp, marked, reduce="amax"
    )
    first = torch.full((size, grasps), length, dtype=torch.long, device=tcp.device).scatter_reduce(
        1, grasp, torch.where(shut, tokens, torch.full_like(tokens, length)).expand(size, length), reduce="amin"
    )

    def held_pose(at: Tensor, offsets: Tensor, relatives: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """Poses ``[B, N, ...]`` of objects held with ``offsets`` at tokens ``at [B]``."""
        point = tcp[rows, at].unsqueeze(-2)
        if not turns:
            return point + offsets, None
        frame = frames[rows, at].unsqueeze(-3)
        return point + _from_frame(frame, offsets), frame @ relatives

    catches, offsets, relatives, rests, rest_rotations = [held], [offset], [grasped_rotation], [rest], [rest_rotation]
    for k in range(grasps):
        if k > 0:  # a closing token: catch the nearest object in reach at its rest position
            start = first[:, k].clamp(max=length - 1)
            point = tcp[rows, start]
            caught = _catch(rest, point, first[:, k] < length, grasp_radius, axis)
            if turns:
                frame = frames[rows, start].unsqueeze(-3)
                offset = torch.where(caught.unsqueeze(-1), _to_frame(frame, rest - point.unsqueeze(-2)), offset)
                grasped_rotation = torch.where(
                    caught[..., None, None], frame.transpose(-1, -2) @ rest_rotation, grasped_rotation
                )
            else:
                offset = torch.where(caught.unsqueeze(-1), rest - point.unsqueeze(-2), offset)
            catches.append(caught), offsets.append(offset), relatives.append(grasped_rotation)
        caught = catches[k]
        ends = last[:, k]
        released, released_rotation = held_pose(ends.clamp(min=0), offset, grasped_rotation)
        moved = caught & (ends >= 0).unsqueeze(-1)
        rest = torch.where(moved.unsqueeze(-1), released, rest)
        if turns:
            rest_rotation = torch.where(moved[..., None, None], released_rotation, rest_rotation)
        rests.append(rest), rest_rotations.append(rest_rotation)

    holding = shut.unsqueeze(-1) & torch.stack(catches, 1)[rows.unsqueeze(-1), grasp]  # [B, L, N]
    at_rest = grasp + (~shut).long()  # open: the grasp has let go
    offset_t = torch.stack(offsets, 1)[rows.unsqueeze(-1), grasp]  # [B, L, N, 3]
    rest_t = torch.stack(rests, 1)[rows.unsqueeze(-1), at_rest]
    if turns:
        frame_t = frames.unsqueeze(-3)  # [B, L, 1, 3, 3]
        carried = tcp.unsqueeze(-2) + _from_frame(frame_t, offset_t)
        turned = frame_t @ torch.stack(relatives, 1)[rows.unsqueeze(-1), grasp]
        rotation_t = torch.where(
            holding[..., None, None], turned, torch.stack(rest_rotations, 1)[rows.unsqueeze(-1), at_rest]
        )
    else:
        carried, rotation_t = tcp.unsqueeze(-2) + offset_t, None
    position_t = torch.where(holding.unsqueeze(-1), carried, rest_t)
    unflat = lambda x: x.reshape(*batch, *x.shape[1:])  # noqa: E731
    return AttachRollout(
        unflat(position_t), unflat(holding), None if rotation_t is None else unflat(rotation_t), None
    )
