"""Gaussians on Riemannian manifolds.

A :class:`Gaussian` is a mean point on a manifold and a covariance in the tangent space at that
mean. Its density at ``x`` is the Euclidean normal density of ``log(mean, x)``:

    log N(x | μ, Σ) = -½ log(μ, x)ᵀ Σ⁻¹ log(μ, x) - ½ log det(2π Σ).

Everything is batched: ``mean (..., A)``, ``cov (..., D, D)`` with A the ambient size and D the
tangent size of the manifold. Linear algebra goes through Cholesky factors and triangular solves.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from .manifolds import Manifold
from .manifolds.base import broadcast_shapes, check_trailing
from .settings import NUMERICS, warn

Ridge = Union[float, Tensor, None]


def _check_cov(cov: Tensor, dim: int, name: str) -> None:
    if not isinstance(cov, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(cov).__name__}")
    if cov.dim() < 2 or cov.shape[-2:] != (dim, dim):
        raise ValueError(f"{name}: expected shape (..., {dim}, {dim}), got {tuple(cov.shape)}")
    if not bool(torch.isfinite(cov).all()):
        raise ValueError(f"{name}: contains NaN or inf")
    asym = (cov - cov.transpose(-1, -2)).abs().amax() if cov.numel() else 0.0
    scale = cov.abs().amax() if cov.numel() else 1.0
    if float(asym) > 1e-8 * max(float(scale), 1e-300):
        raise ValueError(f"{name}: must be symmetric; max |cov - covᵀ| = {float(asym):.3g}")
    _, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        raise ValueError(
            f"{name}: must be positive definite; {int((info > 0).sum())} of the batch are not "
            "(add a ridge to the diagonal, e.g. Gaussian.fit(..., ridge=1e-6))"
        )


class Gaussian:
    """A batch of Gaussians on ``manifold``.

    Parameters
    ----------
    manifold : Manifold
    mean : Tensor, shape (..., A) — points on the manifold.
    cov : Tensor, shape (..., D, D) — symmetric positive definite, in the tangent space at ``mean``.
    precision : Tensor, shape (..., D, D), optional — ``cov⁻¹`` if already known (saves a solve).
    validate : bool — check the arguments (default). Internal callers that built them pass False.
    """

    def __init__(
        self,
        manifold: Manifold,
        mean: Tensor,
        cov: Optional[Tensor],
        *,
        precision: Optional[Tensor] = None,
        validate: bool = True,
    ):
        if cov is None and precision is None:
            raise ValueError("cov: give a covariance (or, internally, a precision)")
        if validate and cov is None:
            raise ValueError("cov: expected a covariance tensor, got None")
        if validate:
            if not isinstance(manifold, Manifold):
                raise TypeError(f"manifold: expected a tptorch Manifold, got {type(manifold).__name__}")
            manifold.check_point(mean, "mean")
            _check_cov(cov, manifold.dim, "cov")
            try:
                broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
            except RuntimeError:
                raise ValueError(
                    f"mean {tuple(mean.shape)} and cov {tuple(cov.shape)}: batch shapes do not broadcast"
                ) from None
        self.manifold = manifold
        self.mean = mean
        self._cov = cov
        self._precision = precision
        self._scale_tril: Optional[Tensor] = None
        self._precision_tril: Optional[Tensor] = None

    # -- basic properties ---------------------------------------------------------------------
    @property
    def cov(self) -> Tensor:
        """Covariance ``(..., D, D)`` in the tangent space at the mean (from the precision if the
        Gaussian was built from one, e.g. by :func:`product`; cached)."""
        if self._cov is None:
            self._cov = torch.cholesky_inverse(self.precision_tril)
        return self._cov

    @property
    def batch_shape(self) -> torch.Size:
        m = self._cov if self._cov is not None else self._precision
        return broadcast_shapes(self.mean.shape[:-1], m.shape[:-2])

    @property
    def scale_tril(self) -> Tensor:
        """Lower Cholesky factor of ``cov``, ``(..., D, D)`` (cached)."""
        if self._scale_tril is None:
            self._scale_tril = torch.linalg.cholesky(self.cov)
        return self._scale_tril

    @property
    def precision_tril(self) -> Tensor:
        """Lower Cholesky factor of the precision, ``(..., D, D)`` (cached)."""
        if self._precision_tril is None:
            self._precision_tril = torch.linalg.cholesky(self.precision)
        return self._precision_tril

    @property
    def precision(self) -> Tensor:
        """``cov⁻¹``, ``(..., D, D)`` (cached), from the Cholesky factor."""
        if self._precision is None:
            self._precision = torch.cholesky_inverse(self.scale_tril)
        return self._precision

    def __getitem__(self, index) -> "Gaussian":
        batch = self.batch_shape
        mean = self.mean.expand(*batch, self.mean.shape[-1])[index]
        if self._cov is None:
            P = self._precision.expand(*batch, *self._precision.shape[-2:])[index]
            return Gaussian(self.manifold, mean, None, precision=P, validate=False)
        cov = self.cov.expand(*batch, *self.cov.shape[-2:])[index]
        return Gaussian(self.manifold, mean, cov, validate=False)

    def __repr__(self) -> str:
        return f"Gaussian({self.manifold}, batch_shape={tuple(self.batch_shape)})"

    # -- density ------------------------------------------------------------------------------
    def log_prob(self, x: Tensor) -> Tensor:
        """Log-density at points ``x (..., A)`` (broadcast against the batch) → ``(...)``."""
        check_trailing(x, self.manifold.ambient_dim, "x", f"points of {self.manifold}")
        D = self.manifold.dim
        if self._cov is None and self._scale_tril is None:
            # Built from a precision Λ = L Lᵀ: vᵀΛv = |Lᵀ v|², log det Σ = −2 Σ log diag L.
            from . import _kernels

            L = self.precision_tril
            layout = self.manifold.kernel_layout
            if layout is not None and _kernels.usable(self.mean, x, L):
                # the log map, Lᵀ v and the log determinant in one compiled pass (the same density)
                return _kernels.gaussian_log_prob(layout, self.mean, L, x)
            v = self.manifold.log(self.mean, x)
            z = (L.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)
            half_logdet = -torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
        else:
            v = self.manifold.log(self.mean, x)
            L = self.scale_tril
            L = L.expand(*broadcast_shapes(L.shape[:-2], v.shape[:-1]), *L.shape[-2:])
            z = torch.linalg.solve_triangular(L, v.unsqueeze(-1), upper=False).squeeze(-1)
            half_logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
        return -0.5 * (z * z).sum(-1) - half_logdet - 0.5 * D * math.log(2 * math.pi)

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> Tensor:
        """``n`` samples per batch entry, ``(n, ..., A)``: exp(mean, L z) with z ~ N(0, I)."""
        batch = self.batch_shape
        z = torch.randn(n, *batch, self.manifold.dim, dtype=self.mean.dtype, device=self.mean.device,
                        generator=generator)
        v = (self.scale_tril @ z.unsqueeze(-1)).squeeze(-1)
        return self.manifold.exp(self.mean.expand(n, *batch, self.mean.shape[-1]), v)

    # -- frames -------------------------------------------------------------------------------
    def transform(self, frame) -> "Gaussian":
        """This Gaussian, given in ``frame``'s local coordinates, expressed in the world."""
        return frame.apply_gaussian(self)

    # -- estimation ---------------------------------------------------------------------------
    @staticmethod
    def fit(
        manifold: Manifold,
        x: Tensor,
        weights: Optional[Tensor] = None,
        *,
        ridge: Ridge = None,
        max_iter: Optional[int] = None,
        tol: Optional[float] = None,
        validate: bool = True,
    ) -> "Gaussian":
        """Weighted maximum-likelihood Gaussian of samples ``x (..., N, A)``.

        ``weights (..., N)`` are non-negative (normalised internally; default uniform). The mean is
        the weighted Fréchet (Karcher) mean, found by iterating ``μ ← exp(μ, Σ w log(μ, x))`` from a
        closed-form start until the step is below ``tol``; on flat manifolds it is the weighted
        average. The covariance is ``Σ w log(μ, x) log(μ, x)ᵀ`` (the MLE, not the unbiased estimate)
        plus ``ridge`` on the diagonal — a float or a tensor ``(D,)`` in tangent units squared,
        default ``NUMERICS.covariance_ridge``. Returns a Gaussian of batch shape ``(...)``.
        """
        if validate:
            if x.dim() < 2:
                raise ValueError(f"x: expected shape (..., N, {manifold.ambient_dim}), got {tuple(x.shape)}")
            manifold.check_point(x, "x")
        N = x.shape[-2]
        if weights is None:
            w = x.new_full(x.shape[:-1], 1.0 / N)
        else:
            if validate:
                if weights.shape != x.shape[:-1]:
                    raise ValueError(
                        f"weights: expected shape {tuple(x.shape[:-1])} (one per sample), got {tuple(weights.shape)}"
                    )
                if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
                    raise ValueError("weights: must be finite and non-negative")
            total = weights.sum(-1, keepdim=True)
            if validate and bool((total <= 0).any()):
                raise ValueError("weights: every batch entry needs a positive total weight")
            w = weights / total
        mean = weighted_mean(manifold, x, w, max_iter=max_iter, tol=tol)
        v = manifold.log(mean.unsqueeze(-2), x)
        cov = torch.einsum("...n,...ni,...nj->...ij", w, v, v)
        ridge = NUMERICS.covariance_ridge if ridge is None else ridge
        ridge = torch.as_tensor(ridge, dtype=cov.dtype, device=cov.device)
        cov = cov + torch.diag_embed(ridge.expand(cov.shape[:-1]))
        cov = 0.5 * (cov + cov.transpose(-1, -2))
        return Gaussian(manifold, mean, cov, validate=False)


