"""Execute planned skill sequences in PyBullet (Algorithm 1, lines 7–10) and judge them physically.

For each skill of the chosen sequence: observe the state, set the skill's free parameters to the
planner's optimum, compute the most likely HSMM state sequence and the LQT reference in the
observed scene (:func:`tptorch.control.reference_trajectory`), track it with the impedance
controller, and judge the skill by physics (:meth:`tptorch.sim.SimEnv.check_success`). A failed
skill stops the sequence; the outcome says which skill failed and why. A skill without a physical
check (one not among :data:`tptorch.sim.SKILLS`, e.g. a skill of your own) is executed and
reported with ``success: null``; the sequence's ``success`` is then null too unless a checked
skill failed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np
import torch

from ..control import reference_trajectory
from .scenes import stdout_to_stderr


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


def execute_sequence(env, skills: Sequence, free: Optional[Sequence[Mapping]] = None,
                     recordings: Optional[list] = None) -> dict:
    """Run ``skills`` one after another in ``env`` from its current state.

    ``free``: per skill, free parameters {name: pose (7,)}. Returns a JSON-ready dict with
    ``success``, ``executed`` (names run), ``outcomes`` (per skill: success, reason, contacts,
    peak contact force, collision, tracking error), ``failed_skill`` (or None), per executed
    skill ``peak_contact_force`` (N) with their maximum and ``collision`` (any skill pressed above
    the limit; such a skill has failed). ``recordings``: a list that receives each skill's
    :class:`tptorch.sim.TrackResult` (for :func:`write_gif`).
    """
    from ..sim.success import SKILLS

    free = [{} for _ in skills] if free is None else list(free)
    outcomes, executed = [], []
    t0 = time.perf_counter()
    for h, skill in enumerate(skills):
        robot, objects = env.observe()
        fp = {k: _t(v) for k, v in free[h].items()}
        # The harness keeps the reference's fingers above the table / platform (a learned target
        # below a surface would otherwise press into it: tptorch.sim.SimEnv.reference_floor).
        floor = getattr(env, "reference_floor", None)
        ref = reference_trajectory(skill, _t(robot), {k: _t(v) for k, v in objects.items()}, fp,
                                   floor=None if floor is None else (lambda s: _t(floor(s.numpy()))))
        states = ref.states.numpy().copy()
        # LQT may overshoot the gripper's mechanical range slightly: clip to it.
        states[:, 7] = np.clip(states[:, 7], 0.0, float(env.config["gripper"]["max_opening"]))
        result = env.track(states)
        if recordings is not None:
            recordings.append(result)
        destination = fp["d"].numpy() if "d" in fp else None
        executed.append(skill.name)
        if skill.name in SKILLS:
            entry = env.check_success(skill.name, result=result, start_objects=objects, destination=destination).as_dict()
        else:
            moved = {n: env.object_pose(n).round(4).tolist() for n in env.movable_names}
            entry = {"success": None, "contacts": [c.as_dict() for c in result.environment_contacts()],
                     "details": {"final_poses": moved},
                     "reason": f"no physical success check for skill {skill.name!r} (checks exist for {list(SKILLS)})"}
        entry.update(skill=skill.name, duration_s=ref.duration_s,
                     rms_position_error=result.rms_position_error,
                     rms_orientation_error=result.rms_orientation_error)
        outcomes.append(entry)
        if entry["success"] is False:
            break
    if any(o["success"] is False for o in outcomes):
        success, failed = False, executed[-1]
    else:
        success, failed = (True if all(o["success"] for o in outcomes) else None), None
    # Safety next to success: the peak contact force (N) of each executed skill, and whether
    # any of them pressed above the scene's success.max_contact_force.
    peaks = [float(o.get("peak_contact_force", 0.0)) for o in outcomes]
    return {"success": success, "executed": executed, "failed_skill": failed, "outcomes": outcomes,
            "peak_contact_force": peaks, "max_peak_contact_force": max(peaks, default=0.0),
            "collision": any(o.get("collision", False) for o in outcomes),
            "execution_s": time.perf_counter() - t0}


def execute_plan(decision, b: int, skills: Mapping, config: Mapping, *, scene_path=None, gui: bool = False,
                 gif: Optional[str] = None, seed: int = 0, candidate: Optional[int] = None) -> dict:
    """Build the scene of scene ``b`` of a :class:`tptorch.planning.Decision`, execute its chosen
    candidate (or ``candidate``) and return the outcome dict (``success``, ``executed``, ...)."""
    with stdout_to_stderr():
        from ..sim import SimEnv
    from .scenes import check_scene

    cand = decision.chosen(b) if candidate is None else decision.candidates[candidate]
    r0, objs0 = cand.evaluation.states[0]
    check_scene(config, {n: p[b] for n, p in objs0.items()})  # the same check as before planning
    free = [{k: v[b] for k, v in f.items()} for f in _free_dicts(cand)]
    with stdout_to_stderr():
        env = SimEnv(config if scene_path is None else scene_path, gui=gui, seed=seed)
        try:
            env.reset(object_poses={n: objs0[n][b].numpy() for n in env.movable_names},
                      robot_state=r0[b].numpy())
            runs: Optional[list] = [] if gif else None  # recordings kept only for the animation
            out = execute_sequence(env, [skills[n] for n in cand.sequence], free, recordings=runs)
            if gif:
                png = Path(gif).with_suffix(".png")
                env.snapshot(png)
                out["figure"] = str(png)
                out["animation"] = str(write_gif(env, runs, gif))
            return out
        finally:
            env.close()


def _free_dicts(cand) -> list[dict]:
    out = [{} for _ in cand.sequence]
    if cand.slots:
        from ..planning.free_parameters import pose_from_vector

        for s, slot in enumerate(cand.slots):
            out[slot.step][slot.name] = pose_from_vector(cand.free_vectors[:, s])
    return out


def write_gif(env, recordings: Sequence, path, fps: float = 10.0, width: int = 320, height: int = 240) -> Path:
    """An animated GIF (``path`` with suffix ``.gif``) of recorded runs, replayed in ``env`` at
    ``fps`` frames per second of simulated time (the env's state is changed: reset it afterwards)."""
    from PIL import Image  # Pillow comes with matplotlib

    path = Path(path).with_suffix(".gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = []
    for result in recordings:
        step = max(1, int(round(env.reference_rate_hz / fps)))
        for i in list(range(0, len(result.times), step)) + [len(result.times) - 1]:
            env.show_recorded(result, i)
            frames.append(Image.fromarray(env.render(width, height)))
    if not frames:
        raise ValueError("write_gif: nothing was executed, no frames to write")
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(1000 / fps)), loop=0)
    return path
