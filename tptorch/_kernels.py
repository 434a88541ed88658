"""Compiled (numba) kernels for Gaussian products, frame transforms and HSMM recursions, used
where autograd is not.

Gaussian products on R^n × S^3 × R^m (:func:`newton_product`), frame rotations of covariances
or precisions (:func:`rotate_matrices`), log maps of S^3 and of products with it (:func:`manifold_log`,
the bulk of EM on poses and robot states) and the HSMM forward and Viterbi recursions
(:func:`hsmm_forward`, :func:`hsmm_viterbi`; see the section below).

:func:`tptorch.gaussian.product` solves the product's fixed-point equation by Newton's method.
In torch every step is a few dozen passes over batches of D × D matrices; for the tiny matrices
of poses (D = 6) and robot states (D = 7) those passes, not arithmetic, bound the throughput.
This module runs the *same* algorithm one batch entry at a time in compiled code, so each entry
stays in registers and cache: the same residuals (log maps), the same derivative (SO(3) Jacobians
of the log map and of the half-angle transport), the same trust region (rotation steps ≤ π/2) and
the same stopping rules (step below 0.1·√tol; give up after four steps that do not halve the best
step) and the same fallbacks (damped fixed-point iteration, Newton from every factor's mean with
damping, then on the logs continued across the cut locus; see :func:`newton_product`).
``tests/test_kernels.py`` and ``tests/test_product_convergence.py`` check it against the torch
implementation entry by entry. Products run on the calling thread unless
``TPTORCH_PARALLEL_PRODUCTS`` asks for threads (:func:`chunk_count`).

The kernels are used only where autograd is not needed (no input requires a gradient, or grad
mode is off) and for float64 CPU tensors (numba's numpy error model: a division by zero gives
inf/NaN as in torch, not an exception); products also need a manifold with exactly one S^3
factor (poses, robot states, S^3). Set ``tptorch.settings.NUMERICS.compiled_kernels = False`` to
use the torch path everywhere. Compiled code is cached on disk by numba (first use: seconds).
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a dependency; the torch path is the fallback if it cannot be imported
    import numba

    _jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    _jit_parallel = numba.njit(cache=True, nogil=True, error_model="numpy", parallel=True)
    # The product kernel's inner functions allocate nothing: compiled without numba's runtime
    # (NRT), they skip the atomic reference counts on every array argument of every call (most
    # of a Newton step's time otherwise).
    _jit_no_nrt = numba.njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
    _jit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only without numba
    numba = None
    AVAILABLE = False

    def _jit(f):
        return f

    _jit_parallel = _jit_no_nrt = _jit_inline = _jit


def chunk_count(n: int) -> int:
    """Blocks of a batch of ``n`` entries for the product kernel: one (the serial kernel, on the
    calling thread) unless the environment variable ``TPTORCH_PARALLEL_PRODUCTS`` asks for more
    than one thread and the batch has ≥ 512 entries; then four per thread (at most
    ``numba.get_num_threads()``), so that a few slow entries do not leave a thread idle. Serial
    by default: on a shared 2-core machine, merely starting numba's thread pool (its OpenMP
    workers spin) halved the serial kernel's throughput."""
    import os

    text = os.environ.get("TPTORCH_PARALLEL_PRODUCTS", "").strip()
    threads = int(text) if text.isdigit() else 1
    if n < 512 or threads <= 1:
        return 1
    return min(n, 4 * min(threads, numba.get_num_threads()))


def usable(*tensors) -> bool:
    """Whether the kernels may stand in for torch on these tensors: enabled
    (``NUMERICS.compiled_kernels``), numba importable, float64 CPU tensors, and no autograd needed."""
    import torch

    from .settings import NUMERICS

    if not (NUMERICS.compiled_kernels and AVAILABLE):
        return False
    if any(t.dtype != torch.float64 or t.device.type != "cpu" for t in tensors):
        return False
    return not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))


# Taylor thresholds, equal to tptorch.manifolds.quaternion's.
_SMALL_ANGLE_SQ = 1e-4
_SMALL_SINE_SQ = 1e-6


@_jit_inline
def _quat_mul(aw, ax, ay, az, bw, bx, by, bz):
    """The Hamilton product a ⊗ b, as :func:`tptorch.manifolds.quaternion.quat_multiply` computes it."""
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@_jit_inline
def _relative_quat(aw, ax, ay, az, bw, bx, by, bz):
    """The quaternion a ⊗ b⁻¹ of unit quaternions a = (aw, ax, ay, az), b = (bw, bx, by, bz)."""
    return _quat_mul(aw, ax, ay, az, bw, -bx, -by, -bz)


@_jit_inline
def _log_factor(w, sq):
    """f with Log(q) = f · (x, y, z) for the quaternion q = (w, x, y, z), sq = x² + y² + z²
    (angle 2·atan2(|v|, w): up to π for w ≥ 0, up to 2π otherwise); a Taylor series where the
    vector part is tiny and w > 0."""
    if sq < _SMALL_SINE_SQ and w > 0.0:
        t = sq / (w * w)
        return 2.0 / w * (1.0 - t / 3.0 + t * t / 5.0)
    n = math.sqrt(sq)
    return 2.0 * math.atan2(n, w) / n


@_jit
def _relative_rotvec(m, a0, mu, b0, out):
    """out[0:3] = Log(mu ⊗ m⁻¹), world-frame rotation vector on the hemisphere w ≥ 0."""
    w, x, y, z = _relative_quat(mu[b0], mu[b0 + 1], mu[b0 + 2], mu[b0 + 3], m[a0], m[a0 + 1], m[a0 + 2], m[a0 + 3])
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    f = _log_factor(w, x * x + y * y + z * z)
    out[0] = f * x
    out[1] = f * y
    out[2] = f * z


@_jit_inline
def _rotvec_quat(v0, v1, v2):
    """Exp at the identity: rotation vector → unit quaternion (w, x, y, z)."""
    sq = v0 * v0 + v1 * v1 + v2 * v2
    if sq < _SMALL_ANGLE_SQ:
        w = 1.0 - sq / 8.0 + sq * sq / 384.0
        s = 0.5 - sq / 48.0 + sq * sq / 3840.0
    else:
        half = 0.5 * math.sqrt(sq)
        w = math.cos(half)
        s = math.sin(half) / (2.0 * half)
    return w, s * v0, s * v1, s * v2


@_jit_inline
def _log_transport(mq, p, muq, sign, out, R):
    """``out[0:3]`` = Log(μ ⊗ m_p⁻¹) for the quaternions ``muq (4,)`` and ``mq[p] (4,)``, a world-frame
    rotation vector, and ``R`` = the rotation matrix of Exp(out / 2) (the transport of a tangent
    vector along that log), both from the relative quaternion (one atan2 and two square roots
    instead of a further cos/sin pair). Returns (cos(θ/2), sin(θ/2)) of the normalised relative
    quaternion (θ = |out|), for :func:`_jacobians_from_half_angle`. ``sign`` 0: the hemisphere
    w ≥ 0 (θ ≤ π, the principal log); ±1: the relative quaternion times ``sign``, no hemisphere
    picked (the log continued across the cut locus, θ < 2π; see :func:`newton_product`)."""
    w, x, y, z = _relative_quat(muq[0], muq[1], muq[2], muq[3], mq[p, 0], mq[p, 1], mq[p, 2], mq[p, 3])
    if sign == 0.0:
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
    elif sign < 0.0:
        w, x, y, z = -w, -x, -y, -z
    sq = x * x + y * y + z * z
    f = _log_factor(w, sq)
    out[0] = f * x
    out[1] = f * y
    out[2] = f * z
    norm = math.sqrt(w * w + sq)
    c = w / norm  # cos(θ/2)
    # Exp(r/2) = (cos(θ/4), sin(θ/4) axis) with cos(θ/4) = sqrt((1 + cos(θ/2)) / 2) and
    # sin(θ/4) axis = v / (2 cos(θ/4) |q|) (sin(θ/2) = 2 sin(θ/4) cos(θ/4)).
    hw = math.sqrt(0.5 * (1.0 + c))
    k = 1.0 / (2.0 * hw * norm)
    hx, hy, hz = k * x, k * y, k * z
    R[0, 0] = 1.0 - 2.0 * (hy * hy + hz * hz)
    R[0, 1] = 2.0 * (hx * hy - hz * hw)
    R[0, 2] = 2.0 * (hx * hz + hy * hw)
    R[1, 0] = 2.0 * (hx * hy + hz * hw)
    R[1, 1] = 1.0 - 2.0 * (hx * hx + hz * hz)
    R[1, 2] = 2.0 * (hy * hz - hx * hw)
    R[2, 0] = 2.0 * (hx * hz - hy * hw)
    R[2, 1] = 2.0 * (hy * hz + hx * hw)
    R[2, 2] = 1.0 - 2.0 * (hx * hx + hy * hy)
    return c, math.sqrt(sq) / norm


