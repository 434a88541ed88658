"""Compiled (numba) kernels for EM of :mod:`tptorch.models.tp_gmm`, used where autograd is not.

Flat manifolds (R^n). One EM iteration is two products over the samples around a little work
per component. The log-density is a quadratic form: with per-sample features FT (G, N) — the
upper triangle of x̃x̃ᵀ, x̃ (the data centred at their mean) per frame, a row of ones
(:func:`flat_features`, cached for the data) — and per-component weights W (C, G) (−½Λ, Λ(μ −
centre) and the constant, from a Cholesky factor per component: :func:`flat_e_weights`), the
logits are W·FT (:func:`flat_logits`); the M-step's weighted sums are RT·FTᵀ with RT the
responsibilities (:func:`weighted_feature_sums`; the ones row gives N_k), then the moments
(:func:`flat_m_step`). Both products are register-blocked loops over samples (tiles of 3
components × 4 features): on EM's thin shapes they run near the core's FMA throughput, faster
than a BLAS call (MKL through torch, OpenBLAS through numpy) on this machine, and without a BLAS
thread pool. :func:`flat_e_step` does the whole E-step in one call: weights, logits, the
per-sample maximum, exp (a vectorisable one, :func:`_exp_nonpositive`: numba has no vector math
library here), the log-sum-exp and the responsibilities, component-major (sample index last),
as the M-step reads them. The formulas are those of the torch code of
:mod:`tptorch.models.tp_gmm`; the tests compare both paths entry by entry.

Curved manifolds (R^n × S^3 × R^m with one S^3 factor): :func:`tangent_logs` computes the log
maps of every (component, frame, sample) in one loop, :func:`tangent_log_density` whitens them
by the Cholesky factors and sums the frames, and :func:`weighted_moments` gives the Karcher step
and the scatter matrices of the M-step: no batched torch product over (K, P, N, D) tensors.

Same conditions as :mod:`tptorch._kernels` (float64 CPU tensors, no autograd,
``NUMERICS.compiled_kernels``).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ._kernels import _SMALL_SINE_SQ, AVAILABLE, _cholesky, _jit, numba  # noqa: F401
from .settings import NUMERICS

# Sums over samples in any order (vectorised; changes rounding only), as tptorch._kernels._dot.
_jit_sum = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"}) if AVAILABLE else _jit
# Products summed in the written order, each multiply–add fused (FMA; changes rounding only).
_jit_fma = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"}) if AVAILABLE else _jit

__all__ = ["AVAILABLE", "usable", "flat_features", "flat_e_weights", "flat_logits", "flat_responsibilities",
           "flat_e_step", "flat_m_step", "weighted_feature_sums", "tangent_logs", "tangent_log_density",
           "weighted_moments", "keep_blocks"]

_FLOAT64 = torch.float64


def usable(*tensors) -> bool:
    """:func:`tptorch._kernels.usable` (enabled, numba importable, float64 CPU tensors, no
    autograd needed), in fewer Python operations: EM asks twice per iteration."""
    if not (NUMERICS.compiled_kernels and AVAILABLE):
        return False
    for t in tensors:
        if t.dtype is not _FLOAT64 or not t.is_cpu:
            return False
    if torch.is_grad_enabled():
        for t in tensors:
            if t.requires_grad:
                return False
    return True


_LOG_2PI = math.log(2.0 * math.pi)
_EPS10 = 10.0 * np.finfo(np.float64).eps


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
def flat_e_weights(mu, cov, centre, log_w, active, with_weights, W):
    """Weights of the expanded quadratic form of :func:`tptorch.models.tp_gmm.component_log_prob`.

    mu (C, P, D) means, cov (C, P, D, D), centre (P, D) the data centre, log_w (C,), active (C,)
    bool; C = R·K flattened components. Writes W (C, G ≥ P·F + 1) with F = D(D+1)/2 + D: per
    frame the upper triangle of −½Λ (off-diagonal entries doubled, −Λ_ij) then Λ(μ − centre);
    in column P·F the constant Σ_p (−½ (μ−c)ᵀΛ(μ−c) − ½ log det Σ) − ½ P D log 2π (+ log_w when
    ``with_weights``; −inf for inactive components, whose other weights are 0), the weight of
    the features' row of ones (:func:`flat_features`); zeros after it. Returns the index of the
    first covariance that is not positive definite, or −1.
    """
    C, P, D = mu.shape
    G = W.shape[1]
    T = D * (D + 1) // 2
    F = T + D
    L = np.empty((D, D))
    Li = np.empty((D, D))
    prec = np.empty((D, D))
    mc = np.empty(D)
    pm = np.empty(D)
    for c in range(C):
        if not active[c]:
            for r in range(G):
                W[c, r] = 0.0
            W[c, P * F] = -np.inf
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
                    W[c, base + t] = prec[i, j] * (-0.5 if i == j else -1.0)
                    t += 1
            for i in range(D):
                W[c, base + T + i] = pm[i]
            total += -0.5 * quad - half_logdet
        total -= 0.5 * P * D * _LOG_2PI
        if with_weights:
            total += log_w[c]
        W[c, P * F] = total
        for r in range(P * F + 1, G):
            W[c, r] = 0.0
    return -1


@_jit
def _flat_moments(S, centre, ridge, n_samples, mu_old, cov_old, active, log_w, mu, cov):
    """M-step on R^n from the weighted sums of the features (see :func:`flat_e_weights`).

    S (C, ≥ P·F + 1): Σ_n r_nc [upper triangle of x̃x̃ᵀ, x̃] per frame (x̃ the data centred at
    ``centre``), then Σ_n r_nc (the features' row of ones); ridge (D,). Writes log_w (C,), mu (C, P, D), cov (C, P, D, D)
    as :func:`tptorch.models.tp_gmm.m_step` (inactive components keep their old parameters).
    """
    C = S.shape[0]
    P, D = centre.shape
    T = D * (D + 1) // 2
    F = T + D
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
        s0 = S[c, P * F]
        nk = s0 + _EPS10
        log_w[c] = math.log(nk / n_samples)
        wsum = s0 / nk
        for p in range(P):
            base = p * F
            for i in range(D):
                mc[i] = (S[c, base + T + i] / nk) / wsum
                mu[c, p, i] = mc[i] + centre[p, i]
            t = 0
            for i in range(D):
                for j in range(i, D):
                    v = S[c, base + t] / nk - wsum * mc[i] * mc[j]
                    if i == j:
                        v += ridge[i]
                    cov[c, p, i, j] = v
                    cov[c, p, j, i] = v
                    t += 1
    return 0


@_jit
def flat_m_step(RT, FT, centre, ridge, n_samples, mu_old, cov_old, active, log_w, mu, cov):
    """M-step on R^n from the responsibilities RT (C, N) (component-major) and the features FT
    (G, N) of :func:`flat_features`: the weighted sums S = RT FTᵀ
    (:func:`weighted_feature_sums`), then the moments, ridge and weights as
    :func:`tptorch.models.tp_gmm.m_step`; writes log_w (C,), mu (C, P, D), cov (C, P, D, D)."""
    S = np.empty((RT.shape[0], FT.shape[0]))
    weighted_feature_sums(RT, FT, S)
    return _flat_moments(S, centre, ridge, n_samples, mu_old, cov_old, active, log_w, mu, cov)


@_jit
def flat_features(x, centre, FT):
    """FT (G, N), G ≥ P·F + 1, for flat data x (N, P, D): per frame the upper triangle of x̃x̃ᵀ
    then x̃ (x̃ = x − centre, centre (P, D)), a row of ones, then rows of zeros (G a multiple of
    the products' tile; sample index last)."""
    N, P, D = x.shape
    G = FT.shape[0]
    T = D * (D + 1) // 2
    F = T + D
    for n in range(N):
        for p in range(P):
            base = p * F
            t = 0
            for i in range(D):
                a = x[n, p, i] - centre[p, i]
                FT[base + T + i, n] = a
                for j in range(i, D):
                    FT[base + t, n] = a * (x[n, p, j] - centre[p, j])
                    t += 1
        FT[P * F, n] = 1.0
        for r in range(P * F + 1, G):
            FT[r, n] = 0.0
    return 0


# The two products over samples (N × (P·F) by C, C = R·K) with the operands' sample index last,
# register-blocked (tiles of components × features, one loop over samples per tile): on the
# shapes of EM (C ~ 10–100, P·F ~ 10–100) they run near the FMA throughput of the core, where a
# BLAS call for these thin shapes reaches half of it. Blocks of _SAMPLE_BLOCK samples keep a
# tile's rows in cache for large N.
_SAMPLE_BLOCK = 4096


@_jit_fma
def _logit_tile_row(o, w0, w1, w2, w3, f0, f1, f2, f3):
    for n in range(o.shape[0]):
        o[n] += w0 * f0[n] + w1 * f1[n] + w2 * f2[n] + w3 * f3[n]
    return 0


@_jit_fma
def _logit_tile(o0, o1, o2, W, c, f, f0, f1, f2, f3):
    """o_i[n] += Σ_j W[c + i, f + j] f_j[n] for i < 3, j < 4."""
    w00, w01, w02, w03 = W[c, f], W[c, f + 1], W[c, f + 2], W[c, f + 3]
    w10, w11, w12, w13 = W[c + 1, f], W[c + 1, f + 1], W[c + 1, f + 2], W[c + 1, f + 3]
    w20, w21, w22, w23 = W[c + 2, f], W[c + 2, f + 1], W[c + 2, f + 2], W[c + 2, f + 3]
    for n in range(o0.shape[0]):
        x0, x1, x2, x3 = f0[n], f1[n], f2[n], f3[n]
        o0[n] += w00 * x0 + w01 * x1 + w02 * x2 + w03 * x3
        o1[n] += w10 * x0 + w11 * x1 + w12 * x2 + w13 * x3
        o2[n] += w20 * x0 + w21 * x1 + w22 * x2 + w23 * x3
    return 0


@_jit_fma
def _axpy_row_plain(o, w, f):
    for n in range(o.shape[0]):
        o[n] += w * f[n]
    return 0


@_jit
def flat_logits(W, FT, L):
    """L[c, n] = Σ_f W[c, f] FT[f, n] for W (C, G), FT (G, N) → L (C, N): with the weights of
    :func:`flat_e_weights` and the features of :func:`flat_features`, the log-densities (plus
    log-weights) of every sample under every component (−inf rows for inactive components)."""
    C, G = W.shape
    N = L.shape[1]
    for c in range(C):
        for n in range(N):
            L[c, n] = 0.0
    for n0 in range(0, N, _SAMPLE_BLOCK):
        n1 = min(N, n0 + _SAMPLE_BLOCK)
        c = 0
        while c < C:
            if c + 3 <= C:
                f = 0
                while f + 4 <= G:
                    _logit_tile(L[c, n0:n1], L[c + 1, n0:n1], L[c + 2, n0:n1], W, c, f,
                                FT[f, n0:n1], FT[f + 1, n0:n1], FT[f + 2, n0:n1], FT[f + 3, n0:n1])
                    f += 4
                for g in range(f, G):
                    for i in range(3):
                        _axpy_row_plain(L[c + i, n0:n1], W[c + i, g], FT[g, n0:n1])
                c += 3
            else:
                f = 0
                while f + 4 <= G:
                    _logit_tile_row(L[c, n0:n1], W[c, f], W[c, f + 1], W[c, f + 2], W[c, f + 3],
                                    FT[f, n0:n1], FT[f + 1, n0:n1], FT[f + 2, n0:n1], FT[f + 3, n0:n1])
                    f += 4
                for g in range(f, G):
                    _axpy_row_plain(L[c, n0:n1], W[c, g], FT[g, n0:n1])
                c += 1
    return 0


@_jit_sum
def _sums_tile(r0, r1, r2, f0, f1, f2, f3):
    """The 3 × 4 dot products of r_i and f_j (one pass over samples, 12 vector accumulators)."""
    a00 = a01 = a02 = a03 = a10 = a11 = a12 = a13 = a20 = a21 = a22 = a23 = 0.0
    for n in range(r0.shape[0]):
        x0, x1, x2, x3 = f0[n], f1[n], f2[n], f3[n]
        y = r0[n]
        a00 += y * x0
        a01 += y * x1
        a02 += y * x2
        a03 += y * x3
        y = r1[n]
        a10 += y * x0
        a11 += y * x1
        a12 += y * x2
        a13 += y * x3
        y = r2[n]
        a20 += y * x0
        a21 += y * x1
        a22 += y * x2
        a23 += y * x3
    return a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23


@_jit_sum
def weighted_feature_sums(RT, FT, S):
    """S[c, f] = Σ_n RT[c, n] FT[f, n] for RT (C, N), FT (G, N) → S (C, G)."""
    C, N = RT.shape
    G = FT.shape[0]
    for c in range(C):
        for g in range(G):
            S[c, g] = 0.0
    for n0 in range(0, N, _SAMPLE_BLOCK):
        n1 = min(N, n0 + _SAMPLE_BLOCK)
        c = 0
        while c + 3 <= C:
            r0, r1, r2 = RT[c, n0:n1], RT[c + 1, n0:n1], RT[c + 2, n0:n1]
            f = 0
            while f + 4 <= G:
                o = _sums_tile(r0, r1, r2, FT[f, n0:n1], FT[f + 1, n0:n1], FT[f + 2, n0:n1], FT[f + 3, n0:n1])
                for i in range(3):
                    for j in range(4):
                        S[c + i, f + j] += o[4 * i + j]
                f += 4
            for g in range(f, G):
                fg = FT[g, n0:n1]
                S[c, g] += _dot_row(r0, fg)
                S[c + 1, g] += _dot_row(r1, fg)
                S[c + 2, g] += _dot_row(r2, fg)
            c += 3
        for cc in range(c, C):
            rc = RT[cc, n0:n1]
            for g in range(G):
                S[cc, g] += _dot_row(rc, FT[g, n0:n1])
    return 0


# exp on (−∞, 0] for the responsibilities, vectorisable (no library call; numba has no vector
# math library here): Cephes' exp.c (Cody–Waite reduction to |r| ≤ ½ log 2, a Padé form, within
# ~1 ulp of math.exp), 2^k by the exponent bits. Below −708 (where exp leaves the normal
# range) it gives 0; NaN stays NaN.
_LOG2E = 1.4426950408889634073599
_EXP_C1 = 6.93145751953125e-1
_EXP_C2 = 1.42860682030941723212e-6
_EXP_P0, _EXP_P1, _EXP_P2 = 1.26177193074810590878e-4, 3.02994407707441961300e-2, 9.99999999999999999910e-1
_EXP_Q0, _EXP_Q1, _EXP_Q2, _EXP_Q3 = (3.00198505138664455042e-6, 2.52448340349684104192e-3,
                                      2.27265548208155028766e-1, 2.00000000000000000009e0)
_EXP_MIN = -708.0

if AVAILABLE:
    from llvmlite import ir as _ir
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _float_from_bits(typingctx, bits):
        """The float64 whose IEEE bits are the int64 ``bits`` (a bit cast)."""
        sig = _types.float64(_types.int64)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _ir.DoubleType())

        return sig, codegen
else:  # pragma: no cover - without numba the kernels are not used
    def _float_from_bits(bits):
        return float(np.array(bits, dtype=np.int64).view(np.float64))


@_jit
def _exp_nonpositive(d):
    """exp(d) for d ≤ 0 (0 below −708), without a library call (see the constants above)."""
    low = d < _EXP_MIN
    x = _EXP_MIN if low else d
    k = math.floor(_LOG2E * x + 0.5)
    x = x - k * _EXP_C1
    x = x - k * _EXP_C2
    xx = x * x
    px = x * ((_EXP_P0 * xx + _EXP_P1) * xx + _EXP_P2)
    e = px / ((((_EXP_Q0 * xx + _EXP_Q1) * xx + _EXP_Q2) * xx + _EXP_Q3) - px)
    e = 1.0 + 2.0 * e
    scale = _float_from_bits((np.int64(k) + 1023) << 52)
    return 0.0 if low else e * scale


@_jit
def _shifted_max_init_row(l, c, top):
    for n in range(l.shape[0]):
        top[n] = l[n] + c
    return 0


@_jit
def _shifted_max_row(l, c, top):
    for n in range(l.shape[0]):
        v = l[n] + c
        t = top[n]
        top[n] = v if v > t else t
    return 0


@_jit
def _exp_row(l, c, top, total):
    """l[n] = exp(l[n] + c − top[n]); total[n] += l[n]."""
    for n in range(l.shape[0]):
        p = _exp_nonpositive(l[n] + c - top[n])
        l[n] = p
        total[n] += p
    return 0


@_jit
def _normalise_row(l, inv_total, threshold):
    """l[n] = l[n] · inv_total[n], 0 where that is ≤ threshold."""
    for n in range(l.shape[0]):
        v = l[n] * inv_total[n]
        l[n] = v if v > threshold else 0.0
    return 0


@_jit
def flat_responsibilities(L, K, threshold, loglik):
    """The E-step from the logits L (R·K, N) (log-densities plus log-weights, sample index last):
    per batch entry r (rows r·K … r·K+K−1) the per-sample maximum top, p = exp(logit − top),
    total = Σ_k p, loglik[r, n] = top + log total and the responsibilities p / total, 0 where
    ≤ ``threshold`` (exp(NUMERICS.log_zero)), as ``tptorch.models.tp_gmm._compiled_e_step``.
    Writes the responsibilities into L (in place: component-major, the M-step's operand; p
    times 1/total, within an ulp of the torch path's quotient).
    Returns the first r whose log-likelihood is not finite for some sample (a sample impossible
    under every component, or NaN), else −1; L is then incomplete."""
    C, N = L.shape
    R = C // K
    top = np.empty(N)
    total = np.empty(N)
    for r in range(R):
        c0 = r * K
        _shifted_max_init_row(L[c0], 0.0, top)
        for c in range(c0 + 1, c0 + K):
            _shifted_max_row(L[c], 0.0, top)
        for n in range(N):
            total[n] = 0.0
        for c in range(c0, c0 + K):
            _exp_row(L[c], 0.0, top, total)
        s = 0.0
        for n in range(N):
            v = top[n] + math.log(total[n])
            loglik[r, n] = v
            s += v
        if not (abs(s) < np.inf):
            return r
        for n in range(N):
            total[n] = 1.0 / total[n]
        for c in range(c0, c0 + K):
            _normalise_row(L[c], total, threshold)
    return -1


@_jit
def flat_e_step(mu, cov, centre, log_w, active, FT, K, threshold, L, loglik):
    """The E-step on R^n in one call: :func:`flat_e_weights` (with the log-weights),
    :func:`flat_logits`, then :func:`flat_responsibilities` into L (R·K, N) and loglik (R, N).
    Returns (the first covariance that is not positive definite, the first batch entry with an
    impossible sample), each −1 if none (then L and loglik are complete)."""
    W = np.empty((mu.shape[0], FT.shape[0]))
    bad = flat_e_weights(mu, cov, centre, log_w, active, True, W)
    if bad >= 0:
        return bad, -1
    flat_logits(W, FT, L)
    return -1, flat_responsibilities(L, K, threshold, loglik)


# --------------------------------------------------------------------------------------------
# Curved manifolds: R^n × S^3 × R^m with one S^3 factor (the layout of tptorch._kernels.log)
# --------------------------------------------------------------------------------------------


# atan on [0, 1] by Cephes' rational approximation (atan.c, relative error ~2e-16): no library call,
# so the loops below vectorise (a call to atan2 costs more than the rest of a log map).
_PIO2 = math.pi / 2
_PIO4 = math.pi / 4
_MOREBITS = 6.123233995736765886130e-17
_P0, _P1, _P2, _P3, _P4 = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
                           -1.228866684490136173410e2, -6.485021904942025371773e1)
