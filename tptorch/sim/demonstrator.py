"""Scripted demonstrator: a stand-in for kinesthetic teaching (docs/design.md, "Demonstrations").

Each attempt draws a scene and a "teacher's style" from a seeded generator — start pose, approach
path (via-point offsets, heights), timing (overall tempo and per-segment jitter) and small smooth
path noise — turns them into a 50 Hz reference of via-points joined by minimum-jerk segments, and
executes it through the same impedance controller that later executes learned skills. The
recording (robot state and every object's pose at 50 Hz) starts when the skill starts and ends
when it is finished; an attempt whose physical check fails is thrown away, as a person would redo
it. Attempt ``k`` of skill ``s`` with seed ``S`` always draws from ``numpy.random.default_rng((S,
index(s), k))``, so a seed reproduces its demonstrations bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..data import Demonstration
from . import rotations as rot
from .env import (
    SimEnv,
    TrackResult,
    box_in_hand,
    side_hand_orientation,
    side_tcp_height,
    top_hand_orientation,
)
from .success import SKILLS

#: Default number of demonstrations per skill (the paper's Fig. 2).
DEFAULT_COUNTS = {"grasp_top": 9, "grasp_side": 7, "translate": 15, "insert": 9, "drop": 6}
OPEN = 0.08


@dataclass
class Waypoint:
    """Target of one segment: reach ``position``/``quaternion``/``gripper`` in ``duration`` s."""

    position: np.ndarray
    quaternion: np.ndarray
    gripper: float
    duration: float
    precise: bool = False  # no path noise on this segment (contact-critical)


def min_jerk(n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return 10 * t**3 - 15 * t**4 + 6 * t**5


def build_reference(start: np.ndarray, waypoints: list[Waypoint], rate_hz: float, rng: np.random.Generator, noise: float) -> np.ndarray:
    """(T, 8) reference from ``start`` (8,) through the waypoints, with smooth path noise."""
    samples = [start[None].copy()]
    precise = [np.array([True])]
    prev = start.copy()
    for wp in waypoints:
        n = max(2, int(round(wp.duration * rate_hz)) + 1)
        s = min_jerk(n)[1:]
        seg = np.empty((n - 1, 8))
        seg[:, :3] = prev[:3] + s[:, None] * (wp.position - prev[:3])
        seg[:, 3:7] = rot.slerp(prev[3:7], wp.quaternion, s)
        seg[:, 7] = prev[7] + s * (wp.gripper - prev[7])
        samples.append(seg)
        precise.append(np.full(n - 1, wp.precise))
        prev = np.concatenate([wp.position, wp.quaternion, [wp.gripper]])
    ref = np.concatenate(samples)
    mask = (~np.concatenate(precise)).astype(np.float64)
    mask[0] = 0.0
    mask[-1] = 0.0
    # Fade the noise in and out over ~0.4 s instead of switching it.
    k = max(1, int(0.4 * rate_hz))
    kernel = np.hanning(2 * k + 1)
    kernel /= kernel.sum()
    mask = np.convolve(np.pad(mask, k, mode="edge"), kernel, mode="valid") * mask
    t = np.arange(ref.shape[0]) / rate_hz
    wobble = np.zeros((ref.shape[0], 3))
    for _ in range(3):
        f = rng.uniform(0.3, 1.2, 3)
        phase = rng.uniform(0, 2 * np.pi, 3)
        wobble += np.sin(2 * np.pi * f * t[:, None] + phase)
    ref[:, :3] += noise / math.sqrt(3) * wobble * mask[:, None]
    ref[:, 3:7] = rot.normalize(ref[:, 3:7])
    return ref


def _uniform(rng: np.random.Generator, region: dict, keys=("x", "y")) -> list[float]:
    return [float(rng.uniform(*region[k])) for k in keys]


def _hand_yaw_for_box(box_yaw: float) -> float:
    """Heading of the hand's x axis for a top grasp: the box's, folded into (-π/2, π/2]."""
    y = (box_yaw + math.pi / 2) % math.pi - math.pi / 2
    return y


class Demonstrator:
    """Produces demonstrations of the five skills in a :class:`SimEnv`."""

    def __init__(self, env: SimEnv) -> None:
        self.env = env
        self.cfg = env.config
        self.dcfg = env.config["demonstrator"]

    # ------------------------------------------------------------------ scene / style sampling
    # Skills are chained by the planner: the state where one skill ends is where the next one
    # starts, and a skill is confident only near its demonstrated starts. So each skill's
    # demonstrations start where the skills before it in the paper's sequences (docs/design.md:
    # grasp_top·drop, grasp_top·translate·grasp_top·drop, grasp_side·insert,
    # grasp_top·translate·grasp_side·insert) end, drawn from that skill's own scene distribution
    # and its end pose worked out analytically (lift/retreat heights as in ``waypoints``), plus a
    # few mm of the scatter a real end state has:
    #   grasp_top  ← home (start region, top-down) | translate's end (retreat above d = the box)
    #   grasp_side ← home (start region, top-down) | translate's end above a platform d = the box
    #   translate  ← grasp_top's end (box lifted above where it was grasped: table or platform)
    #   insert     ← grasp_side's end (box lifted above the platform edge, hand sideways)
    #   drop       ← grasp_top's end for a box in the central region only (by design)
    def _box(self, rng: np.random.Generator, region: dict) -> list[float]:
        x, y, yaw = _uniform(rng, region, ("x", "y", "yaw"))
        return [x, y, float(self.env.support_height(x, y) + self.env.box_size[2] / 2), yaw]

    def _grasp_top_box(self, rng: np.random.Generator) -> list[float]:
        d = self.dcfg
        return self._box(rng, d["platform_region"] if rng.uniform() < 0.4 else d["table_region"])

    @staticmethod
    def _scatter(rng: np.random.Generator, amount: float = 0.003) -> np.ndarray:
        return rng.uniform(-amount, amount, 3)

    def _home_start(self, rng: np.random.Generator) -> tuple[list[float], float]:
        """A top-down start in the start region (the robot's home, where a task begins)."""
        return _uniform(rng, self.dcfg["start_region"], ("x", "y", "z")), float(rng.uniform(-0.4, 0.4))

    def _after_translate(self, rng: np.random.Generator, d: list[float]) -> tuple[list[float], float]:
        """Where translate ends after placing the box at ``d``: retreated above it, top-down."""
        p = np.asarray(d[:3]) + np.array([0.0, 0.0, 0.002 + 0.08 + 0.02 * rng.uniform(-1, 1)]) + self._scatter(rng)
        return p.tolist(), float(d[3]) + float(rng.uniform(-0.05, 0.05))

    def _after_grasp_top(self, rng: np.random.Generator, box: list[float]) -> tuple[list[float], float]:
        """Where grasp_top ends for a box at ``box``: lifted above it, top-down (TCP top_grasp_height above the box centre)."""
        h = float(self.dcfg["top_grasp_height"])
        p = np.asarray(box[:3]) + np.array([0.0, 0.0, h + 0.10 + 0.02 * rng.uniform(-1, 1)]) + self._scatter(rng)
        return p.tolist(), _hand_yaw_for_box(box[3]) + float(rng.uniform(-0.05, 0.05))

    def side_grasp_pose(self, box) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and hand quaternion of the side grasp of a box at ``box`` (x, y, z, yaw)."""
        pitch = self.dcfg["side_pitch"]
        q = side_hand_orientation(float(box[3]), pitch)
        grasp = np.asarray(box[:3], dtype=np.float64) - box_in_hand(np.zeros(3), q, "side", self.cfg)[:3]
        grasp[2] = box[2] - self.env.box_size[2] / 2 + side_tcp_height(pitch) + 0.0005
        return grasp, q

    def sample_parameters(self, skill: str, rng: np.random.Generator, object_pose=None) -> dict[str, Any]:
        d = self.dcfg
        tempo = float(rng.uniform(0.85, 1.2))
        params: dict[str, Any] = {"tempo": tempo}
        if skill in ("grasp_top", "grasp_side"):
            if object_pose is not None:
                box = [float(v) for v in object_pose]
            elif skill == "grasp_top":
                box = self._grasp_top_box(rng)
            else:
                box = self._box(rng, d["side_region"])
            params["box"] = box
            # Half the time the robot comes from home, half the time from having just put the
            # box down there with translate (a'_1, a'_2); both start top-down.
            if rng.uniform() < 0.5:
                params["start"] = "home"
                params["start_position"], params["start_yaw"] = self._home_start(rng)
            else:
                params["start"] = "translate"
                params["start_position"], params["start_yaw"] = self._after_translate(rng, box)
        elif skill == "translate":
            if object_pose is not None:
                dest = [float(v) for v in object_pose]
            else:
                u = rng.uniform()
                # Table, the platform, or the platform's edge (where grasp_side picks it up: a'_2).
                region = d["table_region"] if u < 0.55 else (d["platform_region"] if u < 0.8 else d["side_region"])
                dest = self._box(rng, region)
            params["d"] = dest
            params["grasped_at"] = self._grasp_top_box(rng)
            params["start_position"], params["start_yaw"] = self._after_grasp_top(rng, params["grasped_at"])
        elif skill == "insert":
            box = self._box(rng, d["side_region"])
            params["grasped_at"] = box
            grasp, _ = self.side_grasp_pose(box)
            lift = grasp + np.array([0.0, 0.0, 0.08 + 0.02 * rng.uniform(-1, 1)]) + self._scatter(rng)
            params["start_position"] = lift.tolist()
            params["start_yaw"] = float(box[3] + rng.uniform(-0.03, 0.03))
        elif skill == "drop":
            box = self._box(rng, d["central_start_region"])
            params["grasped_at"] = box
            params["start_position"], params["start_yaw"] = self._after_grasp_top(rng, box)
            params["drop_offset"] = [float(v) for v in rng.uniform(-0.03, 0.03, 2)]
            params["drop_height"] = float(rng.uniform(0.03, 0.05))
        else:
            raise ValueError(f"skill: unknown skill {skill!r}; expected one of {list(SKILLS)}")
        params["jitter"] = [float(v) for v in rng.uniform(0.9, 1.1, 8)]
        params["offsets"] = [float(v) for v in rng.uniform(-1.0, 1.0, 8)]
        # A person pauses once the gripper has closed (before lifting) or opened (before
        # retreating); without the pause the learned model has no "gripper closed/open at the
        # grasp/release pose" component and its reference lifts while closing, retreats while opening.
        params["dwell"] = float(rng.uniform(*self.dcfg["dwell"]))
        return params

    # ------------------------------------------------------------------ set-up (unrecorded)
    def setup(self, skill: str, params: dict[str, Any]) -> dict[str, Any]:
        """Reset the world for the skill's start; returns the call that did it (for replay)."""
        p = np.asarray(params["start_position"])
        if skill in ("grasp_top", "grasp_side"):
            state = np.concatenate([p, top_hand_orientation(params["start_yaw"]), [OPEN]])
            call = {"method": "reset", "object_pose": list(params["box"]), "robot_state": state.tolist()}
            if skill == "grasp_side":
                grasp, qg = self.side_grasp_pose(params["box"])
                try:
                    call["ik_seed"] = self.env.inverse_kinematics(grasp, qg).tolist()
                except ValueError:
                    pass
        elif skill in ("translate", "drop"):
            state = np.concatenate([p, top_hand_orientation(params["start_yaw"])])
            call = {"method": "reset_in_hand", "grasp": "top", "robot_state": state.tolist()}
        else:  # insert: just lifted by grasp_side, on the branch grasp_side used
            q = side_hand_orientation(params["start_yaw"], self.dcfg["side_pitch"])
            call = {"method": "reset_in_hand", "grasp": "side", "robot_state": np.concatenate([p, q]).tolist()}
            grasp, qg = self.side_grasp_pose(params["grasped_at"])
            try:
                call["ik_seed"] = self.env.inverse_kinematics(grasp, qg).tolist()
            except ValueError:
                pass
        run_setup(self.env, call)
        return call

    # ------------------------------------------------------------------ via-points per skill
    def waypoints(self, skill: str, params: dict[str, Any]) -> list[Waypoint]:
        env = self.env
        tempo = params["tempo"]
        jit = params["jitter"]
        off = np.asarray(params["offsets"])

        def dur(i: int, base: float) -> float:
            return base * tempo * jit[i]

        dwell = float(params.get("dwell", 0.2))

        def reach(i: int, base: float, target: np.ndarray) -> float:
            """A first move takes less time when it is short (the hand already hovers near the
            target, e.g. where translate left it): full ``base`` from 25 cm on, 35 % of it near 0."""
            far = float(np.linalg.norm(np.asarray(target) - robot[:3]))
            return dur(i, base) * float(np.clip(0.35 + far / 0.25 * 0.65, 0.35, 1.0))

        robot, objects = env.observe()
        box = objects[env._object(None)]  # the scene's single movable object
        if skill == "grasp_top":
            yaw = _hand_yaw_for_box(float(rot.yaw_of(box[3:])))
            q = top_hand_orientation(yaw)
            # TCP top_grasp_height above the box's centre: the fingertips stay clear of the
            # surface under the box by that plus the box's half height less FINGER_REACH.
            grasp = box[:3] + np.array([0.0, 0.0, float(self.dcfg["top_grasp_height"])])
            pre = grasp + np.array([0.01 * off[0], 0.01 * off[1], 0.09 + 0.03 * off[2]])
            lift = grasp + np.array([0.0, 0.0, 0.10 + 0.02 * off[3]])
            return [
                Waypoint(pre, q, OPEN, reach(0, 1.6, pre)),
                Waypoint(grasp, q, OPEN, dur(1, 1.0), precise=True),
                Waypoint(grasp, q, OPEN, dur(2, 0.2), precise=True),
                Waypoint(grasp, q, 0.0, dur(3, 0.5), precise=True),
                Waypoint(grasp, q, 0.0, dwell, precise=True),
                Waypoint(lift, q, 0.0, dur(4, 1.2), precise=True),
                Waypoint(lift, q, 0.0, 0.3, precise=True),
            ]
        if skill == "grasp_side":
            yaw = float(rot.yaw_of(box[3:]))
            grasp, q = self.side_grasp_pose([box[0], box[1], box[2], yaw])
            a = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            pre = grasp - a * (0.08 + 0.01 * off[0])
            above = pre + np.array([0.0, 0.0, 0.07 + 0.02 * off[1]]) + 0.01 * off[2] * np.array([-a[1], a[0], 0])
            lift = grasp + np.array([0.0, 0.0, 0.08 + 0.02 * off[3]])
            # The hand is turned sideways up high first (at least 25 cm above the table), where
            # the wrist has room to roll; turning it on the way down swings the wrist into the table.
            turn = np.array([robot[0], robot[1], max(float(robot[2]), 0.25 + 0.02 * off[4])])
            return [
                Waypoint(turn, q, OPEN, dur(5, 1.4)),
                Waypoint(above, q, OPEN, reach(0, 1.6, above)),
                Waypoint(pre, q, OPEN, dur(1, 1.0), precise=True),
                Waypoint(grasp, q, OPEN, dur(2, 1.2), precise=True),
                Waypoint(grasp, q, 0.0, dur(3, 0.5), precise=True),
                Waypoint(grasp, q, 0.0, dwell, precise=True),
                Waypoint(lift, q, 0.0, dur(4, 1.2), precise=True),
                Waypoint(lift, q, 0.0, 0.3, precise=True),
            ]
        # Skills that start with the box in hand place the box by moving the TCP so that the box
        # (as it actually sits in the hand now) lands on the target: T_tcp = T_target · T_box⁻¹ · T_tcp.
        q_rel = rot.multiply(rot.conjugate(box[3:]), robot[3:7])
        p_rel = rot.rotate(rot.conjugate(box[3:]), robot[:3] - box[:3])

        def tcp_for_box(position: np.ndarray, quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return position + rot.rotate(quaternion, p_rel), rot.normalize(rot.multiply(quaternion, q_rel))

        width = float(env.box_size[1])
        if skill == "translate":
            dest = np.asarray(params["d"])
            # The box is put down at d's own heading (not the equivalent one turned by π), so the
            # hand ends at heading d_yaw above d: where grasp_top / grasp_side then start from.
            place, qp = tcp_for_box(dest[:3] + [0, 0, 0.002], rot.from_yaw(dest[3]))
            above = place + np.array([0.01 * off[0], 0.01 * off[1], 0.09 + 0.03 * off[2]])
            retreat = place + np.array([0.0, 0.0, 0.08 + 0.02 * off[3]])
            return [
                Waypoint(above, qp, width, dur(0, 1.8)),
                Waypoint(place, qp, width, dur(1, 1.1), precise=True),
                Waypoint(place, qp, width, 0.2, precise=True),
                Waypoint(place, qp, OPEN, dur(2, 0.5), precise=True),
                Waypoint(place, qp, OPEN, dwell, precise=True),
                Waypoint(retreat, qp, OPEN, dur(3, 1.0), precise=True),
                Waypoint(retreat, qp, OPEN, 0.3, precise=True),
            ]
        if skill == "insert":
            from .success import _target

            b1 = self.cfg["objects"][_target(env, "slot")]
            L = b1["inner"][0]
            b1_pose = env.object_pose(_target(env, "slot"))
            axis = rot.rotate(b1_pose[3:], [1.0, 0.0, 0.0])
            gap = 0.003
            # Slide the box in a few mm above b1's floor (and over the pedestal's front edge) and let
            # it drop when released: a reproduction that dips a few mm on the way in still clears it.
            lift = 0.004
            local = np.array([L / 2 - gap - env.box_size[0] / 2, 0.0, env.box_size[2] / 2 + lift])
            target_box = b1_pose[:3] + rot.rotate(b1_pose[3:], local)
            ins, qi = tcp_for_box(target_box, b1_pose[3:])
            # lined up in front of the slot a little higher than the slot, pushed in and down to it
            pre = ins - axis * (0.07 + 0.01 * off[0]) + np.array([0.0, 0.0, 0.008])
            above = pre + np.array([0.0, 0.0, 0.06 + 0.02 * off[1]]) + 0.01 * off[2] * np.array([-axis[1], axis[0], 0.0])
            back = ins - axis * 0.06
            up = back + np.array([0.0, 0.0, 0.06 + 0.02 * off[3]])
            return [
                Waypoint(above, qi, width, dur(0, 1.8)),
                Waypoint(pre, qi, width, dur(1, 1.0), precise=True),
                # lined up with the slot: a moment's pause before pushing in (as a person does)
                Waypoint(pre, qi, width, dur(6, 0.4), precise=True),
                Waypoint(ins, qi, width, dur(2, 1.4), precise=True),
                Waypoint(ins, qi, width, 0.2, precise=True),
                Waypoint(ins, qi, OPEN, dur(3, 0.5), precise=True),
                Waypoint(ins, qi, OPEN, dwell, precise=True),
                Waypoint(back, qi, OPEN, dur(4, 1.0), precise=True),
                Waypoint(up, qi, OPEN, dur(5, 0.8), precise=True),
                Waypoint(up, qi, OPEN, 0.3, precise=True),
            ]
        if skill == "drop":
            from .success import _target

            b2 = self.cfg["objects"][_target(env, "bin")]
            b2_pose = env.object_pose(_target(env, "bin"))
            rim = b2_pose[2] + b2["floor_thickness"] + b2["wall_height"]
            centre = b2_pose[:3] + np.array([params["drop_offset"][0], params["drop_offset"][1], 0.0])
            target_box = np.array([centre[0], centre[1], rim + params["drop_height"] + env.box_size[2] / 2])
            yaw_now = float(rot.yaw_of(box[3:]))
            release, qr = tcp_for_box(target_box, rot.from_yaw(yaw_now + 0.3 * off[4]))
            over = release + np.array([0.0, 0.0, 0.05 + 0.02 * off[2]])
            up = release + np.array([0.0, 0.0, 0.08 + 0.02 * off[3]])
            return [
                Waypoint(over, qr, width, dur(0, 1.8)),
                Waypoint(release, qr, width, dur(1, 0.8), precise=True),
                Waypoint(release, qr, OPEN, dur(2, 0.4), precise=True),
                Waypoint(release, qr, OPEN, dwell, precise=True),
                Waypoint(up, qr, OPEN, dur(3, 0.8), precise=True),
                Waypoint(up, qr, OPEN, 0.5, precise=True),
            ]
        raise ValueError(f"skill: unknown skill {skill!r}; expected one of {list(SKILLS)}")

    # ------------------------------------------------------------------ start states only
    @staticmethod
    def generator(skill: str, seed: int, index: int) -> np.random.Generator:
        """The generator of attempt ``index`` of ``skill`` with ``seed`` (scene, start, style)."""
        if skill not in SKILLS:
            raise ValueError(f"skill: unknown skill {skill!r}; expected one of {list(SKILLS)}")
        return np.random.default_rng((int(seed), SKILLS.index(skill), int(index)))

    def sample_start(self, skill: str, seed: int, index: int, object_pose=None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Draw a scene and start state of ``skill`` from the demonstrator's own distributions
        (the same draw as attempt ``index`` with ``seed``) and set the world up for it, without
        running the scripted motion → ``(parameters, set-up call)``. ``parameters["d"]`` is
        translate's destination (x, y, z, yaw). Raises ``ValueError``/``RuntimeError`` when the
        set-up is impossible (e.g. unreachable); callers draw another index then."""
        params = self.sample_parameters(skill, self.generator(skill, seed, index), object_pose)
        call = self.setup(skill, params)
        return params, call

    # ------------------------------------------------------------------ one attempt
    def attempt(self, skill: str, seed: int, index: int, object_pose=None) -> tuple[Demonstration | None, Any, TrackResult | None]:
        """Run attempt ``index``; returns (demonstration or None if it failed, outcome, result)."""
        if skill not in SKILLS:
            raise ValueError(f"skill: unknown skill {skill!r}; expected one of {list(SKILLS)}")
        rng = self.generator(skill, seed, index)
        params = self.sample_parameters(skill, rng, object_pose)
        try:
            call = self.setup(skill, params)
        except (ValueError, RuntimeError) as exc:
            if object_pose is not None and "object_pose" in str(exc):
                raise
            from .env import Outcome

            return None, Outcome(False, f"set-up failed: {exc}"), None
        start_robot, start_objects = self.env.observe()
        start_joints = self.env.joint_positions()
        wps = self.waypoints(skill, params)
        ref = build_reference(start_robot, wps, self.env.reference_rate_hz, rng, float(self.dcfg["noise"]))
        result = self.env.track(ref)
        destination = params.get("d")
        outcome = self.env.check_success(skill, result=result, start_objects=start_objects, destination=destination)
        if not outcome.success:
            return None, outcome, result
        free = {}
        if skill == "translate":
            free["d"] = self.env._parse_object_pose(destination, "d")
        meta = {
            "seed": int(seed),
            "attempt": int(index),
            "generator": "tptorch.sim.demonstrate",
            "setup": call,
            "start_joints": start_joints.tolist(),
            "parameters": params,
            "outcome": outcome.as_dict(),
            "tracking_rms_position_m": result.rms_position_error,
            "tracking_rms_orientation_rad": result.rms_orientation_error,
            "tcp": "panda_grasptarget",
            "reference": result.reference.tolist(),
        }
        demo = Demonstration(
            skill=skill,
            robot=result.achieved.copy(),
            objects={n: result.objects[n].copy() for n in self.env.object_names},
            rate_hz=self.env.reference_rate_hz,
            free_parameters=free,
            meta=meta,
        )
        return demo, outcome, result


def run_setup(env: SimEnv, call: dict[str, Any]):
    """Re-create a demonstration's start from its ``meta['setup']``."""
    if call["method"] == "reset":
        return env.reset(object_pose=call["object_pose"], robot_state=call["robot_state"], ik_seed=call.get("ik_seed"))
    if call["method"] == "reset_in_hand":
        return env.reset_in_hand(call["grasp"], call["robot_state"], ik_seed=call.get("ik_seed"))
    raise ValueError(f"setup: unknown method {call['method']!r}")


def replay(env: SimEnv, demo: Demonstration):
    """Re-run a demonstration's recorded reference from its recorded start; returns (result, outcome)."""
    run_setup(env, demo.meta["setup"])
    start_objects = env.object_poses()
    result = env.track(np.asarray(demo.meta["reference"]), )
    d = demo.free_parameters.get("d")
    outcome = env.check_success(demo.skill, result=result, start_objects=start_objects, destination=None if d is None else d.numpy())
    return result, outcome
