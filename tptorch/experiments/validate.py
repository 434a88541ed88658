"""Validation sweep: does the confidence predict physical success? (beyond the paper)

For every initial box pose of a grid and both tasks, the planner evaluates the requested sequence
a and the transition alternative a' (free parameters optimised), makes its choice, and the
simulator executes a and a' (the choice is one of them and physics is deterministic, so its
outcome is the chosen one's). Reported: success rates of a, a' and the planner's choice per task
and per support (table/platform), the ROC AUC of confidence vs. success, a success-map figure and
a JSON file. Episodes run in parallel worker processes with a progress bar.

    python -m tptorch.experiments.validate --skills outputs/skills --grid 5x4 --workers 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

TASK_FILES = {"task1": "configs/tasks/task1.yaml", "task2": "configs/tasks/task2.yaml"}
#: Sweep area (m): the table in front of the robot and the platform.
SWEEP_X = (0.30, 0.60)
SWEEP_Y = (-0.15, 0.40)

_worker: dict = {}


def _init_worker(skills_dir: str, scene: Optional[str]) -> None:
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    from ..skill import load_library
    from .scenes import stdout_to_stderr

    with stdout_to_stderr():
        from ..sim import SimEnv

    _worker["skills"] = load_library(skills_dir)
    with stdout_to_stderr():
        _worker["env"] = SimEnv(scene)
    _worker["scene"] = scene


def _episode(job: dict) -> dict:
    from .execute import execute_sequence
    from .scenes import home_state

    env = _worker["env"]
    cfg = env.config
    try:
        env.reset(object_pose=np.asarray(job["object_pose"]), robot_state=home_state(cfg).numpy())
    except (ValueError, RuntimeError) as exc:
        return {**job, "success": False, "executed": [], "failed_skill": None, "error": f"reset: {exc}"}
    skills = [_worker["skills"][n] for n in job["sequence"]]
    free = [{k: np.asarray(v) for k, v in f.items()} for f in job["free"]]
    try:
        out = execute_sequence(env, skills, free)
    except (ValueError, RuntimeError) as exc:
        out = {"success": False, "executed": [], "failed_skill": job["sequence"][0], "error": str(exc), "outcomes": []}
    out["outcomes"] = [{k: o[k] for k in ("skill", "success", "reason")} for o in out.get("outcomes", [])]
    return {**job, **out}


def roc_auc(scores, labels) -> Optional[float]:
    """Area under the ROC curve of ``scores`` for binary ``labels`` (Mann–Whitney U), None if one class."""
    from scipy.stats import rankdata

    scores = np.asarray(scores, dtype=float)
    labels = np.asarray(labels, dtype=bool)
    n1, n0 = int(labels.sum()), int((~labels).sum())
    if n1 == 0 or n0 == 0:
        return None
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def grid_poses(config, nx: int, ny: int) -> tuple[torch.Tensor, list]:
    """Box poses (N, 7) on an ``nx × ny`` grid over the sweep area, and the grid points left out
    because the box would straddle the platform's rim (:func:`~.scenes.rests_on_one_surface`)."""
    from .scenes import box_pose, rests_on_one_surface

    xs = torch.linspace(*SWEEP_X, nx, dtype=torch.float64)
    ys = torch.linspace(*SWEEP_Y, ny, dtype=torch.float64)
    X, Y = (t.reshape(-1) for t in torch.meshgrid(xs, ys, indexing="ij"))
    ok = rests_on_one_surface(config, X, Y)
    skipped = [[round(float(a), 3), round(float(b), 3)] for a, b in zip(X[~ok], Y[~ok])]
    return box_pose(config, X[ok], Y[ok]), skipped


