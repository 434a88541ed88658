"""Planning scenes from the scene configuration (no simulator needed).

A planning scene is the state s_0 the planner sees: the robot's end-effector state and the poses
of ``o``, ``b1`` and ``b2``. The robot starts at the *home* state: the centre of the
demonstrator's ``start_region``, hand pointing down (heading 0), gripper open — where the
demonstrations of the first skills started. The box rests on whatever supports it at (x, y):
the platform's top inside its footprint, else the table.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from typing import Mapping, Optional

import torch
from torch import Tensor

from ..planning.free_parameters import pose_from_vector

#: Hand pointing straight down (180° about x), w-x-y-z.
DOWN = (0.0, 1.0, 0.0, 0.0)


@contextlib.contextmanager
def stdout_to_stderr(discard: bool = False):
    """Send file descriptor 1 to stderr (or, with ``discard``, to /dev/null) for the duration
    (PyBullet prints banners on stdout when imported and connected, which would break
    one-JSON-line outputs)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved, saved_err = os.dup(1), os.dup(2)
    try:
        if discard:  # PyBullet's import banner goes to stderr: discard both
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.dup2(null, 2)
            os.close(null)
        else:
            os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        _flush_c_stdout()  # C printf output is buffered when stdout is a pipe: flush it here
        os.dup2(saved, 1)
        os.dup2(saved_err, 2)
        os.close(saved)
        os.close(saved_err)


def _flush_c_stdout() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to reach (not POSIX): nothing buffered there
        pass


def load_config(path=None) -> dict:
    # Importing tptorch.sim imports PyBullet, whose build-time banner would be a second line
    # before any one-line error; the scene config itself is yaml + validation only.
    with stdout_to_stderr(discard=True):
        from ..sim.config import load_scene_config

    return load_scene_config(path)


def _yaw_pose(x, y, z, yaw) -> Tensor:
    return pose_from_vector(torch.tensor([float(x), float(y), float(z), float(yaw)], dtype=torch.float64))


def home_state(config: Mapping) -> Tensor:
    """The robot's home state (8,): centre of the start region, hand down, gripper open."""
    r = config["demonstrator"]["start_region"]
    pos = torch.tensor([sum(r[k]) / 2 for k in ("x", "y", "z")], dtype=torch.float64)
    q = torch.tensor(DOWN, dtype=torch.float64)
    grip = torch.tensor([float(config["gripper"]["max_opening"])], dtype=torch.float64)
    return torch.cat([pos, q, grip])


