"""plan.py on scenes of one's own: --scene, --pose, --robot, --object-pose's choices, --scenes with
per-object poses, physically impossible scenes refused before planning, tasks without alternatives."""

import json
from pathlib import Path

import pytest
from commands import run_plan

from tptorch import data
from tptorch.skill import Skill, SkillSpec

# plan.py run as a command (an interpreter start and the kernels' load per call): seconds each.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def skills_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("skills")
    for name in ("grasp_top", "drop"):
        spec = SkillSpec.from_config(ROOT / "configs" / "skills" / f"{name}.yaml")
        skill, _ = Skill.fit(spec, data.load(ROOT / "assets" / "demos" / f"{name}.npz")[:10], 5)
        skill.save(out / f"{name}.skill")
    return out


@pytest.fixture(scope="module")
def task(tmp_path_factory):
    p = tmp_path_factory.mktemp("task") / "t.yaml"
    p.write_text("name: pick_and_drop\nsequence: [grasp_top, drop]\n")  # no alternatives, no transitions
    return p


def _json(r):
    assert r.returncode == 0, r.stderr
    return [json.loads(l) for l in r.stdout.splitlines() if l.strip()]


def test_task_without_alternatives_reports_the_sequence_and_its_parts(skills_dir, task):
    (js,) = _json(run_plan("--task", task, "--object-pose", "0.5,0,0.01", "--skills", skills_dir))
    assert js["chosen"] == ["grasp_top", "drop"] and len(js["candidates"]) == 1
    cand = js["candidates"][0]
    assert [p["skill"] for p in cand["per_skill"]] == ["grasp_top", "drop"]
    # eq. (8): the sequence's confidence is a soft minimum below the smallest part
    assert cand["confidence"] <= min(p["confidence"] for p in cand["per_skill"]) + 1e-6


def test_pose_and_robot_override_the_scene(skills_dir, task):
    (a,) = _json(run_plan("--task", task, "--pose", "o=0.45,0.05,0.01,0.3", "--skills", skills_dir))
    (b,) = _json(run_plan("--task", task, "--object-pose", "0.45,0.05,0.01,0.3", "--skills", skills_dir))
    assert a["candidates"][0]["confidence"] == pytest.approx(b["candidates"][0]["confidence"], rel=1e-9)
    (c,) = _json(run_plan("--task", task, "--object-pose", "0.45,0.05,0.01,0.3", "--robot", "0.6,0.3,0.3,0,1,0,0,0.08",
                       "--skills", skills_dir))
    assert c["candidates"][0]["predicted_states"][0]["robot"][:3] == [0.6, 0.3, 0.3]
    # grasp_top's demonstrations started near home: a far start lowers the first skill's confidence
    assert c["candidates"][0]["per_skill"][0]["trajectory_term"] < b["candidates"][0]["per_skill"][0]["trajectory_term"]
    # moving the bin changes drop's precondition on it
    (d,) = _json(run_plan("--task", task, "--object-pose", "0.45,0.05,0.01,0.3", "--pose", "b2=0.2,0.45,0.0",
                       "--skills", skills_dir))
    assert d["candidates"][0]["per_skill"][1]["precondition_terms"]["b2"] < b["candidates"][0]["per_skill"][1]["precondition_terms"]["b2"]


def test_scenes_file_with_per_object_poses(skills_dir, task, tmp_path):
    f = tmp_path / "scenes.json"
    f.write_text(json.dumps([[0.45, 0.05, 0.01, 0.3], {"poses": {"o": [0.45, 0.05, 0.01, 0.3], "b2": [0.2, 0.45, 0.0]}}]))
    rows = _json(run_plan("--task", task, "--scenes", f, "--skills", skills_dir))
    assert len(rows) == 2
    assert rows[1]["candidates"][0]["predicted_states"][0]["objects"]["b2"][:3] == [0.2, 0.45, 0.0]
    assert rows[0]["candidates"][0]["confidence"] != rows[1]["candidates"][0]["confidence"]


def test_object_pose_needs_a_single_movable_object(skills_dir, task, tmp_path):
    scene = tmp_path / "two.yaml"
    scene.write_text("objects:\n  o: {}\n  o2: {size: [0.05, 0.03, 0.02], mass: 0.05, pose: [0.4, 0.1, 0.01, 0]}\n  b2: {}\n")
    r = run_plan("--scene", scene, "--task", task, "--object-pose", "0.5,0,0.01", "--skills", skills_dir)
    assert r.returncode == 2 and r.stdout == ""
    assert "--object-pose" in r.stderr and "['o', 'o2']" in r.stderr
    # naming the objects works
    (js,) = _json(run_plan("--scene", scene, "--task", task, "--pose", "o=0.5,0,0.01", "--skills", skills_dir))
    assert set(js["candidates"][0]["predicted_states"][0]["objects"]) == {"o", "o2", "b2"}


@pytest.mark.parametrize("args, message", [
    (("--object-pose", "0.5,0,0.05"), "object 'o' floats 40.0 mm above the table"),
    (("--pose", "o=0.3,0.4,0.01"), "object 'o' penetrates 'b2' by 5.0 mm"),
])
def test_impossible_scene_exits_2_with_one_line(skills_dir, task, args, message):
    r = run_plan("--task", task, *args, "--skills", skills_dir)
    assert r.returncode == 2 and r.stdout == ""
    lines = [l for l in r.stderr.splitlines() if l.strip() and not l.startswith("pybullet build")]
    assert len(lines) == 1 and message in lines[0], r.stderr
