"""The decision rule's floor mode (a hopeless request never beats a far better alternative) and the
largest-margin choice of free parameters."""

from __future__ import annotations

import pytest
import torch

from tptorch.planning import DecisionRule, FreeSlot, Task, optimize_free_parameters, plan_task, pose_from_vector
from tptorch.skill import ConfidenceTerms
from test_planning import Pick, Place, _scene, _Spec, _NoPrecondition  # noqa: E402  (toy skills)


class Fixed:
    """Toy skill whose confidence is a constant ``c`` and that changes nothing (like a first grasp
    whose confidence does not depend on where the box goes next)."""

    def __init__(self, c, name="fixed"):
        self.spec = _Spec(name, ("o",))
        self.name = name
        self.c = c
        self.precondition = _NoPrecondition()

    def confidence(self, robot, objects, free, product_iterations=None, return_terms=False, validate=True):
        c = torch.full((robot.shape[0],), float(self.c), dtype=robot.dtype)
        return ConfidenceTerms(c, c, {}) if return_terms else c

    def predict(self, robot, objects, free, product_iterations=None, validate=True):
        return robot, dict(objects)


def test_floor_mode_takes_a_far_better_alternative_of_a_hopeless_request():
    paper, floor = DecisionRule(mode="paper"), DecisionRule()
    assert floor.mode == "floor"
    c_req = torch.tensor([-3000.0, 38.0, -3000.0, -15.0, -12.0, 5.0])
    c_alt = torch.tensor([-5.0, 37.0, -2995.0, 12.0, -5.0, 25.0])
    # (1) issue's case: RI = (−5 + 10) / 10 = 0.5 → paper keeps a; a is below the floor and a' beats it by 2995 → a'
    # (2) Table 1's first row: both keep a; (3) both hopeless, a' better by 5 < α: keep
    # (4) RI = 2.2: both take a'; (5) below floor, better by 7 < α: keep; (6) RI = 2: both take a'
    assert paper.prefer_alternative(c_alt, c_req).tolist() == [False, False, False, True, False, True]
    assert floor.prefer_alternative(c_alt, c_req).tolist() == [True, False, False, True, False, True]
    # above the floor the two modes agree everywhere
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1000, generator=g) * 100 - 10
    b = torch.rand(1000, generator=g) * 200 - 100
    assert torch.equal(paper.prefer_alternative(b, a), floor.prefer_alternative(b, a))
    with pytest.raises(ValueError, match="mode"):
        DecisionRule(mode="min")


def test_plan_task_floor_rule_picks_alternative_where_paper_keeps_request(gen):
    """pick far from its demonstrated spot (c ≈ −68) vs. place·pick with pick just below c_min + α."""
    skills = {"pick": Pick([0.45, 0.25], 0.01, sigma=0.05, c0=5.0),
              "place": Place([0.45, 0.25], 0.0, sigma=0.3, c0=5.0),
              "weak": Fixed(-8.0, "weak")}
    task = Task(name="t", sequence=("pick",), alternatives=(("weak", "place", "pick"),))
    robot, _ = _scene(1, gen)
    o = pose_from_vector(torch.tensor([[0.2, -0.3, 0.01, 0.0]]))
    kw = dict(method="search", search=False, robust_tolerance=None)
    d_floor = plan_task(task, skills, robot, {"o": o}, **kw)
    d_paper = plan_task(task, skills, robot, {"o": o}, rule=DecisionRule(mode="paper"), **kw)
    c_req, c_alt = float(d_floor.candidates[0].confidence[0]), float(d_floor.candidates[1].confidence[0])
    assert c_req < -30 and -10 < c_alt < 0  # RI < 1 but a' is far above a hopeless a
    assert d_paper.chosen(0).kind == "requested"
    assert d_floor.chosen(0).kind == "alternative"
    assert d_floor.to_json(0)["decision"]["rule_mode"] == "floor"