def support_height(config: Mapping, x, y) -> Tensor:
    """Height of the supporting surface at (x, y) (platform top or table), elementwise."""
    x = torch.as_tensor(x, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    p = config["objects"]["platform"]
    cx, cy, cz, yaw = p["pose"]
    sx, sy, sz = p["size"]
    dx, dy = x - cx, y - cy
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    inside = (lx.abs() <= sx / 2) & (ly.abs() <= sy / 2)
    top = cz + sz / 2
    return torch.where(inside, torch.full_like(x, top), torch.zeros_like(x))


def rests_on_one_surface(config: Mapping, x, y, yaw=0.0, margin: float = 0.005) -> Tensor:
    """Whether the box lying flat at (x, y) with heading ``yaw`` has its whole footprint, grown by
    ``margin`` (m), on one surface: on the platform's top, or on the table clear of the platform.
    This is conservative: a box whose centre is at the rim tumbles off, one on the table that
    overlaps the platform is pushed away (tests/test_sim_physics.py), and one overhanging the rim
    is not where any skill was shown. Elementwise → bool tensor."""
    x = torch.as_tensor(x, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    yaw = torch.as_tensor(yaw, dtype=torch.float64).expand_as(x)
    hx, hy = (float(v) / 2 + margin for v in config["objects"]["o"]["size"][:2])
    c, s = torch.cos(yaw), torch.sin(yaw)
    centre = support_height(config, x, y)
    same = torch.ones_like(x, dtype=torch.bool)
    for ax, ay in ((hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy)):
        same &= support_height(config, x + c * ax - s * ay, y + s * ax + c * ay) == centre
    return same


def box_pose(config: Mapping, x, y, yaw=0.0, z: Optional[float] = None) -> Tensor:
    """Pose (..., 7) of the box lying flat at (x, y) with heading ``yaw`` (z from the support if None)."""
    x = torch.as_tensor(x, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    half = float(config["objects"]["o"]["size"][2]) / 2
    zz = support_height(config, x, y) + half if z is None else torch.full_like(x, float(z))
    yaw = torch.as_tensor(yaw, dtype=torch.float64).expand_as(x)
    return pose_from_vector(torch.stack([x, y, zz, yaw], -1))


def platform_corners(config: Mapping):
    """The platform's footprint as a (4, 2) numpy array of (x, y) corners (for figures)."""
    import numpy as np

    p = config["objects"]["platform"]
    cx, cy, _, yaw = p["pose"]
    sx, sy = p["size"][:2]
    corners = np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return corners @ R.T + np.array([cx, cy])


def container_poses(config: Mapping) -> dict[str, Tensor]:
    """Poses of the static objects ``b1``, ``b2`` and ``platform`` from the scene configuration."""
    out = {}
    for name in ("b1", "b2", "platform"):
        x, y, z, yaw = config["objects"][name]["pose"]
        out[name] = _yaw_pose(x, y, z, yaw)
    return out


def planning_scene(config: Mapping, object_poses: Tensor, robot_state: Optional[Tensor] = None):
    """Batched planning scene for B box poses ``(B, 7)`` → ``(robot (B, 8), objects {name: (B, 7)})``."""
    B = object_poses.shape[0]
    robot = (home_state(config) if robot_state is None else torch.as_tensor(robot_state, dtype=torch.float64))
    robot = robot.expand(B, 8).clone()
    objects = {"o": object_poses}
    for name, pose in container_poses(config).items():
        objects[name] = pose.expand(B, 7).clone()
    return robot, objects


def parse_object_pose(text: str, config: Mapping, name: str = "--object-pose") -> Tensor:
    """``"x,y,z[,yaw]"`` → box pose (7,). Raises ValueError naming ``name`` with the expected format."""
    try:
        values = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise ValueError(f"{name}: expected numbers 'x,y,z[,yaw]' (m, m, m, rad), got {text!r}") from None
    if len(values) not in (3, 4) or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: expected 3 or 4 finite numbers 'x,y,z[,yaw]', got {text!r}")
    x, y, z = values[:3]
    yaw = values[3] if len(values) == 4 else 0.0
    check_workspace(config, torch.tensor([[x, y, z]]), name)
    return _yaw_pose(x, y, z, yaw)


#: Workspace in which poses are accepted: a box around the robot's reachable table area (m).
WORKSPACE = {"x": (0.15, 0.80), "y": (-0.60, 0.60), "z": (0.0, 0.40)}


def check_workspace(config: Mapping, positions: Tensor, name: str) -> None:
    for i, k in enumerate("xyz"):
        lo, hi = WORKSPACE[k]
        bad = (positions[..., i] < lo) | (positions[..., i] > hi)
        if bool(bad.any()):
            v = float(positions[..., i][bad].reshape(-1)[0])
            raise ValueError(f"{name}: {k} = {v} is outside the workspace [{lo}, {hi}] m; "
                             f"choose a pose within x {WORKSPACE['x']}, y {WORKSPACE['y']}, z {WORKSPACE['z']}")


def resting_projection(config: Mapping):
    """A map of free-parameter vectors ``(..., 4)`` that puts z where the box rests at (x, y).

    Translate's destination is where the object will lie, so only (x, y, yaw) are free: z is the
    support height there (platform top or table) plus half the box's height.
    """
    half = float(config["objects"]["o"]["size"][2]) / 2

    def project(v: Tensor) -> Tensor:
        z = support_height(config, v[..., 0].detach(), v[..., 1].detach()).to(v) + half
        return torch.cat([v[..., :2], z.unsqueeze(-1), v[..., 3:]], -1)

    return project
