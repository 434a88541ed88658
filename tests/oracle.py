"""Independent reference implementations in numpy/scipy, for the oracle tests.

Nothing here imports tptorch: the geometry is written from first principles so that a test
comparing the library with these functions checks the library against a second derivation, not
against itself.

Layout of a point (as in tptorch): position (3), unit quaternion w-x-y-z (4), then any further
Euclidean coordinates (e.g. the gripper). Tangent vectors: position (3), world-frame rotation
vector (3, full angle), the rest. So ``exp(x, v) = Exp(v) ⊗ q`` and ``log(x, y) = Log(q_y ⊗ q_x⁻¹)``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


# -- quaternions (w, x, y, z), Hamilton product -------------------------------------------------
def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def qconj(q):
    return np.array([q[0], -q[1], -q[2], -q[3]])


def rot(q) -> Rotation:
    q = np.asarray(q, dtype=float)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def quat(r: Rotation):
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


def s3_log(x, y):
    """World-frame rotation vector from orientation x to y (scipy's rotvec, angle in [0, π])."""
    return (rot(y) * rot(x).inv()).as_rotvec()


def s3_exp(x, v):
    return quat(Rotation.from_rotvec(v) * rot(x))


def s3_transport(x, y):
    """3 × 3 parallel transport of world-frame rotation vectors from x to y along the geodesic,
    derived in the ambient R^4: a tangent vector at x is u = ½ (0, v) ⊗ x; along the great
    circle from x towards y the component of u along the direction of travel turns in the
    (x, e) plane, the orthogonal part is unchanged; back to a rotation vector at y by
    v = 2 vec(u ⊗ y⁻¹)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x @ y < 0:  # the same orientation on x's hemisphere (log takes the short way)
        y = -y
    c = min(1.0, float(x @ y))
    theta = np.arccos(c)
    if theta < 1e-12:
        return np.eye(3)
    e = (y - c * x) / np.sin(theta)
    T = np.empty((3, 3))
    for i in range(3):
        v = np.zeros(3)
        v[i] = 1.0
        u = 0.5 * qmul(np.r_[0.0, v], x)
        u = u + (u @ e) * ((np.cos(theta) - 1.0) * e - np.sin(theta) * x)
        w = 2.0 * qmul(u, qconj(y))
        assert abs(w[0]) < 1e-9  # a tangent vector at y
        T[:, i] = w[1:]
    return T


# -- poses / robot states ----------------------------------------------------------------------
def log(x, y):
    return np.r_[y[:3] - x[:3], s3_log(x[3:7], y[3:7]), y[7:] - x[7:]]


def exp(x, v):
    return np.r_[x[:3] + v[:3], s3_exp(x[3:7], v[3:6]), x[7:] + v[6:]]


def transport(x, y):
    D = 3 + 3 + (len(x) - 7)
    T = np.eye(D)
    T[3:6, 3:6] = s3_transport(x[3:7], y[3:7])
    return T


def logpdf(mean, cov, x):
    v = log(mean, x)
    sign, logdet = np.linalg.slogdet(2 * np.pi * cov)
    assert sign > 0
    return -0.5 * v @ np.linalg.solve(cov, v) - 0.5 * logdet


def product(means, covs, tol=1e-14, max_iter=2000):
    """Product of Gaussians on R^3 × S^3 [× R^n] by the textbook fixed-point iteration: move every
    factor into the tangent space at the estimate μ (mean by log, precision by parallel
    transport), multiply there as Euclidean Gaussians, step with exp. Returns (μ, precision)."""
    mu = np.array(means[0], float)
    for _ in range(max_iter):
        lam, eta = 0.0, 0.0
        for m, S in zip(means, covs):
            T = transport(m, mu)
            L = T @ np.linalg.inv(S) @ T.T
            lam = lam + L
            eta = eta + L @ log(mu, m)
        step = np.linalg.solve(lam, eta)
        mu = exp(mu, step)
        if np.abs(step).max() < tol:
            break
    else:
        raise AssertionError("oracle product did not converge")
    lam = sum(transport(m, mu) @ np.linalg.inv(S) @ transport(m, mu).T for m, S in zip(means, covs))
    return mu, lam


# -- frames ------------------------------------------------------------------------------------
def frame_apply(frame_pose, x):
    """A local point (pose or robot state) → world, for a frame at ``frame_pose`` (7,)."""
    R = rot(frame_pose[3:7])
    return np.r_[R.apply(x[:3]) + frame_pose[:3], quat(R * rot(x[3:7])), x[7:]]


def frame_apply_inverse(frame_pose, x):
    R = rot(frame_pose[3:7])
    return np.r_[R.inv().apply(x[:3] - frame_pose[:3]), quat(R.inv() * rot(x[3:7])), x[7:]]


def frame_apply_cov(frame_pose, cov):
    R = rot(frame_pose[3:7]).as_matrix()
    A = np.eye(cov.shape[0])
    A[:3, :3] = R
    A[3:6, 3:6] = R
    return A @ cov @ A.T


def karcher_fit(samples, tol=1e-14):
    """Maximum-likelihood Gaussian (Karcher mean, covariance Σ v vᵀ / N) of poses (N, 7[+n])."""
    samples = np.asarray(samples, float)
    mu = samples[0].copy()
    for _ in range(1000):
        step = np.mean([log(mu, s) for s in samples], axis=0)
        mu = exp(mu, step)
        if np.abs(step).max() < tol:
            break
    V = np.array([log(mu, s) for s in samples])
    return mu, V.T @ V / len(samples)
