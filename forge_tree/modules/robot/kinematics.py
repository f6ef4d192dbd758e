"""Differentiable Panda forward kinematics through pytorch-kinematics.

Joint tokens (``pd_joint_pos`` targets) become end-effector geometry here: the TCP position the
loss and the scene graph reason about, and capsules around the links for collision checks.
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

    def tcp_position(self, joints: torch.Tensor) -> torch.Tensor:
        """World-frame TCP position ``[..., 3]`` of joint tokens ``[..., >=7]``."""
        q = self._arm_joints(joints)
        lead = q.shape[:-1]
        matrix = self._chain.forward_kinematics(q.reshape(-1, _NUM_ARM_JOINTS)).get_matrix()
        return matrix[:, :3, 3].reshape(*lead, 3) + self.base_position

    def tcp_pose(self, joints: torch.Tensor) -> torch.Tensor:
        """World-frame TCP transform ``[..., 4, 4]`` (rotation and position)."""
        q = self._arm_joints(joints)
        lead = q.shape[:-1]
        matrix = self._chain.forward_kinematics(q.reshape(-1, _NUM_ARM_JOINTS)).get_matrix()
        matrix = matrix.reshape(*lead, 4, 4).clone()
        matrix[..., :3, 3] = matrix[..., :3, 3] + self.base_position
        return matrix

    def arm_geometry(self, joints: torch.Tensor) -> ArmGeometry:
        """TCP pose and link capsules of joint tokens ``[..., >=7]`` from a single FK pass.

        Same values as :meth:`tcp_position` and :meth:`link_capsules`, for callers that need both
        (plan scoring) and should not pay for forward kinematics twice.
        """
        q = self._arm_joints(joints)
        lead = q.shape[:-1]
        transforms = self._chain.forward_kinematics(q.reshape(-1, _NUM_ARM_JOINTS), end_only=False)
        frames = [f for pair in _CAPSULES for f in pair[:2]]
        pos = torch.stack([transforms[f].get_matrix()[:, :3, 3] for f in frames], dim=-2)
        pos = pos.reshape(*lead, len(frames), 3) + self.base_position
        tcp = transforms[_TCP_LINK].get_matrix()
        tcp_position = tcp[:, :3, 3].reshape(*lead, 3) + self.base_position
        tcp_rotation = tcp[:, :3, :3].reshape(*lead, 3, 3)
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