@_jit_inline
def _jacobians_from_half_angle(r, cos_half, sin_half, Jinv, Jh):
    """Jinv = J_l(r)⁻¹ and Jh = J_l(r / 2), the SO(3) left Jacobians (Taylor-safe near 0), with
    cos θ and sin θ taken from the half angle's (1 + cos θ = 2 cos²(θ/2),
    sin θ = 2 sin(θ/2) cos(θ/2)): no trigonometric calls."""
    sq = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    if sq < _SMALL_ANGLE_SQ:
        c = 1.0 / 12.0 + sq / 720.0 + sq * sq / 30240.0
    else:
        th = math.sqrt(sq)
        # 1/θ² − (1 + cos θ) / (2 θ sin θ) = 1/θ² − cos(θ/2) / (2 θ sin(θ/2))
        c = 1.0 / sq - cos_half / (2.0 * th * sin_half)
    hq = 0.25 * sq  # |r / 2|²
    if hq < _SMALL_ANGLE_SQ:
        a = 0.5 - hq / 24.0 + hq * hq / 720.0
        b = 1.0 / 6.0 - hq / 120.0 + hq * hq / 5040.0
    else:
        th = math.sqrt(hq)
        a = (1.0 - cos_half) / hq
        b = (th - sin_half) / (hq * th)
    r0, r1, r2 = r[0], r[1], r[2]
    # hat(r) entries; [r]×² = r rᵀ − |r|² I.
    Jinv[0, 0] = 1.0 + c * (r0 * r0 - sq)
    Jinv[1, 1] = 1.0 + c * (r1 * r1 - sq)
    Jinv[2, 2] = 1.0 + c * (r2 * r2 - sq)
    Jinv[0, 1] = 0.5 * r2 + c * r0 * r1
    Jinv[1, 0] = -0.5 * r2 + c * r0 * r1
    Jinv[0, 2] = -0.5 * r1 + c * r0 * r2
    Jinv[2, 0] = 0.5 * r1 + c * r0 * r2
    Jinv[1, 2] = 0.5 * r0 + c * r1 * r2
    Jinv[2, 1] = -0.5 * r0 + c * r1 * r2
    # J_l(r/2) = I + a [r/2]× + b [r/2]×², with [r/2]×² = (r rᵀ − |r|² I) / 4.
    a2 = 0.5 * a
    b4 = 0.25 * b
    Jh[0, 0] = 1.0 + b4 * (r0 * r0 - sq)
    Jh[1, 1] = 1.0 + b4 * (r1 * r1 - sq)
    Jh[2, 2] = 1.0 + b4 * (r2 * r2 - sq)
    Jh[0, 1] = -a2 * r2 + b4 * r0 * r1
    Jh[1, 0] = a2 * r2 + b4 * r0 * r1
    Jh[0, 2] = a2 * r1 + b4 * r0 * r2
    Jh[2, 0] = -a2 * r1 + b4 * r0 * r2
    Jh[1, 2] = -a2 * r0 + b4 * r1 * r2
    Jh[2, 1] = a2 * r0 + b4 * r1 * r2


@_jit_no_nrt
def _solve(H, g, out, D):
    """out = H⁻¹ g by Gaussian elimination with partial pivoting (H and g are overwritten).
    Returns False if H is singular."""
    for k in range(D):
        p = k
        big = abs(H[k, k])
        for i in range(k + 1, D):
            if abs(H[i, k]) > big:
                big = abs(H[i, k])
                p = i
        if big == 0.0 or not math.isfinite(big):
            return False
        if p != k:
            for j in range(D):
                H[k, j], H[p, j] = H[p, j], H[k, j]
            g[k], g[p] = g[p], g[k]
        inv = 1.0 / H[k, k]
        for i in range(k + 1, D):
            f = H[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, D):
                    H[i, j] -= f * H[k, j]
                g[i] -= f * g[k]
    for i in range(D - 1, -1, -1):
        s = g[i]
        for j in range(i + 1, D):
            s -= H[i, j] * out[j]
        out[i] = s / H[i, i]
    return True


