"""Gaussian mixture regression (GMR): a GMM or TP-GMM conditioned on some of its coordinates.

A joint mixture p(x_in, x_out) = Σ_k π_k N((x_in, x_out) | μ_k, Σ_k) gives the conditional
p(x_out | x_in) = Σ_k h_k(x_in) N(x_out | m_k(x_in), C_k) with

    h_k ∝ π_k N(x_in | μ_k^in, Σ_k^in),   m_k = μ_k^out + Σ_k^oi (Σ_k^ii)⁻¹ (x_in − μ_k^in),
    C_k = Σ_k^oo − Σ_k^oi (Σ_k^ii)⁻¹ Σ_k^io,

summarised, as usual, by its mean m = Σ h_k m_k and covariance Σ h_k (C_k + m_k m_kᵀ) − m mᵀ.

Outputs on a curved manifold (S^3, poses: Riemannian GMR). The inputs stay Euclidean (time, a
position); the formulas hold in each component's tangent space at its output mean μ_k^out: the
conditional mean of component k is the point m_k = exp(μ_k^out, Σ_k^oi (Σ_k^ii)⁻¹ (x_in − μ_k^in)),
its covariance C_k moved by parallel transport from μ_k^out to m_k. The mixture is summarised at
the h-weighted Fréchet mean m̂ of the m_k (Karcher iterations), with covariance
Σ h_k (T_k C_k T_kᵀ + u_k u_kᵀ), u_k = log(m̂, m_k), T_k the transport m_k → m̂, in the tangent
space at m̂. On R^n these are the classical formulas.

For a TP-GMM the joint mixture is the product over frames of each component's frame-local
Gaussians mapped into the world (:meth:`~tptorch.models.tp_gmm.TPGMM.world`), for a batch of
frame sets at once.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from ..gaussian import Gaussian, weighted_mean
from ..manifolds import Euclidean, Manifold, Product

__all__ = ["GMR", "GMRResult", "condition"]


class GMRResult(NamedTuple):
    """``mean (..., N, A_out)``, ``cov (..., N, D_out, D_out)`` (tangent space at the mean),
    ``responsibilities (..., N, K)`` (h_k of each query)."""

    mean: Tensor
    cov: Tensor
    responsibilities: Tensor


def _split(manifold: Manifold, input_dims: Sequence[int]):
    """(input tangent indices, output tangent indices, output manifold, output ambient indices)."""
    dims = [int(d) for d in input_dims]
    if not dims:
        raise ValueError("input_dims: expected at least one input coordinate")
    if isinstance(manifold, Euclidean):
        n = manifold.dim
        if len(set(dims)) != len(dims) or min(dims) < 0 or max(dims) >= n:
            raise ValueError(f"input_dims: expected distinct coordinates in 0..{n - 1} of {manifold}, got {dims}")
        out = [d for d in range(n) if d not in dims]
        if not out:
            raise ValueError(f"input_dims: {dims} leaves no output coordinate of {manifold}")
        return dims, out, Euclidean(len(out)), out
    if isinstance(manifold, Product) and isinstance(manifold.factors[0], Euclidean):
        d_in = manifold.factors[0].dim
        if dims != list(range(d_in)):
            raise ValueError(f"input_dims: on {manifold} the inputs are the first (Euclidean) factor, "
                             f"input_dims={list(range(d_in))}; got {dims}")
        rest = manifold.factors[1:]
        out_m = rest[0] if len(rest) == 1 else Product(*rest)
        return dims, list(range(d_in, manifold.dim)), out_m, list(range(d_in, manifold.ambient_dim))
    raise ValueError(f"manifold: GMR conditions on Euclidean inputs: a Euclidean(n) mixture, or a Product whose "
                     f"first factor is Euclidean (the inputs); got {manifold}")


def condition(log_weights: Tensor, components: Gaussian, x_in, input_dims: Sequence[int], *,
              max_iter: Optional[int] = None, tol: Optional[float] = None) -> GMRResult:
    # max_iter / tol: of the Fréchet mean of curved outputs (default NUMERICS' iteration settings).
    """GMR of the mixture ``(log_weights (..., K), components (..., K))`` at inputs ``x_in``.

    ``x_in (..., N, d_in)`` (or ``(N,)`` for one input) broadcasts against the mixture's batch
    ``(...)``; ``input_dims`` are the conditioning coordinates (see the module docstring for curved
    outputs). Returns :class:`GMRResult` with batch ``(..., N)``.
    """
    M = components.manifold
    i_t, o_t, out_m, o_a = _split(M, input_dims)
    x_in = torch.as_tensor(x_in, dtype=components.mean.dtype)
    if x_in.dim() == 1:
        x_in = x_in.unsqueeze(-1)
    if x_in.shape[-1] != len(i_t):
        raise ValueError(f"x_in: expected trailing size {len(i_t)} (one value per input dimension {list(input_dims)}), "
                         f"got shape {tuple(x_in.shape)}")
    if not bool(torch.isfinite(x_in).all()):
        raise ValueError("x_in: contains NaN or inf")
    batch = components.batch_shape
    if not len(batch):
        raise ValueError("components: expected a batch (..., K) of Gaussians, one per mixture component")
    mu = components.mean.expand(*batch, M.ambient_dim)  # (..., K, A)
    S = components.cov.expand(*batch, M.dim, M.dim)  # (..., K, D, D)
    log_weights = torch.as_tensor(log_weights, dtype=mu.dtype)
    if log_weights.shape[-1:] != batch[-1:]:
        raise ValueError(f"log_weights: expected trailing size {batch[-1]} (one per component), got shape "
                         f"{tuple(log_weights.shape)}")
    i_idx = torch.tensor(i_t)
    o_idx = torch.tensor(o_t)
    mu_in = mu[..., i_t]  # input coordinates are Euclidean: ambient = tangent indices
    mu_out = mu[..., o_a]
    S_ii = S[..., i_idx[:, None], i_idx]
    S_oi = S[..., o_idx[:, None], i_idx]
    S_oo = S[..., o_idx[:, None], o_idx]
    L = torch.linalg.cholesky(S_ii)  # (..., K, d, d)
    # Gains Σ_oi Σ_ii⁻¹ and conditional covariances, per component.
    gain = torch.cholesky_solve(S_oi.transpose(-1, -2), L).transpose(-1, -2)  # (..., K, o, d)
    C = S_oo - gain @ S_oi.transpose(-1, -2)
    C = 0.5 * (C + C.transpose(-1, -2))
    # Responsibilities of the input marginals, for every query: (..., N, K).
    diff = x_in.unsqueeze(-2) - mu_in.unsqueeze(-3)  # (..., N, K, d)
    z = torch.linalg.solve_triangular(L.unsqueeze(-4), diff.unsqueeze(-1), upper=False).squeeze(-1)
    half_logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)  # (..., K)
    log_in = -0.5 * (z * z).sum(-1) - half_logdet.unsqueeze(-2) - 0.5 * len(i_t) * math.log(2 * math.pi)
    logh = log_in + log_weights.unsqueeze(-2)
    h = torch.softmax(logh, -1)  # (..., N, K)
    offset = (gain.unsqueeze(-4) @ diff.unsqueeze(-1)).squeeze(-1)  # (..., N, K, o) in T_{μ_k^out}
    if out_m.is_flat:
        m_k = mu_out.unsqueeze(-3) + offset
        mean = (h.unsqueeze(-1) * m_k).sum(-2)
        dev = m_k - mean.unsqueeze(-2)
        cov = (h[..., None, None] * (C.unsqueeze(-4) + dev.unsqueeze(-1) * dev.unsqueeze(-2))).sum(-3)
        return GMRResult(mean, 0.5 * (cov + cov.transpose(-1, -2)), h)
    # Each component's conditional mean on the manifold, then their h-weighted Fréchet mean.
    mu_o = mu_out.unsqueeze(-3).expand(*offset.shape[:-1], mu_out.shape[-1])  # (..., N, K, A_out)
    m_k = out_m.exp(mu_o, offset)
    mean = weighted_mean(out_m, m_k, h, max_iter=max_iter, tol=tol)  # (..., N, A_out)
    T = out_m.transport_matrix(m_k, mean.unsqueeze(-2))  # (..., N, K, o, o)
    u = out_m.log(mean.unsqueeze(-2), m_k)
    ubar = (h.unsqueeze(-1) * u).sum(-2)  # ~0 at the Fréchet mean
    Ct = T @ out_m.transport_bilinear(mu_o, m_k, C.unsqueeze(-4).expand(*T.shape)) @ T.transpose(-1, -2)
    cov = (h[..., None, None] * (Ct + u.unsqueeze(-1) * u.unsqueeze(-2))).sum(-3) - ubar.unsqueeze(-1) * ubar.unsqueeze(-2)
    return GMRResult(out_m.canonicalize(mean), 0.5 * (cov + cov.transpose(-1, -2)), h)


class GMR:
    """Regression with a fitted mixture: ``GMR(model, input_dims).predict(x_in[, frames])``.

    ``model``: a :class:`~tptorch.models.gmm.GMM`, a :class:`~tptorch.models.tp_gmm.TPGMM` (the
    world mixture for the frames given to :meth:`predict`), a
    :class:`~tptorch.models.tp_hsmm.TPHSMM` (its TP-GMM), or a pair ``(log_weights (K,),
    Gaussian (K,))``.
    """

    def __init__(self, model, input_dims: Sequence[int]):
        from .gmm import GMM
        from .tp_gmm import TPGMM
        from .tp_hsmm import TPHSMM

        if isinstance(model, GMM):
            model = model._fitted()
        if isinstance(model, TPHSMM):
            model = model.gmm
        if isinstance(model, tuple) and len(model) == 2 and isinstance(model[1], Gaussian):
            self._fixed = (torch.as_tensor(model[0]), model[1])
            self.model = None
            manifold = model[1].manifold
        elif isinstance(model, TPGMM):
            if len(model.batch_shape):
                raise ValueError("model: GMR needs an unbatched TPGMM (use model.select(...))")
            self._fixed = None
            self.model = model
            manifold = model.manifold
        else:
            raise TypeError(f"model: expected a GMM, TPGMM, TPHSMM or (log_weights, Gaussian), got {type(model).__name__}")
        _split(manifold, input_dims)  # validates
        self.input_dims = [int(d) for d in input_dims]
        self.manifold = manifold

    def mixture(self, frames=None):
        """The joint mixture ``(log_weights (K,), Gaussian (*B, K))`` used for ``frames``."""
        if self._fixed is not None:
            if frames is not None:
                raise ValueError("frames: a fixed (log_weights, Gaussian) mixture takes no frames")
            return self._fixed
        return self.model.world(frames)

    def predict(self, x_in, frames=None) -> GMRResult:
        """Conditional mean and covariance at ``x_in (N, d_in)`` (or ``(*B, N, d_in)``) for
        ``frames`` (P frames of batch ``()`` or ``(*B)``; None for a one-frame model)."""
        log_w, g = self.mixture(frames)
        x_in = torch.as_tensor(x_in, dtype=g.mean.dtype)
        if x_in.dim() == 1 and len(self.input_dims) == 1:
            x_in = x_in.unsqueeze(-1)
        return condition(log_w, g, x_in, self.input_dims)