_Q0, _Q1, _Q2, _Q3, _Q4 = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
                           4.853903996359136964868e2, 1.945506571482613964425e2)


@_jit
def _atan2_nonnegative(n, w):
    """atan2(n, w) for n, w ≥ 0, not both 0 (within a few ulps of math.atan2)."""
    swap = n > w
    hi = n if swap else w
    lo = w if swap else n
    r = lo / hi
    big = r > 0.66
    x = (r - 1.0) / (r + 1.0) if big else r
    z = x * x
    p = (((_P0 * z + _P1) * z + _P2) * z + _P3) * z + _P4
    q = ((((z + _Q0) * z + _Q1) * z + _Q2) * z + _Q3) * z + _Q4
    t = x + x * (z * p / q)
    t = (_PIO4 + (t + 0.5 * _MOREBITS)) if big else t
    return (_PIO2 - t + _MOREBITS) if swap else t


@_jit
def _quaternion_log_row(yw, yx, yy, yz, bw, bx, by, bz, ox, oy, oz):
    """(ox, oy, oz)[n] = Log(y_n ⊗ b) on the hemisphere w ≥ 0 for quaternions y_n (rows yw..yz)
    and b = μ⁻¹ (one loop over samples on separate rows: vectorised)."""
    for n in range(yw.shape[0]):
        aw, ax, ay, az = yw[n], yx[n], yy[n], yz[n]
        w = aw * bw - ax * bx - ay * by - az * bz
        qx = aw * bx + ax * bw + ay * bz - az * by
        qy = aw * by - ax * bz + ay * bw + az * bx
        qz = aw * bz + ax * by - ay * bx + az * bw
        sgn = -1.0 if w < 0.0 else 1.0
        w = sgn * w
        sq = qx * qx + qy * qy + qz * qz
        nn = math.sqrt(sq)
        # Near the identity: 2 atan2(|v|, w) / |v| by its Taylor series in t = |v|²/w².
        iw = 1.0 / w
        t = sq * iw * iw
        small = 2.0 * iw * (1.0 - t / 3.0 + t * t / 5.0)
        # Else 2 atan2(|v|, w) / |v| with atan2 as _atan2_nonnegative, its divisions merged.
        swap = nn > w
        hi = nn if swap else w
        lo = w if swap else nn
        big = lo > 0.66 * hi
        x = (lo - hi) / (lo + hi) if big else lo / hi
        z = x * x
        pp = (((_P0 * z + _P1) * z + _P2) * z + _P3) * z + _P4
        qq = ((((z + _Q0) * z + _Q1) * z + _Q2) * z + _Q3) * z + _Q4
        base = (_PIO4 + 0.5 * _MOREBITS) if big else 0.0
        # angle = base + s (s = x (1 + z pp / qq)), or π/2 + MOREBITS − (base + s) when swapped
        A = (_PIO2 + _MOREBITS - base) if swap else base
        B = -1.0 if swap else 1.0
        large = 2.0 * (A * qq + B * x * (qq + z * pp)) / (qq * nn)
        f = sgn * (small if sq < _SMALL_SINE_SQ else large)
        ox[n] = f * qx
        oy[n] = f * qy
        oz[n] = f * qz
    return 0


