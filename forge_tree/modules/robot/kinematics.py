"""Differentiable Panda forward kinematics, on the chain pytorch-kinematics reads from the URDF.

Joint tokens (``pd_joint_pos`` targets) become end-effector geometry here: the TCP position the
loss and the scene graph reason about, and capsules around the links for collision checks. The chain
(joint origins, axes, limits) comes from pytorch-kinematics; the product of its transforms is
computed here with 3x3 rotations and the joints' Rodrigues terms precomputed, a few operations per
joint: plan scoring runs it on every guidance and refinement step, where pytorch-kinematics' general
chain took most of the time (the same values up to float rounding, ``tests/modules/robot``).
"""
from __future__ import annotations

import contextlib
import io
import os
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple, Sequence

import pytorch_kinematics as pk
import torch
from torch import nn

__all__ = ["ArmGeometry", "PandaKinematics", "panda_urdf_path"]

_TCP_LINK = "panda_hand_tcp"
_NUM_ARM_JOINTS = 7

# (start frame, end frame, radius in m): a coarse capsule cover of the Panda's collision meshes.
# Frames whose origins coincide (link1/link2, link5/link6) are merged. The last capsule covers the
# hand with the half-width of the open fingers: it starts at the flange and its segment ends one
# radius short of the TCP along the approach axis, so its round cap reaches down to the TCP (the
# fingertips) and no further.
_CAPSULES: tuple[tuple[str, str, float], ...] = (
    ("panda_link0", "panda_link1", 0.08),
    ("panda_link2", "panda_link3", 0.07),
    ("panda_link3", "panda_link4", 0.07),
    ("panda_link4", "panda_link5", 0.065),
    ("panda_link5", "panda_link7", 0.06),
    ("panda_link8", _TCP_LINK, 0.05),
)


def panda_urdf_path() -> Path:
    """Path of the Panda URDF that ships inside the ``mani_skill`` wheel.

    Located without importing ``mani_skill`` (which pulls in SAPIEN), so training needs no simulator.
    """
    import importlib.util

    spec = importlib.util.find_spec("mani_skill")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError(
            "The Panda URDF is read from the mani_skill package; install it with `pip install mani-skill`."
        )
    path = Path(os.path.dirname(spec.origin)) / "assets" / "robots" / "panda" / "panda_v2.urdf"
    if not path.is_file():
        raise FileNotFoundError(f"Panda URDF not found at {path}; is the mani_skill install complete?")
    return path


class ArmGeometry(NamedTuple):
    """End-effector and link geometry of joint tokens from one forward-kinematics pass (world frame).

    Attributes:
        tcp_position: ``[..., 3]``.
        tcp_rotation: ``[..., 3, 3]`` TCP-to-world rotation; column 2 is the approach axis (the
            direction the fingers point).
        capsule_start: ``[..., K, 3]`` first end points of the link capsule segments.
        capsule_end: ``[..., K, 3]`` second end points.
        capsule_radius: ``[K]``.
    """

    tcp_position: torch.Tensor
    tcp_rotation: torch.Tensor
    capsule_start: torch.Tensor
    capsule_end: torch.Tensor
    capsule_radius: torch.Tensor


@lru_cache(maxsize=None)
def _urdf_bytes(path: str) -> bytes:
    return Path(path).read_bytes()