@_jit_inline
def _cholesky(A, T, n):
    """Lower Cholesky factor of the symmetric ``A[:n, :n]`` (its lower triangle is read) into
    ``T[:n, :n]``, zeros above the diagonal (``T`` may be ``A``); returns whether it is positive
    definite. A non-positive pivot gives NaN from there on (no exception)."""
    ok = True
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= T[j, k] * T[j, k]
        if not s > 0.0:
            ok = False
        d = math.sqrt(s) if s > 0.0 else math.nan
        T[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= T[i, k] * T[j, k]
            T[i, j] = s / d
            T[j, i] = 0.0
    return ok


@_jit_inline
def _flat_cholesky(F, nf, Pl, Lff):
    """Lower Cholesky factor of Σ_p Λ_p[f, f] (the flat block of every step's matrix: it does not
    depend on μ) into ``Lff``; returns False unless positive definite."""
    for i in range(nf):
        for j in range(nf):
            v = 0.0
            for p in range(F):
                v += Pl[p, 3 + i, 3 + j]
            Lff[i, j] = v
    return _cholesky(Lff, Lff, nf)


@_jit_inline
def _cholesky_solve(L, b, off, nf):
    """b[off:off + nf] ← (L Lᵀ)⁻¹ b[off:off + nf] in place."""
    for i in range(nf):
        s = b[off + i]
        for k in range(i):
            s -= L[i, k] * b[off + k]
        b[off + i] = s / L[i, i]
    for i in range(nf - 1, -1, -1):
        s = b[off + i]
        for k in range(i + 1, nf):
            s -= L[k, i] * b[off + k]
        b[off + i] = s / L[i, i]


@_jit_inline
def _flat_inverse(F, nf, Pl, L, b, Mff):
    """``Mff`` = (Σ_p Λ_p[f, f])⁻¹ by its Cholesky factor (in ``L``) solved for the unit vectors
    (``b`` scratch of length ≥ nf): every step's flat solves are then products with it, without
    the Cholesky solve's chain of divisions. Returns False unless positive definite."""
    if not _flat_cholesky(F, nf, Pl, L):
        return False
    for j in range(nf):
        for i in range(nf):
            b[i] = 1.0 if i == j else 0.0
        _cholesky_solve(L, b, 0, nf)
        for i in range(nf):
            Mff[i, j] = b[i]
    return True


@_jit_no_nrt
def _step(F, flat, mq, mf, Pl, Mff, muq, muf, signs, newton, r, w, R, Jinv, Jh, M3, H, G, step):
    """One step at μ = (``muq``, ``muf``) into ``step``, in the entry's permuted tangent order
    (S^3 rotation vector first, then the flat coordinates; ``flat`` the flat coordinates' indices,
    of which only the length is read, see :func:`_product_layout`; ``Pl (F, D, D)`` the precisions
    in that order, ``mq (F, 4)`` / ``mf (F, nf)`` the factors' quaternions and flat coordinates,
    ``Mff`` the inverse of the flat block Σ_p Λ_p[f, f] from :func:`_flat_inverse`).

    ``newton``: Newton's step for G(μ) = Σ_p T_p Λ_p r_p = 0, r_p = log(m_p, μ). T_p is the
    rotation by r_p / 2 and dr_p/dδ = J_l(r_p)⁻¹ (δ a world-frame perturbation μ → Exp(δ) μ); the
    derivative of T_p applied to w = Λ_p r_p adds −½ [T_p w]× J_l(r_p / 2) J_l(r_p)⁻¹; flat
    coordinates contribute identities. Its rotation part is limited to π/2 (a trust region).
    Otherwise the plain fixed-point step −H₀⁻¹ G(μ), H₀ = Σ_p T_p Λ_p T_pᵀ (no trust region: a
    first step beyond π/2 is what lets that iteration leave two far-apart factors' midpoint
    region). ``signs`` picks each factor's log (:func:`_log_transport`). The linear system is
    solved by its Schur complement on the rotation block (the flat block's inverse is fixed).
    Returns the step's largest entry, or inf when the system is singular or the step not
    finite. ``H`` holds the S^3 rows (3, D) and, from row 3, the flat rows' S^3 columns."""
    nf = len(flat)
    D = 3 + nf
    for i in range(D):
        G[i] = 0.0
        for j in range(D):
            H[i, j] = 0.0
    for p in range(F):
        cos_half, sin_half = _log_transport(mq, p, muq, signs[p], r, R)
        for k in range(nf):
            r[3 + k] = muf[k] - mf[p, k]
        for i in range(D):
            s = 0.0
            for j in range(D):
                s += Pl[p, i, j] * r[j]
            w[i] = s
        Rw0 = R[0, 0] * w[0] + R[0, 1] * w[1] + R[0, 2] * w[2]
        Rw1 = R[1, 0] * w[0] + R[1, 1] * w[1] + R[1, 2] * w[2]
        Rw2 = R[2, 0] * w[0] + R[2, 1] * w[1] + R[2, 2] * w[2]
        G[0] += Rw0
        G[1] += Rw1
        G[2] += Rw2
        for k in range(3, D):
            G[k] += w[k]
        # S^3 rows of the flat columns: R Λ_of (both kinds of step).
        for i in range(3):
            for j in range(3, D):
                H[i, j] += R[i, 0] * Pl[p, 0, j] + R[i, 1] * Pl[p, 1, j] + R[i, 2] * Pl[p, 2, j]
        for i in range(3):  # M3 = R Λ_oo
            for j in range(3):
                M3[i, j] = R[i, 0] * Pl[p, 0, j] + R[i, 1] * Pl[p, 1, j] + R[i, 2] * Pl[p, 2, j]
        if newton:
            _jacobians_from_half_angle(r, cos_half, sin_half, Jinv, Jh)
            for i in range(3):  # Jh ← J_l(r/2) J_l(r)⁻¹, row by row in place
                a0, a1, a2 = Jh[i, 0], Jh[i, 1], Jh[i, 2]
                for j in range(3):
                    Jh[i, j] = a0 * Jinv[0, j] + a1 * Jinv[1, j] + a2 * Jinv[2, j]
            # Flat rows of the S^3 columns: Λ_fo J⁻¹.
            for i in range(3, D):
                a0, a1, a2 = Pl[p, i, 0], Pl[p, i, 1], Pl[p, i, 2]
                for j in range(3):
                    H[i, j] += a0 * Jinv[0, j] + a1 * Jinv[1, j] + a2 * Jinv[2, j]
            # S^3 block: R Λ_oo J⁻¹ − ½ [R w]× J_l(r/2) J_l(r)⁻¹.
            for j in range(3):
                H[0, j] += (M3[0, 0] * Jinv[0, j] + M3[0, 1] * Jinv[1, j] + M3[0, 2] * Jinv[2, j]
                            - 0.5 * (-Rw2 * Jh[1, j] + Rw1 * Jh[2, j]))
                H[1, j] += (M3[1, 0] * Jinv[0, j] + M3[1, 1] * Jinv[1, j] + M3[1, 2] * Jinv[2, j]
                            - 0.5 * (Rw2 * Jh[0, j] - Rw0 * Jh[2, j]))
                H[2, j] += (M3[2, 0] * Jinv[0, j] + M3[2, 1] * Jinv[1, j] + M3[2, 2] * Jinv[2, j]
                            - 0.5 * (-Rw1 * Jh[0, j] + Rw0 * Jh[1, j]))
        else:
            # Flat rows of the S^3 columns: Λ_fo Rᵀ; S^3 block: R Λ_oo Rᵀ.
            for i in range(3, D):
                a0, a1, a2 = Pl[p, i, 0], Pl[p, i, 1], Pl[p, i, 2]
                for j in range(3):
                    H[i, j] += a0 * R[j, 0] + a1 * R[j, 1] + a2 * R[j, 2]
            for i in range(3):
                for j in range(3):
                    H[i, j] += M3[i, 0] * R[j, 0] + M3[i, 1] * R[j, 1] + M3[i, 2] * R[j, 2]
    # [H_oo H_of; H_fo H_ff] step = −G: with y = H_ff⁻¹ (−G_f) and X = H_ff⁻¹ H_fo,
    # (H_oo − H_of X) step_o = −G_o − H_of y and step_f = y − X step_o.
    for i in range(nf):
        s = 0.0
        for k in range(nf):
            s -= Mff[i, k] * G[3 + k]
        step[3 + i] = s
    for j in range(3):  # X's columns, in place of H_fo's
        for k in range(nf):
            r[3 + k] = H[3 + k, j]
        for i in range(nf):
            s = 0.0
            for k in range(nf):
                s += Mff[i, k] * r[3 + k]
            H[3 + i, j] = s
    for i in range(3):
        b = -G[i]
        for k in range(3, D):
            b -= H[i, k] * step[k]
        w[i] = b
        for j in range(3):
            s = H[i, j]
            for k in range(3, D):
                s -= H[i, k] * H[k, j]
            M3[i, j] = s
    c00 = M3[1, 1] * M3[2, 2] - M3[1, 2] * M3[2, 1]
    c01 = M3[1, 2] * M3[2, 0] - M3[1, 0] * M3[2, 2]
    c02 = M3[1, 0] * M3[2, 1] - M3[1, 1] * M3[2, 0]
    det = M3[0, 0] * c00 + M3[0, 1] * c01 + M3[0, 2] * c02
    if det == 0.0 or not math.isfinite(det):
        return math.inf
    inv = 1.0 / det
    step[0] = inv * (c00 * w[0] + (M3[0, 2] * M3[2, 1] - M3[0, 1] * M3[2, 2]) * w[1]
                     + (M3[0, 1] * M3[1, 2] - M3[0, 2] * M3[1, 1]) * w[2])
    step[1] = inv * (c01 * w[0] + (M3[0, 0] * M3[2, 2] - M3[0, 2] * M3[2, 0]) * w[1]
                     + (M3[0, 2] * M3[1, 0] - M3[0, 0] * M3[1, 2]) * w[2])
    step[2] = inv * (c02 * w[0] + (M3[0, 1] * M3[2, 0] - M3[0, 0] * M3[2, 1]) * w[1]
                     + (M3[0, 0] * M3[1, 1] - M3[0, 1] * M3[1, 0]) * w[2])
    for k in range(3, D):
        step[k] -= H[k, 0] * step[0] + H[k, 1] * step[1] + H[k, 2] * step[2]
    for i in range(D):
        if not math.isfinite(step[i]):
            return math.inf
    if newton:  # trust region: rotation steps at most π/2
        n = math.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2)
        if n > 0.5 * math.pi:
            s = (0.5 * math.pi) / n
            step[0] *= s
            step[1] *= s
            step[2] *= s
    size = 0.0
    for i in range(D):
        size = max(size, abs(step[i]))
    return size


@_jit_inline
def _exp_inplace(muq, muf, step, scale, nf):
    """μ ← exp(μ, scale · step): add on flat coordinates, Exp(step) ⊗ q on S^3."""
    for k in range(nf):
        muf[k] += scale * step[3 + k]
    aw, ax, ay, az = _rotvec_quat(scale * step[0], scale * step[1], scale * step[2])
    muq[0], muq[1], muq[2], muq[3] = _quat_mul(aw, ax, ay, az, muq[0], muq[1], muq[2], muq[3])


@_jit_no_nrt
def _newton_loop(F, flat, mq, mf, Pl, Mff, muq, muf, signs, r, w, R, Jinv, Jh, M3, H, G, step, threshold, tol,
                 damping, max_iter, steps, patience):
    """Newton's iteration on μ in place (``flat`` as in :func:`_step`). Undamped (``damping`` = 1):
    at most ``max_iter`` steps; converged (that step taken) once the step is below ``threshold``;
    gives up after four steps that do not halve the best step. Damped: steps scaled by
    ``damping``, at most ``steps``; converged (the full step taken) once it is below ``tol``; gives
    up when the step has not halved within ``patience`` steps. Returns whether it converged."""
    nf = len(flat)
    best = math.inf
    stalled = 0
    n_steps = max_iter if damping == 1.0 else steps
    for _ in range(n_steps):
        size = _step(F, flat, mq, mf, Pl, Mff, muq, muf, signs, True, r, w, R, Jinv, Jh, M3, H, G, step)
        if not math.isfinite(size):
            return False
        if size < (threshold if damping == 1.0 else tol):
            # Quadratic convergence: after a step s the error is O(s²); take it and stop.
            _exp_inplace(muq, muf, step, 1.0, nf)
            return True
        if size < 0.5 * best:
            best = size
            stalled = 0
        else:
            stalled += 1
            if stalled >= (4 if damping == 1.0 else patience):  # the step stopped shrinking
                return False
        _exp_inplace(muq, muf, step, damping, nf)
    return False


