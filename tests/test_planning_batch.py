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


def test_decision_json_is_to_json_for_every_scene(library, config):
    """The per-chunk serialiser builds exactly Decision.to_json(b) (same keys, order, floats)."""
    from tptorch.calibration import SuccessCalibration
    from tptorch.planning.batch import decision_json

    task = load_task("configs/tasks/task2.yaml")
    robot, objects = planning_scene(config, _poses(config, 6, seed=3))
    decision = plan_task(task, library, robot, objects, generator=torch.Generator().manual_seed(1),
                         project=resting_projection(config), population=8, generations=2)
    for calibration in (None, SuccessCalibration.fit([-50.0, -5.0, 0.0, 5.0, 20.0], [0, 0, 1, 1, 1])):
        decision.calibration = calibration
        fast = decision_json(decision, first_scene=10)
        assert len(fast) == 6
        for b, js in enumerate(fast):
            assert list(js)[0] == "scene" and js.pop("scene") == 10 + b
            ref = decision.to_json(b)
            assert js == ref and list(js) == list(ref)
            assert [list(c) for c in js["candidates"]] == [list(c) for c in ref["candidates"]]


def test_search_objective_without_the_last_prediction_keeps_every_confidence(library, config):
    """predict_last=False drops only the state after the last skill."""
    task = load_task("configs/tasks/task2.yaml")
    robot, objects = planning_scene(config, _poses(config, 5, seed=2))
    sks = [library[n] for n in task.alternatives[0]]
    slots = _slots(sks)
    init, _ = rough_estimate(sks, slots, robot, objects)
    free = [{} for _ in sks]
    free[slots[0].step][slots[0].name] = pose_from_vector(init + 0.01)[:, 0]
    full = evaluate_sequence(sks, robot, objects, free, validate=False)
    short = evaluate_sequence(sks, robot, objects, free, validate=False, predict_last=False)
    assert len(full.states) == len(sks) + 1 and len(short.states) == len(sks)
    torch.testing.assert_close(short.per_skill, full.per_skill, rtol=0, atol=0)
    torch.testing.assert_close(short.confidence, full.confidence, rtol=0, atol=0)
    for (r1, o1), (r2, o2) in zip(short.states, full.states):
        assert torch.equal(r1, r2) and all(torch.equal(o1[k], o2[k]) for k in o1)
