"""Rotation vectors and matrices, in torch (differentiable).

Our own, so that a registration does not import roma: Anny imports it, and roma imports torch's
compiler stack (``torch._dynamo``, ~1 s). The same formulas as roma's (Rodrigues' with a first-order
map below ``SMALL_ANGLE``; a rotation matrix through its unit quaternion, Markley's variant of
Shepperd's method), equal to them to rounding (``tests/test_rotations.py``).
"""
from __future__ import annotations

import torch

SMALL_ANGLE = 1e-6  # radians: below this the map is first order, R = I + [theta]x (as roma's)


def rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices."""
    theta = torch.linalg.vector_norm(rotvec, dim=-1)
    axis = rotvec / torch.clamp_min(theta[..., None], SMALL_ANGLE)  # finite gradients at 0 (where picks the other branch)
    kx, ky, kz = axis.unbind(-1)
    s, c1 = torch.sin(theta), 1 - torch.cos(theta)
    xs, ys, zs = kx * s, ky * s, kz * s
    xy, xz, yz = kx * ky * c1, kx * kz * c1, ky * kz * c1
    xx, yy, zz = kx * kx * c1, ky * ky * c1, kz * kz * c1
    rodrigues = torch.stack([1 - yy - zz, xy - zs, xz + ys,
                             xy + zs, 1 - xx - zz, yz - xs,
                             xz - ys, yz + xs, 1 - xx - yy], -1)
    x, y, z = rotvec.unbind(-1)
    one = torch.ones_like(x)
    first_order = torch.stack([one, -z, y, z, one, -x, -y, x, one], -1)
    out = torch.where((theta < SMALL_ANGLE)[..., None], first_order, rodrigues)
    return out.reshape(rotvec.shape[:-1] + (3, 3))


def rotmat_to_quat(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w). Of the four vectors
    4 q_i q (one per quaternion component i, each from the matrix's entries) the one of the largest
    q_i^2 is normalised: a unit quaternion even for a slightly non-orthonormal matrix."""
    a = rot.transpose(-1, -2)  # Markley's attitude matrix
    (a11, a12, a13), (a21, a22, a23), (a31, a32, a33) = (row.unbind(-1) for row in a.unbind(-2))
    x = torch.stack([1 + a11 - a22 - a33, a12 + a21, a13 + a31, a23 - a32,
                     a21 + a12, 1 + a22 - a33 - a11, a23 + a32, a31 - a13,
                     a31 + a13, a32 + a23, 1 + a33 - a11 - a22, a12 - a21,
                     a23 - a32, a31 - a13, a12 - a21, 1 + a11 + a22 + a33], -1).unflatten(-1, (4, 4))
    i = x.diagonal(dim1=-2, dim2=-1).argmax(-1)
    best = torch.gather(x, -2, i[..., None, None].expand(*i.shape, 1, 4))[..., 0, :]
    return best / torch.linalg.vector_norm(best, dim=-1, keepdim=True)


def rotmat_to_rotvec(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors of angle at most pi."""
    q = rotmat_to_quat(rot)
    q = q * torch.where(q[..., 3:] > 0, 1.0, -1.0).to(q.dtype)  # w >= 0: the shorter arc
    half = torch.atan2(torch.linalg.vector_norm(q[..., :3], dim=-1), q[..., 3])
    return (2.0 * _inv_sinc(half))[..., None] * q[..., :3]


def _inv_sinc(x: torch.Tensor) -> torch.Tensor:
    """x / sin(x), its Taylor series (1 + x^2 / 6 + 7 x^4 / 360) below 2 eps^(1/6) (5e-3 in float64, 0.14
    in float32), where the two branches' derivatives err alike (as roma's)."""
    small = x.abs() < 2.0 * torch.finfo(x.dtype).eps ** (1 / 6)
    sin = torch.where(small, torch.ones_like(x), torch.sin(x))
    return torch.where(small, 1 + x**2 / 6 + 7 * x**4 / 360, x / sin)
