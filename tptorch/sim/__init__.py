"""PyBullet Panda harness: scene, Cartesian impedance control, scripted demonstrator, success checks.

Public API (see DESIGN.md §6)::

    env = SimEnv("configs/scene.yaml", gui=False, seed=0)
    robot, objects = env.reset(object_pose=[x, y, z, yaw], robot_state=state8)
    robot, objects = env.reset_in_hand("top" | "side", tcp_pose7)
    result = env.track(reference_T_by_8)          # 50 Hz reference -> TrackResult
    outcome = env.check_success("grasp_top", result=result)
    results = track_batch(envs, references)         # several envs, one batched kinematics call/step

This package talks to the rest of tptorch only through :mod:`tptorch.data` and arrays; it is the
only place that imports PyBullet. Quaternions are w-x-y-z here too (PyBullet's x-y-z-w is
converted at the boundary).
"""

from .config import DEFAULTS, load_scene_config
from .env import (
    GRASPS,
    OBJECT_NAMES,
    Contact,
    Outcome,
    SimEnv,
    TrackResult,
    box_in_hand,
    pose_from_xyz_yaw,
    side_hand_orientation,
    top_hand_orientation,
)
from .env import track_batch
from .success import SKILLS

__all__ = [
    "DEFAULTS",
    "GRASPS",
    "OBJECT_NAMES",
    "SKILLS",
    "Contact",
    "Outcome",
    "SimEnv",
    "TrackResult",
    "box_in_hand",
    "load_scene_config",
    "pose_from_xyz_yaw",
    "side_hand_orientation",
    "top_hand_orientation",
    "track_batch",
]
