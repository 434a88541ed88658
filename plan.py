"""Plan skill sequences with learned skills (and optionally execute them in PyBullet).

Examples::

    python plan.py --task configs/tasks/task2.yaml --object-pose 0.5,0.0,0.01
    python plan.py --task configs/tasks/task1.yaml --scenes scenes.json
    python plan.py --table1                       # the paper's Table 1, both methods
    python plan.py --heatmap                      # Fig. 3: relative-improvement maps, both tasks
    python plan.py --task configs/tasks/task2.yaml --object-pose 0.5,0.0,0.01 --execute
    python plan.py --scene my_scene.yaml --task my_task.yaml --skills my_skills --pose cup=0.45,0.1,0.04

Prints one JSON line (``--scenes``: one line per scene). Errors: a one-line message on stderr
and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import NoReturn

import torch

from tptorch.cli import ArgumentParser, command, num_threads
from tptorch.validation import json_text


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="plan.py", description="Plan (and execute) skill sequences with learned skills.")
    ap.add_argument("--task", help="task YAML (configs/tasks/*.yaml)")
    ap.add_argument("--object-pose", help="initial pose 'x,y,z[,yaw]' (m, rad) of the scene's single movable object")
    ap.add_argument("--pose", action="append", default=[], metavar="NAME=x,y,z[,yaw]",
                    help="initial pose of object NAME (repeatable; overrides the scene file's pose)")
    ap.add_argument("--robot", metavar="x,y,z,qw,qx,qy,qz,gripper",
                    help="initial robot state: TCP position (m), hand quaternion w-x-y-z, gripper opening (m); "
                         "default robot.start of the scene")
    ap.add_argument("--scenes", help="JSON file: a list of scenes, each [x, y, z(, yaw)] of the single movable object "
                                     "or {'object_pose': [...], 'poses': {NAME: [x, y, z(, yaw)]}, 'robot': [8 numbers]}")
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
    ap.add_argument("--gif", help="with --execute: write an animated GIF of the run to this path (.gif; "
                                  "plus the final frame as .png beside it)")
    return ap


def _fail(msg: str) -> NoReturn:
    print(f"plan.py: error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def _scenes(args, config):
    """(robot (B, 8), objects {name: (B, 7)}) from --scenes, or from --object-pose / --pose / --robot."""
    from tptorch.experiments.scenes import load_scenes, scene_from_arguments

    if args.scenes:
        if args.object_pose or args.pose or args.robot:
            raise ValueError("--scenes: give the poses in the file, not also --object-pose / --pose / --robot")
        return load_scenes(args.scenes, config)
    if not (args.object_pose or args.pose or args.robot):
        raise ValueError("give --object-pose x,y,z[,yaw], --pose NAME=x,y,z[,yaw] or --scenes FILE (or --table1 / --heatmap)")
    return scene_from_arguments(config, object_pose=args.object_pose, poses=args.pose, robot=args.robot)


@command("plan.py")
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    torch.set_default_dtype(torch.float64)
    # Many small batched ops: one intra-op thread wins on 2 cores (set TPTORCH_NUM_THREADS to change).
    torch.set_num_threads(num_threads())
    try:
        from tptorch.experiments.scenes import check_scene, load_config, main_object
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
            print(json_text(out))
            return 0
        if not args.task:
            raise ValueError("--task: give a task file, e.g. --task configs/tasks/task2.yaml")
        task = load_task(args.task)
        if args.jsonl and not args.scenes:
            raise ValueError("--jsonl: streams a batch of scenes; give --scenes FILE")
        robot, objects = _scenes(args, config)
        check_scene(config, objects)
        skills = load_skills(args.skills)
        task.check_skills(list(skills))
        from tptorch.calibration import load_calibration
        from tptorch.experiments.scenes import resting_projection
        from tptorch.gaussian import PRODUCT_STATS

        calibration = load_calibration(args.skills)
        try:
            label = main_object(config)  # the object each result repeats as object_pose
        except ValueError:
            label = None
        if args.jsonl and args.scenes:
            from tptorch.planning.batch import plan_scenes

            for js in plan_scenes(task, skills, robot, objects, chunk=args.chunk, label=label, seed=args.seed,
                                  method=args.method, search=not args.no_search,
                                  project=resting_projection(config), calibration=calibration):
                js["method"] = args.method
                print(json_text(js), flush=True)
            return 0
        not_converged = PRODUCT_STATS.not_converged
        t0 = time.perf_counter()

        decision = plan_task(task, skills, robot, objects, method=args.method, search=not args.no_search,
                             generator=torch.Generator().manual_seed(args.seed), project=resting_projection(config),
                             calibration=calibration)
        elapsed = time.perf_counter() - t0
        not_converged = PRODUCT_STATS.not_converged - not_converged  # all scenes of the call together
        results = []
        B = robot.shape[0]
        for b in range(B):
            js = decision.to_json(b)
            if label is not None:
                js["object_pose"] = [round(float(x), 5) for x in objects[label][b]]
            js["method"] = args.method
            js["time_s"] = elapsed / B if args.scenes else elapsed
            js["products_not_converged"] = not_converged
            results.append(js)
        if args.execute:
            from tptorch.experiments.execute import execute_plan

            for b, js in enumerate(results):
                js.update(execute_plan(decision, b, skills, config, scene_path=args.scene, gui=args.gui,
                                       gif=args.gif, seed=args.seed))
        for js in results:
            print(json_text(js))
        return 0
    except (ValueError, FileNotFoundError) as exc:
        _fail(str(exc))


if __name__ == "__main__":
    raise SystemExit(main())
