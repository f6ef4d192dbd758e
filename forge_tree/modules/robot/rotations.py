"""Quaternion helpers (``wxyz``, ManiSkill's convention)."""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["quaternion_multiply", "quaternion_to_matrix"]


def _quaternion_products_to_matrix() -> Tensor:
    """``[16, 9]``: ``R - I = 2 / |q|^2 * (q q^T).flatten() @ C`` for ``q = (w, x, y, z)``."""
    w, x, y, z = range(4)
    terms = (  # row-major entries of R - I, each a signed sum of products q_a q_b
        ((-1, y, y), (-1, z, z)), ((1, x, y), (-1, z, w)), ((1, x, z), (1, y, w)),
        ((1, x, y), (1, z, w)), ((-1, x, x), (-1, z, z)), ((1, y, z), (-1, x, w)),
        ((1, x, z), (-1, y, w)), ((1, y, z), (1, x, w)), ((-1, x, x), (-1, y, y)),
    )
    products = torch.zeros(16, 9, dtype=torch.float64)
    for entry, sums in enumerate(terms):
        for sign, a, b in sums:
            products[4 * a + b, entry] += sign
    return products


_PRODUCTS = _quaternion_products_to_matrix()
_EYE = torch.eye(3, dtype=torch.float64).flatten()
_CONSTANTS: dict[tuple[torch.dtype, torch.device], tuple[Tensor, Tensor]] = {}


def quaternion_to_matrix(quaternion: Tensor) -> Tensor:
    """Rotation matrices ``[..., 3, 3]`` from ``wxyz`` quaternions ``[..., 4]`` (any non-zero norm).

    One outer product and one product with a constant matrix, whatever the batch: a handful of
    kernels, where the nine entries one by one took about thirty (the scene graph converts every
    object at every env step).

    Examples:
        >>> quaternion_to_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]))
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    key = (quaternion.dtype, quaternion.device)
    if key not in _CONSTANTS:
        _CONSTANTS[key] = (_PRODUCTS.to(*key[::-1]), _EYE.to(*key[::-1]))
    products, eye = _CONSTANTS[key]
    outer = (quaternion.unsqueeze(-1) * quaternion.unsqueeze(-2)).flatten(-2)
    two_s = 2.0 / (quaternion * quaternion).sum(-1, keepdim=True)
    matrix = torch.addcmul(eye, two_s, outer @ products)
    return matrix.unflatten(-1, (3, 3))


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