@_jit
def _difference_row(y, m, out):
    for n in range(y.shape[0]):
        out[n] = y[n] - m
    return 0


@_jit
def tangent_logs(xt, mu, active, qa, qt, flat_a, flat_t, v):
    """v[c, p, :, n] = log(mu[c, p], x[n, p]) for the data transposed xt (P, A, N) and means
    mu (C, P, A) → v (C, P, D, N) (sample index last, for the vectorised sums below); zeros for
    inactive components. The formulas of :func:`tptorch._kernels.manifold_log` (differences on
    flat factors, Log(x ⊗ μ⁻¹) on the hemisphere w ≥ 0, the same Taylor branch near the identity),
    with atan2 by :func:`_atan2_nonnegative` (equal to rounding)."""
    P, A, N = xt.shape
    C = mu.shape[0]
    D = v.shape[2]
    nf = flat_t.shape[0]
    for c in range(C):
        if not active[c]:
            for p in range(P):
                for d in range(D):
                    for n in range(N):
                        v[c, p, d, n] = 0.0
            continue
        for p in range(P):
            m = mu[c, p]
            o = v[c, p]
            y = xt[p]
            for k in range(nf):
                _difference_row(y[flat_a[k]], m[flat_a[k]], o[flat_t[k]])
            _quaternion_log_row(y[qa], y[qa + 1], y[qa + 2], y[qa + 3], m[qa], -m[qa + 1], -m[qa + 2], -m[qa + 3],
                                o[qt], o[qt + 1], o[qt + 2])
    return 0


