"""PyBullet Panda harness: scene, Cartesian impedance control, scripted demonstrator, success checks.

Public API::

    env = SimEnv("configs/scene.yaml", gui=False, seed=0)
    robot, objects = env.reset(object_pose=[x, y, z, yaw], robot_state=state8)
    robot, objects = env.reset_in_hand("top" | "side", tcp_pose7)
    result = env.track(reference_T_by_8)          # 50 Hz reference -> TrackResult
    outcome = env.check_success("grasp_top", result=result)
    results = track_batch(envs, references)         # several envs, one batched kinematics call/step

This package talks to the rest of tptorch only through :mod:`tptorch.data` and arrays; it is the
only place that imports PyBullet. Quaternions are w-x-y-z here too (PyBullet's x-y-z-w is
converted at the boundary).

Importing the package or :mod:`.config` / :mod:`.assets` (the scene configuration and geometry,
which planning reads) does not import PyBullet; the simulator names below load it on first use.
"""

from .config import DEFAULTS, load_scene_config

_FROM_ENV = {"GRASPS", "OBJECT_NAMES", "Contact", "Outcome", "SimEnv", "TrackResult", "box_in_hand",
             "pose_from_xyz_yaw", "side_hand_orientation", "top_hand_orientation", "track_batch"}


def __getattr__(name):
    if name in _FROM_ENV:
        from . import env

        return getattr(env, name)
    if name == "SKILLS":
        from .success import SKILLS

        return SKILLS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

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
