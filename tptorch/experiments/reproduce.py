"""Reproduce every skill by its learned model on new scenes inside its demonstrated region.

    python -m tptorch.experiments.reproduce --skills outputs/skills --trials 10 --seed 100 [--skill NAME ...]

For each skill, trial ``k`` draws a scene and a start state from the scripted demonstrator's own
distributions (:meth:`tptorch.sim.demonstrator.Demonstrator.sample_start`: the same draw as
demonstration attempt ``k`` with ``--seed``, so use a seed other than the demonstrations', 0 for
``assets/demos``), sets the world up, then executes the LEARNED skill
(:func:`tptorch.experiments.execute.execute_sequence`; translate gets the sampled destination
``d`` as its free parameter) and judges it physically. A draw whose set-up is impossible (e.g.
unreachable) is skipped and counted. Prints one JSON line: per skill the success rate, each
failure's reason, the tracking RMS and the peak contact force of every trial (success is safe
success: a trial that pressed on anything above ``success.max_contact_force`` has failed, see
:mod:`tptorch.sim.success`); a progress bar goes to stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np

from ..cli import ArgumentParser, command, one_line
from ..validation import json_text
from .scenes import stdout_to_stderr

SKILL_NAMES = ("grasp_top", "grasp_side", "translate", "insert", "drop")


def reproduce_skill(env, skill, trials: int, seed: int, *, progress: bool = False, max_skips: Optional[int] = None) -> dict:
    """Run ``trials`` reproductions of ``skill`` (a :class:`tptorch.skill.Skill`) in ``env`` → JSON-ready dict."""
    from tqdm import tqdm

    from ..sim.demonstrator import Demonstrator
    from .execute import execute_sequence

    dm = Demonstrator(env)
    name = skill.name
    max_skips = 4 * trials if max_skips is None else max_skips
    rows, skipped, index = [], [], 0
    bar = tqdm(total=trials, desc=f"reproduce {name}", unit="trial", disable=not progress, file=sys.stderr, leave=False)
    try:
        while len(rows) < trials:
            if len(skipped) > max_skips:
                raise RuntimeError(f"{name}: {len(skipped)} set-ups failed (last: {skipped[-1]['reason']})")
            k, index = index, index + 1
            try:
                with stdout_to_stderr():
                    params, _ = dm.sample_start(name, seed, k)
            except (ValueError, RuntimeError) as exc:
                skipped.append({"index": k, "reason": f"set-up failed: {exc}"})
                continue
            free = {}
            if "d" in skill.spec.free_parameters:
                free["d"] = env._parse_object_pose(params["d"], "d")
            try:
                with stdout_to_stderr():
                    out = execute_sequence(env, [skill], [free])
                o = out["outcomes"][0]
            except ValueError as exc:  # the learned reference itself is not executable (e.g. below the table)
                o = {"success": False, "reason": f"reference rejected: {exc}", "rms_position_error": float("nan"),
                     "rms_orientation_error": float("nan"), "duration_s": float("nan"),
                     "peak_contact_force": 0.0, "collision": False}
            rows.append({"index": k, "success": bool(o["success"]), "reason": o["reason"],
                         "peak_contact_force": float(o["peak_contact_force"]), "collision": bool(o["collision"]),
                         "rms_position_error": float(o["rms_position_error"]),
                         "rms_orientation_error": float(o["rms_orientation_error"]),
                         "duration_s": float(o["duration_s"])})
            bar.update(1)
            bar.set_postfix(ok=f"{sum(r['success'] for r in rows)}/{len(rows)}")
    finally:
        bar.close()
    ok = sum(r["success"] for r in rows)
    rms_p = np.array([r["rms_position_error"] for r in rows if np.isfinite(r["rms_position_error"])] or [np.nan])
    rms_o = np.array([r["rms_orientation_error"] for r in rows if np.isfinite(r["rms_orientation_error"])] or [np.nan])
    return {
        "skill": name,
        "trials": len(rows),
        "successes": int(ok),
        "success_rate": ok / max(1, len(rows)),
        "failures": [{"index": r["index"], "reason": r["reason"]} for r in rows if not r["success"]],
        # Safety: trials that failed by pressing above success.max_contact_force, and every
        # trial's peak contact force (N; the fingers on the box do not count).
        "collisions": int(sum(r["collision"] for r in rows)),
        "peak_contact_force": [round(r["peak_contact_force"], 2) for r in rows],
        "tracking_rms_position_m": {"mean": float(rms_p.mean()), "max": float(rms_p.max())},
        "tracking_rms_orientation_rad": {"mean": float(rms_o.mean()), "max": float(rms_o.max())},
        "setups_skipped": skipped,
    }


def reproduce(skills: Mapping, trials: int, seed: int, *, scene_path=None, progress: bool = False) -> dict:
    """Every skill of ``skills`` {name: Skill} → ``{"seed", "trials", "skills": {name: result}, "all_at_least_90": bool}``."""
    with stdout_to_stderr():
        from ..sim import SimEnv

        env = SimEnv(scene_path, seed=seed)
    try:
        results = {n: reproduce_skill(env, s, trials, seed, progress=progress) for n, s in skills.items()}
    finally:
        with stdout_to_stderr():
            env.close()
    return {"seed": int(seed), "trials": int(trials),
            "success_rate": {n: r["success_rate"] for n, r in results.items()},
            "collisions": {n: r["collisions"] for n, r in results.items()},
            "max_peak_contact_force": {n: max(r["peak_contact_force"], default=0.0) for n, r in results.items()},
            "all_at_least_90": all(r["success_rate"] >= 0.9 for r in results.values()),
            "all_at_least_95": all(r["success_rate"] >= 0.95 for r in results.values()),
            "skills": results}


def load_skills(directory, names: Optional[Sequence[str]] = None) -> dict:
    from ..skill import load_library

    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"--skills: {directory} is not a directory of .skill files (train them with "
                                f"`python train.py library --out {directory}`)")
    names = list(names) if names else [n for n in SKILL_NAMES if (directory / f"{n}.skill").exists()]
    if not names:
        raise FileNotFoundError(f"--skills: no .skill files of {list(SKILL_NAMES)} in {directory}")
    for n in names:
        if n not in SKILL_NAMES:
            raise ValueError(f"--skill: unknown skill {n!r}; expected one of {', '.join(SKILL_NAMES)}")
    # Through load_library: a library's manifest is checked (no mix of runs, no edited file).
    return load_library(directory, names)


@command("python -m tptorch.experiments.reproduce")
def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m tptorch.experiments.reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--skills", default="outputs/skills", help="directory of trained <skill>.skill files")
    ap.add_argument("--skill", nargs="+", default=None, help="only these skills (default: all found)")
    ap.add_argument("--trials", type=int, default=10, help="trials per skill")
    ap.add_argument("--seed", type=int, default=100, help="scene seed; differ from the demonstrations' (0)")
    ap.add_argument("--config", default=None, help="scene YAML (default: built-in = configs/scene.yaml)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    try:
        if args.trials < 1:
            raise ValueError(f"--trials: expected a positive number, got {args.trials}")
        skills = load_skills(args.skills, args.skill)
        result = reproduce(skills, args.trials, args.seed, scene_path=args.config, progress=not args.no_progress)
    except RuntimeError as exc:  # the simulation could not run the trials (not a user error)
        print(f"python -m tptorch.experiments.reproduce: error: {one_line(exc)}", file=sys.stderr)
        return 1
    # User errors (exit 2) and Ctrl-C (130): tptorch.cli.command.
    print(json_text(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
