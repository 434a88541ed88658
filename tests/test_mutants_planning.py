"""Tests written against mutants of tptorch.planning (optimize, batch, decision, sequence) that
survived scripts/mutation.sh (see docs/testing.md, "Mutation testing").

Expected values come from elsewhere than the code under test: closed-form optima of the toy
skills of test_planning.py, counters that must add up (evaluations = scenes x starts x steps,
products that did not converge = the calls that reported them), the options a function must pass
on (seen by a recording skill), the best of every candidate a search evaluated (recorded by the
objective itself), and the documented ranking of the largest-margin refinement written out by hand.
"""

from __future__ import annotations

import inspect
import math
import time

import pytest
import torch

from tptorch.planning import DecisionRule, FreeSlot, Task, evaluate_sequence, optimize_free_parameters, plan_task
from tptorch.planning import optimize as opt
from tptorch.planning.free_parameters import pose_from_vector
from tptorch.planning.optimize import (
    DEFAULT_BOUNDS, nelder_mead_stages, robust_refinement, searched_coordinates, sequence_objective,
)
from test_decision_rule import Fixed  # noqa: E402  (toy skills)
from test_planning import Pick, Place, _NoPrecondition, _Spec, _scene  # noqa: E402

LOW = torch.tensor(DEFAULT_BOUNDS[0], dtype=torch.float64)
HIGH = torch.tensor(DEFAULT_BOUNDS[1], dtype=torch.float64)
SCALE = torch.tensor([0.05, 0.05, 0.01, 0.3], dtype=torch.float64)


class Spy:
    """Wraps a toy skill and records every call: (method, product_iterations, validate, robot)."""

    def __init__(self, inner):
        self.inner, self.spec, self.name, self.precondition = inner, inner.spec, inner.name, inner.precondition
        self.calls = []

    def confidence(self, robot, objects, free, product_iterations=None, return_terms=False, validate=True):
        self.calls.append(("confidence", product_iterations, validate, robot))
        return self.inner.confidence(robot, objects, free, product_iterations=product_iterations,
                                     return_terms=return_terms, validate=validate)

    def predict(self, robot, objects, free, product_iterations=None, validate=True):
        self.calls.append(("predict", product_iterations, validate, robot))
        return self.inner.predict(robot, objects, free, product_iterations=product_iterations, validate=validate)

    def count(self, method):
        return sum(1 for c in self.calls if c[0] == method)


def _place_pick(B, seed=0):
    gen = torch.Generator().manual_seed(seed)
    skills = [Place([0.40, 0.20], 0.3), Pick([0.46, 0.28], 0.03)]
    robot, objects = _scene(B, gen)
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(B, 1, 4).clone()
    return skills, robot, objects, init


# ---- _check, method dispatch, counters ------------------------------------------------------

def test_check_refuses_a_slot_one_past_the_last_step():
    skills, robot, objects, init = _place_pick(2)
    with pytest.raises(ValueError, match="refers to step 2, the sequence has 2 skills"):
        optimize_free_parameters(skills, robot, objects, [FreeSlot(2, "d")], init)


def test_gradient_evaluations_are_scenes_times_starts_times_steps():
    """One start (n_starts 1, and 0 raised to 1) evaluates B x 1 x steps sequences, reported as "gradient"."""
    skills, robot, objects, init = _place_pick(3)
    for n_starts in (1, 0):
        res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="gradient",
                                       n_starts=n_starts, steps=4, scale=SCALE)
        assert res.method == "gradient"
        assert res.evaluations == 3 * 1 * 4
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="gradient",
                                   n_starts=3, steps=2, scale=SCALE)
    assert res.evaluations == 3 * 3 * 2


@pytest.mark.parametrize("alias", ["baseline", "nelder_mead", "nelder-mead"])
def test_nelder_mead_aliases_report_one_method_name(alias):
    skills, robot, objects, init = _place_pick(1)
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method=alias,
                                   scale=SCALE, nm_max_evaluations=20)
    assert res.method == "nelder-mead"


def test_search_without_a_generator_is_seeded_and_ignores_the_global_rng():
    skills, robot, objects, init = _place_pick(2)
    kw = dict(method="search", scale=SCALE, generations=2, population=8, elites=3)
    torch.manual_seed(1)
    a = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, **kw)
    torch.manual_seed(2)
    b = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, **kw)
    c = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init,
                                 generator=torch.Generator().manual_seed(0), **kw)
    assert torch.equal(a.vectors, b.vectors) and torch.equal(a.vectors, c.vectors)


