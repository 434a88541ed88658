"""plan.py end to end on skills trained from the shipped demonstrations: JSON output, errors."""

import json

import pytest
from commands import run_plan

# plan.py run as a command (an interpreter start and the kernels' load per call): seconds each.
pytestmark = pytest.mark.slow


NAMES = ("grasp_top", "translate", "drop")  # the skills of task 1


@pytest.fixture(scope="module")
def skills_dir(task1_skills_dir):
    return task1_skills_dir


def test_plan_prints_one_json_line_with_the_decision(skills_dir):
    r = run_plan("--task", "configs/tasks/task1.yaml", "--object-pose", "0.4,-0.3,0.06", "--skills", str(skills_dir))
    assert r.returncode == 0, r.stderr
    lines = [l for l in r.stdout.splitlines() if l.strip()]
    assert len(lines) == 1
    js = json.loads(lines[0])
    assert {"chosen", "candidates", "decision", "time_s"} <= set(js)
    seqs = [c["sequence"] for c in js["candidates"]]
    assert seqs[0] == ["grasp_top", "drop"] and ["grasp_top", "translate", "grasp_top", "drop"] in seqs
    alt = next(c for c in js["candidates"] if c["sequence"] == ["grasp_top", "translate", "grasp_top", "drop"])
    assert set(alt["free_parameters"]) == {"d@1"} and len(alt["per_skill"]) == 4
    assert len(alt["predicted_states"]) == 5
    # box on the platform: drop was only demonstrated from central boxes -> the transition wins
    assert js["chosen"] == ["grasp_top", "translate", "grasp_top", "drop"]
    assert js["decision"]["relative_improvement"] > 1


@pytest.mark.parametrize("pose, message", [("0.5,0.0", "3 or 4"), ("a,b,c", "numbers"), ("2.0,0,0.01", "outside the workspace")])
def test_bad_object_pose_exits_nonzero(skills_dir, pose, message):
    r = run_plan("--task", "configs/tasks/task1.yaml", "--object-pose", pose, "--skills", str(skills_dir))
    assert r.returncode == 2 and message in r.stderr and r.stdout == ""


def test_unknown_skill_exits_nonzero(skills_dir, tmp_path):
    task = tmp_path / "t.yaml"
    task.write_text("name: t\nsequence: [grasp_top, fly]\n")
    r = run_plan("--task", str(task), "--object-pose", "0.5,0,0.01", "--skills", str(skills_dir))
    assert r.returncode == 2 and "unknown skill" in r.stderr and "fly" in r.stderr


def test_missing_skills_dir_says_how_to_train(tmp_path):
    r = run_plan("--task", "configs/tasks/task1.yaml", "--object-pose", "0.5,0,0.01", "--skills", str(tmp_path / "none"))
    assert r.returncode == 2 and "train.py library" in r.stderr
