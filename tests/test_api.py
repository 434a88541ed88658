"""The public API (import tptorch as tp): every name resolves, and states as people have them
(numpy, lists, float32, unbatched, broadcast batches) give the values of the batched float64 call."""

from pathlib import Path

import numpy as np
import pytest
import torch

import tptorch as tp

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def skills():
    out = {}
    for name, objs, frames in (("grasp_top", ("o",), ("o", "r")), ("drop", ("o", "b2"), ("b2", "r"))):
        demos = tp.load_demonstrations(ROOT / "assets" / "demos" / f"{name}.npz")[:8]
        out[name], _ = tp.Skill.fit(tp.SkillSpec(name, objs, (), frames), demos, 4)
    return out


def test_every_public_name_resolves():
    for name in tp.__all__:
        assert getattr(tp, name) is not None
    assert tp.Skill.__module__ == "tptorch.skill" and tp.from_arrays.__module__ == "tptorch.data.arrays"
    with pytest.raises(AttributeError):
        tp.no_such_name


def _scene(x):
    cfg, robot, objects = tp.scene(poses={"o": [float(x), 0.02, 0.01, 0.2]})
    return robot, objects


def test_numpy_float32_unbatched_equal_the_batched_call(skills):
    s = skills["grasp_top"]
    robot, objects = _scene(0.45)
    ref = s.confidence(robot, objects)  # (1,) float64 tensors
    assert ref.shape == (1,)
    r32 = robot[0].numpy().astype(np.float32)
    o_list = {k: v[0].tolist() for k, v in objects.items()}
    c = s.confidence(r32, o_list)
    assert c.shape == () and c.dtype == torch.float64
    assert float(c) == pytest.approx(float(ref[0]), abs=1e-3)  # float32 inputs: ~1e-7 relative
    c64 = s.confidence(robot[0].numpy(), {k: v[0].numpy() for k, v in objects.items()})
    assert float(c64) == float(ref[0])


def test_one_robot_state_broadcasts_over_object_poses(skills):
    s = skills["drop"]
    xs = [0.4, 0.45, 0.5, 0.55, 0.6, 0.35]
    scenes = [_scene(x) for x in xs]
    robot = scenes[0][0][0]  # (8,)
    objects = {k: torch.cat([sc[1][k] for sc in scenes]).reshape(2, 3, 7) for k in scenes[0][1]}
    c = s.confidence(robot, objects)
    assert c.shape == (2, 3)
    each = torch.stack([s.confidence(r, o)[0] for r, o in scenes]).reshape(2, 3)
    assert torch.allclose(c, each, rtol=1e-12, atol=1e-12)
    terms = s.confidence(robot, objects, return_terms=True)
    assert terms.total.shape == (2, 3) and terms.precondition_terms["o"].shape == (2, 3)
    r_final, o_final = s.predict(robot.tolist(), objects)
    assert r_final.shape == (2, 3, 8) and o_final["o"].shape == (2, 3, 7)


def test_sequence_and_plan_take_plain_inputs(skills):
    robot, objects = _scene(0.45)
    ref = tp.evaluate_sequence([skills["grasp_top"], skills["drop"]], robot, objects).confidence
    plain = tp.evaluate_sequence([skills["grasp_top"], skills["drop"]], robot[0].tolist(),
                                 {k: v[0].numpy() for k, v in objects.items()})
    assert plain.confidence.shape == () and float(plain.confidence) == float(ref[0])
    assert plain.per_skill.shape == (2,)
    d = tp.plan({"name": "t", "sequence": ["grasp_top", "drop"]}, skills, robot[0].numpy(),
                {k: v[0].numpy().astype(np.float32) for k, v in objects.items()})
    assert d.to_json(0)["chosen"] == ["grasp_top", "drop"]


def test_bad_shapes_name_the_field(skills):
    robot, objects = _scene(0.45)
    with pytest.raises(ValueError, match=r"objects\['o'\]: expected shape \(\.\.\., 7\)"):
        skills["grasp_top"].confidence(robot[0], {**{k: v[0] for k, v in objects.items()}, "o": [0.5, 0.0, 0.01]})
    with pytest.raises(ValueError, match="do not broadcast"):
        skills["grasp_top"].confidence(robot.expand(3, 8), {k: v.expand(2, 7) for k, v in objects.items()})
    # Already-batched float64 tensors of the wrong width are checked too (not only other inputs).
    with pytest.raises(ValueError, match=r"robot: expected shape \(\.\.\., 8\)"):
        skills["grasp_top"].confidence(robot[:, :7].contiguous(), objects)
