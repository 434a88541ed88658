"""tptorch.planning.batch: streamed batch planning and confidence-only evaluation against the
single batched calls they are built from."""

import pytest
import torch

from tptorch.experiments.scenes import box_pose, planning_scene, resting_projection
from tptorch.planning import load_task, plan_task
from tptorch.planning.batch import fixed_confidences, plan_scenes
from tptorch.planning.decision import _slots, rough_estimate
from tptorch.planning.free_parameters import pose_from_vector
from tptorch.planning.sequence import evaluate_sequence


def _poses(config, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return box_pose(config, 0.35 + 0.25 * torch.rand(n, generator=g), -0.15 + 0.3 * torch.rand(n, generator=g),
                    torch.rand(n, generator=g) - 0.5)


def test_fixed_confidences_equal_the_sequences_at_the_rough_estimate(library, config):
    task = load_task("configs/tasks/task2.yaml")
    poses = _poses(config, 7)
    robot, objects = planning_scene(config, poses)
    sequences, c = fixed_confidences(task, library, robot, objects, chunk=3)
    assert sequences[0] == tuple(task.sequence) and c.shape == (7, 1 + len(task.alternatives))
    for k, seq in enumerate(sequences):
        sks = [library[n] for n in seq]
        slots = _slots(sks)
        free = None
        if slots:
            init, _ = rough_estimate(sks, slots, robot, objects)
            free = [{} for _ in sks]
            for s, slot in enumerate(slots):
                free[slot.step][slot.name] = pose_from_vector(init)[:, s]
        expected = evaluate_sequence(sks, robot, objects, free, validate=False).confidence
        torch.testing.assert_close(c[:, k], expected, rtol=1e-9, atol=1e-9)


def test_plan_scenes_chunks_equal_one_batched_call_per_chunk(library, config):
    task = load_task("configs/tasks/task1.yaml")
    poses = _poses(config, 5, seed=1)
    project = resting_projection(config)
    robot, objects = planning_scene(config, poses)
    out = list(plan_scenes(task, library, robot, objects, chunk=3, share=False, label="o",
                           progress=False, seed=4, project=project))
    assert [js["scene"] for js in out] == list(range(5)) and [js["chunk"] for js in out] == [0, 0, 0, 1, 1]
    for k, (i0, i1) in enumerate(((0, 3), (3, 5))):
        robot, objects = planning_scene(config, poses[i0:i1])
        ref = plan_task(task, library, robot, objects, generator=torch.Generator().manual_seed(4 + k), project=project)
        for b in range(i1 - i0):
            js, expected = out[i0 + b], ref.to_json(b)
            assert js["chosen"] == expected["chosen"]
            assert js["object_pose"] == pytest.approx(poses[i0 + b].tolist(), abs=1e-5)
            assert [c["confidence"] for c in js["candidates"]] == pytest.approx(
                [c["confidence"] for c in expected["candidates"]], rel=1e-9, abs=1e-9)


def test_plan_scenes_rejects_bad_chunks_and_poses(library, config):
    task = load_task("configs/tasks/task1.yaml")
    robot, objects = planning_scene(config, _poses(config, 2))
    with pytest.raises(ValueError, match="chunk"):
        next(plan_scenes(task, library, robot, objects, chunk=0))
    with pytest.raises(ValueError, match="robot"):
        next(plan_scenes(task, library, torch.zeros(8), objects))
    with pytest.raises(ValueError, match=r"objects\['o'\]"):
        next(plan_scenes(task, library, robot, {**objects, "o": objects["o"][:1]}))
