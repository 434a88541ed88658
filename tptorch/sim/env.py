"""The simulated Panda scene: reset, observe, track a reference, contacts, success checks.

Robot state (8,) = TCP position (m; the URDF frame ``panda_grasptarget``, 0.105 m from
``panda_hand`` along its z axis, 7 mm short of the fingertips; the fingers' collision meshes
reach 8.25 mm past it), hand orientation quaternion
w-x-y-z, gripper opening (m, distance between the fingers). Object pose (7,) = position of the
body's frame (the box's centre; b1: centre of its cavity at floor level; b2: centre of the floor's
underside; platform: its centre; in general as ``tptorch.sim.config`` describes per shape) +
quaternion w-x-y-z. PyBullet's x-y-z-w order never leaves
this package.

Every :meth:`SimEnv.reset` rebuilds the PyBullet world, so what happens after a reset depends
only on the reset's arguments (this is what makes a seed reproduce a demonstration bit for bit).
"""

from __future__ import annotations

import copy
import functools
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np


def _import_pybullet():
    """Import PyBullet with its build-time banner (printed by C code on file descriptor 2 at
    import) discarded, so that command lines keep their one-line errors on stderr."""
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        import pybullet
        import pybullet_data
        from pybullet_utils import bullet_client
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)
    return pybullet, pybullet_data, bullet_client


pb, pybullet_data, bullet_client = _import_pybullet()

from . import _control_kernel
from . import rotations as rot
from .assets import FINGER_HALF_THICKNESS, FINGER_WIDTH, write_scene_urdfs
from .config import DEFAULTS, load_scene_config, main_object, movable_names, object_names, static_names
from .controller import ImpedanceGains, densify, impedance_torques, impedance_torques_single
from .kinematics import PandaKinematics

ARM_JOINTS = [0, 1, 2, 3, 4, 5, 6]
FINGER_JOINTS = [9, 10]
ALL_JOINTS = ARM_JOINTS + FINGER_JOINTS  # the 9 DoF PyBullet's dynamics calls want
#: Objects of the default scene (an environment's own are ``SimEnv.object_names``).
OBJECT_NAMES = object_names(DEFAULTS)
STATIC_NAMES = static_names(DEFAULTS)
ENVIRONMENT_NAMES = ("table",) + STATIC_NAMES
SHOULDER = np.array([0.0, 0.0, 0.333])
#: Height (m) above the table that inverse kinematics wants the elbow's and the wrist's joint
#: origins (joints 4-6) at when some seed allows it (:meth:`SimEnv.inverse_kinematics`).
ARM_CLEARANCE = 0.06
#: Null-space posture family for a sideways hand (side grasps, insert): the arm as for a top-down
#: grasp with the wrist rolled (joints 5 and 7 about ±2 rad), so the wrist stays above the hand;
#: joint 1 is added the target's bearing from the base (:meth:`SimEnv.track`, ``posture="auto"``).
SIDE_POSTURE = (-0.1, 0.4, -0.3, -2.6, 2.1, 1.6, -2.1)
#: Steps between contact queries: 1 = every simulation step (1 ms), so a short impact's peak
#: (the safety rule of :mod:`tptorch.sim.success` judges peaks) is not missed.
_CONTACT_EVERY = 1


@dataclass
class Contact:
    """A contact of one robot link with one other body, aggregated over a run.

    ``max_force`` (N) is the peak over the run's simulation steps of the normal force summed
    over all contact points of this (link, body) pair at that step; ``peak_time`` (s) is when
    it occurred, ``first_time`` when the pair first touched, ``samples`` the number of steps
    in contact.
    """

    robot_link: str
    other: str
    max_force: float
    first_time: float
    samples: int
    peak_time: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {
            "robot_link": self.robot_link,
            "other": self.other,
            "max_force": round(self.max_force, 3),
            "first_time": round(self.first_time, 3),
            "peak_time": round(self.peak_time, 3),
            "samples": self.samples,
        }


@dataclass
class TrackResult:
    """What happened while tracking a reference; samples at the reference rate.

    times : (T,) s; reference, achieved : (T, 8); objects : name → (T, 7); joints : (T, 9);
    position_error : (T,) m and orientation_error : (T,) rad between reference and achieved;
    contacts : robot contacts with the table, platform, b1 and b2 during the run.
    """

    times: np.ndarray
    reference: np.ndarray
    achieved: np.ndarray
    objects: dict[str, np.ndarray]
    joints: np.ndarray
    position_error: np.ndarray
    orientation_error: np.ndarray
    contacts: list[Contact] = field(default_factory=list)
    environment: tuple[str, ...] = ENVIRONMENT_NAMES

    @property
    def rms_position_error(self) -> float:
        return float(np.sqrt(np.mean(self.position_error**2)))

    @property
    def rms_orientation_error(self) -> float:
        return float(np.sqrt(np.mean(self.orientation_error**2)))

    def environment_contacts(self, others: Sequence[str] | None = None) -> list[Contact]:
        """Contacts with the table and the static objects (or with ``others``)."""
        others = self.environment if others is None else others
        return [c for c in self.contacts if c.other in others]


@dataclass
class Outcome:
    """Physical verdict on a skill execution.

    ``success`` is safe success: the skill's physical goal was reached and the robot never pressed
    on anything (other than with its fingers on the held object) with more than
    ``success.max_contact_force``.
    ``peak_contact_force`` (N) is the largest counted contact force of the run, ``collision``
    whether it exceeded the limit (see :mod:`tptorch.sim.success`).
    """

    success: bool
    reason: str
    contacts: list[Contact] = field(default_factory=list)
    details: dict[str, Any] = field(default_factory=dict)
    peak_contact_force: float = 0.0
    collision: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "reason": self.reason,
            "peak_contact_force": round(float(self.peak_contact_force), 3),
            "collision": bool(self.collision),
            "contacts": [c.as_dict() for c in self.contacts],
            "details": self.details,
        }