def test_robust_refinement_finds_the_largest_margin_destination(gen):
    """fixed(c = 0) · place(a) · pick(b): c_a ≈ 0 wherever place and pick are both confident, so the
    plain optimum is anywhere in that plateau; the largest margin min(c_place, c_pick) is at the
    midpoint of a and b (equal σ) with yaw → y0, where both equal c0 − |a − b|²/(8σ²)."""
    a, b = torch.tensor([0.40, 0.20]), torch.tensor([0.48, 0.26])
    sigma, c0 = 0.05, 60.0  # exp(−c0) below float64 resolution: c_a is exactly 0 on the plateau
    skills = [Fixed(0.0), Place(a.tolist(), 0.3, sigma=sigma, c0=c0), Pick(b.tolist(), 0.01, sigma=sigma, c0=c0)]
    robot, objects = _scene(3, gen)
    init = torch.tensor([0.38, 0.18, 0.01, 0.0]).expand(3, 1, 4).clone()  # near a: confident already
    project = lambda v: torch.cat([v[..., :2], torch.full_like(v[..., 2:3], 0.01), v[..., 3:]], -1)  # noqa: E731
    kw = dict(method="search", scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), project=project, generations=20,
              generator=torch.Generator().manual_seed(0))
    plain = optimize_free_parameters(skills, robot, objects, [FreeSlot(1, "d")], init, **kw)
    robust = optimize_free_parameters(skills, robot, objects, [FreeSlot(1, "d")], init, robust_tolerance=0.5, **kw)
    mid = (a + b) / 2
    v = robust.vectors[:, 0]
    assert bool(((v[:, :2] - mid).norm(dim=-1) < 3e-3).all()), v
    assert bool(((v[:, 3] - 0.3).abs() < 3e-2).all()), v
    assert bool((robust.confidence >= plain.confidence - 0.5).all())
    # the plain optimum sits elsewhere on the plateau (its margin is smaller)
    margin_mid = c0 - float(((a - b) ** 2).sum()) / (8 * sigma**2)
    place_c = skills[1].confidence(robot, objects, {"d": plain.poses[:, 0]})
    o_plain = {"o": plain.poses[:, 0]}
    pick_c = skills[2].confidence(robot, o_plain, {})
    assert bool((torch.minimum(place_c, pick_c) < margin_mid - 0.5).any())
    with pytest.raises(ValueError, match="robust_tolerance"):
        optimize_free_parameters(skills, robot, objects, [FreeSlot(1, "d")], init, robust_tolerance=-1.0, **kw)


def test_decision_json_reports_calibrated_success_probability(gen):
    from tptorch.calibration import SuccessCalibration

    skills = {"pick": Pick([0.45, 0.25], 0.01, c0=5.0), "place": Place([0.45, 0.25], 0.0, sigma=0.3, c0=5.0)}
    task = Task(name="t", sequence=("pick",), transitions=(("place",),))
    robot, _ = _scene(2, gen)
    o = pose_from_vector(torch.tensor([[0.2, -0.3, 0.01, 0.0], [0.45, 0.25, 0.01, 0.0]]))
    cal = SuccessCalibration.fit([-50.0, -20.0, -5.0, 0.0, 3.0, 5.0], [False, False, True, False, True, True])
    d = plan_task(task, skills, robot, {"o": o}, method="search", calibration=cal)
    for b in range(2):
        for js in d.to_json(b)["candidates"]:
            assert js["success_probability"] == pytest.approx(float(cal.predict(js["confidence"])), abs=1e-4)
    # the far box's requested pick is hopeless, its calibrated probability the lowest block's
    assert d.to_json(0)["candidates"][0]["success_probability"] == pytest.approx(float(cal.probability[0]), abs=1e-4)
    plain = plan_task(task, skills, robot, {"o": o}, method="search")
    assert all(js["success_probability"] is None for js in plain.to_json(0)["candidates"])