def test_robust_refinement_gets_the_callers_population():
    """search and refinement each run generations x population x scenes evaluations (no ceiling)."""
    skills, robot, objects, init = _place_pick(2)
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="search", scale=SCALE,
                                   population=5, generations=3, elites=2, robust_tolerance=0.5)
    assert res.evaluations == 2 * (2 * 5 * 3)


def test_robust_refinement_defaults_are_the_optimisers_defaults(monkeypatch):
    """A direct call of robust_refinement searches with the population, generations and elites that
    optimize_free_parameters passes on by default."""
    seen = {}

    def fake(objective, init, scale, low, high, population, generations, elites, *rest):
        seen.update(population=population, generations=generations, elites=elites)
        return init, 0

    monkeypatch.setattr(opt, "_batched_search", fake)
    robust_refinement(None, torch.zeros(1, 1, 4), torch.zeros(1), 1.0, SCALE.expand(1, 4), LOW, HIGH)
    defaults = inspect.signature(optimize_free_parameters).parameters
    assert seen == {k: defaults[k].default for k in ("population", "generations", "elites")}


def test_float32_scenes_give_float32_free_parameters():
    skills, robot, objects, init = _place_pick(2)
    robot, objects, init = robot.float(), {k: v.float() for k, v in objects.items()}, init.float()
    for method in ("gradient", "search"):
        res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method=method,
                                       steps=3, n_starts=2, generations=2, population=6, elites=2)
        assert res.vectors.dtype == torch.float32 and res.poses.dtype == torch.float32, method


def test_gradient_first_adam_step_is_the_default_learning_rate():
    """Adam's first step is lr·g/(|g| + ε) ≈ lr·sign(g) per coordinate (in units of scale): with two
    steps the result is the start moved by 0.15 (the default lr) scales towards both optima
    (x down, y, z and yaw up), which is better than the start."""
    skills, robot, objects, init = _place_pick(2)
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="gradient",
                                   scale=SCALE, steps=2, n_starts=1)
    expected = init + 0.15 * SCALE * torch.tensor([-1.0, 1.0, 1.0, 1.0])
    assert torch.allclose(res.vectors, expected, rtol=0, atol=1e-6), res.vectors - expected
    assert bool((res.confidence > res.initial_confidence).all())


def test_gradient_with_default_learning_rate_finds_the_closed_form_optimum():
    """soft-min of two symmetric quadratics in d_xy → their midpoint; yaw → y0 (test_planning's case),
    with the default learning rate and a few more steps than the default."""
    a, b = torch.tensor([0.40, 0.20]), torch.tensor([0.46, 0.28])
    skills, robot, objects, init = _place_pick(2)
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="gradient",
                                   scale=SCALE, steps=150, n_starts=2)
    v = res.vectors[:, 0]
    expected = torch.cat([(a + b) / 2, torch.tensor([0.03, 0.3])])
    assert bool(((v - expected).abs() < torch.tensor([5e-4, 5e-4, 3e-4, 5e-3])).all()), v


# ---- what the objective passes on to the skills -----------------------------------------------

def test_gradient_steps_use_the_fixed_product_iterations_and_the_result_converged_ones():
    """Every Adam step evaluates with product_iterations (one batched call per step); the start and
    the winner are evaluated with converged products (None); the prefix skill, evaluated once, and
    every call inside the optimiser skip validation."""
    prefix, place, pick = Spy(Fixed(0.0)), Spy(Place([0.40, 0.20], 0.3)), Spy(Pick([0.46, 0.28], 0.03))
    robot, objects = _scene(2, torch.Generator().manual_seed(0))
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(2, 1, 4).clone()
    optimize_free_parameters([prefix, place, pick], robot, objects, [FreeSlot(1, "d")], init, method="gradient",
                             steps=5, n_starts=2, product_iterations=3, scale=SCALE)
    pis = [c[1] for c in place.calls if c[0] == "confidence"]
    assert pis.count(3) == 5 and pis.count(None) == 2 and len(pis) == 7
    assert [c[1] for c in pick.calls if c[0] == "confidence"] == pis
    assert prefix.count("confidence") == 1
    assert all(c[2] is False for s in (prefix, place, pick) for c in s.calls)


