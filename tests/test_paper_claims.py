"""The paper's qualitative claims, on skills trained from the shipped demonstrations (§6.2)."""

import pytest
import torch

from tptorch.experiments.scenes import box_pose, planning_scene, resting_projection
from tptorch.planning import load_task, plan_task

pytestmark = pytest.mark.slow


def _decide(task_file, library, config, poses):
    robot, objects = planning_scene(config, torch.stack(poses))
    return plan_task(load_task(task_file), library, robot, objects, search=False, project=resting_projection(config))


def test_task2_translates_from_the_table_not_from_the_platform(library, config):
    table = [box_pose(config, 0.5, 0.0), box_pose(config, 0.42, 0.05, 0.3), box_pose(config, 0.55, -0.1)]
    post = [box_pose(config, 0.40, -0.30), box_pose(config, 0.402, -0.29, 0.15)]  # on the platform post
    d = _decide("configs/tasks/task2.yaml", library, config, table + post)
    for b in range(3):
        assert d.chosen(b).sequence == ("grasp_top", "translate", "grasp_side", "insert"), b
        assert float(d.candidates[0].confidence[b]) < -10  # a_2 hopeless on the table
        # the destination is on the platform post's top, where side grasps work
        v = d.candidates[1].free_vectors[b, 0]
        assert 0.3575 < float(v[0]) < 0.4425 and -0.3425 < float(v[1]) < -0.2575 and abs(float(v[2]) - 0.06) < 1e-6
    for b in (3, 4):
        assert d.chosen(b).sequence == ("grasp_side", "insert"), b


def test_task1_transition_only_where_drop_was_not_demonstrated(library, config):
    central = [box_pose(config, 0.42, 0.0), box_pose(config, 0.45, 0.04, 0.2)]
    platform = [box_pose(config, 0.40, -0.30), box_pose(config, 0.398, -0.31, 0.15)]
    d = _decide("configs/tasks/task1.yaml", library, config, central + platform)
    for b in range(2):
        assert d.chosen(b).sequence == ("grasp_top", "drop"), b
        assert abs(float(d.relative_improvement[b])) < 1.0  # negligible difference
    for b in range(2, 4):
        assert d.chosen(b).sequence == ("grasp_top", "translate", "grasp_top", "drop"), b
