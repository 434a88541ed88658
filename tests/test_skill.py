"""Tests of tptorch.skill: spec validation, training on synthetic demonstrations, confidence,
prediction, batching, gradients, save/load and automatic frame choice."""

from __future__ import annotations

import math

import pytest
import torch

# Two cores shared by several test runs: more than one intra-op thread only adds contention.
torch.set_num_threads(1)

from tptorch.data import Demonstration
from tptorch.manifolds import ROBOT
from tptorch.manifolds.quaternion import quat_multiply, rotvec_to_quat
from tptorch.skill import Skill, SkillFormatError, SkillSpec, choose_frames

DOWN = torch.tensor([0.0, 1.0, 0.0, 0.0])  # gripper pointing down: 180° about x


def _yaw(angle):
    return rotvec_to_quat(torch.tensor([0.0, 0.0, float(angle)]))


def _interp(a, b, n):
    s = torch.linspace(0, 1, n)[:, None]
    s = 0.5 - 0.5 * torch.cos(math.pi * s)  # smooth start/stop
    return a + s * (b - a)


def _slerp_like(qa, qb, n):
    """Geodesic interpolation on S^3 via the manifold."""
    from tptorch.manifolds import UnitQuaternion
    S = UnitQuaternion()
    v = S.log(qa, qb)
    s = torch.linspace(0, 1, n)[:, None]
    s = 0.5 - 0.5 * torch.cos(math.pi * s)
    return S.exp(qa.expand(n, 4), s * v)


def make_grasp_demos(M, generator, *, skill="grasp_top", noise=1e-3):
    """Scripted top grasps: start anywhere → above o → down → close → lift (o lifted with the hand).

    The grasp geometry is fixed in o's frame, so a model with frames {o, r} explains it."""
    demos = []
    for m in range(M):
        g = lambda *s: torch.rand(*s, generator=generator)
        o_pos = torch.tensor([0.3, -0.2, 0.01]) + torch.tensor([0.3, 0.4, 0.0]) * g(3)
        o_yaw = (g(1).item() - 0.5) * 1.5
        o_q = _yaw(o_yaw)
        start = torch.tensor([0.3, -0.1, 0.35]) + torch.tensor([0.2, 0.3, 0.1]) * g(3)
        q_start = quat_multiply(_yaw((g(1).item() - 0.5)), DOWN)
        q_grasp = quat_multiply(o_q, DOWN)
        n1, n2, n3, n4 = [int(n) for n in (40 + 20 * g(1).item(), 20 + 8 * g(1).item(), 12, 20 + 8 * g(1).item())]
        above = o_pos + torch.tensor([0.0, 0.0, 0.10])
        lift = o_pos + torch.tensor([0.0, 0.0, 0.12])
        pos = torch.cat([_interp(start, above, n1), _interp(above, o_pos, n2), o_pos.expand(n3, 3),
                         _interp(o_pos, lift, n4)])
        quat = torch.cat([_slerp_like(q_start, q_grasp, n1), q_grasp.expand(n2 + n3 + n4, 4)])
        grip = torch.cat([torch.full((n1 + n2, 1), 0.08), _interp(torch.tensor([0.08]), torch.tensor([0.03]), n3),
                          torch.full((n4, 1), 0.03)])
        pos = pos + noise * torch.randn(pos.shape, generator=generator)
        robot = torch.cat([pos, quat, grip], -1)
        T = robot.shape[0]
        o_traj = torch.cat([o_pos, o_q]).expand(T, 7).clone()
        o_traj[-n4:, :3] = pos[-n4:] - pos[-n4] + o_pos  # lifted with the hand
        b_pose = torch.cat([torch.tensor([0.5, 0.3, 0.0]) + 0.05 * g(3), _yaw(g(1).item())])
        demos.append(Demonstration(skill, robot, {"o": o_traj, "b": b_pose.expand(T, 7).clone()}, 50.0))
    return demos


SPEC = SkillSpec("grasp_top", ("o",), (), ("o", "r"))


@pytest.fixture(scope="module")
def trained():
    gen = torch.Generator().manual_seed(0)
    demos = make_grasp_demos(9, gen)
    skill, report = Skill.fit(SPEC, demos, candidates=(3, 4, 5, 6))
    return skill, report, demos