class PandaKinematics(nn.Module):
    """Batched, differentiable forward kinematics of the Franka Panda (ManiSkill's ``panda_v2``).

    The chain runs from ``panda_link0`` to ``panda_hand_tcp``. Positions are returned in the world
    frame: the robot base sits at ``base_position`` with no rotation, as in ManiSkill's tabletop tasks
    (base at ``x = -0.615``).

    Args:
        base_position: world position of the robot base (``panda_link0``).
        dtype: floating point type of the chain.
        urdf_path: a URDF to load instead of the one inside ``mani_skill``.

    Examples:
        >>> import torch
        >>> kin = PandaKinematics()
        >>> joints = torch.zeros(2, 5, 8, requires_grad=True)  # [batch, tokens, 7 joints + gripper]
        >>> kin.tcp_position(joints).shape
        torch.Size([2, 5, 3])
        >>> start, end, radius = kin.link_capsules(joints)
        >>> start.shape, radius.shape
        (torch.Size([2, 5, 6, 3]), torch.Size([6]))
        >>> geometry = kin.arm_geometry(joints)  # TCP and capsules from one FK pass
        >>> torch.equal(geometry.capsule_end, end)
        True
    """

    def __init__(
        self,
        *,
        base_position: Sequence[float] = (-0.615, 0.0, 0.0),
        dtype: torch.dtype = torch.float32,
        urdf_path: str | os.PathLike | None = None,
    ) -> None:
        super().__init__()
        path = str(urdf_path) if urdf_path is not None else str(panda_urdf_path())
        # The URDF parser prints a line for every tag it does not know; none of them matter here.
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            chain = pk.build_serial_chain_from_urdf(_urdf_bytes(path), _TCP_LINK)
        self._chain = chain.to(dtype=dtype)
        self._dtype = dtype
        low, high = self._chain.get_joint_limits()
        self.register_buffer("joint_low", torch.as_tensor(low, dtype=dtype), persistent=False)
        self.register_buffer("joint_high", torch.as_tensor(high, dtype=dtype), persistent=False)
        self.register_buffer(
            "base_position", torch.as_tensor(base_position, dtype=dtype).reshape(3), persistent=False
        )
        self.register_buffer(
            "capsule_radius",
            torch.tensor([r for *_, r in _CAPSULES], dtype=dtype),
            persistent=False,
        )
        self._frame_names, joint_columns, rotation_terms, offsets = _chain_constants(chain)
        self._joint_columns = joint_columns  # per frame: its joint's column of q, or None (fixed)
        self.register_buffer("_rotation_terms", rotation_terms.to(dtype), persistent=False)  # [F, 3, 3, 3]
        self.register_buffer("_frame_offsets", offsets.to(dtype), persistent=False)  # [F, 3]
        self._frame_index = {name: i for i, name in enumerate(self._frame_names)}

    @property
    def joint_limits(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper limits of the 7 arm joints (rad)."""
        return self.joint_low, self.joint_high

    def _apply(self, fn, recurse=True):  # keep the pytorch-kinematics chain on the module's device
        module = super()._apply(fn, recurse)
        ref = self.joint_low
        self._chain = self._chain.to(dtype=ref.dtype, device=ref.device)
        return module

    def _arm_joints(self, joints: torch.Tensor) -> torch.Tensor:
        if joints.shape[-1] < _NUM_ARM_JOINTS:
            raise ValueError(
                f"joint tokens need at least {_NUM_ARM_JOINTS} entries in the last dim (7 arm joints "
                f"[+ gripper]), got shape {tuple(joints.shape)}"
            )
        return joints[..., :_NUM_ARM_JOINTS].to(self.joint_low.dtype)

    def frames(self, joints: torch.Tensor, names: Sequence[str] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Robot-base-frame rotations ``[..., F, 3, 3]`` and positions ``[..., F, 3]`` of the chain's
        frames ``names`` (default: every frame, base to TCP) for joint tokens ``[..., >=7]``.

        Frame ``f`` is ``T_f = T_{f-1} C_f J_f(q)``: ``C_f`` its fixed origin, ``J_f`` the rotation of
        its joint about its axis (``R_o J = R_o + sin q R_o K + (1 - cos q) R_o K^2`` with ``K`` the
        axis' cross-product matrix, both terms precomputed), as pytorch-kinematics composes them.
        """
        q = self._arm_joints(joints)
        lead = q.shape[:-1]
        q = q.reshape(-1, _NUM_ARM_JOINTS)
        wanted = list(range(len(self._frame_names))) if names is None else [self._frame_index[n] for n in names]
        count = max(wanted) + 1 if wanted else 0
        terms = self._rotation_terms
        moving = [f for f in range(count) if self._joint_columns[f] is not None]
        columns = [self._joint_columns[f] for f in moving]
        angle = q[:, columns, None, None]  # [B, J, 1, 1]
        turned = terms[moving, 0] + angle.sin() * terms[moving, 1] + (1 - angle.cos()) * terms[moving, 2]
        turned_by_frame = dict(zip(moving, turned.unbind(1)))
        rotation = None
        rotations = []
        for f in range(count):
            local = turned_by_frame.get(f, terms[f, 0])
            rotation = local.expand(q.shape[0], 3, 3) if rotation is None else rotation @ local
            rotations.append(rotation)
        rotation = torch.stack(rotations, dim=-3)  # [B, F, 3, 3]
        # p_f = p_{f-1} + R_{f-1} o_f: every frame's step at once, then summed in order
        before = torch.cat([torch.eye(3, dtype=q.dtype, device=q.device).expand(q.shape[0], 1, 3, 3),
                            rotation[:, :-1]], dim=1)
        position = (before @ self._frame_offsets[:count].unsqueeze(-1)).squeeze(-1).cumsum(dim=1)
        rotation, position = rotation[:, wanted], position[:, wanted]
        return rotation.reshape(*lead, len(wanted), 3, 3), position.reshape(*lead, len(wanted), 3)

    def tcp_position(self, joints: torch.Tensor) -> torch.Tensor:
        """World-frame TCP position ``[..., 3]`` of joint tokens ``[..., >=7]``."""
        _, position = self.frames(joints, [_TCP_LINK])
        return position[..., 0, :] + self.base_position

    def tcp_pose(self, joints: torch.Tensor) -> torch.Tensor:
        """World-frame TCP transform ``[..., 4, 4]`` (rotation and position)."""
        rotation, position = self.frames(joints, [_TCP_LINK])
        top = torch.cat([rotation[..., 0, :, :], (position[..., 0, :] + self.base_position).unsqueeze(-1)], dim=-1)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=top.dtype, device=top.device).expand(*top.shape[:-2], 1, 4)
        return torch.cat([top, bottom], dim=-2)

    def arm_geometry(self, joints: torch.Tensor) -> ArmGeometry:
        """TCP pose and link capsules of joint tokens ``[..., >=7]`` from a single FK pass.

        Same values as :meth:`tcp_position` and :meth:`link_capsules`, for callers that need both
        (plan scoring) and should not pay for forward kinematics twice.
        """
        frames = [f for pair in _CAPSULES for f in pair[:2]]
        rotation, pos = self.frames(joints, frames)
        pos = pos + self.base_position
        tcp_position, tcp_rotation = pos[..., -1, :], rotation[..., -1, :, :]  # the last frame is the TCP
        start, end = pos[..., 0::2, :], pos[..., 1::2, :]
        # The hand capsule's segment stops one radius short of the TCP along the approach axis.
        hand_end = tcp_position - self.capsule_radius[-1] * tcp_rotation[..., :, 2]
        end = torch.cat([end[..., :-1, :], hand_end.unsqueeze(-2)], dim=-2)
        return ArmGeometry(tcp_position, tcp_rotation, start, end, self.capsule_radius)

    def link_capsules(self, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Capsules covering the arm: ``(start [..., K, 3], end [..., K, 3], radius [K])``.

        The first capsule is the fixed base; the last is the hand, whose surface reaches the TCP.
        """
        geometry = self.arm_geometry(joints)
        return geometry.capsule_start, geometry.capsule_end, geometry.capsule_radius


def _chain_constants(chain) -> tuple[list[str], list[int | None], torch.Tensor, torch.Tensor]:
    """Per frame of a serial chain, root to tip: its name, its joint's column of ``q`` (``None``: fixed),
    the rotation terms ``[R_o, R_o K, R_o K^2]`` (``[F, 3, 3, 3]``) and the origin offsets ``[F, 3]``."""
    names, columns, terms, offsets = [], [], [], []
    column = 0
    for frame in chain._serial_frames:
        origin = torch.eye(4, dtype=torch.float64)
        for transform in (frame.link.offset, frame.joint.offset):  # pytorch-kinematics' order
            if transform is not None:
                origin = origin @ transform.get_matrix()[0].to(torch.float64)
        rotation, offset = origin[:3, :3], origin[:3, 3]
        kind = frame.joint.joint_type
        if kind not in ("fixed", "revolute"):
            raise ValueError(f"PandaKinematics: joint {frame.joint.name!r} is {kind}; only revolute and fixed joints")
        axis = torch.as_tensor(frame.joint.axis, dtype=torch.float64).reshape(3)
        axis = axis / axis.norm()
        cross = torch.tensor(
            [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]], dtype=torch.float64
        )
        names.append(frame.name)
        columns.append(None if kind == "fixed" else column)
        column += kind != "fixed"
        terms.append(torch.stack([rotation, rotation @ cross, rotation @ cross @ cross]))
        offsets.append(offset)
    return names, columns, torch.stack(terms), torch.stack(offsets)
