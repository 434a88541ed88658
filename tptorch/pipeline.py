"""The main job, end to end on the shipped default:

demonstrations in ``assets/demos`` → train the five skills (Fig. 2 table, one figure per skill)
→ Table 1 (ours vs the Nelder–Mead baseline) → Fig. 3 heatmaps → one planned sequence executed
in PyBullet → a small validation sweep (a, a' and the planner's choice executed over a grid of
box poses) → a printed summary. Everything goes under ``--out`` (default ``outputs/``).

    python -m tptorch.pipeline [--out outputs] [--grid 50] [--sweep 5x4] [--workers 2] [--quick]

Each step is the project's own command line (``train.py``, ``plan.py``,
``python -m tptorch.experiments.validate``), run in turn; the step that fails stops the job
with its exit status.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from .cli import ArgumentParser, command

ROOT = Path(__file__).resolve().parent.parent


def _run(title: str, cmd: list[str], log: list) -> str:
    print(f"\n=== {title}\n$ {' '.join(cmd)}", flush=True)
    t = time.perf_counter()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=None, text=True, env=env)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if not line.startswith("{"):
            print(line, end="", flush=True)
    rc = proc.wait()
    dt = time.perf_counter() - t
    log.append({"step": title, "seconds": round(dt, 1), "exit": rc})
    if rc != 0:
        print(f"pipeline: step '{title}' failed with exit status {rc}", file=sys.stderr)
        raise SystemExit(rc)
    print(f"--- {title}: {dt:.1f} s", flush=True)
    return "".join(lines)


def _last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {}


def _auc(value) -> str:
    """A ROC AUC for the summary: two decimals, or why there is none (one outcome only)."""
    return "n/a (all episodes had the same outcome)" if value is None else f"{value:.2f}"


@command("python -m tptorch.pipeline")
def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m tptorch.pipeline", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="outputs")
    ap.add_argument("--demos", default="assets/demos")
    ap.add_argument("--grid", type=int, default=50, help="heatmap cells per axis (default: the paper's %(default)s)")
    ap.add_argument("--sweep", default="5x4", help="validation grid NXxNY (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: an 8 x 8 heatmap, the execution without its GIF (25 s of rendering) and a "
                         "1 x 1 sweep (two poses: the grid point and the post's centre; 8 episodes)")
    args = ap.parse_args(argv)
    if args.quick:
        args.grid, args.sweep = 8, "1x1"
    py = sys.executable
    out = Path(args.out)
    skills = out / "skills"
    log: list = []
    t0 = time.perf_counter()
    _run("train the skill library", [py, "train.py", "library", "--demos", args.demos, "--out", str(skills),
                                     "--figures", str(out / "figures")], log)
    t1 = _last_json(_run("Table 1", [py, "plan.py", "--table1", "--skills", str(skills), "--out", str(out)], log))
    hm = _last_json(_run("Fig. 3 heatmaps", [py, "plan.py", "--heatmap", "--grid", str(args.grid), "--skills",
                                            str(skills), "--out", str(out)], log))
    ex = _last_json(_run("plan and execute task 2, box on the table", [
        py, "plan.py", "--task", "configs/tasks/task2.yaml", "--object-pose", "0.5,0.0,0.01", "--skills", str(skills),
        "--execute", *([] if args.quick else ["--gif", str(out / "figures" / "execution_task2.gif")])], log))
    va = _last_json(_run("validation sweep", [py, "-m", "tptorch.experiments.validate", "--skills", str(skills),
                                              "--grid", args.sweep, "--workers", str(args.workers), "--out", str(out)], log))
    summary = {
        "steps": log,
        "total_s": round(time.perf_counter() - t0, 1),
        "table1": t1.get("table1", {}).get("summary"),
        "heatmap": {k: v for k, v in hm.get("heatmap", {}).items() if k != "files"},
        "execution_task2_table": {"chosen": ex.get("chosen"), "success": ex.get("success"),
                                  "failed_skill": ex.get("failed_skill")},
        "validation": {k: v for k, v in va.items() if k != "files"},
        "files": sorted(str(p) for p in out.rglob("*") if p.suffix in (".png", ".gif", ".md", ".json", ".npz")
                        and "lightning_logs" not in p.parts),
    }
    from .validation import write_json

    write_json(out / "summary.json", summary, indent=1)
    print("\n=== summary")
    for s in log:
        print(f"  {s['step']:<45} {s['seconds']:>7.1f} s")
    print(f"  {'total':<45} {summary['total_s']:>7.1f} s")
    if va:
        for key in ("task1", "task2"):
            print(f"  {key}: success a {va.get(f'{key}_success_a', float('nan')):.0%}, a' "
                  f"{va.get(f'{key}_success_alt', float('nan')):.0%}, planner's choice "
                  f"{va.get(f'{key}_success_choice', float('nan')):.0%}; ROC AUC of confidence "
                  f"{_auc(va.get(f'{key}_roc_auc'))}")
        print(f"  ROC AUC of confidence over all episodes: {_auc(va.get('roc_auc_all'))}")
        sf = va.get("safety") or {}
        if sf:  # successes are safe successes: a skill pressing above the contact limit failed
            print(f"  contact safety: {sf['collisions']} of {sf['skill_outcomes']} skill outcomes pressed above the "
                  f"limit; peak contact force median {sf['peak_force_quantiles_N']['median']} N, "
                  f"max {sf['peak_force_quantiles_N']['max']} N")
    print(f"  execution of task 2 (box on the table): chosen {ex.get('chosen')}, success {ex.get('success')}")
    print(f"  figures and tables under {out}/ (summary: {out / 'summary.json'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