# One loop over samples per call, on separate rows: LLVM vectorises these (written inline in the
# loops over components it does not, for fear of aliasing).
@_jit
def _scale_row(a, x, out):
    for n in range(x.shape[0]):
        out[n] = a * x[n]
    return 0


@_jit_sum
def _axpy_row(a, x, out):
    for n in range(x.shape[0]):
        out[n] += a * x[n]
    return 0


@_jit_sum
def _square_add_row(z, acc):
    for n in range(z.shape[0]):
        acc[n] += z[n] * z[n]
    return 0


@_jit_sum
def _product_row(w, u, out):
    """out = w * u elementwise; returns Σ out."""
    s = 0.0
    for n in range(w.shape[0]):
        a = w[n] * u[n]
        out[n] = a
        s += a
    return s


@_jit_sum
def _dot_row(a, b):
    s = 0.0
    for n in range(a.shape[0]):
        s += a[n] * b[n]
    return s


@_jit_sum
def tangent_log_density(v, cov, log_w, active, with_weights, logp):
    """log Π_p N(v[c, p, :, n] | 0, Σ[c, p]) (+ log_w[c] when ``with_weights``) → logp (N, C),
    −inf for inactive components; v (C, P, D, N) tangent vectors at the means (sample index
    last), cov (C, P, D, D). Returns the index of the first covariance that is not positive
    definite, or −1."""
    C, P, D, N = v.shape
    L = np.empty((D, D))
    Li = np.empty((D, D))
    z = np.empty(N)
    acc = np.empty(N)
    for c in range(C):
        if not active[c]:
            for n in range(N):
                logp[n, c] = -np.inf
            continue
        const = -0.5 * P * D * _LOG_2PI
        for n in range(N):
            acc[n] = 0.0
        for p in range(P):
            if not _cholesky(cov[c, p], L, D):
                return c
            for i in range(D):
                const -= math.log(L[i, i])
            _lower_inverse(L, Li, D)
            u = v[c, p]
            for i in range(D):
                _scale_row(Li[i, 0], u[0], z)
                for j in range(1, i + 1):
                    _axpy_row(Li[i, j], u[j], z)
                _square_add_row(z, acc)
        if with_weights:
            const += log_w[c]
        for n in range(N):
            logp[n, c] = const - 0.5 * acc[n]
    return -1


@_jit_sum
def weighted_moments(w, v, first, second):
    """first[c, p] = Σ_n w[c, n] v[c, p, :, n], second[c, p] = Σ_n w[c, n] v[c, p, :, n] v[c, p, :, n]ᵀ
    for w (C, N), v (C, P, D, N)."""
    C, P, D, N = v.shape
    wv = np.empty(N)
    for c in range(C):
        wc = w[c]
        for p in range(P):
            u = v[c, p]
            for i in range(D):
                first[c, p, i] = _product_row(wc, u[i], wv)
                for j in range(i + 1):
                    t = _dot_row(wv, u[j])
                    second[c, p, i, j] = t
                    second[c, p, j, i] = t
    return 0


@_jit
def keep_blocks(keep, src, dst):
    """dst[c, p] = src[c, p] wherever keep[c, p] (in place; blocks (D, N))."""
    C, P = keep.shape
    for c in range(C):
        for p in range(P):
            if keep[c, p]:
                dst[c, p, :, :] = src[c, p, :, :]
    return 0
