"""Unit quaternions S^3 (``w, x, y, z``, scalar first) as the manifold of 3-D orientations.

Convention (fixed; the rest of tptorch relies on it): a tangent vector at ``x`` is a rotation
vector in *world* coordinates (axis × full rotation angle, radians), so

    exp(x, v) = Exp(v) ⊗ x,          log(x, y) = Log(y ⊗ x⁻¹),

with ``Log`` taken on the hemisphere w ≥ 0. Hence ``|log(x, y)| = dist(x, y)`` is the angle of the
relative rotation in [0, π], ``q`` and ``-q`` are the same point, and a covariance of orientations
is in rad² of rotation. This is the bi-invariant metric of SO(3) (twice the round metric of S^3).
Parallel transport along the geodesic from x to y = Exp(w) ⊗ x rotates a tangent vector by half
of that rotation: ``transport(x, y, v) = R(Exp(w / 2)) v``.

Quaternion algebra (products, rotation matrices) comes from pytorch-kinematics, which uses the
same w-x-y-z order.
"""

from __future__ import annotations

import numpy as np
import torch
from pytorch_kinematics.transforms import (
    quaternion_apply,
    quaternion_invert,
    quaternion_raw_multiply,
    quaternion_to_matrix,
)
from torch import Tensor

from ..settings import NUMERICS
from .base import Manifold, check_trailing

__all__ = [
    "UnitQuaternion",
    "quat_multiply",
    "quat_conjugate",
    "quat_rotate",
    "quat_to_matrix",
    "canonicalize_quaternion",
    "rotvec_to_quat",
    "quat_to_rotvec",
]

# Below these squared norms the Taylor branches are used (their next term is < 1e-16).
_SMALL_ANGLE_SQ = 1e-4
_SMALL_SINE_SQ = 1e-6


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a ⊗ b`` (rotation b first, then a): ``(..., 4), (..., 4) -> (..., 4)``."""
    a, b = torch.broadcast_tensors(a, b)
    return quaternion_raw_multiply(a, b)


def quat_conjugate(q: Tensor) -> Tensor:
    """Inverse of a unit quaternion."""
    return quaternion_invert(q)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate 3-vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    q, v = torch.broadcast_tensors(q, torch.cat([v, v[..., :1]], -1))
    return quaternion_apply(q, v[..., :3])


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)``."""
    return quaternion_to_matrix(q)


def canonicalize_quaternion(q: Tensor) -> Tensor:
    """The representative with w ≥ 0 (the one place that picks a hemisphere for storage)."""
    return torch.where(q[..., :1] < 0, -q, q)


def rotvec_to_quat(v: Tensor) -> Tensor:
    """Exp at the identity: rotation vector ``(..., 3)`` → unit quaternion ``(..., 4)``.

    Uses a Taylor branch in |v|² near zero with a "double where", so neither values nor
    gradients become NaN at v = 0.
    """
    sq = (v * v).sum(-1, keepdim=True)
    small = sq < _SMALL_ANGLE_SQ
    sq_big = torch.where(small, torch.ones_like(sq), sq)
    half = 0.5 * torch.sqrt(sq_big)
    w = torch.where(small, 1.0 - sq / 8.0 + sq * sq / 384.0, torch.cos(half))
    s = torch.where(small, 0.5 - sq / 48.0 + sq * sq / 3840.0, torch.sin(half) / (2.0 * half))
    return torch.cat([w, s * v], dim=-1)


def quat_to_rotvec(q: Tensor) -> Tensor:
    """Log at the identity: unit quaternion ``(..., 4)`` → rotation vector ``(..., 3)``.

    Picks the hemisphere w ≥ 0 first, so the angle is in [0, π] and ``q``/``-q`` agree.
    The angle is ``2 atan2(|u|, w)`` (no ``acos``), with a Taylor branch near the identity.
    """
    q = canonicalize_quaternion(q)
    w, u = q[..., :1], q[..., 1:]
    sq = (u * u).sum(-1, keepdim=True)
    small = sq < _SMALL_SINE_SQ
    sq_big = torch.where(small, torch.ones_like(sq), sq)
    n = torch.sqrt(sq_big)
    w_small = torch.where(small, w, torch.ones_like(w))
    t = sq / (w_small * w_small)
    factor = torch.where(
        small,
        2.0 / w_small * (1.0 - t / 3.0 + t * t / 5.0),
        2.0 * torch.atan2(n, w) / n,
    )
    return factor * u


