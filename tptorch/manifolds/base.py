"""The small interface every manifold implements."""

from __future__ import annotations

import torch
from torch import Tensor


class Manifold:
    """A Riemannian manifold embedded in R^ambient_dim with tangent spaces of size ``dim``.

    Manifolds are stateless. Points are tensors of shape ``(..., ambient_dim)``, tangent vectors
    ``(..., dim)``; all methods broadcast over leading dimensions. Base point first everywhere.
    """

    dim: int
    ambient_dim: int
    #: True when exp/log are addition/subtraction, so Gaussian products are exact in one step.
    is_flat: bool = False
    #: Where the compiled kernels (:mod:`tptorch._kernels`) find the S^3 factor and the flat
    #: coordinates: (S^3 ambient offset, S^3 tangent offset, flat ambient indices, flat tangent
    #: indices, tangent size); None when they do not apply (no S^3 factor, or several).
    kernel_layout = None
    #: Whether points are (position in R^3, unit quaternion, R^m): poses and robot states, which
    #: :func:`tptorch._kernels.frame_gaussians` maps by frames.
    pose_layout: bool = False

    def exp(self, x: Tensor, v: Tensor) -> Tensor:
        """Point reached from ``x`` along tangent vector ``v``: ``(..., A), (..., D) -> (..., A)``."""
        raise NotImplementedError(f"{type(self).__name__} does not implement exp")

    def log(self, x: Tensor, y: Tensor) -> Tensor:
        """Tangent vector at ``x`` pointing to ``y`` (|log| = dist): ``-> (..., D)``."""
        raise NotImplementedError(f"{type(self).__name__} does not implement log")

    def transport(self, x: Tensor, y: Tensor, v: Tensor) -> Tensor:
        """Parallel transport of ``v`` (tangent at ``x``) along the geodesic to ``y``."""
        return (self.transport_matrix(x, y) @ v.unsqueeze(-1)).squeeze(-1)

    def transport_matrix(self, x: Tensor, y: Tensor) -> Tensor:
        """Matrix of parallel transport from ``x`` to ``y``: ``(..., D, D)`` (orthogonal)."""
        raise NotImplementedError(f"{type(self).__name__} does not implement transport_matrix")

    def transport_bilinear(self, x: Tensor, y: Tensor, P: Tensor) -> Tensor:
        """A bilinear form ``P (..., D, D)`` on the tangent space at ``x`` moved to ``y``: ``T P Tᵀ``.

        Used for precisions and covariances (transport is orthogonal, so both move the same way).
        """
        T = self.transport_matrix(x, y)
        return T @ P @ T.transpose(-1, -2)

    def dist(self, x: Tensor, y: Tensor) -> Tensor:
        """Geodesic distance ``(...,)``, differentiable everywhere (zero gradient at x == y)."""
        return safe_norm(self.log(x, y))

    def canonicalize(self, x: Tensor) -> Tensor:
        """A unique representative of each point (identity unless a manifold has a double cover)."""
        return x

    def check_point(self, x: Tensor, name: str) -> None:
        """Raise ``ValueError`` naming ``name`` unless ``x`` is a finite batch of points."""
        check_trailing(x, self.ambient_dim, name, f"points of {self}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name}: contains NaN or inf (points of {self})")

    def identity(self, batch_shape=(), dtype=torch.float64, device=None) -> Tensor:
        """A canonical origin point of shape ``(*batch_shape, ambient_dim)``."""
        raise NotImplementedError(f"{type(self).__name__} does not implement identity")

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def check_trailing(x: Tensor, size: int, name: str, what: str) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() == 0 or x.shape[-1] != size:
        raise ValueError(
            f"{name}: expected shape (..., {size}) for {what}, got {tuple(x.shape)}"
        )


def safe_norm(v: Tensor, dim: int = -1) -> Tensor:
    """Euclidean norm whose gradient is 0 (not NaN) at v == 0."""
    sq = (v * v).sum(dim)
    positive = sq > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def broadcast_shapes(*shapes) -> torch.Size:
    """``torch.broadcast_shapes`` for shapes (tuples or ``torch.Size``), in plain Python: torch's
    own takes ~30 µs a call, which adds up when planning calls it thousands of times."""
    n = max((len(s) for s in shapes), default=0)
    out = [1] * n
    for s in shapes:
        for i, d in enumerate(s, n - len(s)):
            if d != 1:
                if out[i] != 1 and out[i] != d:
                    raise RuntimeError(f"shapes {[tuple(t) for t in shapes]} do not broadcast (dimension {i - n})")
                out[i] = d
    return torch.Size(out)
