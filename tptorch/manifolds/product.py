"""Cartesian products of manifolds acting on one concatenated tensor."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import Manifold, broadcast_shapes, check_trailing
from .euclidean import Euclidean
from .quaternion import UnitQuaternion


class Product(Manifold):
    """M_1 × ... × M_n. Points are the factors' points concatenated along the last axis, tangent
    vectors likewise; e.g. poses R^3 × S^3 are ``(..., 7)`` with tangent size 6."""

    def __init__(self, *factors: Manifold):
        if not factors:
            raise ValueError("factors: a Product needs at least one manifold")
        for i, f in enumerate(factors):
            if not isinstance(f, Manifold):
                raise TypeError(f"factors[{i}]: expected a Manifold, got {type(f).__name__}")
        self.factors = tuple(factors)
        self.ambient_sizes = [f.ambient_dim for f in factors]
        self.tangent_sizes = [f.dim for f in factors]
        self.ambient_dim = sum(self.ambient_sizes)
        self.dim = sum(self.tangent_sizes)
        self.is_flat = all(f.is_flat for f in factors)
        # Slices of each factor in the ambient and tangent coordinates.
        a = t = 0
        self.ambient_slices, self.tangent_slices = [], []
        for f in factors:
            self.ambient_slices.append(slice(a, a + f.ambient_dim))
            self.tangent_slices.append(slice(t, t + f.dim))
            a += f.ambient_dim
            t += f.dim
        self.kernel_layout = _compiled_layout(self.factors, self.dim)
        f = self.factors
        self.pose_layout = (len(f) >= 2 and isinstance(f[0], Euclidean) and f[0].dim == 3
                            and isinstance(f[1], UnitQuaternion) and all(isinstance(e, Euclidean) for e in f[2:]))

    def split_point(self, x: Tensor) -> list[Tensor]:
        return list(torch.split(x, self.ambient_sizes, dim=-1))

    def split_tangent(self, v: Tensor) -> list[Tensor]:
        return list(torch.split(v, self.tangent_sizes, dim=-1))

    def exp(self, x: Tensor, v: Tensor) -> Tensor:
        return torch.cat(
            [f.exp(a, b) for f, a, b in zip(self.factors, self.split_point(x), self.split_tangent(v))], -1
        )

    def log(self, x: Tensor, y: Tensor) -> Tensor:
        from .. import _kernels

        if self.kernel_layout is not None and _kernels.usable(x, y):
            return _kernels.log(self.kernel_layout, x, y)
        return torch.cat(
            [f.log(a, b) for f, a, b in zip(self.factors, self.split_point(x), self.split_point(y))], -1
        )

    def transport(self, x: Tensor, y: Tensor, v: Tensor) -> Tensor:
        parts = zip(self.factors, self.split_point(x), self.split_point(y), self.split_tangent(v))
        return torch.cat([f.transport(a, b, c) for f, a, b, c in parts], -1)

    def transport_matrix(self, x: Tensor, y: Tensor) -> Tensor:
        blocks = [f.transport_matrix(a, b) for f, a, b in zip(self.factors, self.split_point(x), self.split_point(y))]
        return block_diag(blocks)

    def transport_bilinear(self, x: Tensor, y: Tensor, P: Tensor) -> Tensor:
        # Only curved factors move: rotate their rows and columns, leave flat blocks alone
        # (cheaper than a full T P Tᵀ with a block-diagonal T).
        batch = broadcast_shapes(x.shape[:-1], y.shape[:-1], P.shape[:-2])
        out = P.expand(*batch, self.dim, self.dim)
        xs, ys = self.split_point(x), self.split_point(y)
        for f, a, b, s in zip(self.factors, xs, ys, self.tangent_slices):
            if f.is_flat:
                continue
            T = f.transport_matrix(a, b)
            # Out of place (autograd): rows of the factor, then its columns.
            out = torch.cat([out[..., : s.start, :], T @ out[..., s, :], out[..., s.stop :, :]], -2)
            out = torch.cat(
                [out[..., :, : s.start], out[..., :, s] @ T.transpose(-1, -2), out[..., :, s.stop :]], -1
            )
        return out

    def canonicalize(self, x: Tensor) -> Tensor:
        return torch.cat([f.canonicalize(a) for f, a in zip(self.factors, self.split_point(x))], -1)

    def check_point(self, x: Tensor, name: str) -> None:
        check_trailing(x, self.ambient_dim, name, f"points of {self}")
        for i, (f, a) in enumerate(zip(self.factors, self.split_point(x))):
            s = self.ambient_slices[i]
            f.check_point(a, f"{name}[..., {s.start}:{s.stop}]")

    def identity(self, batch_shape=(), dtype=torch.float64, device=None) -> Tensor:
        return torch.cat([f.identity(batch_shape, dtype, device) for f in self.factors], -1)

    def __repr__(self) -> str:
        return " × ".join(repr(f) for f in self.factors)

    def __eq__(self, other) -> bool:
        return isinstance(other, Product) and repr(self) == repr(other)

    def __hash__(self) -> int:
        return hash(repr(self))


def _compiled_layout(factors, dim):
    """(S^3 ambient offset, S^3 tangent offset, flat ambient indices, flat tangent indices, D) for
    the compiled log (:func:`tptorch._kernels.log`): products of Euclidean factors and exactly one
    S^3; None otherwise."""
    import numpy as np

    if sum(isinstance(f, UnitQuaternion) for f in factors) != 1:
        return None
    if not all(isinstance(f, (Euclidean, UnitQuaternion)) for f in factors):
        return None
    a = t = 0
    qa = qt = -1
    flat_a, flat_t = [], []
    for f in factors:
        if isinstance(f, UnitQuaternion):
            qa, qt = a, t
        else:
            flat_a += range(a, a + f.dim)
            flat_t += range(t, t + f.dim)
        a += f.ambient_dim
        t += f.dim
    return qa, qt, np.asarray(flat_a, dtype=np.int64), np.asarray(flat_t, dtype=np.int64), dim


def block_diag(blocks: list[Tensor]) -> Tensor:
    """Batched block-diagonal matrix from blocks ``(..., d_i, d_i)`` → ``(..., D, D)``."""
    batch = broadcast_shapes(*[b.shape[:-2] for b in blocks])
    D = sum(b.shape[-1] for b in blocks)
    out = blocks[0].new_zeros(*batch, D, D)
    i = 0
    for b in blocks:
        d = b.shape[-1]
        out[..., i : i + d, i : i + d] = b
        i += d
    return out


def pose_manifold() -> Product:
    """Object poses R^3 × S^3: ``(..., 7)`` = position (m), quaternion w-x-y-z; tangent size 6."""
    return Product(Euclidean(3), UnitQuaternion())


def robot_manifold() -> Product:
    """Robot states R^3 × S^3 × R: ``(..., 8)`` = position, quaternion, gripper; tangent size 7."""
    return Product(Euclidean(3), UnitQuaternion(), Euclidean(1))