@_jit_inline
def _near_first(F, mq, cos_half_angle):
    """Whether every factor's orientation is within the angle 2·acos(``cos_half_angle``) of the
    first factor's (|⟨q_p, q_0⟩| ≥ ``cos_half_angle``)."""
    for p in range(1, F):
        dot = mq[p, 0] * mq[0, 0] + mq[p, 1] * mq[0, 1] + mq[p, 2] * mq[0, 2] + mq[p, 3] * mq[0, 3]
        if abs(dot) < cos_half_angle:
            return False
    return True


@_jit_inline
def _aligned_signs(F, mq, signs):
    """signs[p] = ±1: the sign that puts factor p's quaternion on the first factor's hemisphere."""
    for p in range(F):
        dot = mq[p, 0] * mq[0, 0] + mq[p, 1] * mq[0, 1] + mq[p, 2] * mq[0, 2] + mq[p, 3] * mq[0, 3]
        signs[p] = -1.0 if dot < 0.0 else 1.0


@_jit_inline
def _beyond(F, mq, muq, signs, r, R):
    """Whether some continued residual at μ has an angle beyond π (past that factor's cut locus)."""
    beyond = False
    for p in range(F):
        _log_transport(mq, p, muq, signs[p], r, R)
        if r[0] * r[0] + r[1] * r[1] + r[2] * r[2] > math.pi * math.pi:
            beyond = True
    return beyond


@_jit_inline
def _start(mq, mf, start, sign, muq, muf, nf):
    for i in range(4):
        muq[i] = sign * mq[start, i]
    for k in range(nf):
        muf[k] = mf[start, k]


@_jit_no_nrt
def _product_entry(F, flat, mq, mf, Pl, Mff, tol, max_iter, fixed_iterations, fallback_iterations, damping_levels,
                   r, w, R, Jinv, Jh, M3, H, G, step, muq, muf, tq, tf, trial_step, signs, start_cos):
    """One batch entry of :func:`newton_product` (its data loaded in the permuted order; ``flat`` as
    in :func:`_step`); leaves the mean in ``muq``, ``muf`` and the logs to use for the precision in
    ``signs``; returns its status."""
    nf = len(flat)
    D = 3 + nf
    threshold = 0.1 * math.sqrt(tol)
    for p in range(F):
        signs[p] = 0.0
    _start(mq, mf, 0, 1.0, muq, muf, nf)
    if not _flat_inverse(F, nf, Pl, H, r, Mff):
        return 3 if fixed_iterations >= 0 else 2
    if fixed_iterations >= 0:
        for _ in range(fixed_iterations):
            if not math.isfinite(_step(F, flat, mq, mf, Pl, Mff, muq, muf, signs, True, r, w, R, Jinv, Jh, M3, H, G,
                                       step)):
                return 3
            _exp_inplace(muq, muf, step, 1.0, nf)
        return 0
    # int64 variables, not the literals 0 and 4: numba types a literal argument as a type of its
    # own, which compiled _newton_loop a second time (as the calls below pass int64)
    no_steps, patience = np.int64(0), np.int64(4)
    if start_cos > -1.0 and _near_first(F, mq, start_cos):
        # Factors' orientations close: Newton from the tangent-space product at the first mean
        # (one plain fixed-point step: from the first mean itself, Newton's first step
        # overshoots; this saves about two steps). Where it fails, Newton from the first mean.
        if math.isfinite(_step(F, flat, mq, mf, Pl, Mff, muq, muf, signs, False, r, w, R, Jinv, Jh, M3, H, G, step)):
            _exp_inplace(muq, muf, step, 1.0, nf)
            if _newton_loop(F, flat, mq, mf, Pl, Mff, muq, muf, signs, r, w, R, Jinv, Jh, M3, H, G, step, threshold,
                            tol, 1.0, max_iter, no_steps, patience):
                return 0
        _start(mq, mf, 0, 1.0, muq, muf, nf)
    if _newton_loop(F, flat, mq, mf, Pl, Mff, muq, muf, signs, r, w, R, Jinv, Jh, M3, H, G, step, threshold, tol,
                    1.0, max_iter, no_steps, patience):
        return 0
    # Damped fixed-point iteration from the first factor's mean: linear, but it converges where
    # Newton's steps stop shrinking (factors far apart).
    _start(mq, mf, 0, 1.0, muq, muf, nf)
    size = _step(F, flat, mq, mf, Pl, Mff, muq, muf, signs, False, r, w, R, Jinv, Jh, M3, H, G, step)
    damping = 1.0
    best = size
    since = 0
    for _ in range(fallback_iterations):
        if not math.isfinite(size) or since >= max_iter:
            break  # singular, or the step has not halved in max_iter steps: no fixed point near
        if size < tol:
            _exp_inplace(muq, muf, step, 1.0, nf)
            return 1
        for i in range(4):
            tq[i] = muq[i]
        for k in range(nf):
            tf[k] = muf[k]
        _exp_inplace(tq, tf, step, damping, nf)
        new_size = _step(F, flat, mq, mf, Pl, Mff, tq, tf, signs, False, r, w, R, Jinv, Jh, M3, H, G, trial_step)
        since += 1
        if new_size < 0.5 * best:
            best = new_size
            since = 0
        if new_size < 2.0 * size:  # non-monotone: the plain iteration's steps may grow a little
            for i in range(4):
                muq[i] = tq[i]
            for k in range(nf):
                muf[k] = tf[k]
            for i in range(D):
                step[i] = trial_step[i]
            size = new_size
            damping = min(1.0, 2.0 * damping)
        else:
            damping *= 0.5
            if damping < 1e-6:
                break
    if fallback_iterations <= 0:
        _start(mq, mf, 0, 1.0, muq, muf, nf)
        return 2
    # Newton from every factor's mean, undamped and damped (each of damping_levels): first on the
    # principal equation (a damped run gives up when its step has not halved in max_iter steps),
    # then (4·max_iter) continued across the cut locus: the factors' quaternions keep the
    # signs that put them on the first factor's hemisphere and each residual is the log of the
    # signed relative quaternion (angle up to 2π), so it grows continuously past angle π instead
    # of jumping to the antipodal representative (the product mean of strongly correlated
    # factors may lie beyond a factor's cut locus, where the principal equation has no solution).
    for mode in range(2):
        if mode == 1:
            _aligned_signs(F, mq, signs)
        for k in range(damping_levels.shape[0]):
            for start in range(F):
                if mode == 0 and k == 0 and start == 0:
                    continue  # the first attempt above
                _start(mq, mf, start, 1.0 if mode == 0 else signs[start], muq, muf, nf)
                if _newton_loop(F, flat, mq, mf, Pl, Mff, muq, muf, signs, r, w, R, Jinv, Jh, M3, H, G, step,
                                threshold, tol, damping_levels[k], max_iter, fallback_iterations,
                                max_iter if mode == 0 else 4 * max_iter):
                    if mode == 0:
                        return 4
                    # A fixed point of the principal equation too when no residual passed angle π.
                    if _beyond(F, mq, muq, signs, r, R):
                        return 5
                    for p in range(F):
                        signs[p] = 0.0
                    return 4
    for p in range(F):
        signs[p] = 0.0
    _start(mq, mf, 0, 1.0, muq, muf, nf)  # nothing converged: the first factor's mean
    return 2


