"""Physical success checks per skill: judged by physics, never by a region rule.

- grasp_top / grasp_side: the box is lifted (at least ``success.lift_height`` above where it
  started) with both fingers in contact with it.
- translate: the box is at rest at the destination ``d`` (position within
  ``place_position_tolerance``, heading within ``place_yaw_tolerance`` modulo the box's 180°
  symmetry) and the robot no longer touches it.
- insert / drop: the box is at rest inside b1 / b2 and the robot no longer touches it.

Success is safe success: every skill also fails when, at any simulation step of the run, the
robot pressed on something with more than ``success.max_contact_force`` (default 25 N, about
the Cartesian collision threshold a real Panda is commonly run with). The force of a contact is
the normal force summed over the contact points of one (robot link, other body) pair at one
step; its peak over the run is what counts (:func:`pressing_contacts`). Exempt are only the
fingers on the object the skill manipulates (``held``, by default the scene's single movable
object). The palm or the arm pushing the box, and any link touching the table, the platform or
a container, count.

Every outcome lists the robot's contacts seen during the run, and carries the peak counted force
(``peak_contact_force``) and whether it broke the limit (``collision``).

"The box" is the scene's single movable object, b1 its (first) static ``slot`` and b2 its
(first) static ``bin`` (see :mod:`tptorch.sim.config`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import numpy as np

from . import rotations as rot

if TYPE_CHECKING:  # pragma: no cover
    from .env import Contact, Outcome, SimEnv, TrackResult

SKILLS = ("grasp_top", "grasp_side", "translate", "insert", "drop")


def _target(env: "SimEnv", shape: str) -> str:
    from .config import names_of_shape

    names = names_of_shape(env.config, shape, static=True)
    if not names:
        raise ValueError(f"scene: this check needs a static object of shape {shape!r}; the scene has none")
    return names[0]


def _local(env: "SimEnv", name: str, point: np.ndarray) -> np.ndarray:
    pose = env.object_pose(name)
    return rot.rotate(rot.conjugate(pose[3:]), point - pose[:3])


def _at_rest(env: "SimEnv", held: str | None = None) -> tuple[bool, float, float]:
    lin, ang = env.object_velocity(held)
    v, w = float(np.linalg.norm(lin)), float(np.linalg.norm(ang))
    limit = float(env.config["success"]["rest_speed"])
    return (v < limit and w < 10 * limit), v, w


def inside_slot(env: "SimEnv", box_position: np.ndarray) -> tuple[bool, np.ndarray]:
    slot = _target(env, "slot")
    L, W = env.config["objects"][slot]["inner"]
    local = _local(env, slot, box_position)
    h = env.box_size[2] / 2
    ok = abs(local[0]) < L / 2 and abs(local[1]) < W / 2 and abs(local[2] - h) < 0.006
    return bool(ok), local


def inside_bin(env: "SimEnv", box_position: np.ndarray) -> tuple[bool, np.ndarray]:
    bin_ = _target(env, "bin")
    b2 = env.config["objects"][bin_]
    X, Y = b2["inner"]
    local = _local(env, bin_, box_position)
    ok = abs(local[0]) < X / 2 and abs(local[1]) < Y / 2 and 0.0 < local[2] < b2["floor_thickness"] + b2["wall_height"]
    return bool(ok), local


def counted_contacts(env: "SimEnv", contacts: Sequence["Contact"], held: str | None = None) -> list["Contact"]:
    """The contacts the safety rule judges: every robot contact except a finger on ``held``
    (default: the scene's single movable object)."""
    held = env._object(held)
    fingers = set(env.finger_links)
    return [c for c in contacts if not (c.other == held and c.robot_link in fingers)]


def pressing_contacts(env: "SimEnv", contacts: Sequence["Contact"], held: str | None = None, limit: float | None = None) -> list["Contact"]:
    """Counted contacts whose peak force exceeded ``limit`` (default ``success.max_contact_force``), largest first."""
    limit = float(env.config["success"]["max_contact_force"]) if limit is None else float(limit)
    over = [c for c in counted_contacts(env, contacts, held) if c.max_force > limit]
    return sorted(over, key=lambda c: -c.max_force)


def _safety(env: "SimEnv", result: "TrackResult | None", held: str) -> tuple[list, str, str, dict]:
    """(contacts to report, problem text or "", note on harmless contacts, safety fields)."""
    limit = float(env.config["success"]["max_contact_force"])
    contacts = list(result.contacts) if result is not None else []
    counted = counted_contacts(env, contacts, held)
    over = sorted((c for c in counted if c.max_force > limit), key=lambda c: -c.max_force)  # as pressing_contacts
    peak = max(counted, key=lambda c: c.max_force, default=None)
    fields = {
        "peak_contact_force": 0.0 if peak is None else float(peak.max_force),
        "peak_contact": None if peak is None else f"{peak.robot_link}-{peak.other}",
        "collision": bool(over),
        "max_contact_force": limit,
    }
    problem = ""
    if over:
        t0 = float(result.times[0])
        problem = "robot pressed " + ", ".join(
            f"{c.robot_link} on {c.other} with {c.max_force:.0f} N at {c.peak_time - t0:.2f} s" for c in over
        ) + f" (limit {limit:g} N)"
    below = [c for c in counted if c not in over]
    touched = ", ".join(f"{c.robot_link}-{c.other} ({c.max_force:.0f} N)" for c in below)
    note = f"; robot touched {touched}" if touched else ""
    return contacts, problem, note, fields


def check_success(env: "SimEnv", skill: str, result: "TrackResult | None" = None, start_objects=None, destination=None, held: str | None = None) -> "Outcome":
    """Judge ``skill`` from ``env``'s current state.

    Parameters
    ----------
    result : the :class:`TrackResult` of the run (its contacts are judged by the safety rule and
        reported). Without it only the end state is judged.
    start_objects : {name: pose (7,)} at the skill's start (default: poses at the last reset).
    destination : translate's ``d``, pose (7,) or (4,) x, y, z, yaw of the box.
    held : the object the skill manipulates (its fingers may press on it).
    """
    from .env import Outcome

    if skill not in SKILLS:
        raise ValueError(f"skill: unknown skill {skill!r}; expected one of {list(SKILLS)}")
    held = env._object(held)  # default: the scene's single movable object
    if held not in env.body_ids:
        raise ValueError(f"held: unknown object {held!r}; expected one of {sorted(env.body_ids)}")
    contacts, unsafe, note, safety = _safety(env, result, held)
    start = start_objects if start_objects is not None else env._reset_objects
    box = env.object_pose(held)
    details: dict = {"box_pose": box.tolist(), **safety}

    def outcome(ok: bool, text: str) -> "Outcome":
        if unsafe:
            text = unsafe + ("; otherwise " + text if ok else "; " + text)
        return Outcome(ok and not unsafe, text, contacts, details, safety["peak_contact_force"], safety["collision"])

    if skill in ("grasp_top", "grasp_side"):
        z0 = float(np.asarray(start[held])[2])
        lift = float(box[2] - z0)
        both = env.fingers_touch(held)
        need = float(env.config["success"]["lift_height"])
        details.update(lift=lift, fingers_in_contact=both)
        if lift >= need and both:
            return outcome(True, f"box lifted {lift:.3f} m with both fingers in contact{note}")
        why = []
        if lift < need:
            why.append(f"box lifted only {lift:.3f} m (< {need} m)")
        if not both:
            why.append("not both fingers in contact with the box")
        return outcome(False, " and ".join(why) + note)

    rest, v, w = _at_rest(env, held)
    released = not env.robot_touches(held)
    details.update(at_rest=rest, speed=v, angular_speed=w, released=released)
    problems = []
    if not rest:
        problems.append(f"box still moving ({v:.3f} m/s, {w:.2f} rad/s)")
    if not released:
        problems.append("robot still touches the box")

    if skill == "translate":
        if destination is None:
            raise ValueError("destination: translate needs its destination d (pose (7,) or x, y, z, yaw)")
        d = env._parse_object_pose(destination, "destination")
        tol_p = float(env.config["success"]["place_position_tolerance"])
        tol_y = float(env.config["success"]["place_yaw_tolerance"])
        err_p = float(np.linalg.norm(box[:3] - d[:3]))
        dyaw = float(rot.yaw_of(box[3:]) - rot.yaw_of(d[3:]))
        err_y = abs((dyaw + math.pi / 2) % math.pi - math.pi / 2)  # the box looks the same turned by π
        tilt = float(rot.angle_between(rot.from_yaw(rot.yaw_of(box[3:])), box[3:]))
        details.update(position_error=err_p, yaw_error=err_y, tilt=tilt)
        if err_p > tol_p:
            problems.append(f"box {err_p * 1000:.1f} mm from d (> {tol_p * 1000:.0f} mm)")
        if err_y > tol_y:
            problems.append(f"box heading {math.degrees(err_y):.1f} deg off d")
        if tilt > 0.2:
            problems.append(f"box not lying flat (tilted {math.degrees(tilt):.0f} deg)")
        ok_text = f"box at rest {err_p * 1000:.1f} mm from d, released"
    else:
        inside, local = (inside_slot if skill == "insert" else inside_bin)(env, box[:3])
        target = _target(env, "slot" if skill == "insert" else "bin")
        details.update(inside=inside, local_position=local.tolist())
        if not inside:
            problems.append(f"box not inside {target} (at {np.round(local, 4).tolist()} in {target}'s frame)")
        ok_text = f"box at rest inside {target}, released"
    if problems:
        return outcome(False, "; ".join(problems) + note)
    return outcome(True, ok_text + note)
