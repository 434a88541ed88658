"""examples/own_skill.py end to end: recordings (CSV, x-y-z-w columns, irregular times) →
convert → train.py fit → plan.py on its own scene and task."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_own_skill_example(tmp_path):
    r = subprocess.run([sys.executable, "examples/own_skill.py", "--out", str(tmp_path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    js = json.loads(r.stdout.strip().splitlines()[-1])
    assert js["ok"] and js["confidence_inside"] > js["confidence_outside"] + 20
    assert (tmp_path / "demos" / "lift_mug.npz").exists() and (tmp_path / "skills" / "lift_mug.skill").exists()
    from tptorch import data

    demos = data.load(tmp_path / "demos" / "lift_mug.npz")
    assert len(demos) == 14 and all(d.rate_hz == 50.0 for d in demos)
    # the x-y-z-w columns were read by name: the hand points down, (w, x, y, z) ~ (0, cos, sin, 0)
    q = demos[0].robot[0, 3:7]
    assert abs(float(q[0])) < 1e-6 and abs(float(q[3])) < 1e-6
    # --execute on the example's own scene: the skill has no physical check of its own (success
    # null), but the simulation shows what it did: the learned lift_mug lifted the mug off the tray
    r = subprocess.run([sys.executable, "plan.py", "--scene", str(tmp_path / "scene.yaml"), "--task", str(tmp_path / "task.yaml"),
                        "--skills", str(tmp_path / "skills"), "--pose", "mug=0.47,0.01,0.06,0.2", "--execute",
                        "--gif", str(tmp_path / "run.gif")], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    ex = json.loads(r.stdout.strip().splitlines()[-1])
    assert ex["executed"] == ["lift_mug"] and ex["success"] is None and ex["failed_skill"] is None
    mug = ex["outcomes"][0]["details"]["final_poses"]["mug"]
    assert mug[2] > 0.06 + 0.10  # lifted at least 10 cm
    assert (tmp_path / "run.gif").stat().st_size > 0
