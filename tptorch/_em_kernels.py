"""Compiled (numba) kernels for EM of :mod:`tptorch.models.tp_gmm`, used where autograd is not.

One EM iteration on R^n is two matrix products over the samples (the quadratic-form features
times the per-component weights in the E-step, responsibilities times the features in the
M-step) and, around them, a few dozen torch operations on tiny tensors: Cholesky factors of
the K·P covariances, their inverses, log-determinants, the weights of the expanded quadratic
form, the moments' division, the ridge. For D = 7 and K = 18 those small operations cost more
than the products (each one a dispatch and a pass over a few hundred numbers). The kernels here
do all the small work of one step in one compiled call, per component and frame, with the same
formulas as the torch code of :mod:`tptorch.models.tp_gmm` (the tests compare both paths entry
by entry); the products over samples stay in torch (BLAS).

Curved manifolds (R^n × S^3 × R^m with one S^3 factor): :func:`tangent_e_step` fuses the log
maps of every (component, frame, sample) with the whitening by the Cholesky factor, and
:func:`tangent_m_step` fuses the warm-started Karcher step, the log maps at the new means and
both scatter matrices, so no (K, P, N, D) tensor of tangent vectors goes through torch.

Same conditions as :mod:`tptorch._kernels` (float64 CPU tensors, no autograd,
``NUMERICS.compiled_kernels``).
"""

from __future__ import annotations

import math

import numpy as np

from ._kernels import AVAILABLE, _jit, _relative_rotvec, _rotvec_quat, usable  # noqa: F401

__all__ = ["AVAILABLE", "usable", "flat_e_weights", "flat_m_step"]

_LOG_2PI = math.log(2.0 * math.pi)
_EPS10 = 10.0 * np.finfo(np.float64).eps


@_jit
def _cholesky(A, L, D):
    """Lower Cholesky factor of A (D, D) into L; False when A is not positive definite."""
    for j in range(D):
        s = A[j, j]
        for m in range(j):
            s -= L[j, m] * L[j, m]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, D):
            t = A[i, j]
            for m in range(j):
                t -= L[i, m] * L[j, m]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@_jit
def _lower_inverse(L, Li, D):
    """Li = L⁻¹ (lower triangular) by forward substitution."""
    for j in range(D):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, D):
            s = 0.0
            for m in range(j, i):
                s += L[i, m] * Li[m, j]
            Li[i, j] = -s / L[i, i]
        for i in range(j):
            Li[i, j] = 0.0


@_jit
def flat_e_weights(mu, cov, centre, log_w, active, with_weights, W, const):
    """Weights of the expanded quadratic form of :func:`tptorch.models.tp_gmm.component_log_prob`.

    mu (C, P, D) means, cov (C, P, D, D), centre (P, D) the data centre, log_w (C,), active (C,)
    bool; C = R·K flattened components. Writes W (P·F, C) with F = D(D+1)/2 + D: per frame the
    upper triangle of −½Λ (off-diagonal entries doubled, −Λ_ij) then Λ(μ − centre); and const (C):
    Σ_p (−½ (μ−c)ᵀΛ(μ−c) − ½ log det Σ) − ½ P D log 2π (+ log_w when ``with_weights``), −inf for
    inactive components. Returns the index of the first covariance that is not positive
    definite, or −1.
    """
    C, P, D = mu.shape
    T = D * (D + 1) // 2
    F = T + D
    L = np.empty((D, D))
    Li = np.empty((D, D))
    prec = np.empty((D, D))
    mc = np.empty(D)
    pm = np.empty(D)
    for c in range(C):
        if not active[c]:
            for r in range(P * F):
                W[r, c] = 0.0
            const[c] = -np.inf
            continue
        total = 0.0
        for p in range(P):
            if not _cholesky(cov[c, p], L, D):
                return c
            half_logdet = 0.0
            for i in range(D):
                half_logdet += math.log(L[i, i])
            _lower_inverse(L, Li, D)
            for i in range(D):
                for j in range(i, D):
                    s = 0.0
                    for m in range(j, D):
                        s += Li[m, i] * Li[m, j]
                    prec[i, j] = s
                    prec[j, i] = s
            for i in range(D):
                mc[i] = mu[c, p, i] - centre[p, i]
            quad = 0.0
            for i in range(D):
                s = 0.0
                for j in range(D):
                    s += prec[i, j] * mc[j]
                pm[i] = s
                quad += s * mc[i]
            base = p * F
            t = 0
            for i in range(D):
                for j in range(i, D):
                    W[base + t, c] = prec[i, j] * (-0.5 if i == j else -1.0)
                    t += 1
            for i in range(D):
                W[base + T + i, c] = pm[i]
            total += -0.5 * quad - half_logdet
        total -= 0.5 * P * D * _LOG_2PI
        if with_weights:
            total += log_w[c]
        const[c] = total
    return -1


@_jit
def flat_m_step(S, s0, centre, ridge, n_samples, mu_old, cov_old, active, log_w, mu, cov):
    """M-step on R^n from the weighted sums of the features (see :func:`flat_e_weights`).

    S (C, P, F): Σ_n r_nc [upper triangle of x̃x̃ᵀ, x̃] per frame (x̃ the data centred at
    ``centre``), s0 (C,) Σ_n r_nc; ridge (D,). Writes log_w (C,), mu (C, P, D), cov (C, P, D, D)
    as :func:`tptorch.models.tp_gmm.m_step` (inactive components keep their old parameters).
    """
    C, P, F = S.shape
    D = centre.shape[1]
    T = D * (D + 1) // 2
    mc = np.empty(D)
    for c in range(C):
        if not active[c]:
            log_w[c] = -np.inf
            for p in range(P):
                for i in range(D):
                    mu[c, p, i] = mu_old[c, p, i]
                    for j in range(D):
                        cov[c, p, i, j] = cov_old[c, p, i, j]
            continue
        nk = s0[c] + _EPS10
        log_w[c] = math.log(nk / n_samples)
        wsum = s0[c] / nk
        for p in range(P):
            for i in range(D):
                mc[i] = (S[c, p, T + i] / nk) / wsum
                mu[c, p, i] = mc[i] + centre[p, i]
            t = 0
            for i in range(D):
                for j in range(i, D):
                    v = S[c, p, t] / nk - wsum * mc[i] * mc[j]
                    if i == j:
                        v += ridge[i]
                    cov[c, p, i, j] = v
                    cov[c, p, j, i] = v
                    t += 1
    return 0
