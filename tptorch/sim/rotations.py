"""Small numpy quaternion helpers used inside the 1 kHz control loop.

Quaternions here are **w-x-y-z** (scalar first), as everywhere in tptorch; PyBullet's x-y-z-w
order is converted at the PyBullet boundary only, with :func:`from_pybullet` / :func:`to_pybullet`.

Why numpy and not ``tptorch.manifolds.UnitQuaternion``: the controller evaluates one
orientation error per environment every millisecond; a torch call costs ~5-10 µs of dispatch per
operation, which alone would eat the real-time budget (see ``benchmarks/sim.py``). The S^3 log
here follows the same convention as the library's (rotation vector = axis x full angle, hemisphere
chosen so that the angle is in [0, pi]); ``tests/test_sim.py`` checks it against the library's
implementation when that is importable.

All functions accept batches: shapes ``(..., 4)`` for quaternions, ``(..., 3)`` for vectors.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def from_pybullet(q_xyzw) -> np.ndarray:
    """PyBullet x-y-z-w → w-x-y-z, float64."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def to_pybullet(q_wxyz) -> list[float] | np.ndarray:
    """w-x-y-z → PyBullet x-y-z-w (a list for a single quaternion, as PyBullet wants)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    out = np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)
    return out.tolist() if out.ndim == 1 else out


def normalize(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def canonical(q) -> np.ndarray:
    """The representative of ±q with w ≥ 0."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q[..., :1] < 0.0, -q, q)


def conjugate(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def multiply(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def exp_map(v) -> np.ndarray:
    """Rotation vector (axis × angle, rad) → unit quaternion."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle with its Taylor branch near 0 (no division by zero).
    safe = np.where(angle > 1e-8, angle, 1.0)
    k = np.where(angle > 1e-8, np.sin(half) / safe, 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half), k * v], axis=-1)


def log_map(q) -> np.ndarray:
    """Unit quaternion → rotation vector (axis × angle), after choosing w ≥ 0 (angle in [0, π])."""
    q = canonical(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    safe = np.where(s > 1e-10, s, 1.0)
    k = np.where(s > 1e-10, angle / safe, 2.0 / np.maximum(w, _EPS))
    return k * xyz


def relative_rotation_vector(q_from, q_to) -> np.ndarray:
    """World-frame rotation vector ω with exp(ω) ⊗ q_from ≡ q_to (shortest way, hemisphere chosen).

    This is the orientation error the impedance controller uses: a reference that differs from
    the current orientation only by sign gives zero error, not a 2π turn.
    """
    return log_map(multiply(q_to, conjugate(q_from)))


def angle_between(a, b) -> np.ndarray:
    """Rotation angle (rad, in [0, π]) between two orientations, invariant to q ≡ −q."""
    d = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def slerp(a, b, t) -> np.ndarray:
    """Spherical interpolation from a (t = 0) to b (t = 1) along the shorter arc."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    v = log_map(multiply(b, conjugate(a)))
    return multiply(exp_map(t * v), a)


def to_matrix(q) -> np.ndarray:
    """Unit quaternion (..., 4) → rotation matrix (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def from_matrix(R) -> np.ndarray:
    """Rotation matrix (..., 3, 3) → unit quaternion (..., 4) with w ≥ 0 (Shepperd's method, batched)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidates; each is well conditioned where its pivot is the largest.
    s0 = 2.0 * np.sqrt(np.maximum(1.0 + tr, _EPS))
    s1 = 2.0 * np.sqrt(np.maximum(1.0 + m00 - m11 - m22, _EPS))
    s2 = 2.0 * np.sqrt(np.maximum(1.0 + m11 - m00 - m22, _EPS))
    s3 = 2.0 * np.sqrt(np.maximum(1.0 + m22 - m00 - m11, _EPS))
    cands = np.stack(
        [
            np.stack([0.25 * s0, (m21 - m12) / s0, (m02 - m20) / s0, (m10 - m01) / s0], -1),
            np.stack([(m21 - m12) / s1, 0.25 * s1, (m01 + m10) / s1, (m02 + m20) / s1], -1),
            np.stack([(m02 - m20) / s2, (m01 + m10) / s2, 0.25 * s2, (m12 + m21) / s2], -1),
            np.stack([(m10 - m01) / s3, (m02 + m20) / s3, (m12 + m21) / s3, 0.25 * s3], -1),
        ],
        axis=-2,
    )
    pick = np.argmax(np.stack([tr, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cands, pick[..., None, None], axis=-2)[..., 0, :]
    return canonical(normalize(q))


def from_matrix_single(m: np.ndarray) -> np.ndarray:
    """:func:`from_matrix` for one (3, 3) matrix, in plain float arithmetic (~10x faster)."""
    import math

    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m.tolist()
    tr = m00 + m11 + m22
    if tr > max(m00, m11, m22):
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, _EPS))
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, _EPS))
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, _EPS))
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    sign = -1.0 if q[0] < 0 else 1.0
    return np.array([sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n])


def rotate(q, v) -> np.ndarray:
    """Rotate vector(s) v by q."""
    return np.einsum("...ij,...j->...i", to_matrix(q), np.asarray(v, dtype=np.float64))


def from_axis_angle(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    return exp_map(axis * np.asarray(angle, dtype=np.float64)[..., None])


def from_yaw(yaw) -> np.ndarray:
    """Rotation about world z by ``yaw`` rad."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)


def yaw_of(q) -> np.ndarray:
    """Heading of the rotated x axis projected on the ground plane (rad)."""
    R = to_matrix(q)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])
