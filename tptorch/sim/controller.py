"""Cartesian impedance control law and reference interpolation (numpy, batched over environments).

Law, per environment (world frame, 7 arm joints):

    e_p = p_ref - p                              position error (m)
    e_o = log(q_ref ⊗ q⁻¹)                       orientation error (rad), hemisphere chosen
    F   = [K_p e_p + D_p (v_ref - J_v q̇),  K_o e_o + D_o (ω_ref - J_ω q̇)]
    τ   = Jᵀ F + N (K_n (q_rest - q) - D_n q̇) + (g(q) + C(q, q̇) q̇)
    N   = I - Jᵀ (J Jᵀ + λ² I)⁻¹ J               (null-space projector, damped)
    τ   ← clip(τ, -τ_max, τ_max)

Gravity and Coriolis terms come from PyBullet's inverse dynamics (the caller supplies them).
The gripper is not part of this law: its fingers run PyBullet's position motors with a force cap
(see :func:`gripper_command`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import rotations as rot


@dataclass
class ImpedanceGains:
    position_stiffness: float
    position_damping: float
    orientation_stiffness: float
    orientation_damping: float
    nullspace_stiffness: float
    nullspace_damping: float
    pinv_damping: float
    torque_limits: np.ndarray
    rest_joints: np.ndarray
    joint_lower: np.ndarray | None = None
    joint_upper: np.ndarray | None = None
    #: Joint-limit avoidance: a spring of this stiffness (N·m/rad) acts within ``limit_margin``.
    limit_stiffness: float = 30.0
    limit_margin: float = 0.15

    @classmethod
    def from_config(cls, cfg: dict) -> "ImpedanceGains":
        c = cfg["controller"]
        kd = c["position_damping"]
        if kd is None:
            kd = 2.0 * float(np.sqrt(c["position_stiffness"]))
        return cls(
            position_stiffness=float(c["position_stiffness"]),
            position_damping=float(kd),
            orientation_stiffness=float(c["orientation_stiffness"]),
            orientation_damping=float(c["orientation_damping"]),
            nullspace_stiffness=float(c["nullspace_stiffness"]),
            nullspace_damping=float(c["nullspace_damping"]),
            pinv_damping=float(c["pinv_damping"]),
            torque_limits=np.asarray(c["torque_limits"], dtype=np.float64),
            rest_joints=np.asarray(cfg["robot"]["rest_joints"], dtype=np.float64),
        )


def impedance_torques(
    gains: ImpedanceGains,
    q: np.ndarray,
    qd: np.ndarray,
    position: np.ndarray,
    quaternion: np.ndarray,
    jacobian: np.ndarray,
    ref_position: np.ndarray,
    ref_quaternion: np.ndarray,
    ref_twist: np.ndarray,
    bias: np.ndarray,
) -> np.ndarray:
    """Arm torques (B, 7) in N·m.

    Parameters
    ----------
    q, qd : (B, 7) joint angles (rad) and velocities (rad/s).
    position, quaternion : (B, 3), (B, 4) current TCP pose (w-x-y-z).
    jacobian : (B, 6, 7) TCP Jacobian (linear rows first).
    ref_position, ref_quaternion : (B, 3), (B, 4) reference pose.
    ref_twist : (B, 6) reference linear and angular velocity (feed-forward; zeros for none).
    bias : (B, 7) gravity + Coriolis torques.
    """
    twist = np.einsum("bij,bj->bi", jacobian, qd)
    e_o = rot.relative_rotation_vector(quaternion, ref_quaternion)
    F = np.empty_like(twist)
    F[:, :3] = gains.position_stiffness * (ref_position - position) + gains.position_damping * (
        ref_twist[:, :3] - twist[:, :3]
    )
    F[:, 3:] = gains.orientation_stiffness * e_o + gains.orientation_damping * (ref_twist[:, 3:] - twist[:, 3:])
    Jt = np.swapaxes(jacobian, 1, 2)
    tau = np.einsum("bij,bj->bi", Jt, F)
    # Null-space posture term, projected so it does not disturb the TCP.
    JJt = jacobian @ Jt + (gains.pinv_damping**2) * np.eye(6)
    tau0 = gains.nullspace_stiffness * (gains.rest_joints - q) - gains.nullspace_damping * qd  # rest: (7,) or (B, 7)
    y = np.linalg.solve(JJt, np.einsum("bij,bj->bi", jacobian, tau0)[..., None])[..., 0]
    tau += tau0 - np.einsum("bij,bj->bi", Jt, y)
    if gains.joint_lower is not None:
        # Not projected: staying off the joint limits beats tracking (PyBullet's hard limits
        # would otherwise stop the arm dead and wreck the posture).
        m = gains.limit_margin
        below = np.maximum(gains.joint_lower + m - q, 0.0)
        above = np.maximum(q - (gains.joint_upper - m), 0.0)
        tau += gains.limit_stiffness * (below - above)
    tau += bias
    return np.clip(tau, -gains.torque_limits, gains.torque_limits)


def gripper_command(reference_opening, max_opening: float, squeeze: float) -> np.ndarray:
    """Finger-distance target for a reference opening.

    A reference is a *state* (e.g. a recorded demonstration, where the fingers rest on a 4 cm box
    at opening 0.04). Commanding exactly that would hold the box with zero force, so the target
    lies ``squeeze`` short of it; the affine map keeps "fully open" fully open. The motors' force
    cap then decides the grip force.
    """
    g = np.asarray(reference_opening, dtype=np.float64)
    target = (g - squeeze) * max_opening / (max_opening - squeeze)
    return np.clip(target, 0.0, max_opening)


@dataclass
class DenseReference:
    """A reference resampled to the control rate: (N, ·) arrays, N = (T - 1)·steps + 1."""

    position: np.ndarray
    quaternion: np.ndarray
    gripper: np.ndarray
    twist: np.ndarray


def densify(reference: np.ndarray, steps_per_sample: int, dt: float, velocity: np.ndarray | None = None, feedforward: bool = True) -> DenseReference:
    """Interpolate a (T, 8) reference (position, quaternion w-x-y-z, gripper) to the control rate.

    Positions and gripper are linear between samples, orientations are slerped. The feed-forward
    twist is ``velocity`` (T, 6) held over each interval if given, else (with ``feedforward``) the
    finite-difference twist of each interval, else zero.
    """
    T = reference.shape[0]
    s = steps_per_sample
    n = (T - 1) * s + 1
    idx = np.minimum(np.arange(n) // s, max(T - 2, 0))
    frac = (np.arange(n) - idx * s) / s
    if T == 1:
        idx = np.zeros(n, dtype=int)
        frac = np.zeros(n)
    nxt = np.minimum(idx + 1, T - 1)
    a, b = reference[idx], reference[nxt]
    f = frac[:, None]
    pos = a[:, :3] + f * (b[:, :3] - a[:, :3])
    grip = a[:, 7] + frac * (b[:, 7] - a[:, 7])
    quat = rot.slerp(a[:, 3:7], b[:, 3:7], frac)
    twist = np.zeros((n, 6))
    if velocity is not None:
        twist = velocity[np.minimum(np.arange(n) // s, T - 1)]
    elif feedforward and T > 1:
        h = s * dt
        seg_v = (reference[1:, :3] - reference[:-1, :3]) / h
        seg_w = rot.relative_rotation_vector(reference[:-1, 3:7], reference[1:, 3:7]) / h
        seg = np.concatenate([seg_v, seg_w], axis=1)
        twist = seg[np.minimum(idx, T - 2)]
        twist[-1] = 0.0
    return DenseReference(pos, quat, grip, twist)


def impedance_torques_single(
    gains: ImpedanceGains,
    q: np.ndarray,
    qd: np.ndarray,
    position: np.ndarray,
    quaternion: np.ndarray,
    jacobian: np.ndarray,
    ref_position: np.ndarray,
    ref_quaternion: np.ndarray,
    ref_twist: np.ndarray,
    bias: np.ndarray,
) -> np.ndarray:
    """:func:`impedance_torques` for one environment (unbatched arrays: (7,), (3,), (4,), (6, 7)).

    Same law, written with scalar quaternion arithmetic and 2-D products: at this size numpy's
    per-call overhead is the whole cost, and this runs every millisecond.
    """
    w1, x1, y1, z1 = ref_quaternion.tolist()
    w2, x2, y2, z2 = quaternion.tolist()
    # e = q_ref ⊗ q⁻¹, then its log on the hemisphere w >= 0.
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    x = -w1 * x2 + x1 * w2 - y1 * z2 + z1 * y2
    y = -w1 * y2 + x1 * z2 + y1 * w2 - z1 * x2
    z = -w1 * z2 - x1 * y2 + y1 * x2 + z1 * w2
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(s, w) / s if s > 1e-10 else 2.0 / max(w, 1e-12)
    twist = jacobian @ qd
    F = np.empty(6)
    F[:3] = gains.position_stiffness * (ref_position - position) + gains.position_damping * (ref_twist[:3] - twist[:3])
    F[3:] = gains.orientation_stiffness * k * np.array([x, y, z]) + gains.orientation_damping * (ref_twist[3:] - twist[3:])
    Jt = jacobian.T
    tau = Jt @ F
    JJt = jacobian @ Jt
    JJt.flat[::7] += gains.pinv_damping**2
    tau0 = gains.nullspace_stiffness * (gains.rest_joints - q) - gains.nullspace_damping * qd
    tau += tau0 - Jt @ np.linalg.solve(JJt, jacobian @ tau0)
    if gains.joint_lower is not None:
        m = gains.limit_margin
        tau += gains.limit_stiffness * (np.maximum(gains.joint_lower + m - q, 0.0) - np.maximum(q - (gains.joint_upper - m), 0.0))
    tau += bias
    return np.clip(tau, -gains.torque_limits, gains.torque_limits)