def test_search_never_predicts_past_the_last_skill_unless_bounded():
    """No confidence needs the state after the last skill: the search (start, candidates, result)
    never predicts it; with bound_tolerance the start is evaluated in full, once (for a memo of
    shared_skill_evaluations that the caller's final evaluation finds)."""
    for bound, predicted in ((None, 0), (1e-6, 1)):
        pick = Spy(Pick([0.46, 0.28], 0.03))
        skills, robot, objects, init = _place_pick(2)
        optimize_free_parameters([skills[0], pick], robot, objects, [FreeSlot(0, "d")], init, method="search",
                                 scale=SCALE, generations=2, population=6, elites=2, bound_tolerance=bound)
        assert pick.count("predict") == predicted, bound
        assert pick.count("confidence") == 1 + 2 + 1  # start, two generations, result


def test_sequence_objective_passes_validate_on():
    place = Spy(Place([0.40, 0.20], 0.3))
    skills, robot, objects, init = _place_pick(2)
    c = sequence_objective([place, skills[1]], robot, objects, [FreeSlot(0, "d")], init, validate=True)
    assert [call[2] for call in place.calls] == [True, True]  # confidence and predict
    expected = evaluate_sequence(skills, robot, objects, [{"d": pose_from_vector(init[:, 0])}, {}]).confidence
    assert torch.equal(c, expected)


def test_last_skill_without_prediction_sees_the_robot_state():
    """predict_last=False changes no confidence, also for a skill whose confidence reads the robot."""
    skills, robot, objects, init = _place_pick(3)
    fixed = Spy(Fixed(-2.5))
    free = [{"d": pose_from_vector(init[:, 0])}, {}, {}]
    full = evaluate_sequence([skills[0], skills[1], fixed], robot, objects, free, predict_last=True)
    short = evaluate_sequence([skills[0], skills[1], fixed], robot, objects, free, predict_last=False)
    assert torch.equal(full.confidence, short.confidence)
    assert all(c[3] is robot for c in fixed.calls)


# ---- the cross-entropy search -------------------------------------------------------------------

class _Recorded:
    """A rugged objective of the vectors alone (c = 1000 + 1e-5·g(v), |g| ≤ 2) that records every
    candidate it scores per scene; differences sit below float32's resolution at 1000."""

    def __init__(self, log, index=None):
        self.log, self.index = log, index

    @staticmethod
    def value(v):
        g = torch.sin(37.0 * v[..., 0]) * torch.cos(23.0 * v[..., 1]) + torch.sin(11.0 * v[..., 3])
        return 1000.0 + 1e-5 * g.sum(-1)

    def select(self, index):
        return _Recorded(self.log, index)

    def __call__(self, v, product_iterations=None):
        c = self.value(v)
        for b, x in zip(self.index.tolist(), c.tolist()):
            self.log.setdefault(b, []).append(x)
        return c


@pytest.mark.parametrize("default_dtype", [torch.float64, torch.float32])
def test_batched_search_returns_the_best_candidate_it_evaluated(default_dtype):
    """The search's result is the best of every candidate scored for that scene (float64 scenes,
    whatever the process's default dtype)."""
    B = 6
    init = (LOW + torch.tensor([0.3, 0.5, 0.5, 0.5], dtype=torch.float64) * (HIGH - LOW)).expand(B, 1, 4).clone()
    init[:, 0, 0] += torch.arange(B, dtype=torch.float64) * 0.01
    log = {}
    old = torch.get_default_dtype()
    torch.set_default_dtype(default_dtype)
    try:
        best, evals = opt._batched_search(_Recorded(log), init, SCALE.expand(1, 4), LOW, HIGH, 16, 5, 4, None,
                                          4096, torch.Generator().manual_seed(3), 2.0)
    finally:
        torch.set_default_dtype(old)
    assert evals == B * 16 * 5
    got = _Recorded.value(best).tolist()
    assert got == [max(log[b]) for b in range(B)]


