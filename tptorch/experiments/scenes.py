"""Planning scenes from the scene configuration (no simulator needed).

A planning scene is the state s_0 the planner sees: the robot's end-effector state (8,) and the
pose (7,) of every object the scene configuration declares (``objects:`` in a scene file; the
paper's are ``o``, ``platform``, ``b1`` and ``b2`` in ``configs/scene.yaml``). The robot starts
at ``robot.start``, by default the *home* state: the centre of the demonstrator's
``start_region``, hand pointing down (heading 0), gripper open — where the demonstrations of the
first skills started. Static box-shaped objects are support surfaces: a movable object placed at
(x, y) rests on the highest support top whose footprint holds (x, y), else on the table (z = 0).

:func:`check_scene` refuses physically impossible states — an object penetrating another object
or the table, or floating above every support — before planning and before execution (one
function for both, pure geometry on the configured shapes).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import sys
from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import torch
from torch import Tensor

from ..planning.free_parameters import pose_from_vector

#: Hand pointing straight down (180° about x), w-x-y-z.
DOWN = (0.0, 1.0, 0.0, 0.0)
#: Deepest accepted overlap of two objects, or of an object with the table (m).
PENETRATION_TOLERANCE = 0.002
#: Largest accepted gap between an object's bottom and the support under it (m).
FLOATING_TOLERANCE = 0.005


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
    """The validated scene configuration (``None``: the built-in defaults = the paper's scene)."""
    from ..sim.config import load_scene_config  # yaml + validation only, no PyBullet

    return load_scene_config(path)


def movable_names(config: Mapping) -> tuple[str, ...]:
    from ..sim.config import movable_names

    return movable_names(config)


def static_names(config: Mapping) -> tuple[str, ...]:
    from ..sim.config import static_names

    return static_names(config)


def main_object(config: Mapping, what: str = "object") -> str:
    """The single movable object of the scene (ValueError naming the choices otherwise)."""
    from ..sim.config import main_object

    return main_object(config, what)


def _yaw_pose(x, y, z, yaw) -> Tensor:
    return pose_from_vector(torch.tensor([float(x), float(y), float(z), float(yaw)], dtype=torch.float64))


def home_state(config: Mapping) -> Tensor:
    """The robot's start state (8,): ``robot.start``, else the centre of the start region, hand
    down, gripper open."""
    start = config["robot"].get("start")
    if start is not None:
        s = torch.tensor([float(v) for v in start], dtype=torch.float64)
        s[3:7] = s[3:7] / s[3:7].norm()
        return s
    r = config["demonstrator"]["start_region"]
    pos = torch.tensor([sum(r[k]) / 2 for k in ("x", "y", "z")], dtype=torch.float64)
    q = torch.tensor(DOWN, dtype=torch.float64)
    grip = torch.tensor([float(config["gripper"]["max_opening"])], dtype=torch.float64)
    return torch.cat([pos, q, grip])


def supports(config: Mapping) -> list[tuple[str, float, float, float, float, float, float]]:
    """Support surfaces: ``(name, cx, cy, top, yaw, sx, sy)`` of every static box-shaped object
    (boxes, and urdf objects with a ``size``)."""
    out = []
    for name in static_names(config):
        obj = config["objects"][name]
        if obj["shape"] == "box" or (obj["shape"] == "urdf" and obj.get("size") is not None):
            cx, cy, cz, yaw = (float(v) for v in obj["pose"])
            sx, sy, sz = (float(v) for v in obj["size"])
            out.append((name, cx, cy, cz + sz / 2, yaw, sx, sy))
    return out


def support_height(config: Mapping, x, y) -> Tensor:
    """Height of the supporting surface at (x, y) (highest support top there, else the table), elementwise."""
    x = torch.as_tensor(x, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    h = torch.zeros_like(x)
    for _name, cx, cy, top, yaw, sx, sy in supports(config):
        dx, dy = x - cx, y - cy
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        inside = (lx.abs() <= sx / 2) & (ly.abs() <= sy / 2)
        h = torch.where(inside, torch.maximum(h, torch.full_like(x, top)), h)
    return h


def _size(config: Mapping, name: Optional[str], what: str) -> list[float]:
    name = main_object(config, what) if name is None else name
    obj = config["objects"].get(name)
    if obj is None:
        raise ValueError(f"{what}: unknown object {name!r}; the scene's objects are {list(config['objects'])}")
    if obj.get("size") is None:
        raise ValueError(f"{what}: object {name!r} has no box size; give objects.{name}.size in the scene file")
    return [float(v) for v in obj["size"]]


def rests_on_one_surface(config: Mapping, x, y, yaw=0.0, margin: float = 0.005, name: Optional[str] = None) -> Tensor:
    """Whether the object ``name`` (default: the single movable one) lying flat at (x, y) with
    heading ``yaw`` has its whole footprint, grown by ``margin`` (m), on one surface: on one
    support's top, or on the table clear of every support. This is conservative: a box whose
    centre is at a rim tumbles off, one on the table that overlaps a support is pushed away
    (tests/test_sim_physics.py), and one overhanging a rim is not where any skill was shown.
    Elementwise → bool tensor."""
    x = torch.as_tensor(x, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    yaw = torch.as_tensor(yaw, dtype=torch.float64).expand_as(x)
    hx, hy = (v / 2 + margin for v in _size(config, name, "rests_on_one_surface")[:2])
    c, s = torch.cos(yaw), torch.sin(yaw)
    centre = support_height(config, x, y)
    same = torch.ones_like(x, dtype=torch.bool)
    for ax, ay in ((hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy)):
        same &= support_height(config, x + c * ax - s * ay, y + s * ax + c * ay) == centre
    return same


def box_pose(config: Mapping, x, y, yaw=0.0, z: Optional[float] = None, name: Optional[str] = None) -> Tensor:
    """Pose (..., 7) of the object ``name`` (default: the single movable one) lying flat at (x, y)
    with heading ``yaw`` (z from the support if None)."""
    x = torch.as_tensor(x, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    half = _size(config, name, "box_pose")[2] / 2
    zz = support_height(config, x, y) + half if z is None else torch.full_like(x, float(z))
    yaw = torch.as_tensor(yaw, dtype=torch.float64).expand_as(x)
    return pose_from_vector(torch.stack([x, y, zz, yaw], -1))


def footprints(config: Mapping) -> dict[str, "object"]:
    """Footprint (4, 2) numpy array of (x, y) corners of every static object with geometry (for figures)."""
    import numpy as np

    from ..sim.assets import object_boxes

    out = {}
    for name in static_names(config):
        obj = config["objects"][name]
        boxes = object_boxes(obj)
        if not boxes:
            continue
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        cx, cy, _, yaw = obj["pose"]
        corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        out[name] = corners @ R.T + np.array([cx, cy])
    return out


def support_footprints(config: Mapping) -> dict[str, "object"]:
    """Footprints of the support surfaces only (see :func:`supports`)."""
    fp = footprints(config)
    return {name: fp[name] for name, *_ in supports(config)}


def configured_pose(config: Mapping, name: str) -> Tensor:
    return _yaw_pose(*config["objects"][name]["pose"])


PoseInput = Union[Tensor, Mapping[str, Tensor]]


def planning_scene(config: Mapping, object_poses: Optional[PoseInput] = None, robot_state: Optional[Tensor] = None):
    """Batched planning scene → ``(robot (B, 8), objects {name: (B, 7)})`` for every configured object.

    ``object_poses``: a tensor ``(B, 7)`` for the scene's single movable object, or a mapping
    name → ``(B, 7)`` / ``(7,)`` for any objects (the others keep their configured poses).
    ``robot_state``: ``(8,)`` or ``(B, 8)`` (default: :func:`home_state`).
    """
    given: dict[str, Tensor] = {}
    if object_poses is None:
        pass
    elif isinstance(object_poses, Mapping):
        for name, pose in object_poses.items():
            if name not in config["objects"]:
                raise ValueError(f"object pose: unknown object {name!r}; the scene's objects are {list(config['objects'])}")
            given[name] = torch.as_tensor(pose, dtype=torch.float64)
    else:
        given[main_object(config, "object pose")] = torch.as_tensor(object_poses, dtype=torch.float64)
    robot = home_state(config) if robot_state is None else torch.as_tensor(robot_state, dtype=torch.float64)
    batch = [p.shape[0] for p in given.values() if p.dim() == 2] + ([robot.shape[0]] if robot.dim() == 2 else [])
    B = max(batch, default=1)
    robot = robot.expand(B, 8).clone()
    objects = {}
    for name in config["objects"]:
        pose = given.get(name)
        objects[name] = (configured_pose(config, name) if pose is None else pose).expand(B, 7).clone()
    return robot, objects


def _numbers(text: str, what: str, counts: Sequence[int], form: str) -> list[float]:
    try:
        values = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise ValueError(f"{what}: expected numbers {form!r}, got {text!r}") from None
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        n = " or ".join(str(c) for c in counts)
        raise ValueError(f"{what}: expected {n} finite numbers {form!r}, got {text!r}")
    return values


def _pose_values(values: Sequence[float], what: str) -> Tensor:
    if len(values) == 7:
        q = torch.tensor(values[3:], dtype=torch.float64)
        n = float(q.norm())
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"{what}: quaternion (w-x-y-z) must have unit norm, got norm {n:.6f}")
        return torch.cat([torch.tensor(values[:3], dtype=torch.float64), q / n])
    x, y, z = values[:3]
    return _yaw_pose(x, y, z, values[3] if len(values) == 4 else 0.0)


def parse_object_pose(text: str, config: Mapping, what: str = "--object-pose") -> Tensor:
    """``"x,y,z[,yaw]"`` → pose (7,). Raises ValueError with the expected format."""
    values = _numbers(text, what, (3, 4), "x,y,z[,yaw]' (m, m, m, rad)")
    check_workspace(config, torch.tensor([values[:3]]), what)
    return _pose_values(values, what)


def parse_robot_state(text_or_values, config: Mapping, what: str = "--robot") -> Tensor:
    """``"x,y,z,qw,qx,qy,qz,gripper"`` (or a list of 8 numbers) → robot state (8,)."""
    if isinstance(text_or_values, str):
        values = _numbers(text_or_values, what, (8,), "x,y,z,qw,qx,qy,qz,gripper")
    else:
        values = _list(text_or_values, what, (8,))
    q = torch.tensor(values[3:7], dtype=torch.float64)
    n = float(q.norm())
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"{what}: the hand's quaternion qw,qx,qy,qz (w-x-y-z) must have unit norm, got norm {n:.6f}")
    g = float(config["gripper"]["max_opening"])
    if not 0.0 <= values[7] <= g + 1e-9:
        raise ValueError(f"{what}: gripper opening (8th number) must be in [0, {g}] m, got {values[7]}")
    check_workspace(config, torch.tensor([values[:3]]), what)
    s = torch.tensor(values, dtype=torch.float64)
    s[3:7] = q / n
    return s


def _list(v, what: str, counts: Sequence[int]) -> list[float]:
    if not isinstance(v, (list, tuple)) or len(v) not in counts:
        raise ValueError(f"{what}: expected a list of {' or '.join(map(str, counts))} numbers, got {v!r}")
    for j, x in enumerate(v):  # JSON/YAML numbers only: no strings such as "0.5,0", no booleans
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ValueError(f"{what}: element {j} of {v!r} is not a finite number")
    return [float(x) for x in v]


def parse_named_pose(text: str, config: Mapping, what: str = "--pose") -> tuple[str, Tensor]:
    """``"NAME=x,y,z[,yaw]"`` → (name, pose (7,)); the name must be one of the scene's objects."""
    name, sep, rest = str(text).partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"{what}: expected NAME=x,y,z[,yaw], got {text!r}")
    if name not in config["objects"]:
        raise ValueError(f"{what}: unknown object {name!r}; the scene's objects are {list(config['objects'])}")
    return name, parse_object_pose(rest, config, f"{what} {name}")


def scene_from_arguments(config: Mapping, *, object_pose: Optional[str] = None, poses: Sequence[str] = (),
                         robot: Optional[str] = None) -> tuple[Tensor, dict[str, Tensor]]:
    """One planning scene from command-line style arguments → ``(robot (1, 8), objects {name: (1, 7)})``.

    ``object_pose``: ``"x,y,z[,yaw]"`` of the single movable object; ``poses``: ``"NAME=x,y,z[,yaw]"``
    per object (override the configured pose); ``robot``: ``"x,y,z,qw,qx,qy,qz,gripper"``.
    """
    given: dict[str, Tensor] = {}
    if object_pose is not None:
        given[main_object(config, "--object-pose")] = parse_object_pose(object_pose, config)
    for text in poses:
        name, pose = parse_named_pose(text, config)
        if name in given:
            raise ValueError(f"--pose: object {name!r} is given twice (--object-pose stands for it too)")
        given[name] = pose
    r = None if robot is None else parse_robot_state(robot, config)
    return planning_scene(config, {k: v[None] for k, v in given.items()}, None if r is None else r[None])


def scenes_from_items(config: Mapping, items, source: str = "--scenes") -> tuple[Tensor, dict[str, Tensor]]:
    """A batch of planning scenes from a list (e.g. a JSON file's content) → ``(robot (B, 8), objects)``.

    Each item is ``[x, y, z(, yaw)]`` (the single movable object), or a mapping with any of
    ``object_pose: [x, y, z(, yaw)]``, ``poses: {NAME: [x, y, z(, yaw)] or [x, y, z, qw, qx, qy, qz]}``
    and ``robot: [x, y, z, qw, qx, qy, qz, gripper]``.
    """
    if not isinstance(items, list) or not items:
        raise ValueError(f"{source}: expected a non-empty JSON list of scenes, got {type(items).__name__}")
    robots, per_object = [], {}
    allowed = {"object_pose", "poses", "robot"}
    for i, it in enumerate(items):
        where = f"{source}[{i}]"
        given: dict[str, Tensor] = {}
        robot = None
        if isinstance(it, dict):
            bad = sorted(set(it) - allowed)
            if bad:
                raise ValueError(f"{where}: unknown key {bad[0]!r}; expected {sorted(allowed)}")
            if "object_pose" in it:
                v = _list(it["object_pose"], f"{where}.object_pose", (3, 4))
                given[main_object(config, f"{where}.object_pose")] = _pose_values(v, where)
            poses = it.get("poses", {})
            if not isinstance(poses, dict):
                raise ValueError(f"{where}.poses: expected a mapping NAME -> [x, y, z(, yaw)], got {poses!r}")
            for name, v in poses.items():
                if name not in config["objects"]:
                    raise ValueError(f"{where}.poses: unknown object {name!r}; the scene's objects are {list(config['objects'])}")
                if name in given:
                    raise ValueError(f"{where}: object {name!r} is given twice")
                given[name] = _pose_values(_list(v, f"{where}.poses.{name}", (3, 4, 7)), f"{where}.poses.{name}")
            if it.get("robot") is not None:
                robot = parse_robot_state(it["robot"], config, f"{where}.robot")
        elif isinstance(it, (list, tuple)):
            given[main_object(config, where)] = _pose_values(_list(it, where, (3, 4)), where)
        else:
            raise ValueError(f"{where}: expected [x, y, z(, yaw)] or a mapping with object_pose / poses / robot, got {it!r}")
        for name, pose in given.items():
            check_workspace(config, pose[None, :3], f"{where} {name}")
        robots.append(home_state(config) if robot is None else robot)
        for name in config["objects"]:
            per_object.setdefault(name, []).append(given.get(name, configured_pose(config, name)))
    return torch.stack(robots), {k: torch.stack(v) for k, v in per_object.items()}


def load_scenes(path, config: Mapping) -> tuple[Tensor, dict[str, Tensor]]:
    """:func:`scenes_from_items` on a JSON file."""
    from ..validation import read_text

    p = Path(path)
    text = read_text(p, "--scenes: file", "JSON")
    try:
        items = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--scenes: {p} is not valid JSON ({exc})") from None
    try:
        return scenes_from_items(config, items)
    except ValueError as exc:
        raise ValueError(f"{exc} (in {p})") from None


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


def resting_projection(config: Mapping, name: Optional[str] = None):
    """A map of free-parameter vectors ``(..., 4)`` that puts z where the object ``name`` (default:
    the single movable one) rests at (x, y).

    Translate's destination is where the object will lie, so only (x, y, yaw) are free: z is the
    support height there plus half the object's height. ``None`` when the scene has no single
    movable box (then destinations stay free in z).
    """
    try:
        half = _size(config, name, "resting_projection")[2] / 2
    except ValueError:
        if name is not None:
            raise
        return None

    def project(v: Tensor) -> Tensor:
        z = support_height(config, v[..., 0].detach(), v[..., 1].detach()).to(v) + half
        return torch.cat([v[..., :2], z.unsqueeze(-1), v[..., 3:]], -1)

    return project


# ----------------------------------------------------------------------------- physical validity
def _quat_matrix(q: Tensor) -> Tensor:
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _world_boxes(obj: Mapping, pose: Tensor) -> list[tuple[Tensor, Tensor, Tensor]]:
    """The object's collision boxes in the world: (centre (B, 3), rotation (B, 3, 3), half extents (3,))."""
    from ..sim.assets import object_boxes

    R = _quat_matrix(pose[..., 3:] / pose[..., 3:].norm(dim=-1, keepdim=True))
    out = []
    for lo, hi in object_boxes(obj):
        lo_t = torch.tensor(lo, dtype=torch.float64)
        hi_t = torch.tensor(hi, dtype=torch.float64)
        c_local = (lo_t + hi_t) / 2
        out.append((pose[..., :3] + (R @ c_local.unsqueeze(-1)).squeeze(-1), R, (hi_t - lo_t) / 2))
    return out


def _box_overlap(a, b) -> Tensor:
    """Penetration depth (B,) of two oriented boxes by the separating-axis test (0 if apart)."""
    ca, Ra, ha = a
    cb, Rb, hb = b
    axes = [Ra[..., :, i] for i in range(3)] + [Rb[..., :, i] for i in range(3)]
    for i, j in itertools.product(range(3), range(3)):
        axes.append(torch.linalg.cross(Ra[..., :, i], Rb[..., :, j]))
    d = cb - ca
    depth = torch.full(ca.shape[:-1], math.inf, dtype=torch.float64)
    for L in axes:
        n = L.norm(dim=-1, keepdim=True)
        valid = n.squeeze(-1) > 1e-9
        L = L / n.clamp_min(1e-12)
        ra = (ha * (L.unsqueeze(-2) @ Ra).squeeze(-2).abs()).sum(-1)
        rb = (hb * (L.unsqueeze(-2) @ Rb).squeeze(-2).abs()).sum(-1)
        overlap = ra + rb - (L * d).sum(-1).abs()
        depth = torch.where(valid, torch.minimum(depth, overlap), depth)
    return depth.clamp_min(0.0)


def _corners_z(box) -> Tensor:
    c, R, h = box
    signs = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=3)), dtype=torch.float64)  # (8, 3)
    offsets = (signs * h) @ R.transpose(-1, -2)[..., :, :]  # (B, 8, 3)
    return c[..., None, 2] + offsets[..., 2]


