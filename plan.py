"""Plan skill sequences with learned skills (and optionally execute them in PyBullet).

Examples::

    python plan.py --task configs/tasks/task2.yaml --object-pose 0.5,0.0,0.01
    python plan.py --task configs/tasks/task1.yaml --scenes scenes.json
    python plan.py --table1                       # the paper's Table 1, both methods
    python plan.py --heatmap                      # Fig. 3: relative-improvement maps, both tasks
    python plan.py --task configs/tasks/task2.yaml --object-pose 0.5,0.0,0.01 --execute

Prints one JSON line (``--scenes``: one line per scene). Errors: a one-line message on stderr
and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import NoReturn

import torch


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Plan (and execute) skill sequences with learned skills.")
    ap.add_argument("--task", help="task YAML (configs/tasks/*.yaml)")
    ap.add_argument("--object-pose", help="initial box pose 'x,y,z[,yaw]' (m, rad)")
    ap.add_argument("--scenes", help="JSON file: a list of box poses [x, y, z(, yaw)] (or {'object_pose': ...})")
    ap.add_argument("--scene", default="configs/scene.yaml", help="scene configuration (default: %(default)s)")
    ap.add_argument("--skills", default="outputs/skills", help="directory of trained skill files (default: %(default)s)")
    ap.add_argument("--method", default="search", choices=["search", "gradient", "nelder-mead"],
                    help="free-parameter optimiser: ours (batched direct search, default; or batched "
                         "multi-start gradient) or the paper's Nelder-Mead baseline")
    ap.add_argument("--no-search", action="store_true", help="only compare the task's fixed alternatives")
    ap.add_argument("--jsonl", action="store_true",
                    help="with --scenes: stream one JSON line per scene as soon as it is decided (scene index "
                         "first), in chunks of --chunk scenes, progress on stderr")
    ap.add_argument("--chunk", type=int, default=256, help="with --jsonl: scenes per batched call (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--table1", action="store_true", help="reproduce Table 1 for both tasks (both methods)")
    ap.add_argument("--heatmap", action="store_true", help="Fig. 3 relative-improvement maps for both tasks")
    ap.add_argument("--grid", type=int, default=50, help="heatmap cells per axis (default: %(default)s)")
    ap.add_argument("--out", default="outputs", help="where tables and figures go (default: %(default)s)")
    ap.add_argument("--execute", action="store_true", help="run the chosen sequence in PyBullet (headless)")
    ap.add_argument("--gui", action="store_true", help="with --execute: open the PyBullet window")
    ap.add_argument("--gif", help="with --execute: write a PNG strip / GIF of the run to this path")
    return ap


def _fail(msg: str) -> NoReturn:
    print(f"plan.py: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _scene_poses(args, config) -> torch.Tensor:
    from tptorch.experiments.scenes import parse_object_pose

    if args.scenes:
        p = Path(args.scenes)
        if not p.exists():
            raise ValueError(f"--scenes: file {p} does not exist")
        try:
            items = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"--scenes: {p} is not valid JSON ({exc})") from None
        if not isinstance(items, list) or not items:
            raise ValueError(f"--scenes: expected a non-empty JSON list of poses [x, y, z(, yaw)], got {type(items).__name__}")
        poses = []
        for i, it in enumerate(items):
            v = it.get("object_pose") if isinstance(it, dict) else it
            if not isinstance(v, (list, tuple)):
                raise ValueError(f"--scenes[{i}]: expected [x, y, z(, yaw)], got {it!r}")
            poses.append(parse_object_pose(",".join(str(x) for x in v), config))
        return torch.stack(poses)
    if not args.object_pose:
        raise ValueError("give --object-pose x,y,z[,yaw] or --scenes FILE (or --table1 / --heatmap)")
    return parse_object_pose(args.object_pose, config)[None]


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    torch.set_default_dtype(torch.float64)
    # Many small batched ops: one intra-op thread wins on 2 cores (set TPTORCH_NUM_THREADS to change).
    import os

    torch.set_num_threads(int(os.environ.get("TPTORCH_NUM_THREADS", "1")))
    try:
        from tptorch.experiments.scenes import load_config, planning_scene
        from tptorch.planning import load_task, plan_task
        from tptorch.skill import load_library as load_skills

        config = load_config(args.scene)
        if args.table1 or args.heatmap:
            from tptorch.experiments import paper

            skills = load_skills(args.skills)
            out = {}
            if args.table1:
                out["table1"] = paper.table1(skills, config, out_dir=args.out, seed=args.seed)
            if args.heatmap:
                out["heatmap"] = paper.heatmaps(skills, config, grid=args.grid, out_dir=args.out, seed=args.seed)
            print(json.dumps(out))
            return 0
        if not args.task:
            raise ValueError("--task: give a task file, e.g. --task configs/tasks/task2.yaml")
        task = load_task(args.task)
        poses = _scene_poses(args, config)
        skills = load_skills(args.skills)
        task.check_skills(list(skills))
        from tptorch.experiments.scenes import resting_projection

        if args.jsonl and args.scenes:
            from tptorch.planning.batch import plan_scenes

            for js in plan_scenes(task, skills, poses, lambda p: planning_scene(config, p), chunk=args.chunk,
                                  seed=args.seed, method=args.method, search=not args.no_search,
                                  project=resting_projection(config)):
                js["method"] = args.method
                print(json.dumps(js), flush=True)
            return 0
        from tptorch.gaussian import PRODUCT_STATS

        robot, objects = planning_scene(config, poses)
        not_converged = PRODUCT_STATS.not_converged
        t0 = time.perf_counter()

        decision = plan_task(task, skills, robot, objects, method=args.method, search=not args.no_search,
                             generator=torch.Generator().manual_seed(args.seed), project=resting_projection(config))
        elapsed = time.perf_counter() - t0
        not_converged = PRODUCT_STATS.not_converged - not_converged  # all scenes of the call together
        results = []
        for b in range(poses.shape[0]):
            js = decision.to_json(b)
            js["object_pose"] = [round(float(x), 5) for x in poses[b]]
            js["method"] = args.method
            js["time_s"] = elapsed / poses.shape[0] if args.scenes else elapsed
            js["products_not_converged"] = not_converged
            results.append(js)
        if args.execute:
            from tptorch.experiments.execute import execute_plan

            for b, js in enumerate(results):
                js.update(execute_plan(decision, b, skills, config, scene_path=args.scene, gui=args.gui,
                                       gif=args.gif, seed=args.seed))
        for js in results:
            print(json.dumps(js))
        return 0
    except (ValueError, FileNotFoundError) as exc:
        _fail(str(exc))


if __name__ == "__main__":
    raise SystemExit(main())
