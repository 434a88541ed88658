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
