"""Scene configuration: defaults, YAML loading and validation.

The configuration is a nested dict (sections ``physics``, ``robot``, ``controller``, ``gripper``,
``objects``, ``success``, ``camera``, ``demonstrator``), documented key by key in
``configs/scene.yaml``. A YAML file or dict only needs the keys it changes; the rest come from
:data:`DEFAULTS`. Unknown keys are errors (a typo must not silently fall back to a default).

Objects: an ``objects:`` section lists the scene's objects by name and replaces the default set
(the paper's box ``o``, ``platform``, ``b1`` and ``b2``, which exist only because the defaults and
``configs/scene.yaml`` declare them). Each object has a ``shape``:

- ``box``: ``size: [sx, sy, sz]``, pose = its centre;
- ``slot``: a pedestal with U-shaped walls open towards its local -x (``inner: [depth, width]``,
  ``wall_height``, ``wall_thickness``, ``lip``), pose = centre of the cavity at floor level;
- ``bin``: an open box (``inner: [x, y]``, ``wall_height``, ``wall_thickness``,
  ``floor_thickness``), pose = centre of the floor's underside;
- ``urdf``: ``urdf: FILE`` (relative to the scene file), optional ``size`` = its bounding box
  about the pose (then it takes part in the planning-time contact checks like a box).

The shape is inferred when not given (``urdf`` → urdf, ``lip`` → slot, ``floor_thickness`` →
bin, else box). Common keys: ``pose: [x, y, z, yaw]`` (default: x 0.5, y 0, resting on the
table, yaw 0), ``mass`` (kg; given → the object can move, absent → static, and a support
surface for planning when it is a box), ``lateral_friction``, ``color`` (RGBA). An object named
like a default object starts from that object's keys.
"""

from __future__ import annotations

import copy
import math
import os
from pathlib import Path
from typing import Any, Mapping


