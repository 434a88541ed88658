"""Riemannian manifolds: R^n, unit quaternions S^3 and their products (batched, differentiable)."""

from .base import Manifold, safe_norm
from .euclidean import Euclidean
from .product import Product, block_diag, pose_manifold, robot_manifold
from .quaternion import (
    UnitQuaternion,
    canonicalize_quaternion,
    quat_conjugate,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_quat,
)

#: R^3 × S^3, object poses (..., 7).
POSE = pose_manifold()
#: R^3 × S^3 × R, robot end-effector states (..., 8).
ROBOT = robot_manifold()

__all__ = [
    "Manifold", "Euclidean", "UnitQuaternion", "Product", "POSE", "ROBOT", "pose_manifold",
    "robot_manifold", "safe_norm", "block_diag", "canonicalize_quaternion", "quat_conjugate",
    "quat_multiply", "quat_rotate", "quat_to_matrix", "quat_to_rotvec", "rotvec_to_quat",
]
