"""One control period of :meth:`tptorch.sim.SimEnv.track`, and its posture's inverse kinematics, in
compiled code (numba).

At 1 kHz with one environment the controller's own arithmetic is tiny (a 7-joint chain, a 6 × 6
solve), and numpy's per-call overhead on (3,)…(6, 7) arrays is what costs: forward kinematics,
the Jacobian and the impedance law took about 0.4 ms a step in numpy, four times PyBullet's own
stepping. These kernels do the same arithmetic, in the same order of operations where it
matters, on scalars: :func:`tcp_pose` is :meth:`PandaKinematics._numpy_single` followed by
:func:`tptorch.sim.rotations.from_matrix_single` (for chains whose joints all turn about their
own z axis, like the Panda's); :func:`impedance_step` adds
:func:`tptorch.sim.controller.impedance_torques_single`. ``tests/test_sim.py`` checks both
against the numpy functions (the Cholesky factor and solve are :mod:`tptorch._kernels`' own).
:func:`inverse_kinematics` and :func:`widen_margins` are the
iterations of :meth:`~tptorch.sim.SimEnv.inverse_kinematics` and
:meth:`~tptorch.sim.SimEnv.widen_limit_margins` (the null-space posture of every track: 13 seeds of
up to 300 steps, then up to 400 steps of self-motion; 0.2–1.6 s in numpy, about 10 ms here).
The chain's constants (one static transform before each joint and
one after the last) come from pytorch-kinematics through :class:`PandaKinematics`; this module
imports neither it nor PyBullet.

Gains are passed packed (:func:`pack_gains`) so that a call unboxes few arguments.
"""

from __future__ import annotations

import math

import numpy as np

# numba's settings and its fallback (plain Python functions, AVAILABLE False) as for the library's kernels
from .._kernels import AVAILABLE, _cholesky, _cholesky_solve, _jit

#: Floor of a quaternion-from-matrix branch's radicand (equal to tptorch.sim.rotations._EPS).
_EPS = 1e-12

#: Layout of :func:`pack_gains`' vector.
GAIN_FIELDS = ("position_stiffness", "position_damping", "orientation_stiffness", "orientation_damping",
               "nullspace_stiffness", "nullspace_damping", "pinv_damping", "limit_stiffness", "limit_margin")


def pack_gains(gains) -> tuple[np.ndarray, np.ndarray]:
    """(scalars (10,), joint vectors (4, 7)) of an :class:`~tptorch.sim.controller.ImpedanceGains`:
    the scalars in :data:`GAIN_FIELDS` order and then 1.0 if joint limits are set (else 0.0); the
    rows rest joints, lower limits, upper limits, torque limits (limit rows 0 when unset)."""
    scalars = np.array([float(getattr(gains, f)) for f in GAIN_FIELDS] + [0.0 if gains.joint_lower is None else 1.0])
    joints = np.zeros((4, 7))
    joints[0] = gains.rest_joints
    if gains.joint_lower is not None:
        joints[1] = gains.joint_lower
        joints[2] = gains.joint_upper
    joints[3] = gains.torque_limits
    return scalars, joints


@_jit
def tcp_pose(pre, post, q, pose, J):
    """TCP pose ``pose (7,)`` (position, quaternion w-x-y-z with w ≥ 0) and Jacobian ``J (6, 7)``
    (linear rows first, world frame) of joint angles ``q`` (≥ 7 entries; the first 7 are read).
    ``pre (7, 4, 4)``: the static transform before each joint (each turns about its own z axis),
    ``post (4, 4)``: the one after the last joint."""
    T = np.eye(4)
    A = np.empty((4, 4))
    o = np.empty((3, 7))
    z = np.empty((3, 7))
    for i in range(7):
        P = pre[i]
        for r in range(4):
            for c in range(4):
                A[r, c] = T[r, 0] * P[0, c] + T[r, 1] * P[1, c] + T[r, 2] * P[2, c] + T[r, 3] * P[3, c]
        ci = math.cos(q[i])
        si = math.sin(q[i])
        for r in range(3):
            o[r, i] = A[r, 3]
            z[r, i] = A[r, 2]
        for r in range(4):
            c0 = A[r, 0]
            c1 = A[r, 1]
            T[r, 0] = ci * c0 + si * c1
            T[r, 1] = ci * c1 - si * c0
            T[r, 2] = A[r, 2]
            T[r, 3] = A[r, 3]
    for r in range(4):
        for c in range(4):
            A[r, c] = T[r, 0] * post[0, c] + T[r, 1] * post[1, c] + T[r, 2] * post[2, c] + T[r, 3] * post[3, c]
    px, py, pz = A[0, 3], A[1, 3], A[2, 3]
    pose[0] = px
    pose[1] = py
    pose[2] = pz
    for i in range(7):
        dx = px - o[0, i]
        dy = py - o[1, i]
        dz = pz - o[2, i]
        J[0, i] = z[1, i] * dz - z[2, i] * dy
        J[1, i] = z[2, i] * dx - z[0, i] * dz
        J[2, i] = z[0, i] * dy - z[1, i] * dx
        J[3, i] = z[0, i]
        J[4, i] = z[1, i]
        J[5, i] = z[2, i]
    _quaternion_of(A, pose)


