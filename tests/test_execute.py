"""Executing planned sequences in PyBullet (slow): outcomes are judged by physics."""

import pytest

from tptorch.experiments.execute import execute_plan
from tptorch.experiments.scenes import box_pose, planning_scene, resting_projection
from tptorch.planning import load_task, plan_task

pytestmark = pytest.mark.slow


def _plan(task, library, config, x, y):
    robot, objects = planning_scene(config, box_pose(config, x, y)[None])
    return plan_task(load_task(task), library, robot, objects, search=False, project=resting_projection(config))


def test_task1_executes_to_the_physical_check(library, config):
    d = _plan("configs/tasks/task1.yaml", library, config, 0.45, 0.0)
    out = execute_plan(d, 0, library, config, scene_path="configs/scene.yaml")
    assert out["executed"] == list(d.chosen(0).sequence)
    assert out["success"], out["outcomes"]
    assert "inside b2" in out["outcomes"][-1]["reason"]


def test_task2_from_the_table_transition_succeeds_and_the_requested_sequence_fails(library, config):
    d = _plan("configs/tasks/task2.yaml", library, config, 0.5, 0.0)
    assert d.chosen(0).sequence == ("grasp_top", "translate", "grasp_side", "insert")
    out = execute_plan(d, 0, library, config, scene_path="configs/scene.yaml")
    assert out["success"], out["outcomes"]
    assert "inside b1" in out["outcomes"][-1]["reason"]
    # The requested a_2 (side grasp on the table) fails physically, stops there and says why.
    failed = execute_plan(d, 0, library, config, scene_path="configs/scene.yaml", candidate=0)
    assert not failed["success"] and failed["failed_skill"] == "grasp_side"
    assert failed["executed"] == ["grasp_side"] and len(failed["outcomes"]) == 1
    assert not failed["outcomes"][0]["success"] and failed["outcomes"][0]["reason"]
