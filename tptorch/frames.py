"""Task parameters: coordinate frames built from poses.

A :class:`Frame` with position ``t (..., 3)`` and orientation ``a (..., 4)`` (unit quaternion,
w-x-y-z) maps local coordinates to the world:

- a point ``p`` to ``R(a) p + t``;
- a pose ``(p, q)`` to ``(R(a) p + t, a ⊗ q)``;
- a robot state ``(p, q, g)`` likewise, the gripper opening ``g`` untouched;
- a Gaussian by mapping its mean and rotating its covariance: tangent vectors of positions and of
  orientations (world-frame rotation vectors, see :mod:`tptorch.manifolds.quaternion`) both turn
  by ``R(a)``, so ``Σ ↦ A Σ Aᵀ`` with ``A = blockdiag(R, R[, 1])``. A frame only rotates a
  Gaussian, so its precision is rotated too instead of being re-factorised.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .gaussian import Gaussian
from .manifolds import Euclidean, Manifold, Product, UnitQuaternion
from .manifolds.base import broadcast_shapes, check_trailing
from .manifolds.quaternion import quat_conjugate, quat_multiply, quat_to_matrix

_POSE_SIZES = {3: "point", 4: "quaternion", 7: "pose", 8: "robot state"}


class Frame:
    """A batch of rigid frames. ``position (..., 3)``, ``rotation (..., 4)`` (unit, w-x-y-z)."""

    def __init__(self, position: Tensor, rotation: Tensor, *, validate: bool = True):
        if validate:
            check_trailing(position, 3, "position", "frame origins")
            if not bool(torch.isfinite(position).all()):
                raise ValueError("position: contains NaN or inf")
            UnitQuaternion().check_point(rotation, "rotation")
        self.position = position
        self.rotation = rotation
        self._matrix: Optional[Tensor] = None
        self._batch_shape: Optional[torch.Size] = None

    @classmethod
    def from_pose(cls, pose: Tensor, *, validate: bool = True) -> "Frame":
        """The frame attached to a pose ``(..., 7)`` (position, quaternion w-x-y-z)."""
        if validate:
            check_trailing(pose, 7, "pose", "poses (x, y, z, qw, qx, qy, qz)")
        return cls(pose[..., :3], pose[..., 3:7], validate=validate)

    @classmethod
    def identity(cls, batch_shape=(), dtype=torch.float64, device=None) -> "Frame":
        p = torch.zeros(*batch_shape, 3, dtype=dtype, device=device)
        q = torch.zeros(*batch_shape, 4, dtype=dtype, device=device)
        q[..., 0] = 1.0
        return cls(p, q, validate=False)

    @property
    def batch_shape(self) -> torch.Size:
        if self._batch_shape is None:
            self._batch_shape = broadcast_shapes(self.position.shape[:-1], self.rotation.shape[:-1])
        return self._batch_shape

    @property
    def rotation_matrix(self) -> Tensor:
        """``R(a)``, ``(..., 3, 3)`` (cached)."""
        if self._matrix is None:
            self._matrix = quat_to_matrix(self.rotation)
        return self._matrix

    def to_pose(self) -> Tensor:
        """The frame as a pose ``(..., 7)``."""
        p, q = torch.broadcast_tensors(self.position[..., :1], self.rotation[..., :1])
        b = p.shape[:-1]
        return torch.cat([self.position.expand(*b, 3), self.rotation.expand(*b, 4)], -1)

    def __getitem__(self, index) -> "Frame":
        b = self.batch_shape
        return Frame(self.position.expand(*b, 3)[index], self.rotation.expand(*b, 4)[index], validate=False)

    def __repr__(self) -> str:
        return f"Frame(batch_shape={tuple(self.batch_shape)})"

    # -- algebra ------------------------------------------------------------------------------
    def inverse(self) -> "Frame":
        """The frame mapping world coordinates to this frame's local ones."""
        inv = quat_conjugate(self.rotation)
        t = -(self.rotation_matrix.transpose(-1, -2) @ self.position.unsqueeze(-1)).squeeze(-1)
        return Frame(t, inv, validate=False)

    def compose(self, other: "Frame") -> "Frame":
        """``self ∘ other``: first ``other``'s local-to-parent map, then this one's."""
        t = (self.rotation_matrix @ other.position.unsqueeze(-1)).squeeze(-1) + self.position
        return Frame(t, quat_multiply(self.rotation, other.rotation), validate=False)

    __matmul__ = compose

    # -- acting on points, poses and states ---------------------------------------------------
    def apply_points(self, p: Tensor) -> Tensor:
        """Local points ``(..., 3)`` → world points."""
        return (self.rotation_matrix @ p.unsqueeze(-1)).squeeze(-1) + self.position

    def apply(self, x: Tensor) -> Tensor:
        """Local coordinates → world, for points (3), quaternions (4), poses (7), robot states (8)."""
        n = x.shape[-1]
        if n not in _POSE_SIZES:
            raise ValueError(
                f"x: expected trailing size 3 (point), 4 (quaternion), 7 (pose) or 8 (robot state), "
                f"got shape {tuple(x.shape)}"
            )
        if n == 3:
            return self.apply_points(x)
        if n == 4:
            return quat_multiply(self.rotation, x)
        pos = self.apply_points(x[..., :3])
        quat = quat_multiply(self.rotation, x[..., 3:7])
        parts = [pos, quat]
        if n == 8:
            parts.append(x[..., 7:].expand(*pos.shape[:-1], 1))
        return torch.cat(parts, -1)

    def apply_inverse(self, x: Tensor) -> Tensor:
        """World coordinates → this frame's local coordinates (inverse of :meth:`apply`)."""
        return self.inverse().apply(x)

    def tangent_map(self, manifold: Manifold) -> Tensor:
        """The linear map of tangent vectors of ``manifold`` under this frame, ``(..., D, D)``.

        Positions (the first ``Euclidean(3)`` factor) and orientations rotate by ``R``; other
        Euclidean factors (the gripper) are left alone.
        """
        R = self.rotation_matrix
        D = manifold.dim
        A = torch.eye(D, dtype=R.dtype, device=R.device).expand(*R.shape[:-2], D, D).clone()
        for s in _rotated_starts(manifold).tolist():
            A[..., s : s + 3, s : s + 3] = R
        return A

    def apply_gaussian(self, g: Gaussian) -> Gaussian:
        """A Gaussian in local coordinates → the same Gaussian in the world."""
        mean = self.apply(g.mean)
        # Rotate the precision when it is known or cheap to get (a local model seen from more
        # frames than it has entries): products and densities need only the precision, and the
        # covariance stays lazy. Otherwise rotate the covariance.
        frame_batch = self.batch_shape
        if g._precision is None and g._cov is not None and g.batch_shape.numel() >= frame_batch.numel():
            return Gaussian(g.manifold, mean, self._rotate(g.manifold, g._cov, g.batch_shape), validate=False)
        precision = self._rotate(g.manifold, g.precision, g.batch_shape)
        return Gaussian(g.manifold, mean, None, precision=precision, validate=False)

    def _rotate(self, manifold: Manifold, X: Tensor, batch) -> Tensor:
        """``A X Aᵀ`` for matrices ``X (..., D, D)`` of a Gaussian of batch shape ``batch``."""
        from . import _kernels

        R = self.rotation_matrix
        if _kernels.usable(X, R):
            D = X.shape[-1]
            out_batch = broadcast_shapes(batch, self.batch_shape)
            X = X.expand(*batch, D, D)
            R = R.expand(*self.batch_shape, 3, 3)
            x_index = torch.arange(batch.numel()).reshape(batch).expand(out_batch).reshape(-1)
            r_index = torch.arange(self.batch_shape.numel()).reshape(self.batch_shape).expand(out_batch).reshape(-1)
            out = torch.empty(*out_batch, D, D, dtype=X.dtype)
            _kernels.rotate_matrices(X.reshape(-1, D, D).contiguous().numpy(), x_index.numpy(),
                                     R.reshape(-1, 3, 3).contiguous().numpy(), r_index.numpy(),
                                     _rotated_starts(manifold), out.reshape(-1, D, D).numpy())
            return out
        A = self.tangent_map(manifold)
        return A @ X @ A.transpose(-1, -2)

    def apply_inverse_gaussian(self, g: Gaussian) -> Gaussian:
        """A Gaussian in world coordinates → the same Gaussian in this frame's coordinates."""
        return self.inverse().apply_gaussian(g)


def _rotated_starts(manifold: Manifold):
    """Tangent offsets of the 3 × 3 blocks a frame rotates (see :meth:`Frame.tangent_map`)."""
    import numpy as np

    key = repr(manifold)
    if key not in _STARTS:
        if isinstance(manifold, UnitQuaternion) or (isinstance(manifold, Euclidean) and manifold.dim == 3):
            starts = [0]
        elif isinstance(manifold, Product):
            starts, seen_position, t = [], False, 0
            for f in manifold.factors:
                if isinstance(f, UnitQuaternion) or (isinstance(f, Euclidean) and f.dim == 3 and not seen_position):
                    starts.append(t)
                    seen_position = seen_position or isinstance(f, Euclidean)
                elif not isinstance(f, Euclidean):
                    raise ValueError(f"manifold: a Frame cannot act on factor {f} of {manifold}")
                t += f.dim
        else:
            raise ValueError(f"manifold: a Frame acts on poses/robot states (R^3 × S^3 [× R^n]), not on {manifold}")
        _STARTS[key] = np.asarray(starts, dtype=np.int64)
    return _STARTS[key]


_STARTS: dict = {}