def test_bounded_search_with_shared_candidates():
    """fixed(0) · place: c_a ≤ 0 (the bound). Scene 0 starts at place's optimum (settled at once,
    keeps its start); scenes 1–3 start far off, take the better of their start and the shared
    candidates, and search on; every confidence is the sequence's at the returned vectors."""
    skills = [Fixed(0.0), Place([0.45, 0.25], 0.0, sigma=0.02, c0=40.0)]
    robot, objects = _scene(4, torch.Generator().manual_seed(0))
    init = torch.tensor([[0.45, 0.25, 0.01, 0.0], [0.75, -0.5, 0.01, 0.0], [0.2, 0.5, 0.01, 1.0],
                         [0.7, 0.55, 0.01, -2.0]]).unsqueeze(1)
    candidates = torch.tensor([[[0.6, 0.25, 0.01, 0.0]], [[0.2, -0.4, 0.01, 0.5]]])
    slots = [FreeSlot(1, "d")]
    res = optimize_free_parameters(skills, robot, objects, slots, init, method="search", scale=SCALE,
                                   candidates=candidates, bound_tolerance=1e-6, generations=3, population=8, elites=3)

    def c_of(v):
        return sequence_objective(skills, robot, objects, slots, v)

    assert torch.equal(res.vectors[0], init[0])
    assert torch.allclose(res.confidence, c_of(res.vectors), rtol=0, atol=1e-12)
    assert torch.allclose(res.initial_confidence, c_of(init), rtol=0, atol=1e-12)
    shared = torch.maximum(c_of(candidates[0].expand(4, 1, 4)), c_of(candidates[1].expand(4, 1, 4)))
    start = torch.maximum(c_of(init), shared)
    assert bool((res.confidence[1:] >= start[1:]).all())
    assert bool((start[1:] < -1e-6).all())  # not settled by their starts: they searched on
    assert bool((res.confidence[1:] > start[1:]).all())


# ---- Nelder–Mead ----------------------------------------------------------------------------------

def _record_minimize(monkeypatch):
    import scipy.optimize

    calls, real = [], scipy.optimize.minimize

    def spy(f, x0, **kw):
        calls.append(kw)
        return real(f, x0, **kw)

    monkeypatch.setattr(scipy.optimize, "minimize", spy)
    return calls


def test_nelder_mead_bounds_yaw_unless_its_range_is_a_full_turn(monkeypatch):
    """Only yaw searched (x, y, z pinned): over [−π, π] no bounds on yaw (a heading is periodic);
    over 1 rad (more than 2/π, less than a turn) yaw is bounded by its range."""
    skills, robot, objects, init = _place_pick(1)
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(1, 1, 4).clone()
    for yaw_low, yaw_high, bounded in ((-math.pi, math.pi, False), (-0.5, 0.5, True),
                                       (-math.pi + 0.25, math.pi - 0.25, True)):  # half a rad short of a turn
        calls = _record_minimize(monkeypatch)
        optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="nelder-mead", scale=SCALE,
                                 bounds=((0.5, 0.0, 0.01, yaw_low), (0.5, 0.0, 0.01, yaw_high)), nm_max_evaluations=30)
        assert len(calls) == 1
        box = calls[0]["bounds"]
        if bounded:
            assert box == [pytest.approx((yaw_low / 0.3, yaw_high / 0.3))]
        else:
            assert box == [(None, None)]


@pytest.mark.parametrize("x_start", [0.15, 0.8, 0.5])
def test_nelder_mead_leaves_a_start_on_either_bound(x_start):
    """x alone searched, from its lower bound (0.15), its upper bound (0.8) or inside, to place's
    optimum at x = 0.45. (From the upper bound the initial simplex used to be clipped flat onto
    the start, and the baseline returned the start after two evaluations.)"""
    skills = [Place([0.45, 0.0], 0.0)]
    robot, objects = _scene(1, torch.Generator().manual_seed(0))
    init = torch.tensor([x_start, 0.0, 0.01, 0.0]).expand(1, 1, 4).clone()
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="nelder-mead", scale=SCALE,
                                   bounds=((0.15, 0.0, 0.01, 0.0), (0.8, 0.0, 0.01, 0.0)),
                                   nm_max_evaluations=200, nm_tolerance=1e-6)
    assert float(res.vectors[0, 0, 0]) == pytest.approx(0.45, abs=1e-3)


def test_stages_rank_a_pinned_but_searched_coordinate_by_its_scale():
    """A coordinate pinned by the bounds (z) that a caller still marks searched has no range to
    divide by: its score is its squared scale (1e-4), below x (0.05/0.65)², yaw (0.3/2π)², y (0.05/1.2)²."""
    low = LOW.clone()
    high = HIGH.clone()
    low[2] = high[2] = 0.1
    stages = nelder_mead_stages(SCALE.expand(1, 4), low, high, torch.ones(1, 4, dtype=torch.bool))
    assert stages == [[[0], [0, 3], [0, 3, 1], [0, 3, 1, 2]]]