def scene_violations(config: Mapping, objects: Mapping[str, Tensor]) -> list[str]:
    """Physically impossible states of the movable objects in a batch of scenes; one message per
    problem (empty when every scene is possible). ``objects``: name → pose ``(B, 7)`` or ``(7,)``;
    objects not given are at their configured poses.

    An object penetrates the table or another object by more than :data:`PENETRATION_TOLERANCE`,
    or floats: its bottom is more than :data:`FLOATING_TOLERANCE` above the highest top face,
    below it, of the table or of any other object whose footprint holds its centre.
    """
    cfg = config["objects"]
    poses = {n: torch.as_tensor(p, dtype=torch.float64) for n, p in objects.items() if n in cfg}
    poses = {n: (p if p.dim() == 2 else p[None]) for n, p in poses.items()}
    B = max((p.shape[0] for p in poses.values()), default=1)
    poses = {n: poses[n].expand(B, 7) if n in poses else configured_pose(config, n).expand(B, 7) for n in cfg}
    boxes = {n: _world_boxes(cfg[n], p) for n, p in poses.items()}
    multi = any(p.shape[0] > 1 for p in poses.values())
    problems = []

    def where(mask: Tensor) -> tuple[int, str]:
        i = int(mask.nonzero()[0, 0])
        return i, (f" (scene {i})" if multi else "")

    movable = [n for n in movable_names(config) if n in boxes and boxes[n]]
    for name in movable:
        own = boxes[name]
        bottom = torch.stack([_corners_z(b).min(-1).values for b in own]).min(0).values
        if bool((bottom < -PENETRATION_TOLERANCE).any()):
            i, tag = where(bottom < -PENETRATION_TOLERANCE)
            problems.append(f"object {name!r} penetrates the table by {-float(bottom[i]) * 1000:.1f} mm{tag}; "
                            f"raise it (its bottom must be at z >= 0)")
            continue
        support = torch.zeros_like(bottom)
        names = ["table"] * bottom.shape[0]
        hit = False
        for other, obs in boxes.items():
            if other == name:
                continue
            for b in obs:
                depth = torch.stack([_box_overlap(a, b) for a in own]).max(0).values
                if bool((depth > PENETRATION_TOLERANCE).any()):
                    i, tag = where(depth > PENETRATION_TOLERANCE)
                    problems.append(f"object {name!r} penetrates {other!r} by {float(depth[i]) * 1000:.1f} mm{tag}; "
                                    "objects must not be placed inside each other")
                    hit = True
                    break
                # does b hold the object's centre in its footprint, below the object's bottom?
                c, R, h = b
                centre = poses[name][..., :3]
                local = ((centre - c).unsqueeze(-2) @ R).squeeze(-2)
                inside = (local[..., 0].abs() <= h[0]) & (local[..., 1].abs() <= h[1])
                top = _corners_z(b).max(-1).values
                ok = inside & (top <= bottom + PENETRATION_TOLERANCE) & (top > support)
                for k in ok.nonzero().reshape(-1).tolist():
                    names[k] = other
                support = torch.where(ok, top, support)
            if hit:
                break
        if hit:
            continue
        gap = bottom - support
        if bool((gap > FLOATING_TOLERANCE).any()):
            i, tag = where(gap > FLOATING_TOLERANCE)
            sup = "the table" if names[i] == "table" else repr(names[i])
            problems.append(f"object {name!r} floats {float(gap[i]) * 1000:.1f} mm above {sup}, its highest support{tag}; "
                            f"lower it to z = {float(poses[name][i, 2] - gap[i]):.4f}")
    return problems


def check_scene(config: Mapping, objects: Mapping[str, Tensor]) -> None:
    """Raise ValueError (one line naming the object and by how many mm) if a scene is physically
    impossible (see :func:`scene_violations`); used before planning and before execution."""
    problems = scene_violations(config, objects)
    if problems:
        raise ValueError(f"physically impossible scene: {problems[0]}")