@_jit
def _quaternion_of(m, pose):
    """pose[3:7] ← the unit quaternion (w ≥ 0) of the rotation block of ``m``
    (:func:`tptorch.sim.rotations.from_matrix_single`, branch for branch)."""
    m00, m01, m02 = m[0, 0], m[0, 1], m[0, 2]
    m10, m11, m12 = m[1, 0], m[1, 1], m[1, 2]
    m20, m21, m22 = m[2, 0], m[2, 1], m[2, 2]
    tr = m00 + m11 + m22
    if tr > max(m00, m11, m22):
        s = 2.0 * math.sqrt(1.0 + tr)
        w, x, y, zz = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, _EPS))
        w, x, y, zz = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, _EPS))
        w, x, y, zz = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, _EPS))
        w, x, y, zz = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + zz * zz)
    sign = -1.0 if w < 0 else 1.0
    pose[3] = sign * w / n
    pose[4] = sign * x / n
    pose[5] = sign * y / n
    pose[6] = sign * zz / n


@_jit
def impedance_step(pre, post, scalars, joints, q, qd, bias, ref_position, ref_quaternion, ref_twist, k, pose, J, tau):
    """:func:`tcp_pose` into ``pose``, ``J``, then the impedance law's arm torques into
    ``tau (7,)`` for the reference row ``k`` of ``ref_position (N, 3)``, ``ref_quaternion (N, 4)``,
    ``ref_twist (N, 6)``. ``q``, ``qd``, ``bias`` (≥ 7 entries: angles, velocities, gravity and
    Coriolis torques); ``scalars``, ``joints`` from :func:`pack_gains`."""
    tcp_pose(pre, post, q, pose, J)
    kp, dp, ko, do, kn, dn, lam = scalars[0], scalars[1], scalars[2], scalars[3], scalars[4], scalars[5], scalars[6]
    e = np.empty(6)
    _pose_error(pose, ref_position[k], ref_quaternion[k], e)
    F = np.empty(6)
    for r in range(6):
        t = 0.0
        for j in range(7):
            t += J[r, j] * qd[j]
        F[r] = (kp * e[r] + dp * (ref_twist[k, r] - t)) if r < 3 else (ko * e[r] + do * (ref_twist[k, r] - t))
    # Null-space posture torque, projected: tau0 − Jᵀ (J Jᵀ + λ² I)⁻¹ J tau0.
    tau0 = np.empty(7)
    for j in range(7):
        tau0[j] = kn * (joints[0, j] - q[j]) - dn * qd[j]
    posture = np.empty(7)
    _null_space_part(J, tau0, lam * lam, posture)
    _transpose_times(J, F, tau)
    lo_on = scalars[9] != 0.0
    ks, margin = scalars[7], scalars[8]
    for j in range(7):
        v = tau[j] + posture[j]
        if lo_on:
            v += ks * (max(joints[1, j] + margin - q[j], 0.0) - max(q[j] - (joints[2, j] - margin), 0.0))
        v += bias[j]
        lim = joints[3, j]
        tau[j] = min(max(v, -lim), lim)


@_jit
def _pose_error(pose, target_p, target_q, e):
    """e ← (target position − position, rotation vector from the TCP's orientation to
    ``target_q``): :func:`tptorch.sim.rotations.relative_rotation_vector`'s log, hemisphere w ≥ 0."""
    for r in range(3):
        e[r] = target_p[r] - pose[r]
    w1, x1, y1, z1 = target_q[0], target_q[1], target_q[2], target_q[3]
    w2, x2, y2, z2 = pose[3], -pose[4], -pose[5], -pose[6]
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    zz = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    if w < 0.0:
        w, x, y, zz = -w, -x, -y, -zz
    w = min(max(w, -1.0), 1.0)
    s = math.sqrt(x * x + y * y + zz * zz)
    k = 2.0 * math.atan2(s, w) / s if s > 1e-10 else 2.0 / max(w, _EPS)
    e[3] = k * x
    e[4] = k * y
    e[5] = k * zz


@_jit
def _damped_solve(J, b, damping, out):
    """out ← (J Jᵀ + damping · I)⁻¹ b for ``J (6, 7)``, ``b (6,)`` (by Cholesky)."""
    M = np.empty((6, 6))
    for r in range(6):
        out[r] = b[r]
        for c in range(6):
            t = 0.0
            for j in range(7):
                t += J[r, j] * J[c, j]
            M[r, c] = t + (damping if r == c else 0.0)
    _cholesky(M, M, 6)
    _cholesky_solve(M, out, 0, 6)


@_jit
def _transpose_times(J, y, out):
    """out ← Jᵀ y for ``J (6, 7)``, ``y (6,)``."""
    for j in range(7):
        t = 0.0
        for r in range(6):
            t += J[r, j] * y[r]
        out[j] = t