def test_searched_coordinates_probe_the_near_part_of_the_range():
    """A wall at x = 0.41 (project caps x there): x still moves below the wall (the probe at 31 %
    of the range), so it is searched; a projection that caps x at the lower bound pins it."""
    def wall(v):
        return torch.cat([torch.clamp(v[..., :1], max=0.41), v[..., 1:]], -1)

    def pinned(v):
        return torch.cat([torch.full_like(v[..., :1], 0.15), v[..., 1:]], -1)

    assert searched_coordinates(LOW, HIGH, 2, wall).tolist() == [[True] * 4] * 2
    assert searched_coordinates(LOW, HIGH, 1, pinned).tolist() == [[False, True, True, True]]


# ---- the largest-margin refinement -------------------------------------------------------------

class _Terms:
    """An objective whose terms are given: c (B,) and per-skill confidences (B, H)."""

    def __init__(self, c, per_skill):
        self.c, self.per_skill = c, per_skill

    def terms(self, v, product_iterations=None):
        return self.c, self.per_skill


def test_margin_ranks_kept_candidates_by_margin_and_the_rest_below_by_confidence(monkeypatch):
    """The refinement's score (docstring of robust_refinement): a candidate within the tolerance
    (c ≥ c* − tol, equality included) scores its margin; any other ranks below every kept one,
    among themselves by c_a, saturating at −1e12 (c ≥ 0) and −1e12 − 1e11 (c ≤ −1e11, −inf, NaN)."""
    captured = {}

    def fake(objective, init, *rest):
        captured["objective"] = objective
        return init, 0

    monkeypatch.setattr(opt, "_batched_search", fake)
    nan, inf = float("nan"), float("inf")
    c = torch.tensor([9.0, 12.0, 5.0, -3.0, nan, -inf, -1e13, 12.0, -7.5e10])
    per_skill = torch.tensor([[3.0, 4.0], [5.0, 6.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0],
                              [-inf, 2.0], [1.0, 2.0]])
    B = c.shape[0]
    robust_refinement(_Terms(c, per_skill), torch.zeros(B, 1, 4), torch.full((B,), 10.0), 1.0,
                      SCALE.expand(1, 4), LOW, HIGH)
    score = captured["objective"](torch.zeros(B, 1, 4)).tolist()
    assert score == [3.0, 5.0, -1e12, -1e12 - 3.0, -1.1e12, -1.1e12, -1.1e12, -1e12, -1e12 - 7.5e10]


def test_zero_robust_tolerance_keeps_the_optimum_and_maximises_the_margin():
    """test_decision_rule's plateau: fixed(0) · place(a) · pick(b), c_a exactly 0 wherever both are
    confident. Tolerance 0 is allowed (a difference ≥ 0) and, since the plateau's c_a equals the
    optimum's, still moves to the largest margin: the midpoint of a and b, yaw → y0."""
    a, b = torch.tensor([0.40, 0.20]), torch.tensor([0.48, 0.26])
    skills = [Fixed(0.0), Place(a.tolist(), 0.3, sigma=0.05, c0=60.0), Pick(b.tolist(), 0.01, sigma=0.05, c0=60.0)]
    robot, objects = _scene(2, torch.Generator().manual_seed(0))
    init = torch.tensor([0.38, 0.18, 0.01, 0.0]).expand(2, 1, 4).clone()
    project = lambda v: torch.cat([v[..., :2], torch.full_like(v[..., 2:3], 0.01), v[..., 3:]], -1)  # noqa: E731
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(1, "d")], init, method="search", scale=SCALE,
                                   project=project, generations=20, robust_tolerance=0.0,
                                   generator=torch.Generator().manual_seed(0))
    v = res.vectors[:, 0]
    assert bool((res.confidence == 0.0).all())
    assert bool(((v[:, :2] - (a + b) / 2).norm(dim=-1) < 3e-3).all()), v
    assert bool(((v[:, 3] - 0.3).abs() < 3e-2).all()), v


# ---- plan_task and its JSON ---------------------------------------------------------------------

def _toy_task_skills():
    skills = {"pick": Pick([0.45, 0.25], 0.01, c0=5.0), "place": Place([0.45, 0.25], 0.0, sigma=0.3, c0=5.0)}
    task = Task(name="t", sequence=("pick",), transitions=(("place",),))
    robot, _ = _scene(2, torch.Generator().manual_seed(0))
    o = pose_from_vector(torch.tensor([[0.2, -0.3, 0.01, 0.0], [0.45, 0.25, 0.01, 0.0]]))
    return task, skills, robot, {"o": o}


