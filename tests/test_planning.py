"""Planning: sequence confidence (eq. 7–8), free-parameter optimisation (eq. 9), the decision rule."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from tptorch.planning import (
    DecisionRule, FreeSlot, Task, evaluate_sequence, optimize_free_parameters, plan_task,
    pose_from_vector, relative_improvement, soft_minimum, vector_from_pose,
)
from tptorch.skill import ConfidenceTerms


@dataclass(frozen=True)
class _Spec:
    name: str
    objects: tuple
    free_parameters: tuple = ()


class _NoPrecondition:
    def frames_of(self, name):
        return []


class Place:
    """Toy transition: moves o to the free destination d. c = c0 − |d_xy − a|²/(2σ²) − (yaw − y0)²/(2s²)."""

    def __init__(self, a, y0, sigma=0.05, s=0.3, c0=5.0):
        self.spec = _Spec("place", ("o",), ("d",))
        self.name = "place"
        self.a, self.y0, self.sigma, self.s, self.c0 = torch.tensor(a), y0, sigma, s, c0
        self.precondition = _NoPrecondition()

    def confidence(self, robot, objects, free, product_iterations=None, return_terms=False, validate=True):
        v = vector_from_pose(free["d"])
        c = self.c0 - ((v[:, :2] - self.a) ** 2).sum(-1) / (2 * self.sigma**2) - (v[:, 3] - self.y0) ** 2 / (2 * self.s**2)
        return ConfidenceTerms(c, c, {}) if return_terms else c

    def predict(self, robot, objects, free, product_iterations=None, validate=True):
        out = dict(objects)
        out["o"] = free["d"]
        return robot, out


class Pick:
    """Toy skill on o: c = c0 − |o_xy − b|²/(2σ²) − (z − z0)²/(2ζ²); changes nothing."""

    def __init__(self, b, z0, sigma=0.05, zeta=0.01, c0=5.0):
        self.spec = _Spec("pick", ("o",))
        self.name = "pick"
        self.b, self.z0, self.sigma, self.zeta, self.c0 = torch.tensor(b), z0, sigma, zeta, c0
        self.precondition = _NoPrecondition()

    def confidence(self, robot, objects, free, product_iterations=None, return_terms=False, validate=True):
        o = objects["o"]
        c = self.c0 - ((o[:, :2] - self.b) ** 2).sum(-1) / (2 * self.sigma**2) - (o[:, 2] - self.z0) ** 2 / (2 * self.zeta**2)
        return ConfidenceTerms(c, c, {}) if return_terms else c

    def predict(self, robot, objects, free, product_iterations=None, validate=True):
        return robot, dict(objects)


def _scene(B, gen):
    robot = torch.zeros(B, 8)
    robot[:, 3] = 1.0
    o = pose_from_vector(torch.cat([torch.rand(B, 2, generator=gen) * 0.3 + 0.3, torch.full((B, 1), 0.01), torch.zeros(B, 1)], -1))
    return robot, {"o": o}


def test_soft_minimum_properties(gen):
    c = torch.randn(5, 3, generator=gen) * 10
    sm = soft_minimum(c)
    assert bool((sm <= c.min(-1).values).all())
    assert torch.allclose(soft_minimum(c[:, :1]), c[:, 0])
    # appending never raises
    assert bool((soft_minimum(c) <= soft_minimum(c[:, :2])).all())


def test_sequence_confidence_single_and_appending(gen):
    robot, objects = _scene(6, gen)
    place, pick = Place([0.4, 0.2], 0.3), Pick([0.45, 0.25], 0.02)
    free = [{"d": pose_from_vector(torch.tensor([0.42, 0.22, 0.015, 0.1]).expand(6, 4))}]
    one = evaluate_sequence([place], robot, objects, free)
    assert torch.allclose(one.confidence, place.confidence(robot, objects, free[0]))
    two = evaluate_sequence([place, pick], robot, objects, free + [{}])
    assert bool((two.confidence <= one.confidence).all())
    # the second skill sees the predicted state: o moved to d
    assert torch.allclose(two.states[1][1]["o"], free[0]["d"])
    assert two.per_skill.shape == (6, 2) and len(two.states) == 3


@pytest.mark.parametrize("method", ["search", "gradient", "nelder-mead"])
def test_optimisers_find_closed_form_optimum(method, gen):
    """soft-min of two symmetric quadratics in d_xy → the midpoint; yaw → y0 (place), z → z0 (pick)."""
    a, b = torch.tensor([0.40, 0.20]), torch.tensor([0.46, 0.28])
    skills = [Place(a.tolist(), 0.3), Pick(b.tolist(), 0.03)]
    robot, objects = _scene(3, gen)
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(3, 1, 4).clone()
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method=method,
                                   scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), steps=150, learning_rate=0.1,
                                   nm_max_evaluations=2000, nm_tolerance=1e-6, generations=25)
    v = res.vectors[:, 0]
    expected = torch.cat([(a + b) / 2, torch.tensor([0.03, 0.3])])
    tol = torch.tensor([2e-3, 2e-3, 1e-3, 2e-2])
    assert bool(((v - expected).abs() < tol).all()), v
    assert bool((res.confidence >= res.initial_confidence).all())


def test_relative_improvement_uses_max():
    # Table 1, first row of task 1: c_a = 38, c_a' = 37 → keep a (with `min` it would be 4.7)
    assert relative_improvement(37.0, 38.0) == pytest.approx(-0.1)
    assert relative_improvement(19.0, -1.2) == pytest.approx(2.02)
    assert relative_improvement(37.0, -580.0) == pytest.approx(4.7)  # clamped at c_min
    rule = DecisionRule()
    c = rule.relative_improvement(torch.tensor([37.0, 19.0]), torch.tensor([38.0, -1.2]))
    assert torch.allclose(c, torch.tensor([-0.1, 2.02]))


def test_plan_task_inserts_transition_where_it_helps(gen):
    """Requested [pick] with o far from where pick was demonstrated: inserting `place` (which can put
    o at pick's favourite spot) wins; with o already there, the requested sequence is kept."""
    skills = {"pick": Pick([0.45, 0.25], 0.01, c0=5.0), "place": Place([0.45, 0.25], 0.0, sigma=0.3, c0=5.0)}
    task = Task(name="t", sequence=("pick",), transitions=(("place",),))
    robot, _ = _scene(2, gen)
    o = pose_from_vector(torch.tensor([[0.2, -0.3, 0.01, 0.0], [0.45, 0.25, 0.01, 0.0]]))
    d = plan_task(task, skills, robot, {"o": o}, method="gradient", steps=60)
    assert [c.sequence for c in d.candidates] == [("pick",), ("place", "pick"), ("pick", "place")]
    assert d.chosen(0).sequence == ("place", "pick")
    assert d.chosen(1).sequence == ("pick",)
    js = d.to_json(0)
    assert js["chosen"] == ["place", "pick"] and js["decision"]["relative_improvement"] > 1


def test_bad_input_raises(gen):
    robot, objects = _scene(2, gen)
    skills = {"pick": Pick([0.45, 0.25], 0.01)}
    with pytest.raises(ValueError, match="unknown skill"):
        plan_task(Task(name="t", sequence=("pick", "fly")), skills, robot, objects)
    with pytest.raises(ValueError, match="lacks"):
        plan_task(Task(name="t", sequence=("pick",)), skills, robot, {"b1": objects["o"]})
    with pytest.raises(ValueError, match="init: expected shape"):
        optimize_free_parameters([Place([0.4, 0.2], 0.0)], robot, objects, [FreeSlot(0, "d")], torch.zeros(2, 4))
    with pytest.raises(ValueError, match="sequence"):
        Task.from_dict({"name": "x"})
    with pytest.raises(ValueError, match="unknown key"):
        Task.from_dict({"sequence": ["a"], "sequense": []})


def test_pose_vector_roundtrip(gen):
    v = torch.cat([torch.rand(10, 3, generator=gen), (torch.rand(10, 1, generator=gen) - 0.5) * 6], -1)
    assert torch.allclose(vector_from_pose(pose_from_vector(v)), v, atol=1e-12)


# ---- with real (trained) skills -------------------------------------------------------------
from tptorch.data import Demonstration  # noqa: E402
from tptorch.manifolds.quaternion import quat_multiply  # noqa: E402
from tptorch.skill import Skill, SkillSpec  # noqa: E402
from test_skill import DOWN, _interp, _slerp_like, _yaw, make_grasp_demos  # noqa: E402


def make_translate_demos(M, generator, noise=1e-3):
    """o in hand → carried to a freely chosen destination d on the table → released → retreat."""
    demos = []
    g = lambda *s: torch.rand(*s, generator=generator)
    for _ in range(M):
        start = torch.tensor([0.35, -0.15, 0.15]) + torch.tensor([0.2, 0.3, 0.05]) * g(3)
        q0 = quat_multiply(_yaw((g(1).item() - 0.5)), DOWN)
        d_pos = torch.tensor([0.3, -0.2, 0.01]) + torch.tensor([0.3, 0.4, 0.0]) * g(3)
        d_q = _yaw((g(1).item() - 0.5) * 1.5)
        q_place = quat_multiply(d_q, DOWN)
        above = d_pos + torch.tensor([0.0, 0.0, 0.08])
        n1, n2, n3, n4 = 40 + int(10 * g(1).item()), 20, 10, 20
        pos = torch.cat([_interp(start, above, n1), _interp(above, d_pos, n2), d_pos.expand(n3, 3), _interp(d_pos, above, n4)])
        quat = torch.cat([_slerp_like(q0, q_place, n1), q_place.expand(n2 + n3 + n4, 4)])
        grip = torch.cat([torch.full((n1 + n2, 1), 0.03), _interp(torch.tensor([0.03]), torch.tensor([0.08]), n3), torch.full((n4, 1), 0.08)])
        pos = pos + noise * torch.randn(pos.shape, generator=generator)
        robot = torch.cat([pos, quat, grip], -1)
        T = robot.shape[0]
        o = torch.cat([d_pos, d_q]).expand(T, 7).clone()
        o[: n1 + n2, :3] = pos[: n1 + n2]
        o[: n1, 3:] = quat_multiply(quat[:n1], torch.tensor([0.0, 1.0, 0.0, 0.0]).expand(n1, 4))  # undo DOWN
        o[: n1, 3:] = o[: n1, 3:] / o[: n1, 3:].norm(dim=-1, keepdim=True)
        demos.append(Demonstration("translate", robot, {"o": o}, 50.0, free_parameters={"d": torch.cat([d_pos, d_q])}))
    return demos


@pytest.fixture(scope="module")
def real_skills():
    gen = torch.Generator().manual_seed(3)
    grasp, _ = Skill.fit(SkillSpec("grasp_top", ("o",), (), ("o", "r")), make_grasp_demos(9, gen), candidates=(4,))
    translate, _ = Skill.fit(SkillSpec("translate", ("o",), ("d",), ("d", "r")), make_translate_demos(12, gen), candidates=(4,))
    return {"grasp_top": grasp, "translate": translate}


def _real_scene(B, gen):
    robot = torch.cat([torch.tensor([0.45, 0.0, 0.2]).expand(B, 3) + 0.05 * torch.randn(B, 3, generator=gen),
                       DOWN.expand(B, 4), torch.full((B, 1), 0.03)], -1)
    o = torch.cat([robot[:, :3], torch.tensor([1.0, 0, 0, 0]).expand(B, 4)], -1)
    return robot, {"o": o}


def test_sequence_gradient_matches_finite_differences(real_skills, gen):
    skills = [real_skills["translate"], real_skills["grasp_top"]]
    robot, objects = _real_scene(1, gen)
    v0 = torch.tensor([[[0.42, 0.05, 0.012, 0.2]]])

    def f(v):
        from tptorch.planning.optimize import sequence_objective
        return sequence_objective(skills, robot, objects, [FreeSlot(0, "d")], v, product_iterations=4)

    assert torch.autograd.gradcheck(f, (v0.clone().requires_grad_(),), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_batched_sequence_equals_loop(real_skills, gen):
    skills = [real_skills["translate"], real_skills["grasp_top"]]
    robot, objects = _real_scene(4, gen)
    d = pose_from_vector(torch.tensor([0.42, 0.05, 0.01, 0.2]) + 0.05 * torch.randn(4, 4, generator=gen))
    batched = evaluate_sequence(skills, robot, objects, [{"d": d}, {}])
    for b in range(4):
        one = evaluate_sequence(skills, robot[b : b + 1], {"o": objects["o"][b : b + 1]}, [{"d": d[b : b + 1]}, {}])
        assert torch.allclose(one.confidence, batched.confidence[b : b + 1], atol=1e-8)


def test_our_optimisers_not_worse_than_nelder_mead_on_real_skills(real_skills, gen):
    skills = [real_skills["translate"], real_skills["grasp_top"]]
    robot, objects = _real_scene(2, gen)
    from tptorch.planning.decision import rough_estimate

    slots = [FreeSlot(0, "d")]
    init, scale = rough_estimate(skills, slots, robot, objects)
    base = optimize_free_parameters(skills, robot, objects, slots, init, method="nelder-mead", scale=scale)
    for method in ("search", "gradient"):
        ours = optimize_free_parameters(skills, robot, objects, slots, init, method=method, scale=scale)
        # Not the README's 1e-6: on these synthetic skills (K = 4, a narrow ridge of c over d) the
        # default search's 6 generations end 0.03 nats and Adam's 40 steps 0.008 nats below
        # Nelder–Mead's optimum. The 1e-6 agreement on the shipped skills is checked on Table 1
        # (tests/test_cli_commands.py, slow).
        assert bool((ours.confidence >= base.confidence - 0.05).all()), (method, ours.confidence, base.confidence)
        assert bool((ours.confidence >= ours.initial_confidence).all())