@_jit
def _product_entries(means, precisions, qa, perm, flat_a, tol, max_iter, fixed_iterations, fallback_iterations,
                     damping_levels, start_cos, lo, hi, mu_out, lam_out, tril_out, status_out):
    """Entries ``lo:hi`` of :func:`newton_product` (one thread's block; scratch arrays of its own)."""
    F = means.shape[0]
    nf = len(flat_a)
    D = 3 + nf
    r = np.empty(D)
    w = np.empty(D)
    G = np.empty(D)
    step = np.empty(D)
    trial_step = np.empty(D)
    H = np.empty((D, D))
    R = np.empty((3, 3))
    Jinv = np.empty((3, 3))
    Jh = np.empty((3, 3))
    M3 = np.empty((3, 3))
    muq = np.empty(4)
    tq = np.empty(4)
    muf = np.empty(max(nf, 1))
    tf = np.empty(max(nf, 1))
    signs = np.empty(F)
    mq = np.empty((F, 4))
    mf = np.empty((F, max(nf, 1)))
    Pl = np.empty((F, D, D))
    Lp = np.empty((D, D))
    Mff = np.empty((max(nf, 1), max(nf, 1)))
    _product_range(means, precisions, qa, perm, flat_a, tol, max_iter, fixed_iterations, fallback_iterations,
                   damping_levels, lo, hi, mu_out, lam_out, tril_out, status_out, r, w, G, step, trial_step, H, R,
                   Jinv, Jh, M3, muq, tq, muf, tf, signs, mq, mf, Pl, Lp, Mff, start_cos)


@_jit_no_nrt
def _product_range(means, precisions, qa, perm, flat_a, tol, max_iter, fixed_iterations, fallback_iterations,
                   damping_levels, lo, hi, mu_out, lam_out, tril_out, status_out, r, w, G, step, trial_step, H, R,
                   Jinv, Jh, M3, muq, tq, muf, tf, signs, mq, mf, Pl, Lp, Mff, start_cos):
    """The loop of :func:`_product_entries` over its entries (allocates nothing)."""
    F = means.shape[0]
    nf = len(flat_a)
    D = 3 + nf
    for e in range(lo, hi):
        for p in range(F):
            for i in range(4):
                mq[p, i] = means[p, e, qa + i]
            for k in range(nf):
                mf[p, k] = means[p, e, flat_a[k]]
            for i in range(D):
                for j in range(D):
                    Pl[p, i, j] = precisions[p, e, perm[i], perm[j]]
        status_out[e] = _product_entry(F, flat_a, mq, mf, Pl, Mff, tol, max_iter, fixed_iterations, fallback_iterations,
                                       damping_levels, r, w, R, Jinv, Jh, M3, H, G, step, muq, muf, tq, tf,
                                       trial_step, signs, start_cos)
        for i in range(4):
            mu_out[e, qa + i] = muq[i]
        for k in range(nf):
            mu_out[e, flat_a[k]] = muf[k]
        # Precision at the mean: Σ_p T_p Λ_p T_pᵀ (T_p rotates the S^3 rows and columns by R_p).
        for i in range(D):
            for j in range(D):
                Lp[i, j] = 0.0
        for p in range(F):
            _log_transport(mq, p, muq, signs[p], r, R)
            for i in range(3):
                for j in range(D):
                    M3_ij = R[i, 0] * Pl[p, 0, j] + R[i, 1] * Pl[p, 1, j] + R[i, 2] * Pl[p, 2, j]
                    H[i, j] = M3_ij  # rows of the S^3 block: R Λ[o, :]
            for i in range(3, D):
                for j in range(D):
                    H[i, j] = Pl[p, i, j]
            for i in range(D):  # columns: H[:, o] Rᵀ
                a0, a1, a2 = H[i, 0], H[i, 1], H[i, 2]
                for j in range(3):
                    Lp[i, j] += a0 * R[j, 0] + a1 * R[j, 1] + a2 * R[j, 2]
                for j in range(3, D):
                    Lp[i, j] += H[i, j]
        L = lam_out[e]
        for i in range(D):
            for j in range(D):
                L[perm[i], perm[j]] = Lp[i, j]
        # Its Cholesky factor, in the original order.
        _cholesky(L, tril_out[e], D)


@_jit_parallel
def _newton_product_threads(means, precisions, qa, perm, flat_a, tol, max_iter, fixed_iterations,
                            fallback_iterations, damping_levels, start_cos, chunks, mu_out, lam_out, tril_out,
                            status_out):
    """:func:`newton_product`'s compiled kernel, with ``perm`` and ``flat_a`` from
    :func:`_product_layout`: entries in ``chunks`` contiguous blocks on numba threads."""
    n = means.shape[1]
    chunks = min(n, max(chunks, 1))
    for c in numba.prange(chunks):
        _product_entries(means, precisions, qa, perm, flat_a, tol, max_iter, fixed_iterations, fallback_iterations,
                         damping_levels, start_cos, c * n // chunks, (c + 1) * n // chunks, mu_out, lam_out,
                         tril_out, status_out)


def _product_layout(qt, flat_a, flat_t):
    """(perm, flat_a) for the compiled product kernels: the tangent permutation (the S^3 factor's
    ``qt, qt + 1, qt + 2``, then ``flat_t``) and the flat coordinates' ambient indices, as tuples
    of ints (their lengths are then part of the kernel's type: every loop over the tangent
    coordinates has a bound known at compile time, which LLVM unrolls, and the permuted loads'
    indices are constants: 3.7 against 7.9 µs a product with arrays on benchmarks/gaussians.py's
    disagreeing frames; one compilation per number of flat coordinates); as int64 arrays without
    flat coordinates (an empty tuple cannot be indexed in compiled code)."""
    flat_a = [int(i) for i in flat_a]
    perm = [int(qt), int(qt) + 1, int(qt) + 2] + [int(i) for i in flat_t]
    if flat_a:
        return tuple(perm), tuple(flat_a)
    return np.asarray(perm, dtype=np.int64), np.asarray(flat_a, dtype=np.int64)


def newton_product(means, precisions, qa, qt, flat_a, flat_t, tol, max_iter, fixed_iterations,
                   fallback_iterations, damping_levels, start_cos, chunks, mu_out, lam_out, tril_out, status_out):
    """Product of F Gaussians for n batch entries.

    means (F, n, A), precisions (F, n, D, D) (float64); qa / qt: ambient / tangent offset of the
    S^3 factor; flat_a / flat_t (int64): ambient / tangent index of every flat coordinate
    (:func:`_product_layout` passes them on to the compiled kernel).
    ``fixed_iterations`` ≥ 0 runs exactly that many Newton steps on every entry; −1 iterates to
    ``tol`` (at most ``max_iter`` steps); an entry where Newton stalls restarts from the first
    factor's mean with the damped fixed-point iteration (at most ``fallback_iterations`` steps; a
    step is halved while the step at the new point would be more than twice as long, and doubled
    back after each success) until its step is below ``tol``, giving up when the step has not
    halved within ``max_iter`` tries. Where that fails too, Newton's iteration runs from every
    factor's mean with the steps scaled by each of ``damping_levels`` in turn (1 first:
    undamped), first on the principal equation, then on the residuals continued across the cut
    locus (see :func:`_product_entry`). Where every factor's orientation is within the angle
    2·acos(``start_cos``) of the first factor's (−1: never), Newton starts instead from the plain
    fixed-point step at the first factor's mean (the tangent-space product there), falling back
    to the first mean itself where that does not converge.

    Writes the product mean ``mu_out (n, A)``, its precision ``lam_out (n, D, D)`` =
    Σ_p T_p Λ_p T_pᵀ at that mean, the precision's lower Cholesky factor ``tril_out (n, D, D)``
    (NaN where the precision is not positive definite) and ``status_out (n,)``: 0 Newton
    converged, 1 the fallback converged, 2 nothing converged (the mean is the first factor's), 3
    the Newton system became singular with ``fixed_iterations``, 4 a later start or damping
    converged to a fixed point of the principal equation (every residual angle below π), 5
    it converged with some residual beyond π (the mean and the transports T_p of the precision
    are the continued ones). Each entry is copied into local arrays in a permuted tangent order
    (rotation first) so that the inner loops have fixed shapes. Entries run in ``chunks``
    contiguous blocks in parallel (numba threads). Returns the number of entries with status 2.
    """
    perm, flat = _product_layout(qt, flat_a, flat_t)
    _newton_product_threads(means, precisions, qa, perm, flat, tol, max_iter, fixed_iterations,
                            fallback_iterations, damping_levels, start_cos, chunks, mu_out, lam_out,
                            tril_out, status_out)
    return int(np.count_nonzero(status_out == 2))


def newton_product_serial(means, precisions, qa, qt, flat_a, flat_t, tol, max_iter, fixed_iterations,
                          fallback_iterations, damping_levels, start_cos, chunks, mu_out, lam_out, tril_out,
                          status_out):
    """:func:`newton_product` on the calling thread (small batches: no thread start-up). The
    compiled entry point is the threads' own block function (``lo``, ``hi`` int64 in both: one
    compilation; a wrapper around it would cost a further few seconds of compilation per layout,
    as numba optimises every function again with the code it calls linked in)."""
    perm, flat = _product_layout(qt, flat_a, flat_t)
    _product_entries(means, precisions, qa, perm, flat, tol, max_iter, fixed_iterations, fallback_iterations,
                     damping_levels, start_cos, 0, means.shape[1], mu_out, lam_out, tril_out, status_out)
    return int(np.count_nonzero(status_out == 2))