def test_plan_task_passes_robust_tolerance_and_records_starts_and_times(monkeypatch):
    from tptorch.planning import decision as dec
    from tptorch.planning.decision import _slots, rough_estimate

    seen, real = [], dec.optimize_free_parameters

    def spy(*args, **kw):
        seen.append(kw.get("robust_tolerance", "missing"))
        return real(*args, **kw)

    monkeypatch.setattr(dec, "optimize_free_parameters", spy)
    task, skills, robot, objects = _toy_task_skills()
    d = plan_task(task, skills, robot, objects, method="search", robust_tolerance=0.7, generations=2)
    assert seen == [0.7, 0.7]  # the two insertions of place
    assert d.candidates[0].initial_vectors is None
    for c in d.candidates[1:]:
        sks = [skills[n] for n in c.sequence]
        assert torch.equal(c.initial_vectors, rough_estimate(sks, _slots(sks), robot, objects)[0])
    assert all(0.0 < c.time_s <= d.time_s for c in d.candidates)


def test_single_candidate_decision_has_index_tensors_and_no_alternative():
    from tptorch.planning.batch import decision_json

    task, skills, robot, objects = _toy_task_skills()
    d = plan_task(Task(name="t", sequence=("pick",)), skills, robot, objects)
    assert len(d.candidates) == 1
    assert d.chosen_index.dtype == torch.long and d.best_alternative_index.dtype == torch.long
    assert d.chosen_index.tolist() == [0, 0]
    js = d.to_json(1)
    assert js["chosen"] == ["pick"]
    assert js["decision"]["best_alternative"] is None and js["decision"]["relative_improvement"] is None
    assert decision_json(d)[1] == js


def test_prefer_alternative_takes_plain_floats():
    rule = DecisionRule()
    # RI = (15 − max(−10, −1.2)) / 10 = 1.62 > 1; Table 1: (37 − 38) / 10 = −0.1
    assert bool(rule.prefer_alternative(15.0, -1.2)) is True
    assert bool(rule.prefer_alternative(37.0, 38.0)) is False


def test_success_probability_is_rounded_to_four_digits():
    from tptorch.calibration import SuccessCalibration
    from tptorch.planning.batch import decision_json

    task, skills, robot, objects = _toy_task_skills()
    cal = SuccessCalibration.fit([-50.0, -20.0, -5.0, 0.0, 3.0, 5.0], [False, False, True, False, True, True])
    d = plan_task(task, skills, robot, objects, method="search", calibration=cal, generations=2)
    probs = []
    for b in range(2):
        js = d.to_json(b)
        assert js["candidates"] == decision_json(d)[b]["candidates"]
        for c in js["candidates"]:
            p, exact = c["success_probability"], float(cal.predict(c["confidence"]))
            assert p == round(p, 4) and abs(p - exact) <= 5e-5
            probs.append(exact)
    assert any(round(p, 5) != round(p, 4) for p in probs)  # the check above can tell 4 from 5 digits


# ---- plan_scenes -------------------------------------------------------------------------------

