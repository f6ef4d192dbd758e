"""Quaternion helpers (``wxyz``, ManiSkill's convention)."""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["quaternion_multiply", "quaternion_to_matrix"]


def quaternion_to_matrix(quaternion: Tensor) -> Tensor:
    """Rotation matrices ``[..., 3, 3]`` from ``wxyz`` quaternions ``[..., 4]`` (any non-zero norm).

    Examples:
        >>> quaternion_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]))
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    w, x, y, z = quaternion.unbind(-1)
    two_s = 2.0 / (quaternion * quaternion).sum(-1)
    matrix = torch.stack(
        (
            1 - two_s * (y * y + z * z), two_s * (x * y - z * w), two_s * (x * z + y * w),
            two_s * (x * y + z * w), 1 - two_s * (x * x + z * z), two_s * (y * z - x * w),
            two_s * (x * z - y * w), two_s * (y * z + x * w), 1 - two_s * (x * x + y * y),
        ),
        -1,
    )
    return matrix.reshape(quaternion.shape[:-1] + (3, 3))


def quaternion_multiply(q: Tensor, r: Tensor) -> Tensor:
    """Hamilton product ``q * r`` of ``wxyz`` quaternions.

    Examples:
        >>> i = torch.tensor([0.0, 1.0, 0.0, 0.0]); j = torch.tensor([0.0, 0.0, 1.0, 0.0])
        >>> quaternion_multiply(i, j)  # i * j = k
        tensor([0., 0., 0., 1.])
    """
    w1, v1 = q[..., :1], q[..., 1:]
    w2, v2 = r[..., :1], r[..., 1:]
    w = w1 * w2 - (v1 * v2).sum(-1, keepdim=True)
    v = w1 * v2 + w2 * v1 + torch.linalg.cross(v1, v2, dim=-1)
    return torch.cat([w, v], dim=-1)
