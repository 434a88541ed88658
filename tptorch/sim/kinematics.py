"""Forward kinematics and Jacobians of the Panda's TCP, from pytorch-kinematics.

The TCP is the URDF frame ``panda_grasptarget``: 0.105 m along the hand's z axis from
``panda_hand``, on the fingers' symmetry axis and 7 mm short of the fingertips. Its orientation
equals the hand's. All outputs are in the world frame (= robot base frame).

Two backends evaluate the same kinematic chain, both parsed by pytorch-kinematics from the URDF:

- ``"torch"`` calls ``SerialChain.jacobian(q, ret_eef_pose=True)``; one call serves a whole batch
  of environments (~10-20 µs per configuration in large batches).
- ``"numpy"`` walks the chain's joint offsets and axes (read from the same ``SerialChain``) with
  numpy. pytorch-kinematics costs ~0.3 ms per call for a single configuration, a third of the
  1 ms control period; this path costs ~30 µs, which is what makes one environment run faster
  than real time. ``tests/test_sim.py`` checks that both backends agree to 1e-10.

:meth:`PandaKinematics.compiled_chain` hands the same chain to the compiled controller of
:mod:`tptorch.sim._control_kernel` (``SimEnv``'s default), which evaluates it on scalars.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from . import rotations as rot

ARM_DOF = 7


def _load_chain(urdf_path: str | Path, tcp_link: str):
    import contextlib
    import io
    import logging

    import pytorch_kinematics as pk

    text = Path(urdf_path).read_bytes()
    # pytorch-kinematics' URDF parser logs every tag it does not know (contact, material);
    # those tags only matter to PyBullet.
    logger = logging.getLogger("pytorch_kinematics")
    old = logger.level
    logger.setLevel(logging.ERROR)
    try:
        # ... and its bundled urdf_parser_py writes each one to sys.stderr.
        with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            chain = pk.build_serial_chain_from_urdf(text, tcp_link)
    finally:
        logger.setLevel(old)
    return chain.to(dtype=torch.float64)


class PandaKinematics:
    """TCP pose and geometric Jacobian of a 7-joint serial chain.

    Parameters
    ----------
    urdf_path : the robot's URDF (pybullet_data's ``franka_panda/panda.urdf`` by default).
    tcp_link : the frame whose pose and Jacobian are returned.
    """

    def __init__(self, urdf_path: str | Path, tcp_link: str = "panda_grasptarget") -> None:
        self.chain = _load_chain(urdf_path, tcp_link)
        names = self.chain.get_joint_parameter_names()
        if len(names) != ARM_DOF:
            raise ValueError(
                f"tcp_link: expected a chain with {ARM_DOF} joints up to {tcp_link!r}, "
                f"got {len(names)} ({names})"
            )
        self.joint_names = list(names)
        # Per frame: static offset (4x4), joint type, axis; read once from pytorch-kinematics.
        self._frames = []
        for frame in self.chain._serial_frames:
            joint = frame.joint
            off = np.eye(4) if joint.offset is None else joint.offset.get_matrix()[0].numpy().copy()
            link = None if frame.link.offset is None else frame.link.offset.get_matrix()[0].numpy().copy()
            if link is not None and np.allclose(link, np.eye(4)):
                link = None
            jtype = joint.joint_type
            if jtype not in ("fixed", "revolute"):
                raise ValueError(f"urdf_path: joint {joint.name!r} has unsupported type {jtype!r}")
            axis = joint.axis.numpy().astype(np.float64) if jtype == "revolute" else None
            self._frames.append((off, jtype, axis, link))
        low, high = self.chain.get_joint_limits()
        self.lower = np.asarray(low, dtype=np.float64)
        self.upper = np.asarray(high, dtype=np.float64)

    # -- numpy backend -------------------------------------------------------------------------
    def _compile(self) -> None:
        """Fold consecutive static offsets into one matrix per joint (fewer products per call)."""
        pre = []  # static transform before joint i (4x4)
        acc = np.eye(4)
        self._z_axes = True
        for off, jtype, axis, link in self._frames:
            acc = acc @ off
            if jtype == "revolute":
                pre.append((acc.copy(), axis))
                if not np.allclose(axis, [0.0, 0.0, 1.0]):
                    self._z_axes = False
                acc = np.eye(4)
            if link is not None:
                acc = acc @ link
        self._pre = pre
        self._post = acc

    def compiled_chain(self):
        """(pre (7, 4, 4), post (4, 4)) for :func:`tptorch.sim._control_kernel.tcp_pose`: the
        static transform before each joint and the one after the last; None when numba is
        missing, the compiled kernels are switched off (``tptorch.settings.NUMERICS.compiled_kernels``)
        or a joint does not turn about its own z axis (then the numpy evaluation applies)."""
        from ..settings import NUMERICS
        from . import _control_kernel

        if not hasattr(self, "_pre"):
            self._compile()
        if not (self._z_axes and _control_kernel.AVAILABLE and NUMERICS.compiled_kernels):
            return None
        if not hasattr(self, "_chain_arrays"):
            self._chain_arrays = (np.ascontiguousarray(np.stack([pre for pre, _ in self._pre])),
                                  np.ascontiguousarray(self._post))
        return self._chain_arrays

    def _numpy(self, q: np.ndarray):
        if not hasattr(self, "_pre"):
            self._compile()
        B = q.shape[0]
        T = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()
        z = np.empty((B, 3, ARM_DOF))
        o = np.empty((B, 3, ARM_DOF))
        c, s = np.cos(q), np.sin(q)
        for i, (pre, axis) in enumerate(self._pre):
            T = T @ pre
            if self._z_axes:
                o[:, :, i] = T[:, :3, 3]
                z[:, :, i] = T[:, :3, 2]
                c0 = T[:, :, 0].copy()
                ci, si = c[:, i : i + 1], s[:, i : i + 1]
                T[:, :, 0] = ci * c0 + si * T[:, :, 1]
                T[:, :, 1] = ci * T[:, :, 1] - si * c0
            else:
                o[:, :, i] = T[:, :3, 3]
                z[:, :, i] = T[:, :3, :3] @ axis
                T = T @ _axis_rotation(axis, q[:, i])
        T = T @ self._post
        p = T[:, :3, 3]
        d = p[:, :, None] - o
        lin = np.stack(
            [
                z[:, 1] * d[:, 2] - z[:, 2] * d[:, 1],
                z[:, 2] * d[:, 0] - z[:, 0] * d[:, 2],
                z[:, 0] * d[:, 1] - z[:, 1] * d[:, 0],
            ],
            axis=1,
        )
        J = np.concatenate([lin, z], axis=1)
        return p, T[:, :3, :3], J

    def _numpy_single(self, q: np.ndarray):
        """:meth:`_numpy` for one configuration with 2-D arrays (numpy's per-call overhead is
        the cost at this size, so fewer, smaller calls)."""
        if not hasattr(self, "_pre"):
            self._compile()
        if not self._z_axes:
            p, R, J = self._numpy(q[None])
            return p[0], R[0], J[0]
        T = np.eye(4)
        z = np.empty((3, ARM_DOF))
        o = np.empty((3, ARM_DOF))
        c, s = np.cos(q).tolist(), np.sin(q).tolist()
        for i, (pre, _axis) in enumerate(self._pre):
            T = T @ pre
            o[:, i] = T[:3, 3]
            z[:, i] = T[:3, 2]
            c0 = T[:, 0].copy()
            T[:, 0] = c[i] * c0 + s[i] * T[:, 1]
            T[:, 1] = c[i] * T[:, 1] - s[i] * c0
        T = T @ self._post
        p = T[:3, 3]
        J = np.empty((6, ARM_DOF))
        d = p[:, None] - o
        J[0] = z[1] * d[2] - z[2] * d[1]
        J[1] = z[2] * d[0] - z[0] * d[2]
        J[2] = z[0] * d[1] - z[1] * d[0]
        J[3:] = z
        return p, T[:3, :3], J

    def joint_origins(self, q) -> np.ndarray:
        """World positions (7, 3) of the seven joints' origins (the elbow is row 3, the wrist rows
        4-6) for one configuration ``q`` (7,)."""
        if not hasattr(self, "_pre"):
            self._compile()
        q = np.asarray(q, dtype=np.float64)
        T = np.eye(4)
        out = np.empty((ARM_DOF, 3))
        for i, (pre, axis) in enumerate(self._pre):
            T = T @ pre
            out[i] = T[:3, 3]
            T = T @ _axis_rotation(axis, np.array([q[i]]))[0]
        return out

    # -- public --------------------------------------------------------------------------------
    def tcp(self, q, backend: str = "numpy"):
        """TCP pose and Jacobian.

        Parameters
        ----------
        q : array, shape (B, 7) or (7,) — arm joint angles (rad).
        backend : ``"numpy"`` or ``"torch"`` (pytorch-kinematics' batched Jacobian).

        Returns
        -------
        position : (B, 3) m; quaternion : (B, 4) w-x-y-z (w ≥ 0); jacobian : (B, 6, 7), rows
        linear velocity (m/s) then angular velocity (rad/s), world frame. A (7,) input gives
        unbatched outputs.
        """
        q = np.asarray(q, dtype=np.float64)
        single = q.ndim == 1
        q2 = q[None] if single else q
        if q2.ndim != 2 or q2.shape[1] != ARM_DOF:
            raise ValueError(f"q: expected shape (B, {ARM_DOF}) or ({ARM_DOF},), got {q.shape}")
        if backend == "numpy" and single:
            p, R, J = self._numpy_single(q)
            return p, rot.from_matrix_single(R), J
        if backend == "numpy":
            p, R, J = self._numpy(q2)
        elif backend == "torch":
            with torch.inference_mode():
                Jt, Tt = self.chain.jacobian(torch.from_numpy(q2), ret_eef_pose=True)
            J = Jt.numpy()
            T = Tt.numpy() if isinstance(Tt, torch.Tensor) else Tt.get_matrix().numpy()
            p, R = T[:, :3, 3], T[:, :3, :3]
        else:
            raise ValueError(f"backend: expected 'numpy' or 'torch', got {backend!r}")
        quat = rot.from_matrix(R)
        if single:
            return p[0], quat[0], J[0]
        return p, quat, J


def _axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Homogeneous rotations about a fixed unit ``axis`` by ``angle`` (B,) → (B, 4, 4)."""
    B = angle.shape[0]
    out = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()
    c, s = np.cos(angle), np.sin(angle)
    if axis[0] == 0.0 and axis[1] == 0.0 and axis[2] == 1.0:
        out[:, 0, 0] = c
        out[:, 0, 1] = -s
        out[:, 1, 0] = s
        out[:, 1, 1] = c
        return out
    x, y, z = axis
    C = 1.0 - c
    out[:, :3, :3] = np.stack(
        [
            np.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s], -1),
            np.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s], -1),
            np.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C], -1),
        ],
        axis=-2,
    )
    return out
