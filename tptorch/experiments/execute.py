"""Execute planned skill sequences in PyBullet (Algorithm 1, lines 7–10) and judge them physically.

For each skill of the chosen sequence: observe the state, set the skill's free parameters to the
planner's optimum, compute the most likely HSMM state sequence and the LQT reference in the
observed scene (:func:`tptorch.control.reference_trajectory`), track it with the impedance
controller, and judge the skill by physics (:meth:`tptorch.sim.SimEnv.check_success`). A failed
skill stops the sequence; the outcome says which skill failed and why.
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


def execute_sequence(env, skills: Sequence, free: Optional[Sequence[Mapping]] = None) -> dict:
    """Run ``skills`` one after another in ``env`` from its current state.

    ``free``: per skill, free parameters {name: pose (7,)}. Returns a JSON-ready dict with
    ``success``, ``executed`` (names run), ``outcomes`` (per skill: success, reason, contacts,
    peak contact force, collision, tracking error), ``failed_skill`` (or None), and per executed
    skill ``peak_contact_force`` (N) with their maximum and ``collision`` (any skill pressed above
    the limit; such a skill has failed).
    """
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
        destination = fp["d"].numpy() if "d" in fp else None
        outcome = env.check_success(skill.name, result=result, start_objects=objects, destination=destination)
        executed.append(skill.name)
        entry = outcome.as_dict()
        entry.update(skill=skill.name, duration_s=ref.duration_s,
                     rms_position_error=result.rms_position_error,
                     rms_orientation_error=result.rms_orientation_error)
        outcomes.append(entry)
        if not outcome.success:
            break
    success = len(executed) == len(skills) and all(o["success"] for o in outcomes)
    failed = None if success else executed[-1]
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
    from .scenes import home_state

    cand = decision.chosen(b) if candidate is None else decision.candidates[candidate]
    r0, objs0 = cand.evaluation.states[0]
    free = [{k: v[b] for k, v in f.items()} for f in _free_dicts(cand)]
    with stdout_to_stderr():
        env = SimEnv(scene_path, gui=gui, seed=seed)
        try:
            env.reset(object_pose=objs0["o"][b].numpy(), robot_state=home_state(config).numpy())
            out = execute_sequence(env, [skills[n] for n in cand.sequence], free)
            if gif:
                out["figure"] = str(_final_snapshot(env, gif))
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


def _final_snapshot(env, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return env.snapshot(path.with_suffix(".png"))
