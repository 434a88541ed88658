"""Validation sweep: does the confidence predict physical success? (beyond the paper)

For every initial box pose of a grid and both tasks, the planner evaluates the requested sequence
a and the transition alternative a' (free parameters optimised), makes its choice, and the
simulator executes a and a' (the choice is one of them and physics is deterministic, so its
outcome is the chosen one's). Reported: success rates of a, a' and the planner's choice per task
and per support (table/platform), the ROC AUC of confidence vs. success, a success-map figure and
a JSON file. Episodes run in parallel worker processes with a progress bar.

    python -m tptorch.experiments.validate --skills outputs/skills --grid 5x4 --workers 2
    python -m tptorch.experiments.validate --poses random --n 100 --seed 1 --calibrate   # held-out sweep

``--poses random`` draws box poses uniformly over the table part of the sweep area and, for a
fixed share of them, the platform's top, with headings uniform over the demonstrated range of the
box's support (:func:`random_poses`).
``--calibrate`` fits the confidence → success-probability map on the sweep's episodes and stores
it with the library (``<skills>/calibration.json``, :mod:`tptorch.calibration`); without it, a
stored map is scored on the sweep (Brier score against the base-rate predictor) and drawn in a
reliability diagram. ``--compare-robust`` also executes a' at the largest-margin destination
(:func:`tptorch.planning.optimize.robust_refinement`) where it differs from the plain optimum.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ..cli import ArgumentParser, command
from ..validation import atomic_write, json_text, write_json
from ..planning.free_parameters import vector_from_pose

TASK_FILES = {"task1": "configs/tasks/task1.yaml", "task2": "configs/tasks/task2.yaml"}
#: Table part of the sweep area (m): in front of the robot, around the demonstrated table region.
#: Poses on a support (the platform post) are drawn on its top (:func:`random_poses`, :func:`grid_poses`).
SWEEP_X = (0.30, 0.60)
SWEEP_Y = (-0.15, 0.15)
#: Share of random poses drawn on the supports' tops. The platform is a post barely larger than
#: the box (docs/design.md, "Scene"), so an area-uniform draw over table and platform would
#: almost never land on it.
PLATFORM_SHARE = 0.3
#: Clearance (m) a top grasp's hand (body and open fingers) keeps from every object but the box's
#: support for a random table pose (:func:`hand_clear`).
HAND_CLEARANCE = 0.005

_worker: dict = {}


def _init_worker(skills_dir: str, scene: Optional[str]) -> None:
    import signal

    # Ctrl-C reaches the whole process group: the parent stops the pool (one line, exit 130);
    # workers ignoring it print no tracebacks of their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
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
        return {**job, "success": False, "executed": [], "failed_skill": None, "error": f"reset: {exc}",
                "collision": False, "max_peak_contact_force": 0.0, "peak_contact_force": []}
    skills = [_worker["skills"][n] for n in job["sequence"]]
    free = [{k: np.asarray(v) for k, v in f.items()} for f in job["free"]]
    try:
        out = execute_sequence(env, skills, free)
    except (ValueError, RuntimeError) as exc:
        out = {"success": False, "executed": [], "failed_skill": job["sequence"][0], "error": str(exc), "outcomes": [],
               "collision": False, "max_peak_contact_force": 0.0, "peak_contact_force": []}
    out["outcomes"] = [{k: o[k] for k in ("skill", "success", "reason", "peak_contact_force", "collision")}
                       for o in out.get("outcomes", [])]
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
    """Box poses (N, 7), heading 0: an ``nx × ny`` grid over the table part of the sweep area
    (:data:`SWEEP_X` × :data:`SWEEP_Y`) and the centre of every support's top (the platform), and
    the grid points left out because the box would straddle a support's rim
    (:func:`~.scenes.rests_on_one_surface`)."""
    from .scenes import box_pose, rests_on_one_surface, supports

    xs = torch.linspace(*SWEEP_X, nx, dtype=torch.float64)
    ys = torch.linspace(*SWEEP_Y, ny, dtype=torch.float64)
    X, Y = (t.reshape(-1) for t in torch.meshgrid(xs, ys, indexing="ij"))
    centres = torch.tensor([[cx, cy] for _n, cx, cy, *_ in supports(config)], dtype=torch.float64).reshape(-1, 2)
    X, Y = torch.cat([X, centres[:, 0]]), torch.cat([Y, centres[:, 1]])
    ok = rests_on_one_surface(config, X, Y)
    skipped = [[round(float(a), 3), round(float(b), 3)] for a, b in zip(X[~ok], Y[~ok])]
    return box_pose(config, X[ok], Y[ok]), skipped


def _rectangles_overlap(a, b) -> bool:
    """Whether two convex quadrilaterals (4, 2) overlap (separating-axis test on their edges)."""
    for poly in (a, b):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def hand_clear(config, x, y, yaw, clearance: float = HAND_CLEARANCE) -> torch.Tensor:
    """Whether a top grasp's hand over the box at (x, y, yaw) stays ``clearance`` clear of every
    static object other than the box's support, in plan view (elementwise → bool).

    The footprint is the hand's whole plan outline (:data:`~tptorch.sim.assets.HAND_HALF_WIDTH`
    either side of the box's centre line across its heading, where the fingers open, and
    :data:`~tptorch.sim.assets.HAND_HALF_THICKNESS` along it), which contains the open fingers'
    outline: the hand body is 20 cm wide and, with the fingers at a box on the table, hangs about
    5.5 cm above the table, below b1's walls (7.5 cm). Where the footprint overlaps another object
    (b1's walls, the platform post next to a table pose), the hand lands on that object; no
    skill's frames include it, so no confidence can see it."""
    from ..sim.assets import FINGER_WIDTH, FINGER_HALF_THICKNESS, HAND_HALF_THICKNESS, HAND_HALF_WIDTH
    from .scenes import footprints, support_height, supports

    x, y, yaw = (torch.as_tensor(v, dtype=torch.float64) for v in (x, y, yaw))
    x, y, yaw = torch.broadcast_tensors(x, y, yaw)
    across = max(HAND_HALF_WIDTH, float(config["gripper"]["max_opening"]) / 2 + FINGER_WIDTH) + clearance
    along = max(HAND_HALF_THICKNESS, FINGER_HALF_THICKNESS) + clearance
    others = footprints(config)
    tops = {name: top for name, _cx, _cy, top, *_ in supports(config)}
    under = support_height(config, x, y)
    out = torch.ones_like(x, dtype=torch.bool)
    local = np.array([[-along, -across], [along, -across], [along, across], [-along, across]])
    for i in range(x.numel()):
        c, s = math.cos(float(yaw.reshape(-1)[i])), math.sin(float(yaw.reshape(-1)[i]))
        hand = local @ np.array([[c, s], [-s, c]]) + np.array([float(x.reshape(-1)[i]), float(y.reshape(-1)[i])])
        for name, poly in others.items():
            if name in tops and abs(tops[name] - float(under.reshape(-1)[i])) < 1e-9:
                continue  # the support the box lies on
            if _rectangles_overlap(hand, poly):
                out.view(-1)[i] = False
                break
    return out


def random_poses(config, n: int, seed: int) -> torch.Tensor:
    """``n`` box poses (n, 7). Each pose lies on a support's top (the platform post) with
    probability :data:`PLATFORM_SHARE`, else on the table part of the sweep area
    (:data:`SWEEP_X` × :data:`SWEEP_Y`), with a heading uniform over the demonstrator's range for
    its support (``platform_region`` / ``table_region`` yaw) and then a position uniform over where
    the box at that heading rests on that one surface (rejection sampling,
    :func:`~.scenes.rests_on_one_surface`). A table
    pose is also kept only where a top grasp's hand stays clear of every other object
    (:func:`hand_clear`). Seeded and prefix-stable (the first k of n poses are the k poses)."""
    from .scenes import box_pose, rests_on_one_surface, support_footprints, support_height

    if n < 1:
        raise ValueError(f"--n: expected a positive number of poses, got {n}")
    g = torch.Generator().manual_seed(int(seed))
    demo = config["demonstrator"]
    tops = [np.asarray(fp) for fp in support_footprints(config).values()]
    boxes = {False: (SWEEP_X, SWEEP_Y)}
    if tops:  # the first support's bounding box
        boxes[True] = ((float(tops[0][:, 0].min()), float(tops[0][:, 0].max())),
                       (float(tops[0][:, 1].min()), float(tops[0][:, 1].max())))
    out = []
    while len(out) < n:
        on = bool(tops) and float(torch.rand(1, generator=g, dtype=torch.float64)) < PLATFORM_SHARE
        (x0, x1), (y0, y1) = boxes[on]
        lo, hi = demo["platform_region" if on else "table_region"]["yaw"]
        # the heading first (uniform over the range), then a position where the box fits with it
        yaw = torch.full((64,), float(lo) + float(torch.rand(1, generator=g, dtype=torch.float64)) * (float(hi) - float(lo)),
                         dtype=torch.float64)
        for _ in range(1000):
            u = torch.rand(64, 2, generator=g, dtype=torch.float64)
            x, y = x0 + u[:, 0] * (x1 - x0), y0 + u[:, 1] * (y1 - y0)
            ok = rests_on_one_surface(config, x, y, yaw) & ((support_height(config, x, y) > 0) == on)
            pick = next((k for k in torch.nonzero(ok).reshape(-1).tolist()
                         if on or bool(hand_clear(config, x[k], y[k], yaw[k]))), None)
            if pick is not None:
                out.append((float(x[pick]), float(y[pick]), float(yaw[pick])))
                break
        else:
            raise ValueError(f"random poses: no pose found {'on a support' if on else 'on the table'} "
                             "where the box rests on one surface; check the scene's supports and the sweep area")
    t = torch.tensor(out, dtype=torch.float64)
    return box_pose(config, t[:, 0], t[:, 1], t[:, 2])


def _jobs(key, d, poses, candidates, first_index=0):
    from ..planning.free_parameters import pose_from_vector

    jobs = []
    for b in range(poses.shape[0]):
        for ci, cand in enumerate(candidates, start=first_index):
            free = [{} for _ in cand.sequence]
            for s, slot in enumerate(cand.slots):
                free[slot.step][slot.name] = pose_from_vector(cand.free_vectors[b, s]).tolist()
            jobs.append({"task": key, "pose_index": b, "candidate": ci, "sequence": list(cand.sequence),
                         "object_pose": poses[b].tolist(), "free": free,
                         "confidence": float(cand.confidence[b])})
    return jobs


def run_sweep(skills_dir, *, scene="configs/scene.yaml", nx: int = 5, ny: int = 4, workers: int = 2,
              out_dir="outputs", seed: int = 0, progress: bool = True, poses: str = "grid", n: int = 100,
              calibrate: bool = False, compare_robust: bool = False, backend: str = "pool",
              address: Optional[str] = None) -> dict:
    from ..planning import load_task, plan_task
    from ..planning.decision import MARGIN_TOLERANCE
    from .scenes import load_config, planning_scene, resting_projection

    torch.set_default_dtype(torch.float64)
    config = load_config(scene)
    from ..skill import load_library

    skills = load_library(skills_dir)
    if poses == "random":
        mode, poses, skipped = "random", random_poses(config, n, seed), []
    elif poses == "grid":
        mode, (poses, skipped) = "grid", grid_poses(config, nx, ny)
    else:
        raise ValueError(f"--poses: expected 'grid' or 'random', got {poses!r}")
    if skipped:
        print(f"validate: {len(skipped)} grid point(s) left out, the box would straddle the platform's rim: {skipped}",
              file=sys.stderr)
    support = ["platform" if float(p[2]) > 0.03 else "table" for p in poses]
    jobs, plans, margin = [], {}, {}
    t0 = time.perf_counter()
    for key, path in TASK_FILES.items():
        task = load_task(path)
        robot, objects = planning_scene(config, poses)
        d = plan_task(task, skills, robot, objects, search=False, generator=torch.Generator().manual_seed(seed),
                      project=resting_projection(config))
        plans[key] = d
        jobs += _jobs(key, d, poses, d.candidates[:2])
        if compare_robust:  # a' at the largest-margin destination, executed only where it differs
            p = plan_task(task, skills, robot, objects, search=False, generator=torch.Generator().manual_seed(seed),
                          project=resting_projection(config), robust_tolerance=MARGIN_TOLERANCE)
            margin[key] = p
            jobs += [j for j in _jobs(key, p, poses, p.candidates[1:2], first_index=2)
                     if _moved(j["free"], _job(jobs, key, j["pose_index"], 1)["free"])]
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
    from ..planning import DecisionRule

    table = []
    for key, d in plans.items():
        rows = []
        paper = DecisionRule(d.rule.c_min, d.rule.alpha, mode="paper")
        for b in range(poses.shape[0]):
            chosen = int(d.chosen_index[b])
            ra, ralt = by[(key, b, 0)], by[(key, b, 1)]
            paper_alt = bool(paper.prefer_alternative(torch.tensor(ralt["confidence"]), torch.tensor(ra["confidence"])))
            rows.append({"pose": [round(float(v), 3) for v in poses[b, :3]], "support": support[b],
                         "yaw": round(float(vector_from_pose(poses[b])[3]), 3),
                         "c_a": ra["confidence"], "c_alt": ralt["confidence"],
                         "ri": float(d.relative_improvement[b]), "chosen": "alternative" if chosen else "requested",
                         "success_a": ra["success"], "success_alt": ralt["success"],
                         "success_choice": (ralt if chosen else ra)["success"],
                         "success_choice_paper": (ralt if paper_alt else ra)["success"],
                         "failed_a": ra.get("failed_skill"), "failed_alt": ralt.get("failed_skill"),
                         "collision_a": ra["collision"], "collision_alt": ralt["collision"],
                         "collision_choice": (ralt if chosen else ra)["collision"],
                         "peak_force_a": ra["max_peak_contact_force"], "peak_force_alt": ralt["max_peak_contact_force"],
                         "d": ralt["free"][1].get("d") if len(ralt["free"]) > 1 else None})
            if key in margin:
                rows[-1]["success_alt_margin"] = by.get((key, b, 2), ralt)["success"]
        table.extend({"task": key, **r} for r in rows)
        kinds = ("a", "alt", "choice", "choice_paper") + (("alt_margin",) if key in margin else ())
        for kind in kinds:
            summary[f"{key}_success_{kind}"] = float(np.mean([r[f"success_{kind}"] for r in rows]))
            for sup in ("table", "platform"):
                sel = [r[f"success_{kind}"] for r in rows if r["support"] == sup]
                if sel:
                    summary[f"{key}_{sup}_success_{kind}"] = float(np.mean(sel))
        summary[f"{key}_alternative_chosen"] = float(np.mean([r["chosen"] == "alternative" for r in rows]))
        conf = [r["c_a"] for r in rows] + [r["c_alt"] for r in rows]
        succ = [r["success_a"] for r in rows] + [r["success_alt"] for r in rows]
        summary[f"{key}_roc_auc"] = roc_auc(conf, succ)
    fixed = [r for r in results if r["candidate"] < 2]  # a and a' (not the largest-margin comparison)
    summary["roc_auc_all"] = roc_auc([r["confidence"] for r in fixed], [r["success"] for r in fixed])
    summary["poses_mode"], summary["seed"] = mode, seed
    summary["safety"] = safety_summary(results)
    out_dir = Path(out_dir)
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    summary["calibration"] = _calibration(fixed, skills_dir, calibrate, out_dir, mode, seed)
    js = out_dir / "validation.json"
    write_json(js, {"summary": summary, "rows": table, "episodes": results}, indent=1)
    png = out_dir / "figures" / "validation_success_map.png"
    atomic_write(png, lambda tmp: _plot(table, config, tmp))
    summary["files"] = [str(js), str(png)]
    return summary


def _job(jobs, key, b, candidate):
    return next(j for j in jobs if j["task"] == key and j["pose_index"] == b and j["candidate"] == candidate)


def _moved(free_a, free_b, position_tol=0.002, yaw_tol=0.02) -> bool:
    """Whether two jobs' free parameters differ by more than 2 mm or 0.02 rad in any slot."""
    for fa, fb in zip(free_a, free_b):
        for k in fa:
            va, vb = vector_from_pose(torch.tensor(fa[k])), vector_from_pose(torch.tensor(fb[k]))
            dyaw = float(torch.remainder(va[3] - vb[3] + np.pi, 2 * np.pi) - np.pi)
            if float((va[:3] - vb[:3]).norm()) > position_tol or abs(dyaw) > yaw_tol:
                return True
    return False


def _calibration(episodes, skills_dir, calibrate, out_dir, mode, seed) -> Optional[dict]:
    """Fit (``calibrate``) or score the library's confidence → success map on ``episodes``;
    reliability diagram in ``<out>/figures/reliability.png``."""
    from .. import calibration as cal

    conf = np.array([r["confidence"] for r in episodes], dtype=float)
    succ = np.array([bool(r["success"]) for r in episodes])
    finite = np.isfinite(conf)
    if calibrate:
        fitted = cal.SuccessCalibration.fit(conf[finite], succ[finite],
                                            source={"poses": mode, "seed": seed, "episodes": int(finite.sum())})
        path = cal.save(fitted, skills_dir)
        out = {"fitted": str(path), "in_sample": True}
    else:
        fitted = cal.load_calibration(skills_dir)
        if fitted is None:
            return None
        out = {"fitted": None, "in_sample": False, "source": fitted.source}
    ev = cal.evaluate(fitted, conf, succ)
    png = out_dir / "figures" / "reliability.png"
    cal.plot_reliability(fitted, conf, succ, png, title=("in-sample" if calibrate else "held-out") + f" ({mode}, seed {seed}):")
    return {**out, **ev, "figure": str(png)}


def safety_summary(results) -> dict:
    """Peak contact forces of every executed skill of the episodes (N), the episodes that failed
    by pressing above the limit, and the skill outcomes that would have counted as successes
    without the limit."""
    outcomes = [o for r in results for o in r.get("outcomes", [])]
    peaks = np.array([float(o["peak_contact_force"]) for o in outcomes] or [0.0])
    per_skill = {}
    for o in outcomes:
        per_skill.setdefault(o["skill"], []).append(float(o["peak_contact_force"]))
    q = [0.5, 0.9, 0.95, 1.0]
    return {
        "skill_outcomes": len(outcomes),
        "collisions": int(sum(o["collision"] for o in outcomes)),
        "episodes_failed_by_collision": int(sum(bool(r.get("collision")) for r in results)),
        "peak_force_quantiles_N": dict(zip(("median", "p90", "p95", "max"), np.quantile(peaks, q).round(2).tolist())),
        "peak_force_above_5N": int((peaks > 5.0).sum()),
        "peak_force_max_per_skill_N": {k: round(max(v), 2) for k, v in sorted(per_skill.items())},
    }


def _plot(table, config, path) -> None:
    import matplotlib

    from .scenes import support_footprints

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    tasks = sorted({r["task"] for r in table})
    fig, axes = plt.subplots(len(tasks), 3, figsize=(12, 4.2 * len(tasks)), constrained_layout=True, squeeze=False)
    supports = list(support_footprints(config).values())
    for i, key in enumerate(tasks):
        rows = [r for r in table if r["task"] == key]
        xy = np.array([r["pose"][:2] for r in rows])
        for j, (kind, title) in enumerate((("a", "requested a"), ("alt", "with transition a'"), ("choice", "planner's choice"))):
            ax = axes[i, j]
            ok = np.array([r[f"success_{kind}"] for r in rows])
            hit = np.array([bool(r.get(f"collision_{kind}")) for r in rows]) & ~ok
            for corners in supports:
                ax.add_patch(Polygon(corners, closed=True, fill=True, alpha=0.15, color="grey"))
            ax.scatter(xy[ok, 0], xy[ok, 1], c="tab:green", marker="o", s=70, label="success")
            ax.scatter(xy[~ok & ~hit, 0], xy[~ok & ~hit, 1], c="tab:red", marker="x", s=70, label="failure")
            ax.scatter(xy[hit, 0], xy[hit, 1], c="tab:orange", marker="^", s=70, label="collision (> force limit)")
            if kind == "choice":
                for r in rows:
                    if r["chosen"] == "alternative":
                        ax.annotate("a'", r["pose"][:2], textcoords="offset points", xytext=(6, 4), fontsize=8)
            ax.set_title(f"{key}: {title} — {ok.mean():.0%} success", fontsize=10)
            ax.set_xlabel("box x (m)")
            ax.set_ylabel("box y (m)")
            ax.set_aspect("equal")
            ax.set_xlim(min(SWEEP_X[0], xy[:, 0].min()) - 0.05, max(SWEEP_X[1], xy[:, 0].max()) + 0.05)
            ax.set_ylim(min(SWEEP_Y[0], xy[:, 1].min()) - 0.05, max(SWEEP_Y[1], xy[:, 1].max()) + 0.05)
    # One legend for all panels, below them (inside a panel it hides the poses near its rim).
    from matplotlib.lines import Line2D

    marks = [("o", "tab:green", "success"), ("x", "tab:red", "failure"), ("^", "tab:orange", "collision (> force limit)")]
    handles = [Line2D([], [], linestyle="", marker=m, color=c, markersize=8, label=t) for m, c, t in marks]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)