def _scene(demos):
    robot = torch.stack([d.robot[0] for d in demos])
    objects = {"o": torch.stack([d.objects["o"][0] for d in demos]),
               "b": torch.stack([d.objects["b"][0] for d in demos])}
    return robot, objects


def test_spec_validation():
    with pytest.raises(ValueError, match=r"frames: skill 'x' names unknown frame\(s\) \['b9'\]"):
        SkillSpec("x", ("o",), (), ("o", "b9"))
    with pytest.raises(ValueError, match="reserved"):
        SkillSpec("x", ("r",), (), ("r",))
    with pytest.raises(ValueError, match="frames: skill 'x' needs at least one frame"):
        SkillSpec("x", ("o",), (), ())
    s = SkillSpec("translate", ["o"], ["d"], ["d", "r"])
    assert s.frames == ("d", "r") and s.targets == ("o", "d")
    assert SkillSpec.from_dict(s.to_dict()) == s


def test_fit_report_and_state_sequences(trained):
    skill, report, demos = trained
    assert report["chosen_k"] == skill.n_components and report["chosen_k"] in (3, 4, 5, 6)
    assert len(report["bic"]) == 4 and report["n_demonstrations"] == 9
    h = report["loglik_history"][:, report["candidates"].index(report["chosen_k"]), 0]
    # Generalised EM (README): an M-step update that would lower its term of the objective is not
    # taken, so the log-likelihood never decreases, on S^3 too (rounding: 1e-12 nats per sample).
    assert bool((h.diff() >= -1e-12).all()), float(h.diff().min())
    assert h[-1] > h[0] + 0.1
    from tptorch.skill import demo_sequences
    for s in demo_sequences(SPEC, demos):
        states = skill.trajectory.state_sequence(s)
        assert states[0] == 0 and bool((states.diff() >= 0).all())


def test_confidence_terms_batch_and_sensitivity(trained):
    skill, _, demos = trained
    robot, objects = _scene(demos)
    res = skill.confidence(robot, objects, return_terms=True)
    assert res.total.shape == (9,) and set(res.precondition_terms) == {"o"}
    torch.testing.assert_close(res.total, res.trajectory_term + res.precondition_terms["o"])
    # batched == looped
    for b in range(3):
        single = skill.confidence(robot[b:b + 1], {k: v[b:b + 1] for k, v in objects.items()})
        torch.testing.assert_close(single, res.total[b:b + 1], atol=1e-9, rtol=0)
    # an object 40 cm below and away from any demonstrated relation is much less likely
    far = dict(objects)
    far["o"] = objects["o"].clone()
    far["o"][:, :3] += torch.tensor([0.4, 0.4, -0.3])
    assert bool((skill.confidence(robot, far) < res.total - 10).all())
    # trajectory term = log Σ π_k N(ξ | world_k)
    world = skill.world_components(robot, objects)
    assert world.batch_shape == (9, skill.n_components)
    ref = torch.logsumexp(world.log_prob(robot[:, None]) + skill.log_priors, -1)
    torch.testing.assert_close(res.trajectory_term, ref)


def test_predict(trained):
    skill, _, demos = trained
    robot, objects = _scene(demos)
    robot_final, objects_final = skill.predict(robot, objects)
    assert robot_final.shape == (9, 8)
    assert objects_final["b"] is objects["b"]  # not in O_a: unchanged
    true_final = torch.stack([d.objects["o"][-1] for d in demos])
    assert float((objects_final["o"][:, :3] - true_final[:, :3]).norm(dim=-1).max()) < 0.01
    # the robot's final state: its effect model predicts where the demonstrations ended
    true_robot = torch.stack([d.robot[-1] for d in demos])
    assert float((robot_final[:, :3] - true_robot[:, :3]).norm(dim=-1).max()) < 0.01
    assert float(ROBOT.dist(robot_final, true_robot).max()) < 0.05
    # the paper's rule, the mean of the last component, is centimetres short of it
    import tptorch.skill as skill_module

    skill_module.ROBOT_PREDICTION = "last_component"
    try:
        paper_final, _ = skill.predict(robot, objects)
    finally:
        skill_module.ROBOT_PREDICTION = "effect"
    torch.testing.assert_close(paper_final, skill.world_components(robot, objects)[:, -1].mean)