def rotate_matrices(P, p_index, R, r_index, starts, out):
    """out[e] = A P[p_index[e]] Aᵀ for every e, with A block-diagonal: R[r_index[e]] (3 × 3) on the
    3 × 3 blocks that begin at ``starts``, the identity elsewhere (a frame acting on a covariance
    or precision of positions and orientations; see :meth:`tptorch.frames.Frame.apply_gaussian`).

    P (m, D, D), p_index (n,), R (k, 3, 3), r_index (n,), starts (b,) (int64), out (n, D, D).
    The compiled kernel gets the blocks and, per coordinate, whether a block holds it as tuples
    (:func:`_rotation_layout`), so that every loop bound is known at compile time (one
    compilation per layout; 0.21 → 0.11 µs per 6 × 6 pose matrix).
    """
    block_starts, rotated = _rotation_layout(tuple(int(b) for b in starts), out.shape[-1])
    # contiguous indices (a broadcast one has stride 0): one compilation per layout, not per stride
    _rotate_matrices(P, np.ascontiguousarray(p_index), R, np.ascontiguousarray(r_index), block_starts, rotated, out)


def _rotation_layout(starts: tuple, D: int):
    """(starts, rotated) for :func:`_rotate_matrices`: the blocks' offsets and, per tangent
    coordinate, whether a block holds it, as tuples (no blocks: an empty int64 array, as an empty
    tuple cannot be indexed in compiled code)."""
    key = (starts, D)
    if key not in _ROTATION_LAYOUTS:
        rotated = tuple(any(b <= i < b + 3 for b in starts) for i in range(D))
        _ROTATION_LAYOUTS[key] = (starts if starts else np.zeros(0, dtype=np.int64)), rotated
    return _ROTATION_LAYOUTS[key]


_ROTATION_LAYOUTS: dict = {}


@_jit_inline
def _rotate_one(X, Q, starts, rotated, Y, O):
    """O = A X Aᵀ for one matrix ``X (D, D)``, A block-diagonal with ``Q (3, 3)`` on the blocks at
    ``starts`` (``Y (D, D)`` scratch; see :func:`rotate_matrices`)."""
    D = len(rotated)
    for i in range(D):
        if not rotated[i]:
            for j in range(D):
                Y[i, j] = X[i, j]
    for b in range(len(starts)):  # rows: Y = A X
        s = starts[b]
        for j in range(D):
            x0, x1, x2 = X[s, j], X[s + 1, j], X[s + 2, j]
            for i in range(3):
                Y[s + i, j] = Q[i, 0] * x0 + Q[i, 1] * x1 + Q[i, 2] * x2
    for j in range(D):
        if not rotated[j]:
            for i in range(D):
                O[i, j] = Y[i, j]
    for b in range(len(starts)):  # columns: O = Y Aᵀ
        s = starts[b]
        for i in range(D):
            y0, y1, y2 = Y[i, s], Y[i, s + 1], Y[i, s + 2]
            for j in range(3):
                O[i, s + j] = y0 * Q[j, 0] + y1 * Q[j, 1] + y2 * Q[j, 2]


@_jit
def _rotate_matrices(P, p_index, R, r_index, starts, rotated, out):
    """:func:`rotate_matrices`' compiled kernel."""
    D = len(rotated)
    Y = np.empty((D, D))
    for e in range(out.shape[0]):
        _rotate_one(P[p_index[e]], R[r_index[e]], starts, rotated, Y, out[e])


#: An empty index array: "entry e is row e" (no broadcasting on that side).
IDENTITY_INDEX = np.zeros(0, dtype=np.int64)


def frame_gaussians(position, t_index, rotation, q_index, x, x_index, P, p_index, starts, out_x, out_P):
    """Gaussians on poses or robot states (R^3 × S^3 × R^m, ambient ``(p, q, rest)``) mapped to
    the world by rigid frames, in one pass: for every entry e, with the frame's position
    ``t = position[t_index[e]]`` and quaternion ``a = rotation[q_index[e]]`` (R its matrix):
    ``out_x[e] = (R p + t, a ⊗ q, rest)`` of ``x[x_index[e]]`` and ``out_P[e] = A P[p_index[e]] Aᵀ``
    as :func:`rotate_matrices` (A = blockdiag(R, R, I) on the blocks at ``starts``). R and the
    quaternion product as :func:`tptorch.manifolds.quaternion.quat_to_matrix` and
    :func:`~tptorch.manifolds.quaternion.quat_multiply` compute them (the same operations in the
    same order). position (k, 3), rotation (l, 4), x (m, A), P (r, D, D), indices (n,) int64
    contiguous or empty (:data:`IDENTITY_INDEX`: entry e is row e), out_x (n, A), out_P (n, D, D)."""
    block_starts, rotated = _rotation_layout(tuple(starts.tolist()), out_P.shape[-1])
    _frame_gaussians(position, t_index, rotation, q_index, x, x_index, P, p_index, block_starts, rotated,
                     out_x, out_P)


@_jit
def _frame_gaussians(position, t_index, rotation, q_index, x, x_index, P, p_index, starts, rotated, out_x, out_P):
    """:func:`frame_gaussians`' compiled kernel."""
    D = len(rotated)
    A = out_x.shape[1]
    Y = np.empty((D, D))
    Q = np.empty((3, 3))
    it, iq, ix, ip = len(t_index) > 0, len(q_index) > 0, len(x_index) > 0, len(p_index) > 0  # indexed?
    for e in range(out_x.shape[0]):
        t = position[t_index[e] if it else e]
        a = rotation[q_index[e] if iq else e]
        r, i, j, k = a[0], a[1], a[2], a[3]
        two_s = 2.0 / (r * r + i * i + j * j + k * k)
        Q[0, 0] = 1 - two_s * (j * j + k * k)
        Q[0, 1] = two_s * (i * j - k * r)
        Q[0, 2] = two_s * (i * k + j * r)
        Q[1, 0] = two_s * (i * j + k * r)
        Q[1, 1] = 1 - two_s * (i * i + k * k)
        Q[1, 2] = two_s * (j * k - i * r)
        Q[2, 0] = two_s * (i * k - j * r)
        Q[2, 1] = two_s * (j * k + i * r)
        Q[2, 2] = 1 - two_s * (i * i + j * j)
        xe = x[x_index[e] if ix else e]
        o = out_x[e]
        for d in range(3):
            o[d] = Q[d, 0] * xe[0] + Q[d, 1] * xe[1] + Q[d, 2] * xe[2] + t[d]
        o[3], o[4], o[5], o[6] = _quat_mul(r, i, j, k, xe[3], xe[4], xe[5], xe[6])
        for d in range(7, A):
            o[d] = xe[d]
        _rotate_one(P[p_index[e] if ip else e], Q, starts, rotated, Y, out_P[e])


@_jit
def manifold_log(x, x_index, y, y_index, qa, qt, flat_a, flat_t, out):
    """out[e] = log(x[x_index[e]], y[y_index[e]]) on R^n × S^3 × R^m (one S^3 factor at ambient
    offset ``qa`` and tangent offset ``qt``; flat coordinates ``flat_a`` → ``flat_t``): differences
    on flat factors, Log(y ⊗ x⁻¹) (world rotation vector, hemisphere w ≥ 0) on S^3 — as
    :meth:`tptorch.manifolds.Product.log`. An empty index array means the identity (no
    broadcasting on that side). x (m, A), y (k, A), out (n, D)."""
    n = out.shape[0]
    nf = flat_t.shape[0]
    bx = x_index.shape[0] > 0
    by = y_index.shape[0] > 0
    for e in range(n):
        xe = x[x_index[e]] if bx else x[e]
        ye = y[y_index[e]] if by else y[e]
        o = out[e]
        for k in range(nf):
            o[flat_t[k]] = ye[flat_a[k]] - xe[flat_a[k]]
        _relative_rotvec(xe, qa, ye, qa, o[qt:qt + 3])