DEFAULTS: dict[str, Any] = {
    "physics": {"time_step": 0.001, "gravity": -9.81, "solver_iterations": 50, "reference_rate_hz": 50},
    "robot": {
        "urdf": "franka_panda/panda.urdf",
        "tcp_link": "panda_grasptarget",
        "rest_joints": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
        "reach": 0.85,
        "start": None,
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
        "o": {"shape": "box", "size": [0.06, 0.04, 0.02], "mass": 0.05, "lateral_friction": 1.0,
              "pose": [0.5, 0.0, 0.01, 0.0], "color": [0.85, 0.35, 0.1, 1.0]},
        "platform": {"shape": "box", "size": [0.085, 0.085, 0.05], "lateral_friction": 1.0,
                     "pose": [0.40, -0.30, 0.025, 0.0], "color": [0.55, 0.55, 0.6, 1.0]},
        "b1": {
            "shape": "slot",
            "pose": [0.55, 0.25, 0.05, 0.43],
            "inner": [0.045, 0.046],
            "wall_height": 0.025,
            "wall_thickness": 0.01,
            "lip": 0.015,
            "lateral_friction": 0.5,
            "color": [0.2, 0.45, 0.8, 1.0],
        },
        "b2": {
            "shape": "bin",
            "pose": [0.30, 0.40, 0.0, 0.0],
            "inner": [0.14, 0.14],
            "wall_height": 0.05,
            "wall_thickness": 0.008,
            "floor_thickness": 0.005,
            "lateral_friction": 0.8,
            "color": [0.25, 0.65, 0.3, 1.0],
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
        "platform_region": {"x": [0.397, 0.403], "y": [-0.31, -0.29], "yaw": [-0.2, 0.2]},
        "side_region": {"x": [0.397, 0.403], "y": [-0.31, -0.29], "yaw": [-0.2, 0.2]},
        "start_region": {"x": [0.30, 0.50], "y": [-0.15, 0.15], "z": [0.25, 0.40]},
        "central_start_region": {"x": [0.38, 0.46], "y": [-0.06, 0.06], "yaw": [-0.6, 0.6]},
        "top_grasp_height": 0.006,
        "side_pitch": 0.07,
        "side_grip_depth": 0.010,
        "noise": 0.002,
        "dwell": [0.4, 0.6],
        "max_attempts_factor": 4,
    },
}

#: Keys that may hold ``null``.
_NULLABLE = {("controller", "position_damping"), ("robot", "start")}

#: Keys of an object by shape, with their defaults (``pose`` and ``mass`` are handled apart).
SHAPES: dict[str, dict[str, Any]] = {
    "box": {"size": [0.06, 0.04, 0.02], "lateral_friction": 1.0},
    "slot": {"inner": [0.045, 0.046], "wall_height": 0.025, "wall_thickness": 0.01, "lip": 0.015, "lateral_friction": 0.5},
    "bin": {"inner": [0.14, 0.14], "wall_height": 0.05, "wall_thickness": 0.008, "floor_thickness": 0.005, "lateral_friction": 0.8},
    "urdf": {"urdf": "", "size": None, "lateral_friction": 1.0},
}
_COMMON = ("shape", "pose", "mass", "color")
_PALETTE = ([0.85, 0.35, 0.1, 1.0], [0.55, 0.55, 0.6, 1.0], [0.2, 0.45, 0.8, 1.0], [0.25, 0.65, 0.3, 1.0],
            [0.7, 0.3, 0.7, 1.0], [0.9, 0.75, 0.2, 1.0])
#: Lengths of the list-valued object keys.
_LIST_LENGTHS = {"pose": 4, "size": 3, "inner": 2, "color": 4}

DEFAULT_PATH = Path(__file__).resolve().parents[2] / "configs" / "scene.yaml"


def _merge(base: dict, update: Mapping, where: str) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if where == "" and key == "objects":
            out[key] = _merge_objects(value)
            continue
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


def _shape_of(name: str, entry: Mapping) -> str:
    if "shape" in entry:
        shape = entry["shape"]
        if shape not in SHAPES:
            raise ValueError(f"scene config: objects.{name}.shape must be one of {sorted(SHAPES)}, got {shape!r}")
        return shape
    if "urdf" in entry:
        return "urdf"
    if "lip" in entry:
        return "slot"
    if "floor_thickness" in entry:
        return "bin"
    if name in DEFAULTS["objects"]:
        return DEFAULTS["objects"][name]["shape"]
    if "inner" in entry:
        raise ValueError(f"scene config: objects.{name}: give shape: slot or shape: bin (an 'inner' size fits both)")
    return "box"


def _merge_objects(update: Any) -> dict:
    """The ``objects`` section: the objects listed, each completed from its shape's defaults."""
    if not isinstance(update, Mapping) or not update:
        raise ValueError(f"scene config: objects must be a mapping name -> object with at least one object, got {update!r}")
    out = {}
    for i, (name, entry) in enumerate(update.items()):
        if not isinstance(name, str) or not name or name in ("table", "robot"):
            raise ValueError(f"scene config: objects: {name!r} is not a usable object name ('table' and 'robot' are taken)")
        entry = {} if entry is None else entry
        if not isinstance(entry, Mapping):
            raise ValueError(f"scene config: objects.{name} must be a mapping, got {entry!r}")
        shape = _shape_of(name, entry)
        allowed = set(_COMMON) | set(SHAPES[shape])
        bad = sorted(set(entry) - allowed)
        if bad:
            raise ValueError(f"scene config: unknown key objects.{name}.{bad[0]} for shape {shape!r}; "
                             f"expected one of {sorted(allowed)}")
        default = DEFAULTS["objects"].get(name)
        if default is not None and default["shape"] == shape:
            obj = copy.deepcopy(default)
        else:
            obj = {"shape": shape, **copy.deepcopy(SHAPES[shape]), "color": list(_PALETTE[i % len(_PALETTE)])}
        obj.update(copy.deepcopy(dict(entry)))
        obj["shape"] = shape
        if "pose" not in obj:
            size = obj.get("size")
            z = float(size[2]) / 2 if shape == "box" and isinstance(size, (list, tuple)) and len(size) == 3 else 0.0
            obj["pose"] = [0.5, 0.0, z, 0.0]
        out[name] = obj
    return out


def _number(v: Any, where: str) -> None:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise ValueError(f"scene config: {where} must be a finite number, got {v!r}")


def _check_objects(objects: dict, base_dir: Path | None) -> None:
    for name, obj in objects.items():
        for key, value in obj.items():
            where = f"objects.{name}.{key}"
            if key in ("shape",):
                continue
            if key == "urdf":
                if not isinstance(value, str) or not value:
                    raise ValueError(f"scene config: {where} must be the path of a URDF file, got {value!r}")
                path = Path(value)
                if not path.is_absolute() and base_dir is not None and (base_dir / path).exists():
                    path = base_dir / path
                if not path.exists():
                    raise ValueError(f"scene config: {where}: file {value!r} does not exist (paths are relative to the scene file)")
                obj[key] = str(path.resolve())
                continue
            if value is None:
                if key in ("mass", "size"):
                    continue
                raise ValueError(f"scene config: {where} must not be null")
            if key in _LIST_LENGTHS:
                n = _LIST_LENGTHS[key]
                if not isinstance(value, (list, tuple)) or len(value) != n:
                    raise ValueError(f"scene config: {where} must be a list of {n} numbers, got {value!r}")
                for j, v in enumerate(value):
                    _number(v, f"{where}[{j}]")
                obj[key] = [float(v) for v in value]
            else:
                _number(value, where)
            if key in ("size", "inner", "wall_height", "wall_thickness", "floor_thickness", "mass"):
                vals = obj[key] if isinstance(obj[key], list) else [obj[key]]
                if any(v <= 0 for v in vals):
                    raise ValueError(f"scene config: {where} must be positive, got {value!r}")
            if key in ("lip", "lateral_friction") and value < 0:
                raise ValueError(f"scene config: {where} must not be negative, got {value!r}")


def object_names(cfg: Mapping) -> tuple[str, ...]:
    """Names of the scene's objects, in the order of the configuration."""
    return tuple(cfg["objects"])


def movable_names(cfg: Mapping) -> tuple[str, ...]:
    """Objects with a ``mass`` (they can move; the planner's and the sim's dynamic bodies)."""
    return tuple(n for n, o in cfg["objects"].items() if o.get("mass") is not None)


def static_names(cfg: Mapping) -> tuple[str, ...]:
    """Objects without a ``mass`` (fixed in the world)."""
    return tuple(n for n, o in cfg["objects"].items() if o.get("mass") is None)


def names_of_shape(cfg: Mapping, shape: str, static: bool | None = None) -> tuple[str, ...]:
    return tuple(n for n, o in cfg["objects"].items()
                 if o["shape"] == shape and (static is None or (o.get("mass") is None) == static))


def main_object(cfg: Mapping, what: str = "object") -> str:
    """The scene's single movable object; a ValueError naming the choices if there are none or several."""
    names = movable_names(cfg)
    if len(names) != 1:
        choices = f"the movable objects are {list(names)}" if names else "the scene has no movable object (none has a mass)"
        raise ValueError(f"{what}: needs the scene's single movable object, but {choices}; name the object instead")
    return names[0]


def _check_numbers(cfg: Any, default: Any, where: str) -> None:
    if where == "objects":
        return
    if where == "robot.start" and cfg is not None:
        default = [0.0] * 8  # x, y, z, qw, qx, qy, qz, gripper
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
    """Return a complete, validated scene configuration (errors in a file name the file and the
    key: ``configs/x.yaml: objects.o.mass must be ...``)."""
    try:
        return _load_scene_config(source)
    except ValueError as exc:
        if isinstance(source, (str, os.PathLike)) and str(exc).startswith("scene config: "):
            raise ValueError(f"{source}: {str(exc)[len('scene config: '):]}") from None
        raise


def _load_scene_config(source: str | os.PathLike | Mapping | None = None) -> dict[str, Any]:
    """Return a complete, validated scene configuration.

    Parameters
    ----------
    source : ``None`` (the defaults, identical to ``configs/scene.yaml``), a path to a YAML
        file, or a mapping with the keys to override.
    """
    base_dir = None
    if source is None:
        update: Mapping = {}
    elif isinstance(source, Mapping):
        update = source
    elif isinstance(source, (str, os.PathLike)):
        from ..validation import read_yaml  # one-line errors for a directory, binary file, YAML syntax

        path = Path(source)
        update = read_yaml(path, "scene config") or {}
        base_dir = path.resolve().parent
        if not isinstance(update, Mapping):
            raise ValueError(f"scene config: {path} must hold a mapping at top level, got {type(update).__name__}")
    else:
        raise TypeError(f"scene_config: expected None, a path or a mapping, got {type(source).__name__}")
    cfg = _merge(DEFAULTS, update, "")
    _check_numbers(cfg, DEFAULTS, "")
    _check_objects(cfg["objects"], base_dir)
    for path in (
        "physics.time_step", "physics.reference_rate_hz", "physics.solver_iterations", "robot.reach",
        "controller.position_stiffness", "controller.orientation_stiffness",
        "controller.orientation_damping", "controller.torque_limits", "gripper.force",
        "gripper.max_velocity", "gripper.max_opening", "success.lift_height",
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
    for name in movable_names(cfg):
        obj = cfg["objects"][name]
        if obj["shape"] == "box" and min(obj["size"][:2]) >= g["max_opening"]:
            raise ValueError(
                f"scene config: objects.{name}.size: the box's narrow side ({min(obj['size'][:2])} m) must be "
                f"smaller than gripper.max_opening ({g['max_opening']} m)"
            )
    start = cfg["robot"]["start"]
    if start is not None:
        n = math.sqrt(sum(float(v) ** 2 for v in start[3:7]))
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"scene config: robot.start[3:7] is the hand's quaternion w-x-y-z and must have unit norm, got norm {n:.6f}")
        if not 0.0 <= start[7] <= g["max_opening"]:
            raise ValueError(f"scene config: robot.start[7] is the gripper opening, in [0, {g['max_opening']}] m; got {start[7]}")
    return cfg