def initial_mean(manifold: Manifold, x: Tensor, w: Tensor) -> Tensor:
    """A closed-form starting point for the Fréchet mean of ``x (..., N, A)`` with weights ``(..., N)``.

    Euclidean factors: the weighted average (already exact). Quaternions: the normalised weighted
    average after flipping every sample onto the hemisphere of the heaviest sample.
    """
    from .manifolds import Product, UnitQuaternion

    if isinstance(manifold, Product):
        parts = manifold.split_point(x)
        return torch.cat([initial_mean(f, p, w) for f, p in zip(manifold.factors, parts)], -1)
    if isinstance(manifold, UnitQuaternion):
        ref = torch.gather(x, -2, w.argmax(-1)[..., None, None].expand(*x.shape[:-2], 1, 4))
        sign = torch.where((x * ref).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        m = (w.unsqueeze(-1) * sign * x).sum(-2)
        return m / m.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    return (w.unsqueeze(-1) * x).sum(-2)


def weighted_mean(
    manifold: Manifold, x: Tensor, w: Tensor, *, max_iter: Optional[int] = None, tol: Optional[float] = None
) -> Tensor:
    """Weighted Fréchet mean of ``x (..., N, A)`` with normalised weights ``w (..., N)`` → ``(..., A)``."""
    mean = initial_mean(manifold, x, w)
    if manifold.is_flat:
        return mean
    max_iter = NUMERICS.max_iterations if max_iter is None else max_iter
    tol = NUMERICS.iteration_tolerance if tol is None else tol
    for _ in range(max_iter):
        step = (w.unsqueeze(-1) * manifold.log(mean.unsqueeze(-2), x)).sum(-2)
        mean = manifold.exp(mean, step)
        if float(step.detach().abs().amax()) < tol:
            break
    else:
        warn(f"weighted_mean on {manifold}: not converged after {max_iter} iterations "
             f"(last step {float(step.detach().abs().amax()):.2e} > tol {tol:.0e})")
    return mean


def product(
    *gaussians: Gaussian,
    iterations: Optional[int] = None,
    max_iter: Optional[int] = None,
    tol: Optional[float] = None,
) -> Gaussian:
    """The (normalised) product of Gaussians on one manifold, as a Gaussian.

    On a curved manifold there is no closed form. The product mean μ is the point where the
    factors, moved into the tangent space at μ (means by ``log(μ, ·)``, precisions Λ_p by parallel
    transport T_p), multiply to a Gaussian centred at μ itself:

        G(μ) = Σ_p T_p Λ_p log(m_p, μ) = 0,        Σ(μ) = (Σ_p T_p Λ_p T_pᵀ)⁻¹.

    The textbook iteration (multiply in the tangent space at the current estimate, step with
    ``exp``, repeat) converges linearly and slowly when factors disagree by a large rotation; we
    solve the same equation by Newton's method with its exact derivative (SO(3) Jacobians of the
    log map and of the half-angle transport), which converges quadratically from the first
    factor's mean. Where every factor's orientation is within :data:`TANGENT_START_ANGLE` of the
    first factor's, Newton starts instead from one plain fixed-point step at the first mean (the
    tangent-space product there; about two Newton steps fewer) and, where that does not converge,
    from the first mean itself; the same fixed point on the benchmarks' and tests' workloads. Iteration stops per batch entry when the step is below ``tol`` (default
    ``NUMERICS.iteration_tolerance``). Entries whose Newton step stops shrinking or that reach
    ``max_iter`` (factors far apart, e.g. orientations 2.3–3 rad apart) restart from the first
    mean with the damped fixed-point iteration (the textbook iteration above, its step halved
    while the next step would be more than twice as long), which converges linearly where Newton
    does not. Where that finds no fixed point either, Newton's iteration runs from every factor's
    mean, undamped and with its steps scaled by each of :data:`CONTINUATION_DAMPING`, on the same
    (principal) equation; a fixed point found so is returned as such. Where none is found there
    usually is none: with positions and orientations strongly correlated, the product's
    orientation extrapolates (as a Euclidean product of correlated Gaussians may lie outside its
    factors' means) past angle π from a factor's mean, its cut locus, where that factor's log
    jumps to the antipodal rotation vector. The same starts and dampings are then tried on the
    double cover S^3: the factors' quaternions keep the sign that puts them on the first
    factor's hemisphere, each S^3 residual is the log of the signed relative quaternion
    ``μ ⊗ m_p⁻¹`` (angle up to 2π, continuous across angle π), and the equation is solved with
    those residuals and their transports. A solution with every residual angle below π is a
    principal fixed point (returned as such); otherwise the mean (its quaternion's sign being
    the continued one) and the precision Σ T_p Λ_p T_pᵀ are the continued ones, reported in one
    warning and counted in ``PRODUCT_STATS.beyond_cut_locus``. Entries where nothing converges
    (none on the benchmarks' workloads) get the first factor's mean, one warning, and
    ``PRODUCT_STATS.not_converged``; all fallback entries are counted in :data:`PRODUCT_STATS`.
    ``iterations=k`` runs exactly k steps on the whole batch (a fixed
    cost and autograd graph, as planning uses). On flat manifolds one step is exact.

    Where no autograd is needed (float64 CPU tensors, no input requiring a gradient) and the
    manifold has one S^3 factor, the same algorithm runs compiled per batch entry
    (:mod:`tptorch._kernels`, several times faster); otherwise, and with
    ``NUMERICS.compiled_kernels = False``, in batched torch.

    All factors must share the manifold; their batch shapes broadcast. Returns a Gaussian of the
    broadcast batch shape.
    """
    if len(gaussians) == 1 and isinstance(gaussians[0], (list, tuple)):
        gaussians = tuple(gaussians[0])
    if not gaussians:
        raise ValueError("gaussians: product() needs at least one Gaussian")
    M = gaussians[0].manifold
    for i, g in enumerate(gaussians):
        if not isinstance(g, Gaussian):
            raise TypeError(f"gaussians[{i}]: expected a Gaussian, got {type(g).__name__}")
        if g.manifold is not M and repr(g.manifold) != repr(M):
            raise ValueError(f"gaussians[{i}]: manifold {g.manifold} differs from {M} of gaussians[0]")
    if len(gaussians) == 1:
        return gaussians[0]  # the product of one factor is itself
    batch = broadcast_shapes(*[g.batch_shape for g in gaussians])
    A, D = M.ambient_dim, M.dim
    means = [g.mean.expand(*batch, A) for g in gaussians]
    precisions = [g.precision.expand(*batch, D, D) for g in gaussians]

    if M.is_flat:
        lam = sum(precisions)
        eta = sum((P @ (m - means[0]).unsqueeze(-1)).squeeze(-1) for m, P in zip(means, precisions))
        L = torch.linalg.cholesky(lam)
        mu = means[0] + torch.cholesky_solve(eta.unsqueeze(-1), L).squeeze(-1)
        g = Gaussian(M, mu, None, precision=lam, validate=False)
        g._precision_tril = L
        return g

    # Factors stacked on a leading axis: every operation below runs once for all of them.
    means = torch.stack(means)  # (F, ..., A)
    precisions = torch.stack(precisions)  # (F, ..., D, D)
    layout = _kernel_layout(M, means, precisions)
    if layout is not None:
        return _compiled_product(M, layout, means, precisions, batch, iterations, max_iter, tol)
    mu = means[0]
    if iterations is not None:
        for _ in range(int(iterations)):
            mu = M.exp(mu, _newton_step(M, mu, means, precisions))
        return _at_point(M, mu, means, precisions)

    max_iter = NUMERICS.max_iterations if max_iter is None else max_iter
    tol = NUMERICS.iteration_tolerance if tol is None else tol
    # A flat batch, so that finished entries drop out of the iteration.
    n = math.prod(batch)
    mu = mu.reshape(n, A).clone()
    ms = means.reshape(-1, n, A)
    Ps = precisions.reshape(-1, n, D, D)
    best = mu.new_full((n,), float("inf"))
    stalled = torch.zeros(n, dtype=torch.long, device=mu.device)
    failed = torch.zeros(n, dtype=torch.bool, device=mu.device)
    active = torch.arange(n, device=mu.device)
    near = _near_first(M, ms)
    if near is not None and bool(near.any()):
        # As the compiled kernel: factors' orientations close, Newton from the plain fixed-point
        # step at the first mean; where that fails, from the first mean (the loop below).
        idx = near.nonzero().flatten()
        start = ms[0, idx]
        start = M.exp(start, _fixed_point_step(M, start, ms[:, idx], Ps[:, idx]))
        finite = torch.isfinite(start).all(-1)
        idx, start = idx[finite], start[finite]
        got, ok = _newton_loop(M, start, ms[:, idx], Ps[:, idx], tol, 1.0, max_iter, 0, False, 4)
        mu.index_copy_(0, idx[ok], got[ok])
        first = torch.zeros(n, dtype=torch.bool, device=mu.device)
        first[idx[ok]] = True
        active = (~first).nonzero().flatten()
    mu_a = mu[active]
    ms, Ps = ms[:, active], Ps[:, active]
    for _ in range(max_iter):
        if not active.numel():
            break
        step = _newton_step(M, mu_a, ms, Ps)
        size = step.detach().abs().amax(-1)
        size = torch.where(torch.isfinite(size), size, torch.full_like(size, float("inf")))
        # Newton converges quadratically: after a step of size s the error is O(s²), so a step
        # below 0.1·√tol is taken and the entry is finished (saves the confirming iteration).
        done = size < 0.1 * math.sqrt(tol)
        improved = size < 0.5 * best[active]
        best[active] = torch.where(improved, size, best[active])
        stalled[active] = torch.where(improved, 0, stalled[active] + 1)
        give_up = (stalled[active] >= 4) & ~done
        failed[active[give_up]] = True
        finished = done | give_up
        final = torch.where((done & ~give_up).unsqueeze(-1), M.exp(mu_a, step), mu_a)
        mu.index_copy_(0, active[finished], final[finished])
        keep = ~finished
        if not bool(keep.any()):
            break
        active = active[keep]
        mu_a = M.exp(mu_a[keep], step[keep])
        ms = ms[:, keep]
        Ps = Ps[:, keep]
    else:
        mu.index_copy_(0, active, mu_a)
        failed[active] = True
    ms = means.reshape(-1, n, A)
    Ps = precisions.reshape(-1, n, D, D)
    beyond = None
    if bool(failed.any()):
        stalled = failed.nonzero().flatten()
        steps = FALLBACK_ITERATIONS_PER_ITERATION * max_iter
        fallback_mu, fallback_ok, residual = _fixed_point_fallback(M, ms[:, stalled], Ps[:, stalled], tol,
                                                                   steps, max_iter)
        mu = mu.index_copy(0, stalled, fallback_mu)
        still = stalled[~fallback_ok]
        n_failed = n_beyond = 0
        if still.numel() and steps > 0 and M.kernel_layout is not None:
            cont_mu, status = _continuation(M, ms[:, still], Ps[:, still], tol, max_iter, steps)
            mu = mu.index_copy(0, still, cont_mu)
            beyond = still[status == 5]
            n_beyond = int(beyond.numel())
            still = still[status == 2]
        n_failed = int(still.numel())
        _record(n, int(stalled.numel()), n_failed, n_beyond)
        if n_failed:
            residual = _fixed_point_residual(M, ms[:, still], Ps[:, still], mu[still])
            _warn_not_converged(M, n_failed, n, int(stalled.numel()), tol, max_iter, float(residual.max()),
                                stacklevel=4)
        if n_beyond:
            _warn_beyond_cut_locus(M, n_beyond, n, stacklevel=4)
    else:
        _record(n, 0, 0, 0)
    lam = M.transport_bilinear(ms, mu, Ps).sum(0)
    if beyond is not None and beyond.numel():
        lam = lam.index_copy(0, beyond, _at_point_cover(M, mu[beyond], _aligned(M, ms[:, beyond]), Ps[:, beyond]))
    g = Gaussian(M, mu.reshape(*batch, A), None, precision=lam.reshape(*batch, D, D), validate=False)
    g._precision_tril = torch.linalg.cholesky(g._precision)
    return g


#: Where every factor's orientation is within this angle (rad) of the first factor's, Newton's
#: iteration starts from the plain fixed-point step at the first factor's mean, the tangent-space
#: product there (about two Newton steps fewer; from the first mean itself Newton's first step
#: overshoots), and from the first mean where that does not converge. Beyond it (factors up to π
#: apart: several fixed points), from the first mean only, whose fixed point it finds.
TANGENT_START_ANGLE = 2.0


def _near_first(M: Manifold, means: Tensor) -> Optional[Tensor]:
    """Per entry of ``means (F, n, A)``, whether every factor's orientation is within
    :data:`TANGENT_START_ANGLE` of the first factor's; None on manifolds without the kernel layout."""
    if M.kernel_layout is None:
        return None
    qa = M.kernel_layout[0]
    q = means[..., qa:qa + 4]
    dot = (q[1:] * q[:1]).sum(-1).abs()
    return (dot >= math.cos(0.5 * TANGENT_START_ANGLE)).all(0)


def _kernel_layout(M: Manifold, means: Tensor, precisions: Tensor):
    """(S^3 ambient offset, S^3 tangent offset, flat ambient indices, flat tangent indices) when
    the compiled kernel can take this product (see :mod:`tptorch._kernels`), else None."""
    from . import _kernels

    if M.kernel_layout is None or not _kernels.usable(means, precisions):
        return None
    return M.kernel_layout[:4]


def _constant_along_first(x: Tensor) -> bool:
    """Whether stacked factors ``x (F, B, ...)`` are the same for every index of the first batch
    dimension (e.g. scenes in which the frames of a product do not move)."""
    first = x[:, :1]
    return torch.equal(x[:, -1:], first) and bool((x == first).all())


def _compiled_product(M, layout, means, precisions, batch, iterations, max_iter, tol, repeat: int = 1) -> Gaussian:
    """:func:`product` by the compiled kernel (same algorithm, no autograd). A batch whose factors
    do not change along its first dimension is computed once and repeated (the same numbers:
    every entry is computed independently); ``repeat`` scales the counts in :data:`PRODUCT_STATS`
    and the warnings accordingly."""
    from . import _kernels

    if len(batch) >= 1 and batch[0] > 1 and _constant_along_first(means) and _constant_along_first(precisions):
        one = _compiled_product(M, layout, means[:, :1], precisions[:, :1], torch.Size((1, *batch[1:])), iterations,
                                max_iter, tol, repeat * batch[0])
        g = Gaussian(M, one.mean.expand(*batch, M.ambient_dim).clone(), None,
                     precision=one._precision.expand(*batch, M.dim, M.dim).clone(), validate=False)
        g._precision_tril = one._precision_tril.expand(*batch, M.dim, M.dim).clone()
        return g
    A, D = M.ambient_dim, M.dim
    n = math.prod(batch)
    F = means.shape[0]
    ms = means.detach().reshape(F, n, A).contiguous()
    Ps = precisions.detach().reshape(F, n, D, D).contiguous()
    mu = torch.empty(n, A, dtype=torch.float64)
    lam = torch.empty(n, D, D, dtype=torch.float64)
    tril = torch.empty(n, D, D, dtype=torch.float64)
    qa, qt, flat_a, flat_t = layout
    max_iter = NUMERICS.max_iterations if max_iter is None else int(max_iter)
    tol = NUMERICS.iteration_tolerance if tol is None else float(tol)
    fixed = -1 if iterations is None else int(iterations)
    status = np.empty(n, dtype=np.int64)
    chunks = _kernels.chunk_count(n)
    kernel = _kernels.newton_product if chunks > 1 else _kernels.newton_product_serial
    tril_np = tril.numpy()
    failed = kernel(ms.numpy(), Ps.numpy(), qa, qt, flat_a, flat_t, tol, max_iter, fixed,
                    FALLBACK_ITERATIONS_PER_ITERATION * max_iter, _DAMPING_LEVELS,
                    math.cos(0.5 * TANGENT_START_ANGLE), chunks, mu.numpy(), lam.numpy(), tril_np, status)
    if iterations is None:
        fallback = int((status >= 1).sum())
        n_beyond = int((status == 5).sum())
        _record(repeat * n, repeat * fallback, repeat * int(failed), repeat * n_beyond)
        level = 5 if repeat == 1 else 6
        if failed:
            bad = torch.from_numpy(status == 2)
            residual = _fixed_point_residual(M, ms[:, bad], Ps[:, bad], mu[bad])
            _warn_not_converged(M, repeat * int(failed), repeat * n, repeat * fallback, tol, max_iter,
                                float(residual.max()), stacklevel=level)
        if n_beyond:
            _warn_beyond_cut_locus(M, repeat * n_beyond, repeat * n, stacklevel=level)
    g = Gaussian(M, mu.reshape(*batch, A), None, precision=lam.reshape(*batch, D, D), validate=False)
    if np.isnan(tril_np).any():  # not positive definite: torch's error names it
        tril = torch.linalg.cholesky(lam)
    g._precision_tril = tril.reshape(*batch, D, D)
    return g


#: The damped fixed-point fallback of :func:`product` may take this many times ``max_iter`` steps
#: (it converges linearly).
FALLBACK_ITERATIONS_PER_ITERATION = 20


class ProductStats:
    """Counts of iterative Gaussian products (to tolerance) since the last :meth:`reset`:
    ``entries`` computed, ``fallback`` entries where Newton stalled and the damped fixed-point
    iteration took over, ``beyond_cut_locus`` entries solved only with a factor's log continued
    across its cut locus (see :func:`product`), ``not_converged`` entries where nothing converged
    (both reported in a :class:`~tptorch.settings.NumericalWarning` as well). Read by callers that summarise a run
    (``plan.py``'s JSON) without relying on warning filters. Global and not thread-safe."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.entries = 0
        self.fallback = 0
        self.not_converged = 0
        self.beyond_cut_locus = 0

    def as_dict(self) -> dict:
        return {"entries": self.entries, "fallback": self.fallback, "not_converged": self.not_converged,
                "beyond_cut_locus": self.beyond_cut_locus}


#: Process-wide :class:`ProductStats`.
PRODUCT_STATS = ProductStats()


def _record(entries: int, fallback: int, not_converged: int, beyond_cut_locus: int) -> None:
    PRODUCT_STATS.entries += entries
    PRODUCT_STATS.fallback += fallback
    PRODUCT_STATS.not_converged += not_converged
    PRODUCT_STATS.beyond_cut_locus += beyond_cut_locus


def _warn_beyond_cut_locus(M, count, n, stacklevel):
    warn(f"Gaussian product on {M}: {count} of {n} have their mean beyond a factor's cut locus (a residual "
         "rotation of more than π): the tangent-space equation with principal logs has no solution there "
         "(strongly position-orientation-correlated factors extrapolate the orientation), and the returned "
         "mean solves it with the logs continued across the cut locus (quaternion signs kept from the first "
         "factor's hemisphere); tptorch.gaussian.PRODUCT_STATS.beyond_cut_locus counts them",
         stacklevel=stacklevel)


def _warn_not_converged(M, failed, n, fallback, tol, max_iter, residual, stacklevel):
    warn(f"Gaussian product on {M}: {failed} of {n} not converged (tol {tol:.0e}): Newton's steps stopped "
         f"shrinking within {max_iter} iterations on {fallback} entries and the damped fixed-point iteration "
         f"found no fixed point on {failed} of them either (largest remaining step {residual:.2g}); their "
         "factors disagree too much for a product (e.g. near each other's cut locus, or orientation and "
         "position correlated in opposite ways); tptorch.gaussian.PRODUCT_STATS counts them",
         stacklevel=stacklevel)


def _fixed_point_step(M: Manifold, mu: Tensor, means, precisions) -> Tensor:
    """Step of the plain fixed-point iteration at μ: δ = −H₀⁻¹ Σ_p T_p Λ_p log(m_p, μ) with
    H₀ = Σ_p T_p Λ_p T_pᵀ (no trust region, as the compiled kernel's)."""
    r = M.log(means, mu)
    w = (precisions @ r.unsqueeze(-1)).squeeze(-1)
    G = M.transport(means, mu, w).sum(0)
    H0 = M.transport_bilinear(means, mu, precisions).sum(0)
    return -torch.linalg.solve(H0, G)


def _step_size(step: Tensor) -> Tensor:
    size = step.detach().abs().amax(-1)
    return torch.where(torch.isfinite(size), size, torch.full_like(size, float("inf")))


def _fixed_point_residual(M: Manifold, means, precisions, mu) -> Tensor:
    """Largest entry of the fixed-point step at ``mu`` (0 at a product mean)."""
    return _step_size(_fixed_point_step(M, mu, means, precisions))


def _fixed_point_fallback(M: Manifold, means, precisions, tol: float, max_steps: int, patience: int):
    """The damped fixed-point iteration from the first factor's mean, per entry: a step is halved
    while the step at the new point would be more than twice as long (the plain iteration's steps
    may grow a little on the way), and doubled back (up to 1) after each success;
    converged once the step is below ``tol`` (that step is taken); an entry whose step has not
    halved within ``patience`` tries gives up (no fixed point near). The same algorithm as the
    compiled kernel's fallback. Returns (mean (m, A), converged (m,), last step size (m,))."""
    mu = means[0]
    step = _fixed_point_step(M, mu, means, precisions)
    size = _step_size(step)
    damping = torch.ones_like(size)
    done = torch.zeros_like(size, dtype=torch.bool)
    stuck = ~torch.isfinite(size)
    best = size.clone()
    since = torch.zeros_like(size, dtype=torch.long)
    for _ in range(max_steps):
        stuck = stuck | (since >= patience)
        finish = (size < tol) & ~done & ~stuck
        if bool(finish.any()):
            mu = torch.where(finish[:, None], M.exp(mu, step), mu)
            done = done | finish
        active = ~done & ~stuck
        if not bool(active.any()):
            break
        trial = M.exp(mu, damping[:, None] * step)
        trial_step = _fixed_point_step(M, trial, means, precisions)
        trial_size = _step_size(trial_step)
        halved = trial_size < 0.5 * best
        best = torch.where(active & halved, trial_size, best)
        since = torch.where(active & halved, 0, since + active.long())
        accept = active & (trial_size < 2 * size)
        reject = active & ~accept
        mu = torch.where(accept[:, None], trial, mu)
        step = torch.where(accept[:, None], trial_step, step)
        size = torch.where(accept, trial_size, size)
        damping = torch.where(accept, (2 * damping).clamp(max=1.0), torch.where(reject, 0.5 * damping, damping))
        stuck = stuck | (reject & (damping < 1e-6))
    return mu, done, size


def _at_point(M: Manifold, mu: Tensor, means, precisions) -> Gaussian:
    """The product Gaussian with mean ``mu``: covariance = inverse of the transported precisions."""
    lam = M.transport_bilinear(means, mu, precisions).sum(0)
    g = Gaussian(M, mu, None, precision=lam, validate=False)
    g._precision_tril = torch.linalg.cholesky(lam)
    return g


def _cover_rotvec(q: Tensor) -> Tensor:
    """Log at the identity of quaternions ``(..., 4)`` *without* picking the hemisphere w ≥ 0:
    the rotation vector of angle 2·atan2(|u|, w) ∈ [0, 2π), so that q and −q differ (the log on
    S^3, the double cover of the rotations). Equals :func:`quat_to_rotvec` where w ≥ 0."""
    from .manifolds.quaternion import quat_to_rotvec

    w, u = q[..., :1], q[..., 1:]
    n = u.norm(dim=-1, keepdim=True)
    far = 2.0 * torch.atan2(n, w) / n.clamp_min(1e-300) * u
    return torch.where(w >= 0, quat_to_rotvec(q), far)


def _residuals(M: Manifold, means: Tensor, mu: Tensor, cover: bool = False) -> Tensor:
    """``log(m_p, μ)`` for factor means ``(F, ..., A)``; with ``cover``, the S^3 part is instead
    the continued log of ``μ ⊗ m_p⁻¹`` (:func:`_cover_rotvec`, no hemisphere picked: a residual
    grows past the cut locus, angle π, up to 2π instead of jumping to its antipodal
    representative). Where every such angle is below π both agree."""
    if not cover:
        return M.log(means, mu)
    from .manifolds import Product, UnitQuaternion
    from .manifolds.quaternion import quat_conjugate, quat_multiply

    factors = M.factors if isinstance(M, Product) else (M,)
    a_slices = M.ambient_slices if isinstance(M, Product) else [slice(0, M.ambient_dim)]
    mu = mu.expand_as(means)
    parts = []
    for f, s in zip(factors, a_slices):
        if isinstance(f, UnitQuaternion):
            parts.append(_cover_rotvec(quat_multiply(mu[..., s], quat_conjugate(means[..., s]))))
        else:
            parts.append(f.log(means[..., s], mu[..., s]))
    return torch.cat(parts, -1)


def _aligned(M: Manifold, means: Tensor) -> Tensor:
    """Factor means ``(F, ..., A)`` with each quaternion's sign flipped onto the hemisphere of the
    first factor's (the same points; the continuation's branch)."""
    qa = M.kernel_layout[0]
    q = means[..., qa:qa + 4]
    sign = torch.where((q * q[:1]).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(means.dtype)
    return torch.cat([means[..., :qa], sign * q, means[..., qa + 4:]], -1)


#: Damping factors of the continued Newton iteration of :func:`product` (tried in turn, each
#: from every factor's mean; the compiled kernel's are :data:`tptorch._kernels.CONTINUATION_DAMPING`).
CONTINUATION_DAMPING = (1.0, 0.5, 0.25)
_DAMPING_LEVELS = np.asarray(CONTINUATION_DAMPING, dtype=np.float64)  # the compiled kernel's argument


def _newton_loop(M: Manifold, mu: Tensor, ms, Ps, tol: float, damping: float, max_iter: int, steps: int,
                 cover: bool, patience: int):
    """Newton's iteration from ``mu (m, A)`` per entry, as the compiled kernel's ``_newton_loop``:
    undamped, at most ``max_iter`` steps, converged (that step taken) below 0.1·√tol, given up
    after four steps that do not halve the best step; damped (steps scaled by ``damping``), at
    most ``steps``, converged (the full step taken) below ``tol``, given up when the step has not
    halved within ``patience`` steps. Returns (mean (m, A), converged (m,))."""
    m = mu.shape[0]
    out = mu.clone()
    converged = torch.zeros(m, dtype=torch.bool, device=mu.device)
    best = mu.new_full((m,), float("inf"))
    stalled = torch.zeros(m, dtype=torch.long, device=mu.device)
    active = torch.arange(m, device=mu.device)
    threshold = 0.1 * math.sqrt(tol) if damping == 1.0 else tol
    patience = 4 if damping == 1.0 else patience
    mu_a = mu
    for _ in range(max_iter if damping == 1.0 else steps):
        if not active.numel():
            break
        step = _newton_step(M, mu_a, ms, Ps, cover=cover)
        size = _step_size(step)
        singular = ~torch.isfinite(step).all(-1)
        done = (size < threshold) & ~singular
        out.index_copy_(0, active[done], M.exp(mu_a[done], step[done]))
        converged[active[done]] = True
        improved = size < 0.5 * best[active]
        best[active] = torch.where(improved, size, best[active])
        stalled[active] = torch.where(improved, 0, stalled[active] + 1)
        keep = ~done & ~singular & (stalled[active] < patience)
        active = active[keep]
        mu_a = M.exp(mu_a[keep], damping * step[keep] if damping != 1.0 else step[keep])
        ms, Ps = ms[:, keep], Ps[:, keep]
    return out, converged


def _continuation(M: Manifold, ms, Ps, tol: float, max_iter: int, steps: int):
    """For entries ``(F, m, ...)`` where the other iterations failed, as the compiled kernel:
    Newton from every factor's mean, undamped and damped by each of :data:`CONTINUATION_DAMPING`,
    first on the principal equation (damped runs give up when the step has not halved within
    ``max_iter`` steps), then on the residuals continued across the cut locus (:func:`_residuals`
    with the means :func:`_aligned`; within 4·``max_iter``). Returns (mean (m, A), status (m,): 4 a
    fixed point of the principal equation (every residual angle below π), 5 of the continued one
    beyond a cut locus, 2 none; the mean is then the first factor's)."""
    aligned = _aligned(M, ms)
    m = ms.shape[1]
    mu = ms[0].clone()
    status = torch.full((m,), 2, dtype=torch.long, device=ms.device)
    for cover, means in ((False, ms), (True, aligned)):
        for k, damping in enumerate(CONTINUATION_DAMPING):
            for start in range(ms.shape[0]):
                if not cover and k == 0 and start == 0:
                    continue  # the first attempt (product's Newton iteration)
                todo = (status == 2).nonzero().flatten()
                if not todo.numel():
                    break
                got, ok = _newton_loop(M, means[start, todo], means[:, todo], Ps[:, todo], tol, damping,
                                       max_iter, steps, cover, 4 * max_iter if cover else max_iter)
                mu.index_copy_(0, todo[ok], got[ok])
                status.index_fill_(0, todo[ok], 4 if not cover else 6)
    found = status == 6
    if bool(found.any()):
        qt = M.kernel_layout[1]
        r = _residuals(M, aligned[:, found], mu[found], cover=True)[..., qt:qt + 3]
        beyond = ((r * r).sum(-1) > math.pi ** 2).any(0)
        status[found.nonzero().flatten()] = torch.where(beyond, 5, 4)
    return mu, status


def _at_point_cover(M: Manifold, mu: Tensor, means, precisions) -> Tensor:
    """Σ_p T_p Λ_p T_pᵀ at ``mu`` with the continued transports (rotations by half the continued
    residuals, means :func:`_aligned`)."""
    from .manifolds.quaternion import quat_to_matrix, rotvec_to_quat

    qt = M.kernel_layout[1]
    r = _residuals(M, means, mu, cover=True)[..., qt:qt + 3]
    T = torch.eye(M.dim, dtype=mu.dtype).expand(*r.shape[:-1], M.dim, M.dim).clone()
    T[..., qt:qt + 3, qt:qt + 3] = quat_to_matrix(rotvec_to_quat(0.5 * r))
    return (T @ precisions @ T.transpose(-1, -2)).sum(0)


def _newton_step(M: Manifold, mu: Tensor, means, precisions, cover: bool = False) -> Tensor:
    """Newton step δ (tangent at μ) for G(μ) = Σ_p T_p Λ_p r_p = 0, r_p = log(m_p, μ).

    For an S^3 factor, T_p is the rotation by r_p / 2 and dr_p/dδ = J_l(r_p)⁻¹ (δ a world-frame
    perturbation μ → Exp(δ) μ); the derivative of T_p applied to w = Λ_p r_p adds
    -½ [T_p w]× J_l(r_p / 2) J_l(r_p)⁻¹. Flat factors contribute identities. Rotation parts of the
    step are limited to π/2 (a trust region for factors far apart). With ``cover`` the
    residuals are continued across the cut locus (:func:`_residuals`).
    """
    from .manifolds import Product, UnitQuaternion
    from .manifolds.quaternion import hat, left_jacobian, left_jacobian_inverse, quat_to_matrix, rotvec_to_quat

    factors = M.factors if isinstance(M, Product) else (M,)
    t_slices = M.tangent_slices if isinstance(M, Product) else [slice(0, M.dim)]
    # means (F, ..., A) and precisions (F, ..., D, D): all factors at once.
    r = _residuals(M, means, mu, cover)
    w = (precisions @ r.unsqueeze(-1)).squeeze(-1)
    tracked = torch.is_grad_enabled() and (means.requires_grad or precisions.requires_grad or mu.requires_grad)
    X = precisions.expand(*r.shape[:-1], M.dim, M.dim)
    if not tracked:
        X = X.clone()  # updated in place below (fewer passes over the batch of matrices)
    Tw = w
    for f, s in zip(factors, t_slices):
        if not isinstance(f, UnitQuaternion):
            continue  # flat factors: T = J = I and no curvature term
        r_o = r[..., s]
        R = quat_to_matrix(rotvec_to_quat(0.5 * r_o))
        Jinv = left_jacobian_inverse(r_o)
        Rw = (R @ w[..., s].unsqueeze(-1)).squeeze(-1)
        Tw = torch.cat([Tw[..., : s.start], Rw, Tw[..., s.stop :]], -1)
        E = -0.5 * hat(Rw) @ (left_jacobian(0.5 * r_o) @ Jinv)
        # X ← T X J (the factor's rows by R, its columns by J_l⁻¹), plus E on its block.
        if tracked:  # out of place, for autograd
            X = torch.cat([X[..., : s.start, :], R @ X[..., s, :], X[..., s.stop :, :]], -2)
            X = torch.cat([X[..., :, : s.start], X[..., :, s] @ Jinv, X[..., :, s.stop :]], -1)
            X = X + torch.nn.functional.pad(E, (s.start, M.dim - s.stop, s.start, M.dim - s.stop))
        else:
            X[..., s, :] = R @ X[..., s, :]
            X[..., :, s] = X[..., :, s] @ Jinv
            X[..., s, s] += E
    H = X.sum(0)
    G = Tw.sum(0)
    step = -torch.linalg.solve(H, G)
    for f, s in zip(factors, t_slices):
        if isinstance(f, UnitQuaternion):
            norm = step[..., s].norm(dim=-1, keepdim=True)
            scale = torch.where(norm > math.pi / 2, (math.pi / 2) / norm.clamp_min(1e-300), torch.ones_like(norm))
            step = torch.cat([step[..., : s.start], step[..., s] * scale, step[..., s.stop :]], -1)
    return step


def stack(gaussians: Sequence[Gaussian], dim: int = 0) -> Gaussian:
    """Stack Gaussians of equal batch shape along a new batch dimension ``dim``."""
    M = gaussians[0].manifold
    b = broadcast_shapes(*[g.batch_shape for g in gaussians])
    mean = torch.stack([g.mean.expand(*b, M.ambient_dim) for g in gaussians], dim if dim >= 0 else dim - 1)
    cov = torch.stack([g.cov.expand(*b, M.dim, M.dim) for g in gaussians], dim if dim >= 0 else dim - 2)
    return Gaussian(M, mean, cov, validate=False)