def test_confidence_gradient(trained):
    skill, _, demos = trained
    robot, objects = _scene(demos[:2])
    pos = objects["o"][:, :3].clone().requires_grad_(True)

    def f(p):
        o = torch.cat([p, objects["o"][:, 3:]], -1)
        return skill.confidence(robot, {"o": o}, product_iterations=3, validate=False)

    assert torch.autograd.gradcheck(f, (pos,), eps=1e-6, atol=1e-4)


def test_save_load_roundtrip_and_errors(trained, tmp_path):
    skill, _, demos = trained
    robot, objects = _scene(demos)
    path = skill.save(tmp_path / "grasp_top.skill")
    assert [p.name for p in tmp_path.iterdir()] == ["grasp_top.skill"]  # no temporary left behind
    loaded = Skill.load(path, expected_name="grasp_top")
    assert loaded.spec == skill.spec and loaded.n_components == skill.n_components
    torch.testing.assert_close(loaded.confidence(robot, objects), skill.confidence(robot, objects), atol=0, rtol=0)
    for a, b in zip(loaded.predict(robot, objects)[0], skill.predict(robot, objects)[0]):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    torch.testing.assert_close(loaded.dynamics.duration_mean, skill.dynamics.duration_mean, atol=0, rtol=0)
    with pytest.raises(SkillFormatError, match="holds skill 'grasp_top', expected 'drop'"):
        Skill.load(path, expected_name="drop")
    corrupt = tmp_path / "corrupt.skill"
    corrupt.write_bytes(path.read_bytes()[:200])
    with pytest.raises(SkillFormatError, match="not a readable tptorch skill file"):
        Skill.load(corrupt)
    foreign = tmp_path / "foreign.skill"
    torch.save({"format": "tptorch.skill", "format_version": 99}, foreign)
    with pytest.raises(SkillFormatError, match="format_version 99 is not supported"):
        Skill.load(foreign)
    payload = torch.load(path, weights_only=True)
    payload["n_components"] += 1
    torch.save(payload, foreign)
    with pytest.raises(SkillFormatError, match="contents do not match"):
        Skill.load(foreign)


def test_bad_input_raises(trained):
    skill, _, demos = trained
    gen = torch.Generator().manual_seed(3)
    with pytest.raises(ValueError, match="at least 3 are needed"):
        Skill.fit(SPEC, demos[:2])
    other = make_grasp_demos(3, gen)
    other[1] = Demonstration("grasp_top", other[1].robot, {"o": other[1].objects["o"]}, 50.0)
    with pytest.raises(ValueError, match=r"demonstrations\[1\].objects"):
        Skill.fit(SPEC, other)
    with pytest.raises(ValueError, match=r"skill 'grasp_top' needs objects \['o2'\]"):
        Skill.fit(SkillSpec("grasp_top", ("o2",), (), ("o2", "r")), demos)
    robot, objects = _scene(demos)
    bad = robot.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="robot.*NaN"):
        skill.confidence(bad, objects)
    bad = dict(objects)
    bad["o"] = objects["o"].clone()
    bad["o"][0, 3:] *= 2
    with pytest.raises(ValueError, match="unit norm"):
        skill.confidence(robot, bad)
    with pytest.raises(ValueError, match="needs the pose of 'o'"):
        skill.predict(robot, {"b": objects["b"]})


def test_choose_frames_prefers_object_frame(trained):
    _, _, demos = trained
    spec, report = choose_frames(SPEC, demos, [("o", "r"), ("r",)], n_components=4, folds=3)
    assert set(report["scores"]) == {("o", "r"), ("r",)}
    assert "o" in spec.frames  # the grasp is fixed relative to o: without it the model cannot generalise
    assert report["scores"][("o", "r")] > report["scores"][("r",)]


def test_spec_from_config(tmp_path):
    spec = SkillSpec.from_config("configs/skills/grasp_side.yaml")
    assert (spec.name, spec.objects, spec.frames) == ("grasp_side", ("o", "platform"), ("o", "r", "platform"))
    cfg = tmp_path / "s.yaml"
    cfg.write_text("data: {skill: translate, objects: [o], free_parameters: [d], frames: all}\n")
    assert SkillSpec.from_config(cfg).frames == ("o", "d", "r")
    cfg.write_text("data: {skill: translate, objects: [o], frames: auto}\n")
    with pytest.raises(ValueError, match="frames"):
        SkillSpec.from_config(cfg)
    with pytest.raises(FileNotFoundError):
        SkillSpec.from_config(tmp_path / "missing.yaml")
