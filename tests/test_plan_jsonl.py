"""plan.py --scenes FILE --jsonl: one JSON line per scene, in order, the same decisions as the
batched (non-streaming) call, product convergence counted, progress on stderr."""

import json

import pytest
from commands import run_plan

# plan.py run as a command (an interpreter start and the kernels' load per call): seconds each.
pytestmark = pytest.mark.slow


NAMES = ("grasp_top", "translate", "drop")  # the skills of task 1


@pytest.fixture(scope="module")
def skills_dir(task1_skills_dir):
    return task1_skills_dir


def test_jsonl_streams_one_line_per_scene_with_the_batched_decisions(skills_dir, tmp_path):
    poses = [[0.4, -0.3, 0.06], [0.5, 0.0, 0.01, 0.3], [0.45, -0.2, 0.01], [0.4, 0.1, 0.01, -0.5], [0.55, -0.2, 0.01]]
    scenes = tmp_path / "scenes.json"
    scenes.write_text(json.dumps(poses))
    common = ("--task", "configs/tasks/task1.yaml", "--scenes", str(scenes), "--skills", str(skills_dir))
    streamed = run_plan(*common, "--jsonl", "--chunk", "5")
    assert streamed.returncode == 0, streamed.stderr
    lines = [json.loads(line) for line in streamed.stdout.splitlines() if line.strip()]
    assert [js["scene"] for js in lines] == list(range(5))
    assert all(next(iter(js)) == "scene" for js in lines)  # the index comes first
    assert all(isinstance(js["products_not_converged"], int) for js in lines)
    assert "scene" in streamed.stderr  # the tqdm bar
    batched = run_plan(*common)
    assert batched.returncode == 0, batched.stderr
    reference = [json.loads(line) for line in batched.stdout.splitlines() if line.strip()]
    # One chunk: both count the same non-converged products (for the call as a whole).
    assert [js["products_not_converged"] for js in reference] == [js["products_not_converged"] for js in lines]
    for js, ref in zip(lines, reference):  # one chunk, same seed: the same decisions
        assert js["chosen"] == ref["chosen"]
        assert js["object_pose"] == ref["object_pose"]
        assert [c["confidence"] for c in js["candidates"]] == pytest.approx([c["confidence"] for c in ref["candidates"]])
    # Smaller chunks still give every scene, in order.
    chunked = run_plan(*common, "--jsonl", "--chunk", "2")
    assert [json.loads(line)["scene"] for line in chunked.stdout.splitlines() if line.strip()] == list(range(5))