class UnitQuaternion(Manifold):
    """S^3 with the conventions in the module docstring. ``dim = 3``, ``ambient_dim = 4``."""

    dim = 3
    ambient_dim = 4
    kernel_layout = (0, 0, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), 3)

    def exp(self, x: Tensor, v: Tensor) -> Tensor:
        return quat_multiply(rotvec_to_quat(v), x)

    def log(self, x: Tensor, y: Tensor) -> Tensor:
        from .. import _kernels

        if _kernels.usable(x, y):
            return _kernels.log(self.kernel_layout, x, y)
        return quat_to_rotvec(quat_multiply(y, quat_conjugate(x)))

    def transport_matrix(self, x: Tensor, y: Tensor) -> Tensor:
        return quat_to_matrix(rotvec_to_quat(0.5 * self.log(x, y)))

    def transport(self, x: Tensor, y: Tensor, v: Tensor) -> Tensor:
        return quat_rotate(rotvec_to_quat(0.5 * self.log(x, y)), v)

    def canonicalize(self, x: Tensor) -> Tensor:
        return canonicalize_quaternion(x)

    def check_point(self, x: Tensor, name: str) -> None:
        check_trailing(x, 4, name, "unit quaternions (w, x, y, z)")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name}: contains NaN or inf (unit quaternions w, x, y, z)")
        dev = (x.norm(dim=-1) - 1.0).abs()
        tol = NUMERICS.quaternion_tolerance
        if bool((dev > tol).any()):
            worst = float(dev.max())
            raise ValueError(
                f"{name}: quaternions must have unit norm within {tol}; the worst has norm "
                f"{1 + worst:.6g} or {1 - worst:.6g}. Normalise them (q / q.norm(dim=-1, keepdim=True))."
            )

    def identity(self, batch_shape=(), dtype=torch.float64, device=None) -> Tensor:
        e = torch.zeros(*batch_shape, 4, dtype=dtype, device=device)
        e[..., 0] = 1.0
        return e


def hat(v: Tensor) -> Tensor:
    """Skew-symmetric matrices ``[v]×`` ``(..., 3, 3)`` of 3-vectors ``(..., 3)``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


def _angle_coefficients(v: Tensor):
    """(1-cosθ)/θ², (θ-sinθ)/θ³ and 1/θ² - (1+cosθ)/(2θ sinθ) of |v| = θ, Taylor-safe near 0."""
    sq = (v * v).sum(-1)[..., None, None]
    small = sq < _SMALL_ANGLE_SQ
    s = torch.where(small, torch.ones_like(sq), sq)
    th = torch.sqrt(s)
    a = torch.where(small, 0.5 - sq / 24 + sq * sq / 720, (1 - torch.cos(th)) / s)
    b = torch.where(small, 1 / 6 - sq / 120 + sq * sq / 5040, (th - torch.sin(th)) / (s * th))
    c = torch.where(small, 1 / 12 + sq / 720 + sq * sq / 30240,
                    1 / s - (1 + torch.cos(th)) / (2 * th * torch.sin(th)))
    return a, b, c


def left_jacobian(v: Tensor) -> Tensor:
    """SO(3) left Jacobian ``J_l(v)`` ``(..., 3, 3)``: Exp(v + dv) ≈ Exp(J_l(v) dv) Exp(v)."""
    a, b, _ = _angle_coefficients(v)
    return torch.eye(3, dtype=v.dtype, device=v.device) + a * hat(v) + b * _hat_squared(v)


def left_jacobian_inverse(v: Tensor) -> Tensor:
    """``J_l(v)⁻¹`` ``(..., 3, 3)``: Log(Exp(d) Exp(v)) ≈ v + J_l(v)⁻¹ d (valid for |v| < π)."""
    _, _, c = _angle_coefficients(v)
    return torch.eye(3, dtype=v.dtype, device=v.device) - 0.5 * hat(v) + c * _hat_squared(v)


def _hat_squared(v: Tensor) -> Tensor:
    """``[v]×² = v vᵀ - |v|² I`` without a matrix product."""
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return v.unsqueeze(-1) * v.unsqueeze(-2) - (v * v).sum(-1)[..., None, None] * eye