@_jit
def _null_space_part(J, v, damping, out):
    """out ← v − Jᵀ (J Jᵀ + damping · I)⁻¹ J v: the part of the joint vector ``v (7,)`` that
    leaves the TCP still (damped)."""
    b = np.empty(6)
    for r in range(6):
        t = 0.0
        for j in range(7):
            t += J[r, j] * v[j]
        b[r] = t
    y = np.empty(6)
    _damped_solve(J, b, damping, y)
    u = np.empty(7)
    _transpose_times(J, y, u)
    for j in range(7):  # out may be v
        out[j] = v[j] - u[j]


@_jit
def inverse_kinematics(pre, post, target_p, target_q, q, rest, lower, upper, iterations):
    """The damped least-squares iteration of :meth:`tptorch.sim.SimEnv.inverse_kinematics` from
    the joints ``q (7,)`` (updated in place): at most ``iterations`` steps, stopping once the
    TCP is within 2e-5 m and 2e-4 rad of the target; for the first third of the steps the
    null-space motion pulls towards ``rest``; each step's joint changes are clipped to ±0.3 rad
    and the joints to 1e-3 rad inside ``lower``, ``upper``."""
    pose = np.empty(7)
    J = np.empty((6, 7))
    e = np.empty(6)
    y = np.empty(6)
    dq = np.empty(7)
    v = np.empty(7)
    for it in range(iterations):
        tcp_pose(pre, post, q, pose, J)
        _pose_error(pose, target_p, target_q, e)
        if math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) < 2e-5 and math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2) < 2e-4:
            break
        _damped_solve(J, e, 1e-4, y)
        _transpose_times(J, y, dq)
        if it < iterations // 3:  # pull towards the rest posture, then converge exactly
            for j in range(7):
                v[j] = 0.1 * (rest[j] - q[j])
            _null_space_part(J, v, 1e-4, v)
            for j in range(7):
                dq[j] += v[j]
        for j in range(7):
            step = min(max(dq[j], -0.3), 0.3)
            q[j] = min(max(q[j] + step, lower[j] + 1e-3), upper[j] - 1e-3)


@_jit
def _min_margin(x, lower, upper):
    m = math.inf
    for j in range(7):
        m = min(m, min(x[j] - lower[j], upper[j] - x[j]))
    return m


@_jit
def widen_margins(pre, post, target_p, target_q, q, lower, upper, goal, iterations, best):
    """The self-motion iteration of :meth:`tptorch.sim.SimEnv.widen_limit_margins` from ``q (7,)``:
    each step holds the TCP on the target pose (a damped least-squares step) and climbs the soft
    minimum of the joints' distances to their limits in the Jacobian's null space (0.005 rad);
    ``best (7,)`` receives the on-pose joints (within 2e-4 m, 2e-3 rad) with the largest smallest
    margin, and the loop stops once that reaches ``goal``. Returns whether any step improved on ``q``
    (by more than 1e-4 rad)."""
    pose = np.empty(7)
    J = np.empty((6, 7))
    e = np.empty(6)
    y = np.empty(6)
    dq = np.empty(7)
    w = np.empty(7)
    m = np.empty(7)
    x = q.copy()
    best_min = _min_margin(q, lower, upper)
    improved = False
    for _ in range(iterations):
        tcp_pose(pre, post, x, pose, J)
        _pose_error(pose, target_p, target_q, e)
        _damped_solve(J, e, 1e-6, y)
        _transpose_times(J, y, dq)  # stay on the pose
        lowest = math.inf
        for j in range(7):
            m[j] = min(x[j] - lower[j], upper[j] - x[j])
            lowest = min(lowest, m[j])
        # ascend the soft minimum of the margins (the joints nearest a limit weigh most)
        for j in range(7):
            w[j] = math.exp(-(m[j] - lowest) / 0.05) * (1.0 if x[j] - lower[j] < upper[j] - x[j] else -1.0)
        _null_space_part(J, w, 1e-6, w)
        n = math.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2 + w[3] ** 2 + w[4] ** 2 + w[5] ** 2 + w[6] ** 2)
        for j in range(7):
            step = dq[j] + (0.005 * w[j] / n if n > 1e-9 else 0.0)
            x[j] = min(max(x[j] + step, lower[j] + 1e-3), upper[j] - 1e-3)
        tcp_pose(pre, post, x, pose, J)
        d = abs(pose[3] * target_q[0] + pose[4] * target_q[1] + pose[5] * target_q[2] + pose[6] * target_q[3])
        angle = 2.0 * math.acos(min(max(d, 0.0), 1.0))
        dist = math.sqrt((target_p[0] - pose[0]) ** 2 + (target_p[1] - pose[1]) ** 2 + (target_p[2] - pose[2]) ** 2)
        if dist < 2e-4 and angle < 2e-3:
            lowest = _min_margin(x, lower, upper)
            if lowest > best_min + 1e-4:
                for j in range(7):
                    best[j] = x[j]
                best_min = lowest
                improved = True
                if best_min >= goal:
                    break
    return improved
