"""Your own skill, scene and recordings, end to end, with tptorch's command-line tools only.

1. Synthetic recordings of a made-up skill, ``lift_mug``: the hand comes down on a mug standing on
   a tray, closes and lifts it. Written as CSV files the way a logger might: irregular
   timestamps and the quaternion columns in x-y-z-w order (``robot.qx, robot.qy, robot.qz,
   robot.qw``; the header names them, so nothing is guessed).
2. ``python -m tptorch.data.convert csv ... --skill lift_mug`` → ``demos/lift_mug.npz`` (50 Hz).
3. ``python train.py fit --config lift_mug.yaml`` with the skill's own config.
4. ``python plan.py --scene scene.yaml --task task.yaml --scenes scenes.json`` on a scene file
   with just the mug and the tray: the confidence of ``lift_mug`` with the mug inside the
   demonstrated region is far above the one with the mug outside it.

Run: ``python examples/own_skill.py [--out DIR]`` (about half a minute). Prints one JSON line;
exits 1 if the confidence inside is not well above the one outside.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TRAY_TOP = 0.02
MUG = [0.05, 0.05, 0.08]  # m; the gripper opens to 0.08

SCENE = f"""\
# A scene of its own: only these two objects exist (every other key keeps its default).
objects:
  mug:                      # moves (it has a mass); pose = centre of the box
    size: {MUG}
    mass: 0.3
    pose: [0.47, 0.0, {TRAY_TOP + MUG[2] / 2}, 0.0]
  tray:                     # static box: a support surface
    size: [0.30, 0.30, {TRAY_TOP}]
    pose: [0.47, 0.0, {TRAY_TOP / 2}, 0.0]
robot:
  start: [0.40, 0.0, 0.32, 0.0, 1.0, 0.0, 0.0, 0.08]   # x, y, z, qw, qx, qy, qz, gripper
"""

TASK = "name: lift\nsequence: [lift_mug]   # no alternatives: plan.py reports the sequence's confidence\n"


def skill_config(out: Path) -> str:
    return f"""\
seed_everything: 0
data:
  skill: lift_mug
  demos: {out / 'demos' / 'lift_mug.npz'}
  objects: [mug]
  free_parameters: []
  frames: [mug, r]
model:
  out: {out / 'skills' / 'lift_mug.skill'}
  candidates: [4, 5, 6]
trainer:
  max_epochs: 60
  logger: false
  enable_progress_bar: false
"""


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10 - 15 * u + 6 * u * u)  # minimum-jerk profile


def _hand(yaw):
    """Hand pointing down, turned by yaw about z: w-x-y-z (0, cos(yaw/2), sin(yaw/2), 0)."""
    return np.stack([0 * yaw, np.cos(yaw / 2), np.sin(yaw / 2), 0 * yaw], -1)


def recording(rng, start, mug):
    """One demonstration sampled at irregular times: (times (T,), robot (T, 8) w-x-y-z, mug (T, 7))."""
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.014, 0.026, 159))])
    above = np.array([mug[0], mug[1], mug[2] + 0.12])
    grasp = np.array([mug[0], mug[1], mug[2] + 0.015])
    lift = grasp + [0.0, 0.0, 0.15]
    p = np.empty((len(t), 3))
    s1, s2, s4 = _smooth(t / 1.2), _smooth((t - 1.2) / 0.8), _smooth((t - 2.4) / 0.8)
    for k in range(3):
        p[:, k] = np.where(t < 1.2, start[k] + s1 * (above[k] - start[k]),
                           np.where(t < 2.0, above[k] + s2 * (grasp[k] - above[k]),
                                    np.where(t < 2.4, grasp[k], grasp[k] + s4 * (lift[k] - grasp[k]))))
    p += 0.001 * np.sin(np.outer(t, [1.3, 1.7, 2.1]) + rng.uniform(0, 6, 3))
    yaw = s1 * mug[3]
    grip = np.where(t < 2.0, 0.08, 0.08 - _smooth((t - 2.0) / 0.3) * (0.08 - MUG[0]))
    robot = np.concatenate([p, _hand(yaw), grip[:, None]], 1)
    mug_pos = np.where((t >= 2.4)[:, None], p - (grasp - mug[:3]), mug[:3])
    mug_q = np.tile([math.cos(mug[3] / 2), 0.0, 0.0, math.sin(mug[3] / 2)], (len(t), 1))
    return t, robot, np.concatenate([mug_pos, mug_q], 1)


def write_recordings(directory: Path, n: int = 14, seed: int = 0) -> list[Path]:
    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    files = []
    header = ["time", "robot.x", "robot.y", "robot.z", "robot.qx", "robot.qy", "robot.qz", "robot.qw", "robot.gripper",
              "mug.x", "mug.y", "mug.z", "mug.qx", "mug.qy", "mug.qz", "mug.qw"]
    for i in range(n):
        start = [0.40 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.32 + rng.uniform(-0.01, 0.01)]
        mug = [rng.uniform(0.42, 0.52), rng.uniform(-0.06, 0.06), TRAY_TOP + MUG[2] / 2, rng.uniform(-0.5, 0.5)]
        t, robot, obj = recording(rng, start, mug)
        xyzw = lambda q: q[:, [1, 2, 3, 0]]  # noqa: E731  the logger writes x-y-z-w
        rows = np.concatenate([t[:, None], robot[:, :3], xyzw(robot[:, 3:7]), robot[:, 7:], obj[:, :3], xyzw(obj[:, 3:])], 1)
        path = directory / f"lift_mug_{i:02d}.csv"
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows([[f"{v:.6f}" for v in row] for row in rows])
        files.append(path)
    return files


def run(*args, cwd=ROOT) -> str:
    r = subprocess.run([sys.executable, *map(str, args)], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"own_skill.py: {' '.join(map(str, args[:3]))} failed:\n{r.stderr[-3000:]}")
    return r.stdout


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="working directory (default: a temporary one)")
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="tptorch_own_skill_")).resolve()
    files = write_recordings(out / "recordings")
    run("-m", "tptorch.data.convert", "csv", *files, "--skill", "lift_mug", "--out", out / "demos", "--rate-hz", 50)
    (out / "lift_mug.yaml").write_text(skill_config(out))
    run("train.py", "fit", "--config", out / "lift_mug.yaml")
    (out / "scene.yaml").write_text(SCENE)
    (out / "task.yaml").write_text(TASK)
    z_tray, z_table = TRAY_TOP + MUG[2] / 2, MUG[2] / 2
    scenes = [{"poses": {"mug": [0.47, 0.01, z_tray, 0.2]}},       # inside the demonstrated region, on the tray
              {"poses": {"mug": [0.70, 0.30, z_table, 0.2]}}]      # outside, on the table
    (out / "scenes.json").write_text(json.dumps(scenes))
    lines = run("plan.py", "--scene", out / "scene.yaml", "--task", out / "task.yaml", "--skills", out / "skills",
                "--scenes", out / "scenes.json").splitlines()
    inside, outside = (json.loads(l)["candidates"][0]["confidence"] for l in lines if l.strip())
    ok = inside > outside + 20.0
    print(json.dumps({"out": str(out), "confidence_inside": inside, "confidence_outside": outside, "ok": ok}))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