def _as_array(x, shape_last: Sequence[int], name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected an array of numbers, got {type(x).__name__}") from None
    if a.ndim == 0 or a.shape[-1] not in shape_last:
        raise ValueError(f"{name}: expected last dimension in {tuple(shape_last)}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf: {a}")
    return a


def pose_from_xyz_yaw(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """(7,) pose from a position and a heading about world z."""
    return np.concatenate([[x, y, z], rot.from_yaw(yaw)])


class SimEnv:
    """One PyBullet world with the Panda and the scene configuration's objects (by default the
    paper's: the box ``o``, the platform, ``b1`` and ``b2``).

    Parameters
    ----------
    scene_config : path to a scene YAML, a dict of overrides, or ``None`` for the defaults.
    gui : open the PyBullet window (references are then played in real time).
    seed : stored for callers that draw random numbers for this environment (the physics
        itself is deterministic and uses no randomness).
    kinematics : how :meth:`track` evaluates the pytorch-kinematics chain and the impedance law
        every control period: ``"compiled"`` (default; one numba call a step for both,
        :mod:`tptorch.sim._control_kernel`, about 6 µs a step under cProfile; the numpy path where numba is missing
        or ``tptorch.settings.NUMERICS.compiled_kernels`` is off),
        ``"numpy"`` (fast single-configuration numpy evaluation of the chain and the numpy
        law, about 0.4 ms a step) or ``"torch"`` (pytorch-kinematics' own batched call).
    """

    def __init__(self, scene_config=None, gui: bool = False, seed: int = 0, kinematics: str = "compiled") -> None:
        self.config = load_scene_config(scene_config)
        if kinematics not in ("compiled", "numpy", "torch"):
            raise ValueError(f"kinematics: expected 'compiled', 'numpy' or 'torch', got {kinematics!r}")
        self.kinematics_backend = kinematics
        self.gui = bool(gui)
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self._asset_dir = tempfile.TemporaryDirectory(prefix="tptorch_sim_")
        self._urdfs = write_scene_urdfs(self._asset_dir.name, self.config)
        self._robot_urdf = str(Path(pybullet_data.getDataPath()) / self.config["robot"]["urdf"])
        self.kin = PandaKinematics(self._robot_urdf, self.config["robot"]["tcp_link"])
        self.gains = ImpedanceGains.from_config(self.config)
        self.gains.joint_lower = self.kin.lower.copy()
        self.gains.joint_upper = self.kin.upper.copy()
        phys = self.config["physics"]
        self.dt = float(phys["time_step"])
        self.reference_rate_hz = float(phys["reference_rate_hz"])
        self.steps_per_sample = int(round(1.0 / (self.dt * self.reference_rate_hz)))
        g = self.config["gripper"]
        self._grip_force = float(g["force"])
        self._grip_vmax = float(g["max_velocity"])
        self._grip_max = float(g["max_opening"])
        self._grip_squeeze = float(g["squeeze"])
        self.object_names = object_names(self.config)
        self.static_names = static_names(self.config)
        self.movable_names = movable_names(self.config)
        #: The single movable object (the paper's box); None if the scene has none or several.
        self.main_object = self.movable_names[0] if len(self.movable_names) == 1 else None
        size = self.config["objects"][self.main_object].get("size") if self.main_object else None
        self.box_size = None if size is None else np.asarray(size, dtype=np.float64)
        self._client = bullet_client.BulletClient(connection_mode=pb.GUI if self.gui else pb.DIRECT)
        # bound once (BulletClient wraps each attribute access anew): read every control period
        self._contact_points = functools.partial(pb.getContactPoints, physicsClientId=self._client._client)
        self.time = 0.0
        self._build()
        self._reset_objects = self.object_poses()

    # ------------------------------------------------------------------------------- building
    def _build(self) -> None:
        c = self._client
        c.resetSimulation()
        c.setGravity(0.0, 0.0, float(self.config["physics"]["gravity"]))
        c.setTimeStep(self.dt)
        c.setPhysicsEngineParameter(numSolverIterations=int(self.config["physics"]["solver_iterations"]), deterministicOverlappingPairs=1)
        self.table_id = c.loadURDF(str(Path(pybullet_data.getDataPath()) / "plane.urdf"))
        # Self-collision is off: it doubles the cost of a step, and the controller keeps the arm
        # in postures far from touching itself.
        self.robot_id = c.loadURDF(self._robot_urdf, [0, 0, 0], [0, 0, 0, 1], useFixedBase=True)
        self.link_names = {-1: c.getBodyInfo(self.robot_id)[0].decode()}
        for j in range(c.getNumJoints(self.robot_id)):
            self.link_names[j] = c.getJointInfo(self.robot_id, j)[12].decode()
        # Torque control needs PyBullet's default velocity motors switched off.
        c.setJointMotorControlArray(self.robot_id, ARM_JOINTS, pb.VELOCITY_CONTROL, forces=[0.0] * 7)
        fr = float(self.config["gripper"]["lateral_friction"])
        for j in FINGER_JOINTS:
            c.changeDynamics(self.robot_id, j, lateralFriction=fr, spinningFriction=0.001)
        gear = c.createConstraint(self.robot_id, 9, self.robot_id, 10, pb.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0])
        c.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50)
        objs = self.config["objects"]
        self.body_ids: dict[str, int] = {}
        for name in self.static_names + self.movable_names:
            pose = pose_from_xyz_yaw(*objs[name]["pose"])
            urdf = objs[name]["urdf"] if objs[name]["shape"] == "urdf" else str(self._urdfs[name])
            static = name in self.static_names
            self.body_ids[name] = c.loadURDF(urdf, pose[:3], rot.to_pybullet(pose[3:]), useFixedBase=static)
            if not static:
                c.changeDynamics(self.body_ids[name], -1, lateralFriction=float(objs[name]["lateral_friction"]), spinningFriction=0.001, rollingFriction=0.0)
        self.body_names = {v: k for k, v in self.body_ids.items()}
        self.body_names[self.table_id] = "table"
        self.body_names[self.robot_id] = "robot"
        self._grip_target = None
        self.time = 0.0

    def close(self) -> None:
        if self._client is not None:
            self._client.disconnect()
            self._client = None
        self._asset_dir.cleanup()

    def __enter__(self) -> "SimEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------- state
    def joint_positions(self) -> np.ndarray:
        """(9,) arm joints (rad) then both finger joints (m)."""
        return np.array([s[0] for s in self._client.getJointStates(self.robot_id, ALL_JOINTS)])

    def joint_velocities(self) -> np.ndarray:
        return np.array([s[1] for s in self._client.getJointStates(self.robot_id, ALL_JOINTS)])

    def robot_state(self) -> np.ndarray:
        """(8,) TCP position, hand quaternion w-x-y-z (w ≥ 0), gripper opening."""
        q = self.joint_positions()
        p, quat, _ = self.kin.tcp(q[:7])
        return np.concatenate([p, quat, [q[7] + q[8]]])

    def object_pose(self, name: str) -> np.ndarray:
        if name not in self.body_ids:
            raise ValueError(f"name: unknown object {name!r}; expected one of {sorted(self.body_ids)}")
        pos, orn = self._client.getBasePositionAndOrientation(self.body_ids[name])
        return np.concatenate([pos, rot.canonical(rot.from_pybullet(orn))])

    def object_poses(self) -> dict[str, np.ndarray]:
        return {n: self.object_pose(n) for n in self.object_names}

    def observe(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(robot state (8,), {name: pose (7,)} for every object of the scene)."""
        return self.robot_state(), self.object_poses()

    def object_velocity(self, name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        lin, ang = self._client.getBaseVelocity(self.body_ids[self._object(name)])
        return np.asarray(lin), np.asarray(ang)

    def _object(self, name: str | None) -> str:
        if name is not None:
            return name
        if self.main_object is None:
            raise ValueError(f"name: this scene has {len(self.movable_names)} movable objects {list(self.movable_names)}; name one")
        return self.main_object

    def support_height(self, x: float, y: float) -> float:
        """Height of the surface under (x, y): the highest static box's top there, or the table (z = 0)."""
        h = 0.0
        for name in self.static_names:
            obj = self.config["objects"][name]
            if obj["shape"] != "box" and not (obj["shape"] == "urdf" and obj.get("size") is not None):
                continue
            px, py, pz, pyaw = obj["pose"]
            sx, sy, sz = obj["size"]
            c, s = math.cos(-pyaw), math.sin(-pyaw)
            lx, ly = c * (x - px) - s * (y - py), s * (x - px) + c * (y - py)
            if abs(lx) <= sx / 2 and abs(ly) <= sy / 2:
                h = max(h, float(pz + sz / 2))
        return h

    def finger_low_offset(self, quaternion, opening) -> np.ndarray:
        """Height of the fingers' lowest point relative to the TCP (m, ≤ 0) for hand
        orientations (..., 4) w-x-y-z and gripper openings (...): the lowest corner of a box
        around both fingers in the hand frame (x: ±FINGER_HALF_THICKNESS; y, the direction the
        fingers move: ±(opening / 2 + FINGER_WIDTH); z: from FINGER_LENGTH behind the TCP to
        FINGER_REACH past it)."""
        q = np.asarray(quaternion, dtype=np.float64)
        w = np.asarray(opening, dtype=np.float64)
        R = rot.to_matrix(q)  # (..., 3, 3)
        col = R[..., 2, :]  # world z of the hand's x, y, z axes
        low = (
            -np.abs(col[..., 0]) * FINGER_HALF_THICKNESS
            - np.abs(col[..., 1]) * (w / 2 + FINGER_WIDTH)
            + np.minimum(col[..., 2] * FINGER_REACH, -col[..., 2] * FINGER_LENGTH)
        )
        return low

    def reference_floor(self, states, clearance: float | None = None) -> np.ndarray:
        """Lowest TCP height (T,) that keeps the fingers' lowest point ``clearance`` (default
        ``controller.support_clearance``) above the support surface under the TCP (the table or
        the platform) for robot states (T, 8). :meth:`tptorch.control.reference_trajectory` raises
        a learned reference to it (``floor=``), so a learned target below a surface cannot drive
        the fingers into it."""
        st = np.asarray(states, dtype=np.float64)
        c = float(self.config["controller"]["support_clearance"]) if clearance is None else float(clearance)
        support = np.array([self.support_height(x, y) for x, y in st[:, :2]])
        return support + c - self.finger_low_offset(st[:, 3:7], np.clip(st[:, 7], 0.0, self._grip_max))

    def box_pose_on_support(self, x: float, y: float, yaw: float = 0.0) -> np.ndarray:
        """(7,) pose of the box lying flat at (x, y) on whatever supports it there."""
        return pose_from_xyz_yaw(x, y, self.support_height(x, y) + self.box_size[2] / 2, yaw)

    # ------------------------------------------------------------------------------- inputs
    def _parse_object_pose(self, pose, name: str = "object_pose") -> np.ndarray:
        a = _as_array(pose, (3, 4, 7), name)
        if a.ndim != 1:
            raise ValueError(f"{name}: expected shape (7,), (4,) = x, y, z, yaw or (3,) = x, y, yaw; got {a.shape}")
        if a.shape[0] == 3:
            return self.box_pose_on_support(a[0], a[1], a[2])
        if a.shape[0] == 4:
            return pose_from_xyz_yaw(*a)
        n = np.linalg.norm(a[3:])
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"{name}: quaternion (w-x-y-z) must have unit norm, got norm {n:.6f}")
        return np.concatenate([a[:3], a[3:] / n])

    def _parse_robot_state(self, state, name: str = "robot_state") -> np.ndarray:
        a = _as_array(state, (8,), name)
        if a.ndim != 1:
            raise ValueError(f"{name}: expected shape (8,), got {a.shape}")
        n = np.linalg.norm(a[3:7])
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"{name}: quaternion (columns 3:7, w-x-y-z) must have unit norm, got {n:.6f}")
        if not 0.0 <= a[7] <= self._grip_max + 1e-9:
            raise ValueError(f"{name}: gripper opening must be in [0, {self._grip_max}] m, got {a[7]}")
        a = a.copy()
        a[3:7] /= n
        self._check_reachable(a[None, :3], name)
        return a

    def _check_reachable(self, positions: np.ndarray, name: str) -> None:
        reach = float(self.config["robot"]["reach"])
        d = np.linalg.norm(positions - SHOULDER, axis=-1)
        bad = np.nonzero(d > reach)[0]
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"{name}: TCP position {np.round(positions[i], 4).tolist()} (sample {i}) is out of "
                f"reach: {d[i]:.3f} m from the shoulder, the Panda reaches {reach} m"
            )
        low = np.nonzero(positions[:, 2] < -0.01)[0]
        if low.size:
            i = int(low[0])
            raise ValueError(
                f"{name}: TCP position {np.round(positions[i], 4).tolist()} (sample {i}) is below "
                "the table (z < -0.01 m); expected z >= 0"
            )

    # ------------------------------------------------------------------------------- IK
    def inverse_kinematics(self, position, quaternion, seed: np.ndarray | None = None, iterations: int = 300,
                           near: np.ndarray | None = None) -> np.ndarray:
        """Arm joints (7,) placing the TCP at the pose; raises ``ValueError`` if unreachable.

        The redundant seventh degree of freedom is pulled towards ``near`` (default: the rest
        posture ``robot.rest_joints``) for the first third of the iterations, then the pose is
        converged exactly; a solution whose elbow or wrist dips below :data:`ARM_CLEARANCE` is
        returned only if no seed gives one clear of the table. Without ``near`` the first clear
        solution is returned; with it, every seed is tried and the clear solution whose elbow and
        wrist (joint origins 3-7) move least from their places at ``near`` wins."""
        target_p = np.asarray(position, dtype=np.float64)
        target_q = rot.normalize(np.asarray(quaternion, dtype=np.float64))
        lo, hi = self.kin.lower, self.kin.upper
        rest = self.gains.rest_joints if near is None else np.asarray(near, dtype=np.float64)
        seeds = [rest if seed is None else np.asarray(seed, dtype=np.float64)]
        rng = np.random.default_rng(12345)  # fixed: IK must not depend on any caller's randomness
        seeds += [np.clip(rest + rng.normal(0, 0.8, 7), lo, hi) for _ in range(12)]
        best = (np.inf, None)
        fallback, fallback_rank = None, None
        near_origins = None if near is None else self.kin.joint_origins(rest)[2:]
        chain = self.kin.compiled_chain() if self.kinematics_backend == "compiled" else None
        for q in seeds:
            q = q.copy()
            if chain is not None:  # the loop below, compiled
                _control_kernel.inverse_kinematics(chain[0], chain[1], target_p, target_q, q, rest, lo, hi, iterations)
            for it in range(0 if chain is not None else iterations):
                p, quat, J = self.kin.tcp(q)
                e = np.concatenate([target_p - p, rot.relative_rotation_vector(quat, target_q)])
                if np.linalg.norm(e[:3]) < 2e-5 and np.linalg.norm(e[3:]) < 2e-4:
                    break
                JJt = J @ J.T + 1e-4 * np.eye(6)
                dq = J.T @ np.linalg.solve(JJt, e)
                N = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
                if it < iterations // 3:  # pull towards the rest posture, then converge exactly
                    dq += N @ (0.1 * (rest - q))
                q = np.clip(q + np.clip(dq, -0.3, 0.3), lo + 1e-3, hi - 1e-3)
            p, quat, _ = self.kin.tcp(q)
            pe = float(np.linalg.norm(target_p - p))
            oe = float(rot.angle_between(quat, target_q))
            if pe < 5e-4 and oe < 5e-3:
                # A branch whose elbow or wrist dips to the table (a low, horizontal hand far from
                # the rest posture's heading) is kept only if no seed gives one clear of it.
                # clear: elbow and wrist above ARM_CLEARANCE, and the wrist not below the TCP
                # (for a sideways hand: the wrist held above it, not hanging towards the table)
                z = self.kin.joint_origins(q)[:, 2]
                clear = float(z[3:6].min()) >= ARM_CLEARANCE and float(z[4:6].min()) >= float(target_p[2])
                if near is None:
                    if clear:
                        return q
                    if fallback is None:
                        fallback = q
                    continue
                # near given: of all seeds' solutions, the clear one whose elbow and wrist move
                # least from where they are at ``near`` (a wrist roll rather than an arm swing)
                moved = np.linalg.norm(self.kin.joint_origins(q)[2:] - near_origins, axis=1).max()
                rank = (not clear, float(moved))
                if fallback is None or rank < fallback_rank:
                    fallback, fallback_rank = q, rank
                continue
            if pe + 0.1 * oe < best[0]:
                best = (pe + 0.1 * oe, (pe, oe))
        if fallback is not None:
            return fallback
        pe, oe = best[1]
        raise ValueError(
            f"robot_state: TCP pose at {np.round(target_p, 4).tolist()} with orientation "
            f"{np.round(target_q, 4).tolist()} (w-x-y-z) is not reachable within the joint limits "
            f"(best IK residual {pe * 1000:.1f} mm, {math.degrees(oe):.1f} deg)"
        )

    def widen_limit_margins(self, q, position, quaternion, goal: float | None = None, iterations: int = 400) -> np.ndarray:
        """Joints (7,) holding the TCP at the pose of ``q`` (``position``, ``quaternion``), moved along
        the arm's self-motion (the Jacobian's null space) until every joint is ``goal`` rad inside its
        limits (default: twice the controller's joint-limit-avoidance band, ``limit_margin``), or as
        far as the self-motion allows; ``q`` itself when it is already clear or when no clear
        solution keeps the elbow and wrist above the table.

        Why: this is the null-space posture the controller pulls towards (:meth:`track`,
        ``posture="auto"``). A posture inside the avoidance band (a sideways hand turned towards b1
        puts joint 5 within 0.07 rad of its limit) leaves the limit spring, which is not projected
        into the null space, pushing against the Cartesian law: a steady-state TCP error of about
        3 mm and 2 degrees, as large as b1's clearance. The self-motion is a continuous move, so
        the arm stays on its branch."""
        q = np.array(q, dtype=np.float64)
        target_p = np.asarray(position, dtype=np.float64)
        target_q = rot.normalize(np.asarray(quaternion, dtype=np.float64))
        lo, hi = self.kin.lower, self.kin.upper
        goal = 2.0 * float(self.gains.limit_margin) if goal is None else float(goal)

        def margins(x):
            return np.minimum(x - lo, hi - x)

        if margins(q).min() >= goal:
            return q
        x = q.copy()
        best, best_min = q, float(margins(q).min())
        chain = self.kin.compiled_chain() if self.kinematics_backend == "compiled" else None
        if chain is not None:  # the loop below, compiled
            out = np.empty(7)
            if _control_kernel.widen_margins(chain[0], chain[1], target_p, target_q, q, lo, hi, goal, iterations, out):
                best = out
        for _ in range(0 if chain is not None else iterations):
            p, quat, J = self.kin.tcp(x)
            e = np.concatenate([target_p - p, rot.relative_rotation_vector(quat, target_q)])
            JJt = J @ J.T + 1e-6 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, e)  # stay on the pose
            m = margins(x)
            # ascend the soft minimum of the margins (the joints nearest a limit weigh most)
            w = np.exp(-(m - m.min()) / 0.05) * np.where(x - lo < hi - x, 1.0, -1.0)
            step = w - J.T @ np.linalg.solve(JJt, J @ w)
            n = float(np.linalg.norm(step))
            if n > 1e-9:
                dq = dq + 0.005 * step / n
            x = np.clip(x + dq, lo + 1e-3, hi - 1e-3)
            p, quat, _ = self.kin.tcp(x)
            on_pose = np.linalg.norm(target_p - p) < 2e-4 and rot.angle_between(quat, target_q) < 2e-3
            if on_pose and margins(x).min() > best_min + 1e-4:
                best, best_min = x.copy(), float(margins(x).min())
                if best_min >= goal:
                    break
        if best is q:
            return q
        z = self.kin.joint_origins(best)[:, 2]
        if float(z[3:6].min()) < ARM_CLEARANCE or float(z[4:6].min()) < float(target_p[2]) - 1e-9:
            z0 = self.kin.joint_origins(q)[:, 2]
            if float(z0[3:6].min()) >= ARM_CLEARANCE and float(z0[4:6].min()) >= float(target_p[2]):
                return q  # widening would bring the elbow or wrist down to the table
        return best

    # ------------------------------------------------------------------------------- reset
    def reset(
        self,
        object_pose=None,
        robot_state=None,
        joints=None,
        settle_s: float = 0.3,
        check_overlap: bool = True,
        ik_seed=None,
        object_poses: Mapping | None = None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Rebuild the world and place the robot and the box; returns :meth:`observe`.

        Parameters
        ----------
        object_pose : the single movable object's pose: (7,) position + quaternion w-x-y-z, (4,)
            x, y, z, yaw, or (3,) x, y, yaw (lying flat on its support); default from the config.
        object_poses : {name: pose} for any movable objects (same forms), instead of or besides
            ``object_pose``; the others start at their configured poses.
        robot_state : (8,) TCP pose + gripper opening, solved by IK (nearest the rest posture).
        joints : (9,) or (7,) joint positions, instead of ``robot_state``.
        settle_s : seconds of holding still afterwards (the box settles, transients decay).
        ik_seed : (7,) joints to start the IK from (picks the arm's branch); default rest.
        """
        if robot_state is not None and joints is not None:
            raise ValueError("reset: give robot_state or joints, not both")
        placed = {n: pose_from_xyz_yaw(*self.config["objects"][n]["pose"]) for n in self.movable_names}
        if object_pose is not None:
            placed[self._object(None)] = self._parse_object_pose(object_pose)
        for n, p in (object_poses or {}).items():
            if n not in self.movable_names:
                raise ValueError(f"object_poses: {n!r} is not a movable object; expected one of {list(self.movable_names)}")
            placed[n] = self._parse_object_pose(p, f"object_poses[{n!r}]")
        if robot_state is not None:
            rs = self._parse_robot_state(robot_state)
            seed = None if ik_seed is None else _as_array(ik_seed, (7,), "ik_seed")
            q = np.concatenate([self.inverse_kinematics(rs[:3], rs[3:7], seed=seed), [rs[7] / 2, rs[7] / 2]])
        elif joints is not None:
            j = _as_array(joints, (7, 9), "joints")
            q = np.concatenate([j, [self._grip_max / 2] * 2]) if j.shape[0] == 7 else j.copy()
        else:
            q = np.concatenate([self.gains.rest_joints, [self._grip_max / 2] * 2])
        self._build()
        c = self._client
        for j, v in zip(ALL_JOINTS, q):
            c.resetJointState(self.robot_id, j, float(v), 0.0)
        for n, p in placed.items():
            c.resetBasePositionAndOrientation(self.body_ids[n], p[:3].tolist(), rot.to_pybullet(p[3:]))
        if check_overlap:
            for n, p in placed.items():
                self._check_placement(p, n)
        self._set_gripper(q[7] + q[8], force=True)
        if settle_s > 0:
            self.hold(settle_s)
        self._reset_objects = self.object_poses()
        return self.observe()

    def _check_placement(self, o_pose: np.ndarray, name: str) -> None:
        o = self.body_ids[name]
        others = [("table", self.table_id)] + [(n, self.body_ids[n]) for n in self.object_names if n != name]
        size = self.config["objects"][name].get("size")
        kind = "box" if self.config["objects"][name]["shape"] == "box" else "object"
        for other, bid in others:
            depth = self._penetration(o, bid)
            if depth > 0.002:
                hint = (f" (e.g. put it on top: z = {self.support_height(o_pose[0], o_pose[1]) + size[2] / 2:.3f})"
                        if size is not None else "")
                raise ValueError(
                    f"object_pose: {kind} {name} at {np.round(o_pose[:3], 4).tolist()} penetrates {other} by "
                    f"{depth * 1000:.1f} mm; objects must not be placed inside each other{hint}"
                )
        depth = self._penetration(o, self.robot_id)
        if depth > 0.002:
            raise ValueError(
                f"object_pose: {kind} {name} at {np.round(o_pose[:3], 4).tolist()} overlaps the robot by "
                f"{depth * 1000:.1f} mm; move the object or the robot"
            )

    def _closest(self, a: int, b: int):
        pts = self._client.getClosestPoints(a, b, 0.0)
        return pts if pts else None

    def _penetration(self, a: int, b: int) -> float:
        pts = self._client.getClosestPoints(a, b, 0.0)
        return max((-p[8] for p in pts), default=0.0)

    def reset_in_hand(self, grasp: str, robot_state, settle_s: float = 0.4, ik_seed=None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Rebuild the world with the box held in the hand (set-up for translate/insert/drop).

        Parameters
        ----------
        grasp : ``"top"`` or ``"side"`` — how the box sits in the hand (see :func:`box_in_hand`).
        robot_state : (8,) or (7,) TCP pose; the gripper opening is taken from the box.
        ik_seed : (7,) joints to start the IK from (picks the arm's branch).
        """
        if grasp not in GRASPS:
            raise ValueError(f"grasp: expected one of {sorted(GRASPS)}, got {grasp!r}")
        held = self._object(None)
        a = _as_array(robot_state, (7, 8), "robot_state")
        width = float(self.box_size[1])
        rs = self._parse_robot_state(np.concatenate([a[:7], [width]]))
        box = box_in_hand(rs[:3], rs[3:7], grasp, self.config)
        seed = None if ik_seed is None else _as_array(ik_seed, (7,), "ik_seed")
        q = np.concatenate([self.inverse_kinematics(rs[:3], rs[3:7], seed=seed), [width / 2 + 0.001] * 2])
        self._build()
        c = self._client
        for j, v in zip(ALL_JOINTS, q):
            c.resetJointState(self.robot_id, j, float(v), 0.0)
        c.resetBasePositionAndOrientation(self.body_ids[held], box[:3].tolist(), rot.to_pybullet(box[3:]))
        for name in ("table",) + self.static_names:
            bid = self.table_id if name == "table" else self.body_ids[name]
            if self._penetration(self.body_ids[held], bid) > 0.002 or self._penetration(self.robot_id, bid) > 0.002:
                raise ValueError(
                    f"robot_state: holding the box ({grasp} grasp) at {np.round(rs[:3], 4).tolist()} "
                    f"puts the robot or the box inside {name}"
                )
        self._set_gripper(width, force=True)
        self.hold(settle_s, gripper=width)
        if not self.fingers_touch(held):
            raise RuntimeError(f"reset_in_hand: the {grasp} grasp set-up did not end with both fingers on the box")
        self._reset_objects = self.object_poses()
        return self.observe()

    # ------------------------------------------------------------------------------- control
    def _set_gripper(self, reference_opening: float, force: bool = False) -> None:
        g, m = float(reference_opening), self._grip_max
        target = min(max((g - self._grip_squeeze) * m / (m - self._grip_squeeze), 0.0), m)  # = gripper_command
        if not force and self._grip_target is not None and abs(target - self._grip_target) < 1e-6:
            return
        self._grip_target = target
        for j in FINGER_JOINTS:
            self._client.setJointMotorControl2(
                self.robot_id, j, pb.POSITION_CONTROL, targetPosition=target / 2,
                force=self._grip_force, maxVelocity=self._grip_vmax,
            )

    def _current_posture(self) -> np.ndarray:
        return self.joint_positions()[:7]

    def hold(self, seconds: float, gripper: float | None = None) -> TrackResult:
        """Hold the current TCP pose (and gripper, unless given) for ``seconds``."""
        state = self.robot_state()
        if gripper is not None:
            state[7] = gripper
        n = max(2, int(round(seconds * self.reference_rate_hz)) + 1)
        return self.track(np.repeat(state[None], n, axis=0), feedforward=False, check=False, posture=self._current_posture())

    def track(
        self,
        reference,
        velocity=None,
        feedforward: bool = True,
        check: bool = True,
        posture="auto",
    ) -> TrackResult:
        """Track a reference given at the reference rate (50 Hz) with the impedance controller.

        Parameters
        ----------
        reference : (T, 8) robot states (TCP position, quaternion w-x-y-z, gripper opening).
            Sample 0 is the target at the current instant; the run lasts (T - 1) / 50 s.
        velocity : optional (T, 6) feed-forward twist (linear m/s, angular rad/s, world frame),
            held over each interval. Without it, ``feedforward`` uses the reference's own
            finite-difference twist.
        check : validate the reference (shape, finite, unit quaternions, within reach).
        posture : the null-space posture (7,) joint angles; ``"auto"`` (default) = the IK
            solution of the reference's last pose nearest the arm's current joints, which keeps
            the redundant arm on the branch it starts on (for a side grasp from a top-down start,
            a wrist held above the table), moved off the joint limits for a sideways hand
            (:meth:`widen_limit_margins`); ``"rest"`` = ``robot.rest_joints`` of the config.

        Returns
        -------
        :class:`TrackResult` with one sample per reference sample.
        """
        ref = self._check_reference(reference, velocity) if check else np.asarray(reference, dtype=np.float64)
        vel = None if velocity is None else np.asarray(velocity, dtype=np.float64)
        gains = self._posture_gains(ref, posture)
        dense = densify(ref, self.steps_per_sample, self.dt, vel, feedforward)
        T = ref.shape[0]
        s = self.steps_per_sample
        c = _RawClient(self._client)
        rid = self.robot_id
        kin = self.kin
        zeros9 = [0.0] * 9
        achieved = np.empty((T, 8))
        joints = np.empty((T, 9))
        obj_ids = [(n, self.body_ids[n]) for n in self.object_names]
        objects = {n: np.empty((T, 7)) for n in self.object_names}
        contacts: dict[tuple[str, str], Contact] = {}
        env_ids = {self.table_id: "table", **{self.body_ids[n]: n for n in self.object_names}}
        n_steps = (T - 1) * s
        t0 = self.time
        wall0 = time.perf_counter()
        torch_backend = self.kinematics_backend == "torch"
        chain = kin.compiled_chain() if self.kinematics_backend == "compiled" else None
        if chain is not None:  # one compiled call a step: kinematics and the impedance law
            scalars, joint_gains = _control_kernel.pack_gains(gains)
            pose, J, tau = np.empty(7), np.empty((6, 7)), np.empty(7)
        for k in range(n_steps + 1):
            states = c.getJointStates(rid, ALL_JOINTS)
            q = [st[0] for st in states]
            if chain is not None:
                qv = np.array(q)
                if k == n_steps:
                    _control_kernel.tcp_pose(chain[0], chain[1], qv, pose, J)
                else:
                    qd = [st[1] for st in states]
                    bias = c.calculateInverseDynamics(rid, q, qd, zeros9)
                    _control_kernel.impedance_step(chain[0], chain[1], scalars, joint_gains, qv, np.array(qd),
                                                   np.array(bias), dense.position, dense.quaternion, dense.twist,
                                                   k, pose, J, tau)
                p, quat = pose[:3], pose[3:]
            else:
                qa = np.array(q[:7])
                if torch_backend:
                    p, quat, J = kin.tcp(qa[None], backend="torch")
                    p, quat, J = p[0], quat[0], J[0]
                else:
                    p, quat, J = kin.tcp(qa)
            if k % s == 0:
                i = k // s
                achieved[i, :3] = p
                achieved[i, 3:7] = quat
                achieved[i, 7] = q[7] + q[8]
                joints[i] = q
                for n, bid in obj_ids:
                    pos, orn = c.getBasePositionAndOrientation(bid)
                    objects[n][i, :3] = pos
                    objects[n][i, 3:] = (orn[3], orn[0], orn[1], orn[2])
                if self.gui:
                    lag = (self.time - t0) - (time.perf_counter() - wall0)
                    if lag > 0:
                        time.sleep(lag)
            if k == n_steps:
                break
            if chain is None:
                qd = [st[1] for st in states]
                bias = c.calculateInverseDynamics(rid, q, qd, zeros9)
                tau = impedance_torques_single(
                    gains, qa, np.array(qd[:7]), p, quat, J,
                    dense.position[k], dense.quaternion[k], dense.twist[k], np.array(bias[:7]),
                )
            c.setJointMotorControlArray(rid, ARM_JOINTS, pb.TORQUE_CONTROL, forces=tau.tolist())
            self._set_gripper(dense.gripper[k])
            c.stepSimulation()
            self.time += self.dt
            if k % _CONTACT_EVERY == 0:
                self._collect_contacts(contacts, env_ids)
        return self._finish(ref, achieved, objects, joints, contacts, t0)

    def _posture_gains(self, ref: np.ndarray, posture) -> ImpedanceGains:
        if isinstance(posture, str):
            if posture == "rest":
                return self.gains
            if posture != "auto":
                raise ValueError(f"posture: expected 'auto', 'rest' or (7,) joint angles, got {posture!r}")
            # The IK solution of the last pose nearest the arm's current joints: the arm stays
            # on the branch it is on (a side grasp from a top-down start keeps its wrist above
            # the table instead of swinging over to the branch nearest the rest posture).
            now = self._current_posture()
            near = now
            sideways = abs(float(rot.rotate(ref[-1, 3:7], [0.0, 0.0, 1.0])[2])) < 0.5
            if sideways:
                # a sideways hand: the wrist-roll family (wrist above the hand), turned to the target
                near = np.array(SIDE_POSTURE, dtype=np.float64)
                near[0] += math.atan2(float(ref[-1, 1]), float(ref[-1, 0]))
            key = tuple(np.round(ref[-1, :7], 9)) + tuple(np.round(near, 6))
            cache = getattr(self, "_posture_cache", {})
            if key not in cache:
                try:
                    q_end = self.inverse_kinematics(ref[-1, :3], ref[-1, 3:7], seed=near, near=near)
                    # A sideways hand: the same pose, moved along the arm's self-motion off its
                    # joint limits (b1's slot needs the accuracy). Not for a top-down hand: close
                    # to the base (x = 0.3) the elbow sits inside the band and clearing it takes
                    # a self-motion of about 1 rad per joint, whose null-space pull during the
                    # descent drove a finger into the table (109 N); without it the grasp is clean.
                    cache[key] = self.widen_limit_margins(q_end, ref[-1, :3], ref[-1, 3:7]) if sideways else q_end
                except ValueError:
                    cache[key] = now
                self._posture_cache = cache if len(cache) < 256 else {key: cache[key]}
            target = cache[key]
        else:
            target = _as_array(posture, (7,), "posture")
        g = copy.copy(self.gains)
        g.rest_joints = np.asarray(target, dtype=np.float64)
        return g

    def _collect_contacts(self, contacts: dict, env_ids: dict) -> None:
        """Add this step's robot contacts to ``contacts`` {(link, body): Contact}: the normal
        forces of all touching points of a (link, body) pair are summed, and the pair's peak
        of that sum over the run is kept."""
        points = self._contact_points(bodyA=self.robot_id)
        if not points:
            return
        step: dict[tuple[str, str], float] = {}
        for pt in points:
            other = env_ids.get(pt[2])
            # PyBullet also lists points within its contact margin; only touching ones count.
            if other is None or pt[8] > 0.0:
                continue
            key = (self.link_names.get(pt[3], str(pt[3])), other)
            step[key] = step.get(key, 0.0) + float(pt[9])
        now = round(self.time, 6)
        for key, f in step.items():
            ct = contacts.get(key)
            if ct is None:
                contacts[key] = Contact(key[0], key[1], f, now, 1, now)
                continue
            if f > ct.max_force:
                ct.max_force, ct.peak_time = f, now
            ct.samples += 1

    def _finish(self, ref, achieved, objects, joints, contacts, t0) -> TrackResult:
        achieved[:, 3:7] = continuous_quaternions(achieved[:, 3:7])
        for n in objects:
            objects[n][:, 3:] = continuous_quaternions(objects[n][:, 3:])
        T = ref.shape[0]
        times = t0 + np.arange(T) / self.reference_rate_hz
        pos_err = np.linalg.norm(ref[:, :3] - achieved[:, :3], axis=1)
        ori_err = rot.angle_between(ref[:, 3:7], achieved[:, 3:7])
        return TrackResult(times, ref, achieved, objects, joints, pos_err, ori_err, list(contacts.values()),
                           ("table",) + self.static_names)

    def _check_reference(self, reference, velocity) -> np.ndarray:
        ref = _as_array(reference, (8,), "reference")
        if ref.ndim != 2 or ref.shape[0] < 2:
            raise ValueError(f"reference: expected shape (T, 8) with T >= 2, got {ref.shape}")
        n = np.linalg.norm(ref[:, 3:7], axis=1)
        bad = np.nonzero(np.abs(n - 1.0) > 1e-3)[0]
        if bad.size:
            raise ValueError(
                f"reference: quaternion (columns 3:7, w-x-y-z) must have unit norm; sample "
                f"{int(bad[0])} has norm {n[bad[0]]:.6f}"
            )
        ref = ref.copy()
        # Renormalise only rows that need it, so an already-normalised reference (e.g. one read
        # back from a demonstration) is used bit for bit and replays reproduce exactly.
        off = np.abs(n - 1.0) > 1e-12
        ref[off, 3:7] /= n[off, None]
        if (ref[:, 7] < -1e-6).any() or (ref[:, 7] > self._grip_max + 1e-6).any():
            raise ValueError(f"reference: gripper opening (column 7) must be in [0, {self._grip_max}] m")
        self._check_reachable(ref[:, :3], "reference")
        if velocity is not None:
            v = _as_array(velocity, (6,), "velocity")
            if v.shape != (ref.shape[0], 6):
                raise ValueError(f"velocity: expected shape ({ref.shape[0]}, 6), got {v.shape}")
        return ref

    # ------------------------------------------------------------------------------- contacts
    @property
    def finger_links(self) -> tuple[str, ...]:
        """Names of the robot's finger links (the only links allowed to press on the held object)."""
        return tuple(self.link_names[j] for j in FINGER_JOINTS)

    def fingers_touch(self, name: str | None = None) -> bool:
        """Both fingers are in contact with object ``name`` (default: the single movable object)."""
        bid = self.body_ids[self._object(name)]
        c = self._client
        return all(len(c.getContactPoints(self.robot_id, bid, j, -1)) > 0 for j in FINGER_JOINTS)

    def robot_touches(self, name: str | None = None) -> bool:
        return len(self._client.getContactPoints(self.robot_id, self.body_ids[self._object(name)])) > 0

    def current_contacts(self) -> list[Contact]:
        contacts: dict = {}
        env_ids = {self.table_id: "table", **{self.body_ids[n]: n for n in self.object_names}}
        self._collect_contacts(contacts, env_ids)
        return list(contacts.values())

    # ------------------------------------------------------------------------------- success
    def check_success(self, skill: str, result: TrackResult | None = None, start_objects=None, destination=None, held: str | None = None) -> Outcome:
        """Judge the skill physically from the current state and the run's contacts, safety
        included (see :mod:`tptorch.sim.success`)."""
        from .success import check_success

        return check_success(self, skill, result=result, start_objects=start_objects, destination=destination, held=held)

    # ------------------------------------------------------------------------------- images
    def snapshot(self, path: str | Path, width: int | None = None, height: int | None = None) -> Path:
        """Render the scene with the configured camera and save it as PNG."""
        import matplotlib.image

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        matplotlib.image.imsave(path, self.render(width, height))
        return path

    def render(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """The scene seen by the configured camera: an RGB image (height, width, 3) uint8."""
        cam = self.config["camera"]
        w = int(width or cam["width"])
        h = int(height or cam["height"])
        c = self._client
        view = c.computeViewMatrixFromYawPitchRoll(cam["target"], cam["distance"], cam["yaw"], cam["pitch"], 0.0, 2)
        proj = c.computeProjectionMatrixFOV(50.0, w / h, 0.02, 5.0)
        renderer = pb.ER_BULLET_HARDWARE_OPENGL if self.gui else pb.ER_TINY_RENDERER
        img = c.getCameraImage(w, h, view, proj, renderer=renderer)
        rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (h, w, 4))
        return np.ascontiguousarray(rgba[:, :, :3])

    def show_recorded(self, result: TrackResult, i: int) -> None:
        """Put the robot and the objects where ``result`` recorded them at sample ``i`` (for replays;
        velocities are zeroed, so call :meth:`reset` before simulating again)."""
        c = self._client
        for j, v in zip(ALL_JOINTS, result.joints[i]):
            c.resetJointState(self.robot_id, j, float(v), 0.0)
        for n, poses in result.objects.items():
            if n in self.body_ids:
                c.resetBasePositionAndOrientation(self.body_ids[n], poses[i, :3].tolist(), rot.to_pybullet(poses[i, 3:]))


class _RawClient:
    """PyBullet functions bound to one physics client once (BulletClient re-wraps every
    attribute access in a new partial, a few µs that matter at 1 kHz)."""

    def __init__(self, client) -> None:
        cid = client._client
        for name in ("getJointStates", "getBasePositionAndOrientation", "calculateInverseDynamics", "setJointMotorControlArray", "stepSimulation"):
            setattr(self, name, functools.partial(getattr(pb, name), physicsClientId=cid))


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip signs along a (T, 4) sequence so consecutive samples share a hemisphere (first w ≥ 0)."""
    q = np.array(q, dtype=np.float64)
    if q.shape[0] == 0:
        return q
    q[0] = rot.canonical(q[0])
    dots = np.sum(q[1:] * q[:-1], axis=1)
    # Cumulative sign: a flip at sample i propagates to every later one.
    raw = np.sum(q[1:] * q[:-1], axis=1)
    signs = np.ones(q.shape[0])
    for i in range(1, q.shape[0]):
        if np.dot(q[i], q[i - 1] * signs[i - 1]) < 0:
            signs[i] = -1.0
    del dots, raw
    return q * signs[:, None]


# ----------------------------------------------------------------------------------- grasps
GRASPS = ("top", "side")


def side_hand_orientation(approach_yaw: float, pitch: float) -> np.ndarray:
    """Hand quaternion for a side grasp: approach along heading ``approach_yaw``, pitched down by
    ``pitch``, fingers spreading horizontally (hand x pointing up, hand y = -world y at heading 0).

    This is :func:`top_hand_orientation` (``approach_yaw``) pitched up by 90° - ``pitch`` about
    the hand's y axis — a plain wrist pitch, so a teacher can turn a top-down hand sideways on the
    way to the box. (The other choice, hand x down, is the same grip for the symmetric Panda
    gripper but differs from top-down by a further 180° twist about the approach axis, which runs
    joint 7 into its limit.)"""
    ct, st = math.cos(pitch), math.sin(pitch)
    z = np.array([ct, 0.0, -st])
    y = np.array([0.0, -1.0, 0.0])
    x = np.cross(y, z)
    R0 = np.stack([x, y, z], axis=1)
    Rz = rot.to_matrix(rot.from_yaw(approach_yaw))
    return rot.from_matrix(Rz @ R0)


def top_hand_orientation(yaw: float) -> np.ndarray:
    """Hand quaternion pointing straight down with the hand's x axis at heading ``yaw``."""
    return rot.multiply(rot.from_yaw(yaw), np.array([0.0, 1.0, 0.0, 0.0]))


def box_in_hand(tcp_position, tcp_quaternion, grasp: str, config: Mapping) -> np.ndarray:
    """World pose (7,) of the box when held with ``grasp`` at the given TCP pose.

    top: box centre ``demonstrator.top_grasp_height`` past the TCP along the hand's z axis, box x
    along hand x, box z against hand z (the fingers pinch the box's narrow sides). side: the fingertips are ``side_grip_depth`` past the box's rear face,
    box x along the horizontal approach, box bottom 2 mm below the lowest fingertip point.
    """
    p = np.asarray(tcp_position, dtype=np.float64)
    qh = rot.normalize(np.asarray(tcp_quaternion, dtype=np.float64))
    if grasp == "top":
        q_box = rot.multiply(qh, np.array([0.0, 1.0, 0.0, 0.0]))
        h = float(config["demonstrator"]["top_grasp_height"])
        return np.concatenate([p + h * rot.rotate(qh, [0.0, 0.0, 1.0]), rot.canonical(q_box)])
    if grasp == "side":
        size = np.asarray(config["objects"][main_object(config, "box_in_hand")]["size"], dtype=np.float64)
        pitch = float(config["demonstrator"]["side_pitch"])
        depth = float(config["demonstrator"]["side_grip_depth"])
        # In the hand frame of side_hand_orientation(0, pitch), box axes are world axes.
        R0 = rot.to_matrix(side_hand_orientation(0.0, pitch))
        q_rel = rot.from_matrix(R0.T)
        forward = TIP_OFFSET * math.cos(pitch) - depth + size[0] / 2
        down = side_tcp_height(pitch) - size[2] / 2
        p_rel = R0.T @ np.array([forward, 0.0, -down])
        return np.concatenate([p + rot.rotate(qh, p_rel), rot.canonical(rot.multiply(qh, q_rel))])
    raise ValueError(f"grasp: expected one of {GRASPS}, got {grasp!r}")


#: Distance from the TCP to the fingertips along the hand's z axis (m). (The fingers' collision
#: meshes reach a little further, :data:`FINGER_REACH`.)
TIP_OFFSET = 0.007
#: Distance from the TCP to the lowest point of the fingers' collision meshes along the hand's z
#: axis (m), measured in PyBullet (closest points of a top-down hand to the table).
FINGER_REACH = 0.00825
#: From the TCP back towards the hand (m): with FINGER_WIDTH and FINGER_HALF_THICKNESS
#: (:mod:`tptorch.sim.assets`, PyBullet-free for planning), bounds for :meth:`SimEnv.finger_low_offset`.
FINGER_LENGTH = 0.055


def side_tcp_height(pitch: float, clearance: float = 0.002) -> float:
    """Height of the TCP above the support during a side grasp (lowest finger point at ``clearance``)."""
    return clearance + TIP_OFFSET * math.sin(pitch) + FINGER_HALF_THICKNESS * math.cos(pitch)


def track_batch(envs: Sequence[SimEnv], references, feedforward: bool = True, kinematics: str = "torch", posture="auto") -> list[TrackResult]:
    """Track one reference per environment, stepping all environments together.

    Each control step reads every environment's joints, evaluates the TCP kinematics of all of
    them in **one** batched call (pytorch-kinematics by default), applies the impedance law to the
    whole batch at once and then steps each PyBullet world.

    Parameters
    ----------
    envs : B environments (each its own PyBullet world).
    references : (B, T, 8) references at the reference rate, one per environment.
    kinematics : ``"torch"`` (pytorch-kinematics, batched) or ``"numpy"``.
    posture : ``"auto"``, ``"rest"`` (as in :meth:`SimEnv.track`), (7,) or (B, 7) joint angles.
    """
    if len(envs) == 0:
        raise ValueError("envs: expected at least one environment")
    refs = [envs[b]._check_reference(r, None) for b, r in enumerate(references)]
    if len({r.shape[0] for r in refs}) != 1 or len(refs) != len(envs):
        raise ValueError("references: expected one (T, 8) reference per environment, all of the same T")
    B, T = len(envs), refs[0].shape[0]
    s = envs[0].steps_per_sample
    dense = [densify(r, s, e.dt, None, feedforward) for e, r in zip(envs, refs)]
    dpos = np.stack([d.position for d in dense], axis=1)
    dquat = np.stack([d.quaternion for d in dense], axis=1)
    dtwist = np.stack([d.twist for d in dense], axis=1)
    dgrip = np.stack([d.gripper for d in dense], axis=1)
    gains = copy.copy(envs[0].gains)
    if isinstance(posture, str):
        gains.rest_joints = np.stack([e._posture_gains(r, posture).rest_joints for e, r in zip(envs, refs)])
    else:
        gains.rest_joints = _as_array(posture, (7,), "posture") * np.ones((B, 7))
    kin = envs[0].kin
    clients = [_RawClient(e._client) for e in envs]
    rids = [e.robot_id for e in envs]
    zeros9 = [0.0] * 9
    achieved = np.empty((T, B, 8))
    joints = np.empty((T, B, 9))
    objects = [{n: np.empty((T, 7)) for n in e.object_names} for e in envs]
    obj_ids = [[(n, e.body_ids[n]) for n in e.object_names] for e in envs]
    contacts = [dict() for _ in envs]
    env_ids = [{e.table_id: "table", **{e.body_ids[n]: n for n in e.object_names}} for e in envs]
    t0 = [e.time for e in envs]
    Q = np.empty((B, 9))
    QD = np.empty((B, 9))
    bias = np.empty((B, 7))
    n_steps = (T - 1) * s
    for k in range(n_steps + 1):
        for b in range(B):
            st = clients[b].getJointStates(rids[b], ALL_JOINTS)
            Q[b] = [x[0] for x in st]
            QD[b] = [x[1] for x in st]
        p, quat, J = kin.tcp(Q[:, :7], backend=kinematics)
        if k % s == 0:
            i = k // s
            achieved[i, :, :3] = p
            achieved[i, :, 3:7] = quat
            achieved[i, :, 7] = Q[:, 7] + Q[:, 8]
            joints[i] = Q
            for b in range(B):
                for n, bid in obj_ids[b]:
                    pos, orn = clients[b].getBasePositionAndOrientation(bid)
                    objects[b][n][i, :3] = pos
                    objects[b][n][i, 3:] = (orn[3], orn[0], orn[1], orn[2])
        if k == n_steps:
            break
        for b in range(B):
            bias[b] = clients[b].calculateInverseDynamics(rids[b], Q[b].tolist(), QD[b].tolist(), zeros9)[:7]
        tau = impedance_torques(gains, Q[:, :7], QD[:, :7], p, quat, J, dpos[k], dquat[k], dtwist[k], bias)
        for b in range(B):
            clients[b].setJointMotorControlArray(rids[b], ARM_JOINTS, pb.TORQUE_CONTROL, forces=tau[b].tolist())
            envs[b]._set_gripper(dgrip[k, b])
            clients[b].stepSimulation()
            envs[b].time += envs[b].dt
            if k % _CONTACT_EVERY == 0:
                envs[b]._collect_contacts(contacts[b], env_ids[b])
    return [envs[b]._finish(refs[b], achieved[:, b].copy(), objects[b], joints[:, b].copy(), contacts[b], t0[b]) for b in range(B)]
