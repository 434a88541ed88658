"""Scene configuration: defaults, YAML loading and validation.

The configuration is a nested dict (sections ``physics``, ``robot``, ``controller``, ``gripper``,
``objects``, ``success``, ``camera``, ``demonstrator``), documented key by key in
``configs/scene.yaml``. A YAML file or dict only needs the keys it changes; the rest come from
:data:`DEFAULTS`. Unknown keys are errors (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import copy
import math
import os
from pathlib import Path
from typing import Any, Mapping

import yaml

DEFAULTS: dict[str, Any] = {
    "physics": {"time_step": 0.001, "gravity": -9.81, "solver_iterations": 50, "reference_rate_hz": 50},
    "robot": {
        "urdf": "franka_panda/panda.urdf",
        "tcp_link": "panda_grasptarget",
        "rest_joints": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
        "reach": 0.85,
    },
    "controller": {
        "position_stiffness": 1500.0,
        "position_damping": None,
        "orientation_stiffness": 100.0,
        "orientation_damping": 4.0,
        "nullspace_stiffness": 10.0,
        "nullspace_damping": 1.0,
        "pinv_damping": 0.01,
        "torque_limits": [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0],
        "support_clearance": 0.002,
    },
    "gripper": {"force": 20.0, "max_velocity": 0.1, "max_opening": 0.08, "squeeze": 0.01, "lateral_friction": 1.0},
    "objects": {
        "o": {"size": [0.06, 0.04, 0.02], "mass": 0.05, "lateral_friction": 1.0, "pose": [0.5, 0.0, 0.01, 0.0]},
        "platform": {"size": [0.20, 0.27, 0.05], "pose": [0.35, 0.315, 0.025, 0.0]},
        "b1": {
            "pose": [0.55, -0.25, 0.05, -0.43],
            "inner": [0.045, 0.046],
            "wall_height": 0.025,
            "wall_thickness": 0.01,
            "lip": 0.015,
        },
        "b2": {
            "pose": [0.30, -0.40, 0.0, 0.0],
            "inner": [0.14, 0.14],
            "wall_height": 0.05,
            "wall_thickness": 0.008,
            "floor_thickness": 0.005,
        },
    },
    "success": {
        "lift_height": 0.03,
        "rest_speed": 0.02,
        "place_position_tolerance": 0.02,
        "place_yaw_tolerance": 0.26,
        "max_contact_force": 25.0,
    },
    "camera": {"width": 640, "height": 480, "target": [0.4, 0.0, 0.1], "distance": 1.1, "yaw": 50.0, "pitch": -35.0},
    "demonstrator": {
        "table_region": {"x": [0.38, 0.60], "y": [-0.12, 0.10], "yaw": [-0.6, 0.6]},
        "platform_region": {"x": [0.32, 0.40], "y": [0.25, 0.38], "yaw": [-0.6, 0.6]},
        "side_region": {"x": [0.30, 0.40], "y": [0.209, 0.226], "yaw": [1.45, 1.69]},
        "start_region": {"x": [0.30, 0.50], "y": [-0.15, 0.15], "z": [0.25, 0.40]},
        "central_start_region": {"x": [0.38, 0.46], "y": [-0.06, 0.06], "yaw": [-0.6, 0.6]},
        "top_grasp_height": 0.006,
        "side_pitch": 0.07,
        "side_grip_depth": 0.015,
        "noise": 0.002,
        "dwell": [0.4, 0.6],
        "max_attempts_factor": 4,
    },
}

#: Keys that may hold ``null``.
_NULLABLE = {("controller", "position_damping")}

DEFAULT_PATH = Path(__file__).resolve().parents[2] / "configs" / "scene.yaml"


def _merge(base: dict, update: Mapping, where: str) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if key not in base:
            raise ValueError(
                f"scene config: unknown key {where}{key!r}; expected one of {sorted(base)}"
            )
        if isinstance(base[key], dict):
            if not isinstance(value, Mapping):
                raise ValueError(f"scene config: {where}{key} must be a mapping, got {value!r}")
            out[key] = _merge(base[key], value, f"{where}{key}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _check_numbers(cfg: Any, default: Any, where: str) -> None:
    if isinstance(default, dict):
        for k in default:
            _check_numbers(cfg[k], default[k], f"{where}.{k}" if where else k)
        return
    if cfg is None:
        if tuple(where.split(".")) in _NULLABLE:
            return
        raise ValueError(f"scene config: {where} must not be null")
    if isinstance(default, list):
        if not isinstance(cfg, (list, tuple)) or len(cfg) != len(default):
            raise ValueError(
                f"scene config: {where} must be a list of {len(default)} numbers, got {cfg!r}"
            )
        for i, v in enumerate(cfg):
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"scene config: {where}[{i}] must be a finite number, got {v!r}")
    elif isinstance(default, (int, float)) or default is None:
        if not isinstance(cfg, (int, float)) or isinstance(cfg, bool) or not math.isfinite(cfg):
            raise ValueError(f"scene config: {where} must be a finite number, got {cfg!r}")
    elif isinstance(default, str) and not isinstance(cfg, str):
        raise ValueError(f"scene config: {where} must be a string, got {cfg!r}")


def _positive(cfg: dict, path: str) -> None:
    node: Any = cfg
    for k in path.split("."):
        node = node[k]
    values = node if isinstance(node, list) else [node]
    if any(v <= 0 for v in values):
        raise ValueError(f"scene config: {path} must be positive, got {node!r}")


def load_scene_config(source: str | os.PathLike | Mapping | None = None) -> dict[str, Any]:
    """Return a complete, validated scene configuration.

    Parameters
    ----------
    source : ``None`` (the defaults, identical to ``configs/scene.yaml``), a path to a YAML
        file, or a mapping with the keys to override.
    """
    if source is None:
        update: Mapping = {}
    elif isinstance(source, Mapping):
        update = source
    elif isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.exists():
            raise FileNotFoundError(f"scene config: file {path} does not exist")
        with open(path) as f:
            update = yaml.safe_load(f) or {}
        if not isinstance(update, Mapping):
            raise ValueError(f"scene config: {path} must hold a mapping at top level, got {type(update).__name__}")
    else:
        raise TypeError(f"scene_config: expected None, a path or a mapping, got {type(source).__name__}")
    cfg = _merge(DEFAULTS, update, "")
    _check_numbers(cfg, DEFAULTS, "")
    for path in (
        "physics.time_step", "physics.reference_rate_hz", "physics.solver_iterations", "robot.reach",
        "controller.position_stiffness", "controller.orientation_stiffness",
        "controller.orientation_damping", "controller.torque_limits", "gripper.force",
        "gripper.max_velocity", "gripper.max_opening", "objects.o.size", "objects.o.mass",
        "objects.platform.size", "objects.b1.inner", "objects.b1.wall_height",
        "objects.b1.wall_thickness", "objects.b2.inner", "objects.b2.wall_height",
        "objects.b2.wall_thickness", "objects.b2.floor_thickness", "success.lift_height",
        "demonstrator.top_grasp_height", "controller.support_clearance",
        "success.rest_speed", "success.place_position_tolerance", "success.place_yaw_tolerance",
        "success.max_contact_force",
    ):
        _positive(cfg, path)
    steps = 1.0 / (cfg["physics"]["time_step"] * cfg["physics"]["reference_rate_hz"])
    if abs(steps - round(steps)) > 1e-9:
        raise ValueError(
            "scene config: physics.reference_rate_hz must divide the simulation rate "
            f"1/time_step = {1 / cfg['physics']['time_step']:g} Hz, got {cfg['physics']['reference_rate_hz']}"
        )
    g = cfg["gripper"]
    if not 0 <= g["squeeze"] < g["max_opening"]:
        raise ValueError(f"scene config: gripper.squeeze must be in [0, max_opening), got {g['squeeze']}")
    o_width = min(cfg["objects"]["o"]["size"][:2])
    if o_width >= g["max_opening"]:
        raise ValueError(
            f"scene config: objects.o.size: the box's narrow side ({o_width} m) must be smaller "
            f"than gripper.max_opening ({g['max_opening']} m)"
        )
    return cfg