@command("python -m tptorch.experiments.validate")
def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m tptorch.experiments.validate",
                        description="Execute a, a' and the planner's choice over a grid of box poses.")
    ap.add_argument("--skills", default="outputs/skills")
    ap.add_argument("--scene", default="configs/scene.yaml")
    ap.add_argument("--grid", default="5x4", help="poses per axis, NXxNY (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default="outputs")
    ap.add_argument("--seed", type=int, default=0, help="planner seed, and with --poses random the poses' seed")
    ap.add_argument("--poses", default="grid", choices=["grid", "random"],
                    help="box poses: the --grid, or --n random ones (seed --seed) over table and platform")
    ap.add_argument("--n", type=int, default=100, help="number of random poses (default: %(default)s)")
    ap.add_argument("--calibrate", action="store_true",
                    help="fit the confidence -> success-probability map on this sweep and store it in --skills")
    ap.add_argument("--compare-robust", action="store_true",
                    help="also execute a' at the largest-margin destination where it differs from the optimum")
    ap.add_argument("--backend", default="pool", choices=["pool", "ray"],
                    help="where episodes run: local process pool (default) or Ray (pip install 'tptorch[ray]')")
    ap.add_argument("--address", help="with --backend ray: a Ray cluster's address (default: a local Ray)")
    args = ap.parse_args(argv)
    if args.address and args.backend != "ray":
        raise ValueError("--address: only used with --backend ray")
    try:
        nx, ny = (int(v) for v in args.grid.lower().split("x"))
        if nx < 1 or ny < 1:
            raise ValueError
    except ValueError:
        raise ValueError(f"--grid: expected NXxNY with positive integers, got {args.grid!r}") from None
    if args.workers < 1:
        raise ValueError(f"--workers: expected a positive number of processes, got {args.workers}")
    # User errors (exit 2) and Ctrl-C (130) end in one line: tptorch.cli.command.
    summary = run_sweep(args.skills, scene=args.scene, nx=nx, ny=ny, workers=args.workers, out_dir=args.out,
                        seed=args.seed, poses=args.poses, n=args.n, calibrate=args.calibrate,
                        compare_robust=args.compare_robust, backend=args.backend,
                        address=args.address)
    print(json_text(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
