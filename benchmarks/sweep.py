"""Validation-sweep throughput: simulation episodes per second on the local process pool and on
Ray (local, started in-process), the same jobs on both, measured in the same run.

Plans a ``--grid`` of box poses for both tasks once, then executes a and a' of every pose on each
backend (:func:`tptorch.experiments.backends.run_episodes`) and checks that the outcomes agree.
Prints one JSON line. Usage: ``python benchmarks/sweep.py --skills outputs/skills [--grid 2x2]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skills", default="outputs/skills")
    ap.add_argument("--scene", default="configs/scene.yaml")
    ap.add_argument("--grid", default="2x2")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    from tptorch.experiments import validate
    from tptorch.experiments.backends import run_episodes
    from tptorch.experiments.scenes import load_config, planning_scene, resting_projection
    from tptorch.planning import load_task, plan_task
    from tptorch.planning.free_parameters import pose_from_vector
    from tptorch.skill import load_library

    nx, ny = (int(v) for v in args.grid.lower().split("x"))
    config = load_config(args.scene)
    skills = load_library(args.skills)
    poses, _ = validate.grid_poses(config, nx, ny)
    jobs = []
    for key, path in validate.TASK_FILES.items():
        robot, objects = planning_scene(config, poses)
        d = plan_task(load_task(path), skills, robot, objects, search=False, project=resting_projection(config))
        for b in range(poses.shape[0]):
            for ci, cand in enumerate(d.candidates[:2]):
                free = [{} for _ in cand.sequence]
                for s, slot in enumerate(cand.slots):
                    free[slot.step][slot.name] = pose_from_vector(cand.free_vectors[b, s]).tolist()
                jobs.append({"task": key, "pose_index": b, "candidate": ci, "sequence": list(cand.sequence),
                             "object_pose": poses[b].tolist(), "free": free})
    result = {"episodes": len(jobs), "workers": args.workers}
    outcomes = {}
    for backend in ("pool", "ray"):
        t = time.perf_counter()
        try:
            res = run_episodes(jobs, args.skills, args.scene, backend=backend, workers=args.workers, progress=False)
        except ValueError as exc:  # ray not installed
            result[f"{backend}_error"] = str(exc)
            continue
        s = time.perf_counter() - t
        result[f"{backend}_s"] = round(s, 2)
        result[f"{backend}_episodes_per_s"] = round(len(jobs) / s, 4)
        outcomes[backend] = [(r["success"], r.get("failed_skill")) for r in res]
    if len(outcomes) == 2:
        result["same_outcomes"] = outcomes["pool"] == outcomes["ray"]
    print(json.dumps(result))


if __name__ == "__main__":
    main()
