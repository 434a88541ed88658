"""R^n as a manifold: exp is addition, log is subtraction, transport is the identity."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import Manifold, broadcast_shapes


class Euclidean(Manifold):
    is_flat = True

    def __init__(self, n: int):
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n: expected a positive int (dimension of R^n), got {n!r}")
        self.dim = n
        self.ambient_dim = n

    def exp(self, x: Tensor, v: Tensor) -> Tensor:
        return x + v

    def log(self, x: Tensor, y: Tensor) -> Tensor:
        return y - x

    def transport(self, x: Tensor, y: Tensor, v: Tensor) -> Tensor:
        return torch.broadcast_to(v, broadcast_shapes(v.shape, x.shape, y.shape))

    def transport_matrix(self, x: Tensor, y: Tensor) -> Tensor:
        batch = broadcast_shapes(x.shape[:-1], y.shape[:-1])
        return torch.eye(self.dim, dtype=x.dtype, device=x.device).expand(*batch, self.dim, self.dim)

    def transport_bilinear(self, x: Tensor, y: Tensor, P: Tensor) -> Tensor:
        return P

    def identity(self, batch_shape=(), dtype=torch.float64, device=None) -> Tensor:
        return torch.zeros(*batch_shape, self.dim, dtype=dtype, device=device)

    def __repr__(self) -> str:
        return f"Euclidean({self.dim})"