def run_sweep(skills_dir, *, scene="configs/scene.yaml", nx: int = 5, ny: int = 4, workers: int = 2,
              out_dir="outputs", seed: int = 0, progress: bool = True, backend: str = "pool",
              address: Optional[str] = None) -> dict:
    from ..planning import load_task, plan_task
    from .scenes import load_config, planning_scene, resting_projection

    torch.set_default_dtype(torch.float64)
    config = load_config(scene)
    from ..skill import load_library

    skills = load_library(skills_dir)
    poses, skipped = grid_poses(config, nx, ny)
    if skipped:
        print(f"validate: {len(skipped)} grid point(s) left out, the box would straddle the platform's rim: {skipped}",
              file=sys.stderr)
    support = ["platform" if float(p[2]) > 0.03 else "table" for p in poses]
    jobs, plans = [], {}
    t0 = time.perf_counter()
    for key, path in TASK_FILES.items():
        task = load_task(path)
        robot, objects = planning_scene(config, poses)
        d = plan_task(task, skills, robot, objects, search=False, generator=torch.Generator().manual_seed(seed),
                      project=resting_projection(config))
        plans[key] = d
        for b in range(poses.shape[0]):
            for ci, cand in enumerate(d.candidates[:2]):
                free = [{} for _ in cand.sequence]
                for s, slot in enumerate(cand.slots):
                    from ..planning.free_parameters import pose_from_vector

                    free[slot.step][slot.name] = pose_from_vector(cand.free_vectors[b, s]).tolist()
                jobs.append({"task": key, "pose_index": b, "candidate": ci, "sequence": list(cand.sequence),
                             "object_pose": poses[b].tolist(), "free": free,
                             "confidence": float(cand.confidence[b])})
    plan_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    from .backends import run_episodes

    results = run_episodes(jobs, str(skills_dir), scene, backend=backend, workers=workers, address=address,
                           progress=progress)
    exec_s = time.perf_counter() - t1
    results.sort(key=lambda r: (r["task"], r["pose_index"], r["candidate"]))
    summary = {"backend": backend, "poses": int(poses.shape[0]), "skipped_poses": skipped, "episodes": len(results), "planning_s": plan_s, "execution_s": exec_s,
               "episodes_per_minute": 60 * len(results) / max(exec_s, 1e-9)}
    by = {(r["task"], r["pose_index"], r["candidate"]): r for r in results}
    table = []
    for key, d in plans.items():
        rows = []
        for b in range(poses.shape[0]):
            chosen = int(d.chosen_index[b])
            ra, ralt = by[(key, b, 0)], by[(key, b, 1)]
            rows.append({"pose": [round(float(v), 3) for v in poses[b, :3]], "support": support[b],
                         "c_a": ra["confidence"], "c_alt": ralt["confidence"],
                         "ri": float(d.relative_improvement[b]), "chosen": "alternative" if chosen else "requested",
                         "success_a": ra["success"], "success_alt": ralt["success"],
                         "success_choice": (ralt if chosen else ra)["success"],
                         "failed_a": ra.get("failed_skill"), "failed_alt": ralt.get("failed_skill"),
                         "d": ralt["free"][1].get("d") if len(ralt["free"]) > 1 else None})
        table.extend({"task": key, **r} for r in rows)
        for kind in ("a", "alt", "choice"):
            summary[f"{key}_success_{kind}"] = float(np.mean([r[f"success_{kind}"] for r in rows]))
            for sup in ("table", "platform"):
                sel = [r[f"success_{kind}"] for r in rows if r["support"] == sup]
                if sel:
                    summary[f"{key}_{sup}_success_{kind}"] = float(np.mean(sel))
        summary[f"{key}_alternative_chosen"] = float(np.mean([r["chosen"] == "alternative" for r in rows]))
        conf = [r["c_a"] for r in rows] + [r["c_alt"] for r in rows]
        succ = [r["success_a"] for r in rows] + [r["success_alt"] for r in rows]
        summary[f"{key}_roc_auc"] = roc_auc(conf, succ)
    summary["roc_auc_all"] = roc_auc([r["confidence"] for r in results], [r["success"] for r in results])
    out_dir = Path(out_dir)
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    js = out_dir / "validation.json"
    js.write_text(json.dumps({"summary": summary, "rows": table, "episodes": results}, indent=1))
    png = out_dir / "figures" / "validation_success_map.png"
    _plot(table, config, png)
    summary["files"] = [str(js), str(png)]
    return summary


def _plot(table, config, path) -> None:
    import matplotlib

    from .scenes import platform_corners

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    tasks = sorted({r["task"] for r in table})
    fig, axes = plt.subplots(len(tasks), 3, figsize=(12, 4.2 * len(tasks)), constrained_layout=True, squeeze=False)
    corners = platform_corners(config)
    for i, key in enumerate(tasks):
        rows = [r for r in table if r["task"] == key]
        xy = np.array([r["pose"][:2] for r in rows])
        for j, (kind, title) in enumerate((("a", "requested a"), ("alt", "with transition a'"), ("choice", "planner's choice"))):
            ax = axes[i, j]
            ok = np.array([r[f"success_{kind}"] for r in rows])
            ax.add_patch(Polygon(corners, closed=True, fill=True, alpha=0.15, color="grey"))
            ax.scatter(xy[ok, 0], xy[ok, 1], c="tab:green", marker="o", s=70, label="success")
            ax.scatter(xy[~ok, 0], xy[~ok, 1], c="tab:red", marker="x", s=70, label="failure")
            if kind == "choice":
                for r in rows:
                    if r["chosen"] == "alternative":
                        ax.annotate("a'", r["pose"][:2], textcoords="offset points", xytext=(6, 4), fontsize=8)
            ax.set_title(f"{key}: {title} — {ok.mean():.0%} success", fontsize=10)
            ax.set_xlabel("box x (m)")
            ax.set_ylabel("box y (m)")
            ax.set_aspect("equal")
            ax.set_xlim(SWEEP_X[0] - 0.05, SWEEP_X[1] + 0.05)
            ax.set_ylim(SWEEP_Y[0] - 0.05, SWEEP_Y[1] + 0.05)
            if j == 0:
                ax.legend(loc="lower left", fontsize=8)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Execute a, a' and the planner's choice over a grid of box poses.")
    ap.add_argument("--skills", default="outputs/skills")
    ap.add_argument("--scene", default="configs/scene.yaml")
    ap.add_argument("--grid", default="5x4", help="poses per axis, NXxNY (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default="outputs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="pool", choices=["pool", "ray"],
                    help="where episodes run: local process pool (default) or Ray (pip install 'tptorch[ray]')")
    ap.add_argument("--address", help="with --backend ray: a Ray cluster's address (default: a local Ray)")
    args = ap.parse_args(argv)
    if args.address and args.backend != "ray":
        print("validate: error: --address: only used with --backend ray", file=sys.stderr)
        return 2
    try:
        nx, ny = (int(v) for v in args.grid.lower().split("x"))
        if nx < 1 or ny < 1:
            raise ValueError
    except ValueError:
        print(f"validate: error: --grid: expected NXxNY with positive integers, got {args.grid!r}", file=sys.stderr)
        return 2
    try:
        summary = run_sweep(args.skills, scene=args.scene, nx=nx, ny=ny, workers=args.workers, out_dir=args.out,
                            seed=args.seed, backend=args.backend, address=args.address)
    except (ValueError, FileNotFoundError) as exc:
        print(f"validate: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