def log(layout, x, y):
    """:func:`manifold_log` on torch tensors ``x (..., A)``, ``y (..., A)`` that broadcast → ``(..., D)``.
    ``layout`` = (qa, qt, flat_a, flat_t, D)."""
    import torch

    from .manifolds.base import broadcast_shapes

    qa, qt, flat_a, flat_t, D = layout
    bx, by = x.shape[:-1], y.shape[:-1]
    batch = broadcast_shapes(bx, by) if bx != by else bx
    A = x.shape[-1]
    xs = x.reshape(-1, A).contiguous()
    ys = y.reshape(-1, A).contiguous()
    out = torch.empty(*batch, D, dtype=x.dtype)
    manifold_log(xs.numpy(), broadcast_index(bx, batch, xs.shape[0]), ys.numpy(), broadcast_index(by, batch, ys.shape[0]),
                 qa, qt, flat_a, flat_t, out.view(-1, D).numpy())
    return out


@_jit
def _gaussian_log_prob(mean, m_index, tril, t_index, x, x_index, qa, qt, flat_a, flat_t, const, out):
    """out[e] = log N(x_e; μ_e, Λ_e⁻¹) with Λ_e = L_e L_eᵀ (``tril`` the lower factors L):
    −½ |L_eᵀ log(μ_e, x_e)|² + log Π_i L_e[i, i] − ``const``, the log map as :func:`manifold_log`.
    Index arrays as there (empty: the identity)."""
    n = out.shape[0]
    D = tril.shape[1]
    nf = flat_t.shape[0]
    bm = m_index.shape[0] > 0
    bt = t_index.shape[0] > 0
    bx = x_index.shape[0] > 0
    v = np.empty(D)
    for e in range(n):
        me = mean[m_index[e] if bm else e]
        xe = x[x_index[e] if bx else e]
        b = t_index[e] if bt else e
        for k in range(nf):
            v[flat_t[k]] = xe[flat_a[k]] - me[flat_a[k]]
        _relative_rotvec(me, qa, xe, qa, v[qt:qt + 3])
        quad = 0.0
        diag = 1.0
        for j in range(D):
            s = 0.0
            for i in range(j, D):  # (Lᵀ v)_j; L is lower triangular
                s += tril[b, i, j] * v[i]
            quad += s * s
            diag *= tril[b, j, j]
        if 1e-300 < diag < 1e300:  # one logarithm of the product of the diagonal
            logdet = math.log(diag)
        else:  # it would under- or overflow (or a pivot is not positive): the sum of logarithms
            logdet = 0.0
            for j in range(D):
                logdet += math.log(tril[b, j, j])
        out[e] = -0.5 * quad + logdet - const


def broadcast_index(batch_of, batch, rows: int):
    """For the kernels' index arguments: the row (of ``rows`` rows, a flattened batch of shape
    ``batch_of``) that each entry of the flattened broadcast ``batch`` reads;
    :data:`IDENTITY_INDEX` where the shapes are the same."""
    if tuple(batch_of) == tuple(batch):
        return IDENTITY_INDEX
    # contiguous (a broadcast index has stride 0): one compilation, not one per stride
    return np.ascontiguousarray(np.broadcast_to(np.arange(rows).reshape(tuple(batch_of)), tuple(batch)).reshape(-1))


def gaussian_log_prob(layout, mean, tril, x):
    """:func:`_gaussian_log_prob` on torch tensors ``mean (..., A)``, ``tril (..., D, D)``,
    ``x (..., A)`` whose batch shapes broadcast → ``(...)``. ``layout`` = (qa, qt, flat_a, flat_t, D)."""
    import torch

    from .manifolds.base import broadcast_shapes

    qa, qt, flat_a, flat_t, D = layout
    bm, bt, bx = mean.shape[:-1], tril.shape[:-2], x.shape[:-1]
    batch = broadcast_shapes(bm, bt, bx)
    A = x.shape[-1]
    ms = mean.reshape(-1, A).contiguous()
    ts = tril.reshape(-1, D, D).contiguous()
    xs = x.reshape(-1, A).contiguous()
    out = torch.empty(batch, dtype=x.dtype)
    _gaussian_log_prob(ms.numpy(), broadcast_index(bm, batch, ms.shape[0]), ts.numpy(),
                       broadcast_index(bt, batch, ts.shape[0]), xs.numpy(), broadcast_index(bx, batch, xs.shape[0]),
                       qa, qt, flat_a, flat_t, 0.5 * D * math.log(2 * math.pi), out.view(-1).numpy())
    return out


# --------------------------------------------------------------------------------------------
# HSMM recursions (tptorch.models.hsmm)
# --------------------------------------------------------------------------------------------
#
# The explicit-duration forward recursion of tptorch.models.hsmm._explicit_duration_recursion,
# one sequence at a time, with the same floors (log 0 as the finite LOG_ZERO, logsumexp terms
# clamped at the log floor). The log-space sums are where the time goes: K·(D + K) exponentials
# per step. Two exact shortcuts remove almost all of them:
#
# - Transitions: enter_t(i) = log Σ_j exp(α_{t-1}(j)) a_ji. With m = max_j α_{t-1}(j) and
#   p_j = exp(α_{t-1}(j) − m) (K exponentials), enter_t(i) = m + log Σ_j p_j a_ji. Terms lost
#   to underflow are below e^-700 relative to m; whenever the sum is above 1e-250 they are
#   negligible (< 1e-50 relative) and the result is exact to rounding. Otherwise (state i
#   reachable only from states far below the best) that row is summed in log space as in torch.
# - Durations: per state, the window of segments that end at t, exp(window[d] − m_i), is kept in
#   probability space relative to a per-state offset m_i. Every window entry gains the same
#   emission each step, so m_i absorbs it and the entries stay as they are: one exponential per
#   state and step (the new segment start) and a dot product with p_i(d). When a new entry is
#   far above the offset the window is rescaled; when the dot product falls below 1e-250 (the
#   dominant segments left the window, or their durations are improbable) the step is summed in
#   log space and the offset is re-anchored at the window's maximum.
#
# The log-space window is kept as well (one add per entry and step, as in torch), so the
# fallbacks and the maximisation (Viterbi, no exponentials) are exact.

_SUM_FLOOR = 1e-250  # below this, a probability-space sum falls back to log space
_FLUSH = 1e-300  # probability-space entries below this are set to 0 (no subnormals)
_RESCALE = 30.0  # a new window entry this far (log) above the offset rescales the window


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"}) if AVAILABLE else _jit
def _dot(p, y, n):
    """Σ_q p[q] y[q] for q < n, summed in any order (vectorised; changes rounding only)."""
    s = 0.0
    for q in range(n):
        s += p[q] * y[q]
    return s


# exp by Cephes' rational approximation (exp.c; within a few ulps of libm) in a loop without
# library calls, so it vectorises: the log-space fallbacks of the forward recursion below take a
# short row of exponentials at a time, and with libm's scalar calls they were most of its time.
_EXP_LOG2E = 1.4426950408889634
_EXP_C1 = 6.93145751953125e-1
_EXP_C2 = 1.42860682030941723212e-6
_EXP_P0, _EXP_P1, _EXP_P2 = 1.26177193074810590878e-4, 3.02994407707441961300e-2, 9.99999999999999999910e-1
_EXP_Q0, _EXP_Q1, _EXP_Q2, _EXP_Q3 = (3.00198505138664455042e-6, 2.52448340349684104192e-3,
                                      2.27265548208155028766e-1, 2.00000000000000000009e0)


@_jit
def _exp_rows(x, out, n, floor, bits):
    """out[k] = exp(x[k]) if x[k] ≥ floor else exp(floor), for k < n and x ≤ 700, floor ≥ −1000
    (the scale 2^m stays a normal number). ``bits`` int64 scratch of length ≥ n."""
    for k in range(n):
        v = x[k] if x[k] >= floor else floor
        m = math.floor(_EXP_LOG2E * v + 0.5)
        r = v - m * _EXP_C1
        r = r - m * _EXP_C2
        rr = r * r
        pr = r * ((_EXP_P0 * rr + _EXP_P1) * rr + _EXP_P2)
        r = pr / ((((_EXP_Q0 * rr + _EXP_Q1) * rr + _EXP_Q2) * rr + _EXP_Q3) - pr)
        out[k] = 1.0 + 2.0 * r
        bits[k] = (np.int64(m) + 1023) << 52
    scale = bits.view(np.float64)
    for k in range(n):
        out[k] = out[k] * scale[k]


