"""Free-parameter optimisation: ours (batched direct search) against the paper's Nelder–Mead.

Trains the five skills from ``assets/demos`` (or loads ``--skills``), draws box poses on the table
and the platform (the validation sweep's held-out poses,
:func:`tptorch.experiments.validate.random_poses`: boxes that rest on one surface, clear of the
other objects), and optimises translate's destination d of both tasks' alternatives a'_1, a'_2:

- ours: every scene of a task in one batched call (:func:`optimize_free_parameters`,
  ``method="search"``), time divided by the number of scenes;
- baseline: scipy Nelder–Mead one scene at a time (coordinates in order of demonstrated
  variance, converged products), on the first ``--baseline-scenes`` scenes of each task;

and reports the mean optimum of both on the *same* scenes. Then times the Fig. 3 heatmaps for
both tasks on a ``--grid``² mesh.

Batch queries (task 2, the validation sweep's held-out box poses on the table and the platform,
which plan.py accepts as physically possible):

- ``scenes_10k_s``, ``peak_rss_mb``: ``plan.py --scenes FILE --jsonl`` on ``--stream-scenes``
  scenes (default 10,000) in a subprocess: wall time, the subprocess's peak resident memory, and
  ``stream_first_line_s`` (time to the first JSON line: results stream). With fewer scenes,
  ``scenes_10k_s`` is extrapolated from the per-scene time and says so
  (``scenes_10k_s_extrapolated``).
- ``confidence_only_scenes_per_s``: confidences of the requested sequence and the fixed
  alternatives at the rough estimate (:func:`tptorch.planning.batch.fixed_confidences`) on
  ``--confidence-scenes`` scenes; baseline ``confidence_only_baseline_scenes_per_s``: the same
  confidences scene by scene (:func:`tptorch.planning.evaluate_sequence` on one scene per call) on
  the first ``--confidence-baseline-scenes`` of them, with ``confidence_only_speedup`` and the
  largest difference between both (``confidence_only_max_abs_diff``);
  ``confidence_only_scenes_per_cpu_s``: the same per second of process CPU time (steadier on a
  shared machine).

``--scenes 0`` skips the optimiser comparison, ``--grid 0`` the heatmaps.

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch


def _skills(path):
    from tptorch import data
    from tptorch.skill import Skill, SkillSpec, load_library

    if path:
        return load_library(path)
    names = ("grasp_top", "grasp_side", "translate", "insert", "drop")
    return {n: Skill.fit(SkillSpec.from_config(f"configs/skills/{n}.yaml"), data.load(f"assets/demos/{n}.npz"))[0]
            for n in names}


def _stream(args, config, skills) -> dict:
    """plan.py --scenes FILE --jsonl in a subprocess: wall time, first line, peak RSS. The scenes:
    the validation sweep's held-out box poses, which plan.py accepts as physically possible
    (uniform draws over the sweep area put some boxes inside b2)."""
    from tptorch.experiments.validate import random_poses

    n = args.stream_scenes
    poses = random_poses(config, n, args.seed + 2)
    with tempfile.TemporaryDirectory() as tmp:
        skills_dir = args.skills
        if not skills_dir:
            skills_dir = os.path.join(tmp, "skills")
            os.makedirs(skills_dir)
            for name, skill in skills.items():
                skill.save(Path(skills_dir) / f"{name}.skill")
        scenes = Path(tmp) / "scenes.json"
        scenes.write_text(json.dumps([[round(float(v), 5) for v in (p[0], p[1], p[2])] for p in poses]))
        cmd = [sys.executable, "plan.py", "--task", "configs/tasks/task2.yaml", "--scenes", str(scenes), "--jsonl",
               "--skills", skills_dir, "--seed", str(args.seed)]
        root = Path(__file__).resolve().parents[1]
        t = time.perf_counter()
        with open(Path(tmp) / "stderr.txt", "w+") as err:  # plan.py's progress bar; on failure, its error
            proc = subprocess.Popen(cmd, cwd=root, stdout=subprocess.PIPE, stderr=err, text=True,
                                    env=dict(os.environ, PYTHONPATH=str(root)))
            first, lines, not_converged = None, 0, 0
            chunks = set()
            for line in proc.stdout:
                if first is None:
                    first = time.perf_counter() - t
                js = json.loads(line)
                lines += 1
                if js["chunk"] not in chunks:  # the count is per chunk
                    chunks.add(js["chunk"])
                    not_converged += js["products_not_converged"]
            if proc.wait() != 0:
                err.seek(0)
                tail = "".join(err.readlines()[-20:])
                raise SystemExit(f"benchmark: {' '.join(cmd)} failed with status {proc.returncode}:\n{tail}")
        total = time.perf_counter() - t
    out = {"stream_scenes": n, "stream_lines": lines, "stream_s": round(total, 2),
           "stream_s_per_scene": round(total / n, 4), "stream_first_line_s": round(first, 2),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1),
           "stream_products_not_converged": not_converged}
    out["scenes_10k_s"] = round(total * 10_000 / n, 1)
    out["scenes_10k_s_extrapolated"] = n != 10_000
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skills", help="directory of trained skills (default: train from assets/demos)")
    ap.add_argument("--scenes", type=int, default=40, help="scenes per task for ours")
    ap.add_argument("--baseline-scenes", type=int, default=4, help="scenes per task for Nelder-Mead")
    ap.add_argument("--grid", type=int, default=50, help="heatmap cells per axis (0: skip)")
    ap.add_argument("--stream-scenes", type=int, default=10_000, help="scenes for plan.py --jsonl (0: skip)")
    ap.add_argument("--confidence-scenes", type=int, default=10_000, help="scenes for confidence only (0: skip)")
    ap.add_argument("--confidence-baseline-scenes", type=int, default=200,
                    help="scenes for the scene-by-scene confidence baseline")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    from tptorch.experiments import paper
    from tptorch.experiments.scenes import load_config

    config = load_config("configs/scene.yaml")
    skills = _skills(args.skills)
    result = {"scenes_per_task": args.scenes, "baseline_scenes_per_task": args.baseline_scenes, "torch_threads": 1}
    if args.scenes:
        result.update(_optimisers(args, config, skills))
    if args.confidence_scenes:
        result.update(_confidence_only(args, config, skills))
    if args.stream_scenes:
        result.update(_stream(args, config, skills))
    if args.grid:
        hm = paper.heatmaps(skills, config, grid=args.grid, out_dir="outputs/benchmark", seed=args.seed)
        result["heatmap_grid"] = args.grid
        result["heatmap_s"] = hm["total_s"]
    print(json.dumps(result))


def _confidence_only(args, config, skills) -> dict:
    """fixed_confidences on --confidence-scenes scenes against the scene-by-scene evaluation."""
    from tptorch.experiments import paper
    from tptorch.experiments.scenes import planning_scene
    from tptorch.experiments.validate import random_poses
    from tptorch.planning import evaluate_sequence, load_task
    from tptorch.planning.batch import fixed_confidences
    from tptorch.planning.decision import _slots, rough_estimate
    from tptorch.planning.free_parameters import pose_from_vector

    task = load_task(paper.TASK_FILES["task2"])
    cposes = random_poses(config, args.confidence_scenes, args.seed + 1)
    robot, objects = planning_scene(config, cposes)
    fixed_confidences(task, skills, robot[:64], {k: v[:64] for k, v in objects.items()})  # warm-up
    t, c = time.perf_counter(), time.process_time()
    sequences, ours = fixed_confidences(task, skills, robot, objects)
    ours_s, ours_cpu_s = time.perf_counter() - t, time.process_time() - c
    m = min(args.confidence_baseline_scenes, args.confidence_scenes)
    base = torch.empty(m, len(sequences))
    t = time.perf_counter()
    with torch.no_grad():
        for b in range(m):  # one scene per call, every sequence in full (as a single query does)
            r, o = robot[b : b + 1], {k: v[b : b + 1] for k, v in objects.items()}
            for k, seq in enumerate(sequences):
                sks = [skills[n] for n in seq]
                slots = _slots(sks)
                free = None
                if slots:
                    poses = pose_from_vector(rough_estimate(sks, slots, r, o)[0])
                    free = [{} for _ in sks]
                    for s, slot in enumerate(slots):
                        free[slot.step][slot.name] = poses[:, s]
                base[b, k] = evaluate_sequence(sks, r, o, free).confidence[0]
    base_s = time.perf_counter() - t
    rate, base_rate = args.confidence_scenes / ours_s, m / base_s
    return {"confidence_only_scenes": args.confidence_scenes, "confidence_only_scenes_per_s": round(rate),
            # per second of this process's CPU time: steadier than the wall clock on a shared machine
            "confidence_only_scenes_per_cpu_s": round(args.confidence_scenes / ours_cpu_s),
            "confidence_only_baseline_scenes": m, "confidence_only_baseline_scenes_per_s": round(base_rate, 1),
            "confidence_only_speedup": round(rate / base_rate, 1),
            "confidence_only_max_abs_diff": float((ours[:m] - base).abs().max())}


def _optimisers(args, config, skills) -> dict:
    """Ours (batched search) against scipy Nelder-Mead on the same scenes, both tasks."""
    from tptorch.experiments import paper
    from tptorch.experiments.scenes import planning_scene, resting_projection
    from tptorch.experiments.validate import random_poses
    from tptorch.planning import load_task
    from tptorch.planning.decision import _slots, rough_estimate
    from tptorch.planning.optimize import optimize_free_parameters

    n = args.scenes
    poses = random_poses(config, n, args.seed)  # physically possible scenes, as the other parts use
    project = resting_projection(config)
    result = {}
    ours_t = base_t = 0.0
    ours_c, base_c, ours_c_same = [], [], []
    for key, path in paper.TASK_FILES.items():
        task = load_task(path)
        seq = [skills[s] for s in task.alternatives[0]]
        slots = _slots(seq)
        robot, objects = planning_scene(config, poses)
        init, scale = rough_estimate(seq, slots, robot, objects)
        t = time.perf_counter()
        ours = optimize_free_parameters(seq, robot, objects, slots, init, method="search", scale=scale,
                                        project=project, generator=torch.Generator().manual_seed(args.seed))
        ours_t += time.perf_counter() - t
        ours_c.append(ours.confidence)
        m = args.baseline_scenes
        r, o = robot[:m], {k: v[:m] for k, v in objects.items()}
        t = time.perf_counter()
        base = optimize_free_parameters(seq, r, o, slots, init[:m], method="nelder-mead", scale=scale, project=project)
        base_t += time.perf_counter() - t
        base_c.append(base.confidence)
        ours_c_same.append(ours.confidence[:m])
        result[f"{key}_ours_confidence_mean"] = float(ours.confidence[:m].mean())
        result[f"{key}_baseline_confidence_mean"] = float(base.confidence.mean())
    tasks = len(paper.TASK_FILES)
    result["ours_s_per_scene"] = ours_t / (n * tasks)
    result["baseline_s_per_scene"] = base_t / (args.baseline_scenes * tasks)
    result["speedup"] = result["baseline_s_per_scene"] / result["ours_s_per_scene"]
    result["ours_confidence_mean"] = float(torch.cat(ours_c_same).mean())
    result["baseline_confidence_mean"] = float(torch.cat(base_c).mean())
    result["ours_minus_baseline_confidence_mean"] = result["ours_confidence_mean"] - result["baseline_confidence_mean"]
    result["ours_confidence_mean_all_scenes"] = float(torch.cat(ours_c).mean())
    result["ours_not_worse_fraction"] = float((torch.cat(ours_c_same) >= torch.cat(base_c) - 1e-6).double().mean())
    return result


if __name__ == "__main__":
    main()
