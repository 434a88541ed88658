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


def test_bounded_search_stops_only_at_the_bound(library, config):
    """bound_tolerance: c_a never exceeds the soft minimum of the skills before the first free one;
    scenes that start within the tolerance keep their start, the others are searched; with an
    unreachable bound the bounded search is the plain search, draw for draw."""
    import math

    from tptorch.planning.optimize import _Objective, _batched_search, optimize_free_parameters
    from tptorch.planning.sequence import soft_minimum

    task = load_task("configs/tasks/task2.yaml")
    robot, objects = planning_scene(config, _poses(config, 12, seed=5))
    project = resting_projection(config)
    sks = [library[n] for n in task.alternatives[0]]
    slots = _slots(sks)
    init, scale = rough_estimate(sks, slots, robot, objects)
    opts = dict(scale=scale, project=project, population=8, generations=2)
    plain = optimize_free_parameters(sks, robot, objects, slots, init, generator=torch.Generator().manual_seed(3), **opts)
    tol = 1e-6
    bounded = optimize_free_parameters(sks, robot, objects, slots, init, generator=torch.Generator().manual_seed(3),
                                       bound_tolerance=tol, **opts)
    prefix = evaluate_sequence(sks[: slots[0].step], robot, objects, validate=False).per_skill
    ceiling = soft_minimum(prefix)
    assert bool((plain.confidence <= ceiling + 1e-9).all()) and bool((bounded.confidence <= ceiling + 1e-9).all())
    settled = bounded.initial_confidence >= ceiling - tol
    assert bool(settled.any())  # the shipped skills reach the bound at many poses
    torch.testing.assert_close(bounded.vectors[settled], project(init)[settled], rtol=0, atol=1e-12)
    assert bool((bounded.confidence[settled] >= plain.confidence[settled] - tol).all())
    # unreachable bound: the same draws and the same result as the plain search
    objective = _Objective(sks, robot, objects, slots, project=project)
    low, high = torch.tensor([0.15, -0.6, 0.0, -math.pi]), torch.tensor([0.8, 0.6, 0.2, math.pi])
    args = (objective, init, scale, low, high, 8, 2, 3, None, 4096)
    v1, n1 = _batched_search(*args, torch.Generator().manual_seed(7), 1.0)
    v2, n2 = _batched_search(*args, torch.Generator().manual_seed(7), 1.0,
                             torch.full((12,), math.inf), torch.zeros(12, dtype=torch.bool))
    assert torch.equal(v1, v2) and n1 == n2
    with pytest.raises(ValueError, match="bound_tolerance"):
        optimize_free_parameters(sks, robot, objects, slots, init, bound_tolerance=-1.0, **opts)


@pytest.mark.parametrize("search", [True, False])
def test_shared_plan_scenes_equal_plan_task_per_chunk(library, config, search):
    """The shared (many-scene) path, with and without the insertion search: every streamed line is
    plan_task's decision on its chunk with the shared starts, the refinement and the bound, scene
    index first."""
    from tptorch.planning import batch

    task = load_task("configs/tasks/task2.yaml")
    poses = _poses(config, 30, seed=6)
    project = resting_projection(config)
    robot, objects = planning_scene(config, poses)
    out = list(plan_scenes(task, library, robot, objects, chunk=16, share=True, label="o", progress=False,
                           seed=2, project=project, search=search))
    assert [js["scene"] for js in out] == list(range(30)) and all(next(iter(js)) == "scene" for js in out)
    assert len(out[0]["candidates"]) == (4 if search else 2)
    options = dict(project=project, search=search)
    candidates = batch._shared_candidates(task, library, robot, objects, 2, options)  # a full search
    options["bound_tolerance"] = batch.BOUND_TOLERANCE
    for k, i0 in enumerate((0, 16)):
        i1 = min(30, i0 + 16)
        r, o = planning_scene(config, poses[i0:i1])
        ref = plan_task(task, library, r, o, generator=torch.Generator().manual_seed(2 + k), candidates=candidates,
                        **options, **batch.REFINE)
        for b in range(i1 - i0):
            js, expected = dict(out[i0 + b]), ref.to_json(b)
            assert js["chosen"] == expected["chosen"]
            for c, e in zip(js["candidates"], expected["candidates"]):
                assert c["confidence"] == pytest.approx(e["confidence"], rel=1e-9, abs=1e-9)
                assert c["free_parameters"] == e["free_parameters"]


def test_shared_skill_evaluations_reuse_only_identical_inputs(library, config):
    """The memo returns a skill's stored result for state tensors of the same values (also other
    tensors, also after a copy), and recomputes after an in-place change and outside the block."""
    from unittest import mock

    from tptorch.planning.sequence import shared_skill_evaluations

    robot, objects = planning_scene(config, _poses(config, 4, seed=8))
    sks = [library["grasp_side"], library["insert"]]
    ref = evaluate_sequence(sks, robot, objects, validate=False)
    calls = []
    original = type(sks[0]).evaluate

    def counted(self, *a, **k):
        calls.append(self.name)
        return original(self, *a, **k)

    with mock.patch.object(type(sks[0]), "evaluate", counted), shared_skill_evaluations():
        first = evaluate_sequence(sks, robot, objects, validate=False)
        again = evaluate_sequence(sks, robot.clone(), {k: v.clone() for k, v in objects.items()}, validate=False)
        assert calls == ["grasp_side", "insert"]  # equal values: reused
        assert again.terms[0] is first.terms[0] and torch.equal(again.confidence, ref.confidence)
        evaluate_sequence(sks, robot + 1e-9, objects, validate=False)  # other values
        assert calls == ["grasp_side", "insert"] * 2
        moved = robot.clone()
        before = evaluate_sequence(sks[:1], moved, objects, validate=False)
        assert len(calls) == 4  # the values of robot: reused
        moved[:, 0] += 0.05  # in place: the stored result no longer applies
        after = evaluate_sequence(sks[:1], moved, objects, validate=False)
        assert calls[4:] == ["grasp_side"]
        assert not torch.equal(before.confidence, after.confidence)
    calls.clear()
    with mock.patch.object(type(sks[0]), "evaluate", counted):  # outside the block: no memo
        evaluate_sequence(sks, robot, objects, validate=False)
        evaluate_sequence(sks, robot, objects, validate=False)
    assert calls == ["grasp_side", "insert"] * 2