class _Reporting(Pick):
    """Pick that reports one non-converged product per confidence call (as a skill's Gaussian
    products would through PRODUCT_STATS)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.reports = 0

    def confidence(self, *a, **kw):
        from tptorch.gaussian import PRODUCT_STATS

        self.reports += 1
        PRODUCT_STATS.not_converged += 1
        return super().confidence(*a, **kw)


def test_plan_scenes_reports_each_chunks_products_and_time_per_scene(monkeypatch):
    from tptorch.gaussian import PRODUCT_STATS
    from tptorch.planning.batch import plan_scenes

    monkeypatch.setattr(PRODUCT_STATS, "not_converged", 0)
    pick = _Reporting([0.45, 0.25], 0.01, c0=5.0)
    skills = {"pick": pick, "place": Place([0.45, 0.25], 0.0, sigma=0.3, c0=5.0)}
    task = Task(name="t", sequence=("pick",), transitions=(("place",),))
    gen = torch.Generator().manual_seed(0)
    robot, objects = _scene(6, gen)
    out, walls, reports = [], [], []
    it = plan_scenes(task, skills, robot, objects, chunk=3, share=False, progress=False, generations=4)
    t = time.perf_counter()
    while True:
        try:
            js = next(it)
        except StopIteration:
            break
        walls.append(time.perf_counter() - t)
        reports.append(pick.reports)
        out.append(js)
        t = time.perf_counter()
    assert [js["chunk"] for js in out] == [0, 0, 0, 1, 1, 1]
    assert [js["products_not_converged"] for js in out] == [reports[0]] * 3 + [reports[3] - reports[0]] * 3
    assert reports[3] > reports[0] > 0
    for k in (0, 3):  # the first result of a chunk comes after the chunk's whole planning
        assert 0 < out[k]["time_s"] * 3 <= walls[k]


def test_shared_candidates_use_the_seed():
    from tptorch.planning.batch import _shared_candidates

    skills = {"pick": Pick([0.46, 0.28], 0.03), "place": Place([0.40, 0.20], 0.3)}
    task = Task(name="t", sequence=("place", "pick"))
    robot, objects = _scene(4, torch.Generator().manual_seed(0))
    options = {"method": "search", "generations": 2, "population": 6, "elites": 2}
    a = _shared_candidates(task, skills, robot, objects, 5, options)
    b = _shared_candidates(task, skills, robot, objects, 0, options)
    d = plan_task(task, skills, robot, objects, generator=torch.Generator().manual_seed(5), **options)
    assert torch.equal(a[0], d.candidates[0].free_vectors[0])
    assert not torch.equal(a, b)


# ---- sixth session: survivors of the run on the fixed Nelder–Mead -----------------------------

def test_constrain_wraps_yaw_into_the_turn_centred_on_its_bounds():
    """Yaw bounds [2, 4] (centre 3): −3 rad is the heading 2π − 3 = 3.283 inside them; 4.5 lies in
    the turn [3 − π, 3 + π) and is clamped to 4; x, y, z are clamped."""
    from tptorch.planning.optimize import constrain

    low = torch.tensor([0.0, 0.0, 0.0, 2.0], dtype=torch.float64)
    high = torch.tensor([1.0, 1.0, 1.0, 4.0], dtype=torch.float64)
    v = torch.tensor([[1.5, -0.2, 0.5, -3.0], [0.5, 0.5, 0.5, 4.5]], dtype=torch.float64)
    out = constrain(v, low, high)
    torch.testing.assert_close(out, torch.tensor([[1.0, 0.0, 0.5, 2 * math.pi - 3.0], [0.5, 0.5, 0.5, 4.0]],
                                                 dtype=torch.float64), rtol=0, atol=1e-12)


def test_searched_coordinates_probe_interior_points_upwards():
    """A projection under which x moves only inside a narrow band of its range: [70 %, 85 %] (seen
    by the probe at 77 %) or [50 %, 52 %] (seen only by a small step up from the probe at 50 %)."""
    span = HIGH - LOW

    def band(lo_frac, hi_frac):
        def project(v):
            x = torch.clamp(v[..., :1], min=float(LOW[0] + lo_frac * span[0]), max=float(LOW[0] + hi_frac * span[0]))
            return torch.cat([x, v[..., 1:]], -1)
        return project

    for lo_frac, hi_frac in ((0.7, 0.85), (0.5, 0.52)):
        assert searched_coordinates(LOW, HIGH, 1, band(lo_frac, hi_frac)).tolist() == [[True] * 4], (lo_frac, hi_frac)
    assert searched_coordinates(LOW, HIGH, 1, band(0.9, 0.95)).tolist() == [[False, True, True, True]]


class _Shift:
    """Toy skill without free parameters that moves o by dx and is always confident (c = 10)."""

    def __init__(self, dx):
        self.spec = _Spec("shift", ("o",))
        self.name, self.dx = "shift", dx
        self.precondition = _NoPrecondition()

    def confidence(self, robot, objects, free, product_iterations=None, return_terms=False, validate=True):
        from test_planning import ConfidenceTerms

        c = torch.full((robot.shape[0],), 10.0, dtype=robot.dtype)
        return ConfidenceTerms(c, c, {}) if return_terms else c

    def predict(self, robot, objects, free, product_iterations=None, validate=True):
        out = dict(objects)
        o = objects["o"].clone()
        o[:, 0] += self.dx
        out["o"] = o
        return robot, out


class _PlaceNear(Place):
    """Place whose optimum is 5 cm beyond o in x: its confidence depends on the state it starts in."""

    def confidence(self, robot, objects, free, product_iterations=None, return_terms=False, validate=True):
        from tptorch.planning.free_parameters import vector_from_pose
        from test_planning import ConfidenceTerms

        v = vector_from_pose(free["d"])
        target = objects["o"][:, :2] + torch.tensor([0.05, 0.0], dtype=robot.dtype)
        c = self.c0 - ((v[:, :2] - target) ** 2).sum(-1) / (2 * self.sigma ** 2)
        return ConfidenceTerms(c, c, {}) if return_terms else c


def test_the_free_skill_sees_the_state_after_the_whole_prefix():
    """Two shifts of o (+3 cm each) before the free skill: the optimised confidence is the full
    sequence's at the returned destination, and the destination is 5 cm beyond o's shifted x."""
    skills = [_Shift(0.03), _Shift(0.03), _PlaceNear([0.0, 0.0], 0.0, c0=5.0)]
    robot, objects = _scene(2, torch.Generator().manual_seed(0))
    init = torch.cat([objects["o"][:, :3], torch.zeros(2, 1)], -1)[:, None].clone()
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(2, "d")], init, scale=SCALE)
    full = evaluate_sequence(skills, robot, objects, [{}, {}, {"d": res.poses[:, 0]}])
    torch.testing.assert_close(res.confidence, full.confidence, rtol=0, atol=1e-12)
    torch.testing.assert_close(res.vectors[:, 0, 0], objects["o"][:, 0] + 0.11, rtol=0, atol=5e-3)


def test_gradient_defaults_are_eight_starts_of_forty_steps():
    skills, robot, objects, init = _place_pick(2)
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="gradient", scale=SCALE)
    assert res.evaluations == 2 * 8 * 40


def test_a_zero_scale_is_refused_with_the_field_named():
    skills, robot, objects, init = _place_pick(1)
    with pytest.raises(ValueError, match="scale: every coordinate's scale must be positive"):
        optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init,
                                 scale=torch.tensor([0.05, 0.05, 0.0, 0.3], dtype=torch.float64))


def test_bound_tolerance_stops_scenes_at_the_bound():
    """A fixed first skill (c = 0) bounds c_a by 0. With ``bound_tolerance=0`` a start whose free
    skill is so confident (c = 40) that c_a equals the bound to the last bit searches not at all;
    a start far from the free skill's optimum (c ≈ −0.5) stops in the first generation that comes
    within 1e-6 of the bound, before the six generations of 32 candidates are spent."""
    fixed = Fixed(0.0)
    place = Place([0.40, 0.20], 0.0, c0=40.0)
    robot, objects = _scene(1, torch.Generator().manual_seed(0))
    at_optimum = torch.tensor([0.40, 0.20, 0.01, 0.0], dtype=torch.float64).expand(1, 1, 4).clone()
    res = optimize_free_parameters([fixed, place], robot, objects, [FreeSlot(1, "d")], at_optimum, scale=SCALE,
                                   bound_tolerance=0.0)
    assert res.evaluations == 0 and float(res.confidence[0]) == 0.0
    far = torch.tensor([0.40, 0.20 - 0.45, 0.01, 0.0], dtype=torch.float64).expand(1, 1, 4).clone()
    res = optimize_free_parameters([fixed, place], robot, objects, [FreeSlot(1, "d")], far, scale=SCALE,
                                   bound_tolerance=1e-6)
    assert float(res.initial_confidence[0]) < -0.1
    assert float(res.confidence[0]) >= -1e-6
    assert 0 < res.evaluations < 6 * 32


def test_robust_refinement_starts_with_one_demonstrated_spread():
    """The refinement's first generation samples around v* with one scale (its documented default
    spread): the candidates' spread per coordinate is about ``scale``, not twice it."""
    seen = []

    class Recorder:
        def select(self, index):
            return self

        def terms(self, v, product_iterations=None):
            seen.append(v.clone())
            c = -(v ** 2).sum((-1, -2))
            return c, c[:, None]

    v_star = torch.tensor([[[0.5, 0.0, 0.1, 0.0]]], dtype=torch.float64)
    robust_refinement(Recorder(), v_star, torch.zeros(1, dtype=torch.float64), 1.0, SCALE.expand(1, 4), LOW, HIGH,
                      population=200, generations=1)
    first = seen[0].reshape(-1, 4)[1:]  # the first candidate is v* itself
    ratio = (first - v_star.reshape(4)).std(0) / SCALE
    assert bool(((ratio > 0.8) & (ratio < 1.25))[[0, 1, 3]].all()), ratio  # z is clamped at 0 on one side
