"""Reproductions of the paper's Table 1 and Fig. 3 on our skills and scene.

- :func:`table1` — confidences c_a, c_a' and the optimised destination p_d* with its optimisation
  time for the paper's five initial box poses, both tasks, our batched gradient method and the
  paper's Nelder–Mead baseline side by side. Written to ``<out>/table1.md`` and ``.json``.
- :func:`heatmaps` — Fig. 3: the relative improvement RI = (c_a' − max(c_min, c_a)) / α of the
  transition alternative over the requested sequence on a grid of box positions, per-cell
  optimisation of d, both tasks; PNG + raw arrays (``.npz``) under ``<out>/figures``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from ..planning import Task, load_task
from ..planning.decision import DecisionRule, _slots, rough_estimate
from ..planning.optimize import optimize_free_parameters
from ..planning.sequence import evaluate_sequence
from ..validation import atomic_write, write_json
from .scenes import box_pose, planning_scene, resting_projection, static_names, support_footprints

#: The paper's five initial box positions (Table 1); z is replaced by the support height here.
#: Our scene is the paper's mirrored about the x-z plane (the platform at -y, docs/design.md,
#: "Scene"), so are its poses: (0.4, -0.3) lies on the platform post.
PAPER_POSES = [(0.5, 0.0), (0.6, -0.1), (0.3, 0.08), (0.4, -0.3), (0.3, -0.4)]
TASK_FILES = {"task1": "configs/tasks/task1.yaml", "task2": "configs/tasks/task2.yaml"}
#: Heatmap area (m): covers the table in front of the robot and the platform.
HEATMAP_X = (0.25, 0.70)
HEATMAP_Y = (-0.40, 0.25)


def _tasks() -> dict[str, Task]:
    return {k: load_task(v) for k, v in TASK_FILES.items()}


def _optimise(task: Task, skills, robot, objects, method: str, seed: int, config=None, **options):
    """c_a and the best fixed alternative's optimised c_a' (its first free slot's vector)."""
    base = evaluate_sequence([skills[n] for n in task.sequence], robot, objects, validate=False).confidence
    alt = [skills[n] for n in task.alternatives[0]]
    slots = _slots(alt)
    init, scale = rough_estimate(alt, slots, robot, objects)
    t = time.perf_counter()
    project = resting_projection(config) if config is not None else None
    res = optimize_free_parameters(alt, robot, objects, slots, init, method=method, scale=scale,
                                   generator=torch.Generator().manual_seed(seed), project=project, **options)
    return base, res, time.perf_counter() - t


def table1(skills: Mapping, config: Mapping, *, out_dir="outputs", seed: int = 0) -> dict:
    """Table 1 for both tasks; prints it and writes ``table1.md`` / ``table1.json``."""
    tasks = _tasks()
    poses = torch.stack([box_pose(config, x, y) for x, y in PAPER_POSES])
    rows = []
    for b in range(poses.shape[0]):
        robot, objects = planning_scene(config, poses[b : b + 1])
        row = {"p_box": [round(float(v), 3) for v in poses[b, :3]]}
        for key, task in tasks.items():
            for method in ("search", "nelder-mead"):
                base, res, dt = _optimise(task, skills, robot, objects, method, seed, config)
                tag = "ours" if method == "search" else "nm"
                row[f"{key}_c_a"] = float(base[0])
                row[f"{key}_c_alt_{tag}"] = float(res.confidence[0])
                row[f"{key}_p_d_{tag}"] = [round(float(v), 3) for v in res.vectors[0, 0]]
                row[f"{key}_t_opt_{tag}"] = dt
                rule = DecisionRule(task.c_min, task.alpha)
                row[f"{key}_ri_{tag}"] = float(rule.relative_improvement(res.confidence, base)[0])
                row[f"{key}_evaluations_{tag}"] = res.evaluations
        rows.append(row)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = _table1_markdown(rows)
    print(md)
    write_json(out_dir / "table1.json", rows, indent=1)  # strict JSON first: a NaN fails before any file
    atomic_write(out_dir / "table1.md", lambda tmp: Path(tmp).write_text(md + "\n"))
    summary = {}
    for key in tasks:
        for tag in ("ours", "nm"):
            summary[f"{key}_mean_c_alt_{tag}"] = float(np.mean([r[f"{key}_c_alt_{tag}"] for r in rows]))
            summary[f"{key}_mean_t_opt_{tag}"] = float(np.mean([r[f"{key}_t_opt_{tag}"] for r in rows]))
    return {"rows": rows, "summary": summary, "files": [str(out_dir / "table1.md"), str(out_dir / "table1.json")]}


def _fmt_p(p):
    return "(" + ", ".join(f"{v:.2f}" for v in p[:3]) + f"; {p[3]:+.2f})"


def _table1_markdown(rows) -> str:
    lines = [
        "Table 1 — confidence at the paper's initial box poses (c: eq. 7; p_d*: x, y, z; yaw rad; "
        "T_opt: s; ours = batched direct search, NM = Nelder–Mead baseline)",
        "",
        "| p_box | c_a2 | c_a'2 ours | p_d* ours | T_opt ours | c_a'2 NM | p_d* NM | T_opt NM "
        "| c_a1 | c_a'1 ours | p_d* ours | T_opt ours | c_a'1 NM | p_d* NM | T_opt NM |",
        "|" + "---|" * 15,
    ]
    for r in rows:
        cells = [str(tuple(r["p_box"]))]
        for key in ("task2", "task1"):
            cells.append(f"{r[f'{key}_c_a']:.1f}")
            for tag in ("ours", "nm"):
                cells += [f"{r[f'{key}_c_alt_{tag}']:.1f}", _fmt_p(r[f"{key}_p_d_{tag}"]), f"{r[f'{key}_t_opt_{tag}']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def heatmaps(skills: Mapping, config: Mapping, *, grid: int = 50, out_dir="outputs", seed: int = 0,
             chunk: int = 1250, coarse: int = 6) -> dict:
    """Fig. 3 for both tasks on a ``grid × grid`` mesh; returns timings and file names.

    Per-cell optimisation in two stages: a full search on a ``coarse × coarse`` sub-grid, then
    every cell starts from the best of its rough estimate and the coarse optima and refines with
    a short local search (two generations at half the demonstrated spread).
    """
    from tqdm import tqdm

    if isinstance(grid, bool) or not isinstance(grid, int) or grid < 2:
        raise ValueError(f"--grid: expected an integer >= 2 (heatmap cells per axis), got {grid!r}")
    tasks = _tasks()
    xs = torch.linspace(*HEATMAP_X, grid, dtype=torch.float64)
    ys = torch.linspace(*HEATMAP_Y, grid, dtype=torch.float64)
    X, Y = torch.meshgrid(xs, ys, indexing="ij")
    poses = box_pose(config, X.reshape(-1), Y.reshape(-1))
    sub = torch.linspace(0, grid - 1, min(coarse, grid)).round().long()
    coarse_idx = (sub[:, None] * grid + sub[None, :]).reshape(-1)
    out_dir = Path(out_dir) / "figures"
    out_dir.mkdir(parents=True, exist_ok=True)
    result = {"grid": grid, "cells": grid * grid, "coarse_cells": int(coarse_idx.numel())}
    from .scenes import rests_on_one_surface, support_height

    px, py = poses[:, 0], poses[:, 1]
    rests = rests_on_one_surface(config, px, py)
    raised = support_height(config, px, py) > 0
    on_support = {"platform": rests & raised, "table": rests & ~raised}
    result.update({f"{k}_cells": int(v.sum()) for k, v in on_support.items()})
    maps = {}
    t_all = time.perf_counter()
    for key, task in tasks.items():
        t0 = time.perf_counter()
        robot, objects = planning_scene(config, poses[coarse_idx])
        _, res, _ = _optimise(task, skills, robot, objects, "search", seed, config)
        shared = _distinct(res.vectors)  # (≤ Nc, S, 4): neighbouring cells mostly share their optimum
        c_a, c_alt, d = [], [], []
        for i0 in tqdm(range(0, poses.shape[0], chunk), desc=f"heatmap {key}", unit="chunk", leave=False):
            robot, objects = planning_scene(config, poses[i0 : i0 + chunk])
            base, res, _ = _optimise(task, skills, robot, objects, "search", seed, config, candidates=shared,
                                     generations=2, population=12, elites=3, spread=0.5)
            c_a.append(base)
            c_alt.append(res.confidence)
            d.append(res.vectors[:, 0])
        c_a, c_alt, d = torch.cat(c_a), torch.cat(c_alt), torch.cat(d)
        ri = DecisionRule(task.c_min, task.alpha).relative_improvement(c_alt, c_a)
        result[f"{key}_s"] = time.perf_counter() - t0
        maps[key] = {"ri": ri.reshape(grid, grid).numpy(), "c_a": c_a.reshape(grid, grid).numpy(),
                     "c_alt": c_alt.reshape(grid, grid).numpy(), "d": d.reshape(grid, grid, 4).numpy()}
        result[f"{key}_fraction_alternative_chosen"] = float((ri > 1).double().mean())
        for where, cells in on_support.items():  # cells where the box rests on the platform / table
            result[f"{key}_fraction_alternative_chosen_{where}"] = float((ri > 1)[cells].double().mean()) if bool(cells.any()) else None
    result["total_s"] = time.perf_counter() - t_all
    npz = out_dir / "fig3_heatmaps.npz"
    atomic_write(npz, lambda tmp: np.savez_compressed(tmp, x=xs.numpy(), y=ys.numpy(),
                                                   **{f"{k}_{n}": v for k, m in maps.items() for n, v in m.items()}))
    png = out_dir / "fig3_heatmaps.png"
    atomic_write(png, lambda tmp: _plot_heatmaps(maps, xs.numpy(), ys.numpy(), config, tmp, tasks))
    result["files"] = [str(png), str(npz)]
    return result


def _distinct(vectors: torch.Tensor, position_tol: float = 0.01, yaw_tol: float = 0.1) -> torch.Tensor:
    """Greedy de-duplication of optima ``(N, S, 4)``: drop those within ~1 cm and 0.1 rad of a kept one."""
    kept = []
    for v in vectors:
        if not any(bool(((v[:, :3] - k[:, :3]).norm(dim=-1) < position_tol).all()
                        and ((v[:, 3] - k[:, 3]).abs() < yaw_tol).all()) for k in kept):
            kept.append(v)
    return torch.stack(kept)


def _plot_heatmaps(maps, xs, ys, config, path, tasks):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, axes = plt.subplots(1, len(maps), figsize=(6 * len(maps), 5.2), constrained_layout=True)
    axes = np.atleast_1d(axes)
    supports = support_footprints(config)
    markers = [n for n in static_names(config) if n not in supports]
    for ax, (key, m) in zip(axes, maps.items()):
        ri = np.clip(m["ri"], -5, 5)
        im = ax.pcolormesh(xs, ys, ri.T, cmap="RdBu_r", vmin=-5, vmax=5, shading="nearest")
        ax.contour(xs, ys, m["ri"].T, levels=[1.0], colors="k", linewidths=1.0, linestyles="--")
        for corners in supports.values():
            ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor="k", linewidth=2))
        for name, colour in zip(markers, ("tab:green", "tab:purple", "tab:orange", "tab:brown")):
            bx, by = config["objects"][name]["pose"][:2]
            ax.plot(bx, by, "s", color=colour, markersize=9, label=name)
        t = tasks[key]
        ax.set_title(f"{key}: RI of {'·'.join(t.alternatives[0])}\nover {'·'.join(t.sequence)} (dashed: RI = 1)", fontsize=9)
        ax.set_xlabel("box x (m)")
        ax.set_ylabel("box y (m)")
        ax.set_aspect("equal")
        ax.legend(loc="lower right", fontsize=8)
        fig.colorbar(im, ax=ax, label="relative improvement (clipped to ±5)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