@_jit
def _lse_clamped_rows(x, n, floor, work, bits, n_floored):
    """torch's hsmm._logsumexp of x[:n] and ``n_floored`` more entries far below the others
    (≤ max + floor; e.g. log 0 floored), max + log Σ exp(max(x − max, floor)), with the
    exponentials of :func:`_exp_rows` (``work`` and ``bits`` scratch of length ≥ n + 1)."""
    shift = x[0]
    for k in range(1, n):
        if x[k] > shift:
            shift = x[k]
    if shift < -1e20:  # |shift| so large that adding log(total) ∈ [0, log n] leaves it unchanged
        return shift
    for k in range(n):
        work[k] = x[k] - shift
    work[n] = floor
    _exp_rows(work, work, n + 1, floor, bits)
    total = 0.0
    for k in range(n):
        total += work[k]
    if n_floored:
        total += n_floored * work[n]
    return shift + math.log(total)


@_jit
def hsmm_forward(emission, log_duration, duration, log_initial, log_transition, transition,
                 log_zero, floor, alpha_out):
    """Forward variable α (B, T, K) of tptorch.models.hsmm (summing recursion), floors kept.

    emission (B, T, K) floored log-emissions; log_duration (K, D) floored log p_i(d) and
    duration (K, D) = p_i(d) (0 where below e^floor); log_initial (K,), log_transition (K, K)
    floored; transition (K, K) = a_ij (0 where below e^floor). D ≤ T already.
    """
    B, T, K = emission.shape
    D = log_duration.shape[1]
    # Per state, a ring of the D segments that end at t, slot (t - d + 1) mod D for duration d:
    # L[i, q] = their log-probability (entering at the start, emissions since) minus offset[i],
    # P[i, q] = exp(L[i, q]).
    L = np.empty((K, D))
    P = np.empty((K, D))
    offset = np.empty(K)
    # Y[i, j] = p_i(((D - 1 - j) mod D) + 1): the durations of slots q are Y[i, q + D - 1 - h]
    # with h the newest slot, one contiguous dot product.
    Y = np.empty((K, 2 * D - 1))
    LY = np.empty((K, 2 * D - 1))
    for i in range(K):
        for j in range(2 * D - 1):
            Y[i, j] = duration[i, (D - 1 - j) % D]
            LY[i, j] = log_duration[i, (D - 1 - j) % D]
    enter = np.empty(K)
    prob = np.empty(K)
    scratch = np.empty(max(K, D))
    work = np.empty(max(K, D) + 1)
    bits = np.empty(max(K, D) + 1, dtype=np.int64)
    into = np.ascontiguousarray(transition.T)  # into[i, j] = a_ji: contiguous rows for the dot products
    # pred[i, :n_pred[i]]: the states j with a_ji possible (log a_ji above the floored log 0)
    pred = np.empty((K, K), dtype=np.int64)
    n_pred = np.zeros(K, dtype=np.int64)
    for i in range(K):
        for j in range(K):
            if log_transition[j, i] > log_zero:
                pred[i, n_pred[i]] = j
                n_pred[i] += 1
    for b in range(B):
        for i in range(K):
            offset[i] = 0.0
            for q in range(D):
                L[i, q] = log_zero
                P[i, q] = 0.0
        for t in range(T):
            if t == 0:
                for i in range(K):
                    enter[i] = log_initial[i]
            else:
                prev = alpha_out[b, t - 1]
                m = prev[0]
                for j in range(1, K):
                    if prev[j] > m:
                        m = prev[j]
                for j in range(K):
                    work[j] = prev[j] - m
                _exp_rows(work, prob, K, floor, bits)
                for j in range(K):
                    prob[j] = prob[j] if work[j] > floor else 0.0
                for i in range(K):
                    s = _dot(prob, into[i], K)
                    if s > _SUM_FLOOR:
                        enter[i] = m + math.log(s)
                    else:
                        # Log space over the possible predecessors; each impossible one
                        # (a_ji = 0, floored log) adds exactly what the floor gives.
                        n = n_pred[i]
                        if n == 0:
                            for j in range(K):
                                scratch[j] = prev[j] + log_transition[j, i]
                            enter[i] = _lse_clamped_rows(scratch, K, floor, work, bits, 0)
                        else:
                            for q in range(n):
                                j = pred[i, q]
                                scratch[q] = prev[j] + log_transition[j, i]
                            enter[i] = _lse_clamped_rows(scratch, n, floor, work, bits, K - n)
            h = t % D
            shift = D - 1 - h
            for i in range(K):
                e = emission[b, t, i]
                l = L[i]
                p = P[i]
                first = enter[i] + e
                offset[i] += e  # every segment in the window gains e; the offset carries it
                v = first - offset[i]
                if v > _RESCALE:  # the new segment start dominates: rescale to it
                    f = math.exp(-v) if -v > floor else 0.0
                    for q in range(D):
                        l[q] -= v
                        x = p[q] * f
                        p[q] = x if x >= _FLUSH else 0.0
                    offset[i] = first
                    v = 0.0
                l[h] = v
                p[h] = math.exp(v) if v > floor else 0.0
                s = _dot(p, Y[i, shift:shift + D], D)
                if s > _SUM_FLOOR:
                    a = offset[i] + math.log(s)
                else:
                    ly = LY[i]
                    o = offset[i]
                    for q in range(D):
                        scratch[q] = (l[q] + o) + ly[q + shift]
                    a = _lse_clamped_rows(scratch, D, floor, work, bits, 0)
                    # Re-anchor the offset at the window's largest entry (if it holds a real one).
                    top = l[0]
                    for q in range(1, D):
                        if l[q] > top:
                            top = l[q]
                    if top + o > 0.5 * log_zero:
                        offset[i] = o + top
                        for q in range(D):
                            l[q] -= top
                            p[q] = math.exp(l[q]) if l[q] > floor else 0.0
                alpha_out[b, t, i] = a if a > log_zero else log_zero
    return 0


@_jit
def unfloor_inplace(a, threshold):
    """a[...] = −inf wherever a ≤ threshold (tptorch.models.hsmm._unfloor, in place)."""
    flat = a.reshape(-1)
    for e in range(flat.shape[0]):
        if flat[e] <= threshold:
            flat[e] = -np.inf
    return 0


@_jit
def hsmm_viterbi(emission, log_duration, log_initial, log_transition, log_zero, final_state,
                 delta_out, states_out):
    """Maximising recursion and backtracking of tptorch.models.hsmm.viterbi, floors kept.

    Writes δ (B, T, K) and the state sequences (B, T); ties go to the lowest index (as torch's
    max). ``final_state`` < 0: the best final state. Inputs as :func:`hsmm_forward`'s.
    """
    B, T, K = emission.shape
    D = log_duration.shape[1]
    W = np.empty((K, D))
    enter = np.empty(K)
    best_duration = np.empty((T, K), dtype=np.int64)
    best_previous = np.zeros((T, K), dtype=np.int64)
    for b in range(B):
        for i in range(K):
            for d in range(D):
                W[i, d] = log_zero
        for t in range(T):
            if t == 0:
                for i in range(K):
                    enter[i] = log_initial[i]
            else:
                prev = delta_out[b, t - 1]
                for i in range(K):
                    top = prev[0] + log_transition[0, i]
                    arg = 0
                    for j in range(1, K):
                        v = prev[j] + log_transition[j, i]
                        if v > top:
                            top = v
                            arg = j
                    enter[i] = top
                    best_previous[t, i] = arg
            for i in range(K):
                e = emission[b, t, i]
                w = W[i]
                for d in range(D - 1, 0, -1):
                    w[d] = w[d - 1] + e
                w[0] = enter[i] + e
                ld = log_duration[i]
                top = w[0] + ld[0]
                arg = 0
                for d in range(1, D):
                    v = w[d] + ld[d]
                    if v > top:
                        top = v
                        arg = d
                best_duration[t, i] = arg + 1
                delta_out[b, t, i] = top if top > log_zero else log_zero
        last = delta_out[b, T - 1]
        if final_state < 0:
            state = 0
            for i in range(1, K):
                if last[i] > last[state]:
                    state = i
        else:
            state = final_state
        # Backtrack: `start` is the first step of the current segment.
        start = T - best_duration[T - 1, state]
        for t in range(T - 1, -1, -1):
            if t < start:
                s = min(max(start, 0), T - 1)
                state = best_previous[s, state]
                start = t - best_duration[t, state] + 1
            states_out[b, t] = state
    return 0
