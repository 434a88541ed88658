"""The Nelder–Mead baseline as the paper cites it (adaptive coefficients, stages by scaled variance,
searched coordinates only), yaw wrapped instead of clamped, and left-to-right HSMMs that start in
their first state."""

from __future__ import annotations

import math

import pytest
import torch

from tptorch.models.hsmm import HSMMDynamics
from tptorch.planning import FreeSlot, optimize_free_parameters
from tptorch.planning.optimize import (
    DEFAULT_BOUNDS, constrain, nelder_mead_stages, searched_coordinates, wrap_angle,
)
from test_planning import Pick, Place, _scene  # noqa: E402  (toy skills with closed-form optima)

LOW = torch.tensor(DEFAULT_BOUNDS[0], dtype=torch.float64)
HIGH = torch.tensor(DEFAULT_BOUNDS[1], dtype=torch.float64)


def _resting(v):
    """z overwritten (as a resting projection does): only x, y, yaw are searched."""
    return torch.cat([v[..., :2], torch.full_like(v[..., 2:3], 0.01), v[..., 3:]], -1)


def test_wrap_and_constrain():
    a = torch.tensor([-3 * math.pi, -math.pi - 0.2, 0.3, math.pi + 0.2, 7.0])
    w = wrap_angle(a)
    assert bool(((w >= -math.pi) & (w < math.pi)).all())
    torch.testing.assert_close(torch.sin(w), torch.sin(a))
    torch.testing.assert_close(torch.cos(w), torch.cos(a))
    v = torch.tensor([[0.9, -0.7, 0.05, math.pi + 0.2]], dtype=torch.float64)
    c = constrain(v, LOW, HIGH)
    # positions clamped, yaw wrapped (not clamped to π)
    torch.testing.assert_close(c[0, :3], torch.tensor([0.8, -0.6, 0.05], dtype=torch.float64))
    assert float(c[0, 3]) == pytest.approx(-math.pi + 0.2)
    # narrower yaw bounds: wrapped about their centre, then clamped
    low, high = LOW.clone(), HIGH.clone()
    low[3], high[3] = 2.0, 3.0
    c = constrain(torch.tensor([[0.5, 0.0, 0.0, 2.5 - 2 * math.pi]], dtype=torch.float64), low, high)
    assert float(c[0, 3]) == pytest.approx(2.5)


def test_searched_coordinates_drop_projected_and_pinned():
    assert searched_coordinates(LOW, HIGH, 2).all()
    m = searched_coordinates(LOW, HIGH, 2, _resting)
    assert m.tolist() == [[True, True, False, True]] * 2
    low = LOW.clone()
    low[0] = HIGH[0]
    assert searched_coordinates(low, HIGH, 1).tolist() == [[False, True, True, True]]


def test_stages_ordered_by_scaled_variance():
    scale = torch.tensor([[0.05, 0.05, 0.01, 0.3]], dtype=torch.float64)
    # scaled variances (σ / range)²: x 5.9e-3, y 1.7e-3, z 2.5e-3, yaw 2.3e-3 — not yaw first as raw σ says
    assert nelder_mead_stages(scale, LOW, HIGH, torch.ones(1, 4, dtype=torch.bool)) == [
        [[0], [0, 2], [0, 2, 3], [0, 2, 3, 1]]]
    searched = searched_coordinates(LOW, HIGH, 1, _resting)
    assert nelder_mead_stages(scale, LOW, HIGH, searched) == [[[0], [0, 3], [0, 3, 1]]]


def test_nelder_mead_uses_adaptive_coefficients_and_only_searched_coordinates(monkeypatch, gen):
    import scipy.optimize

    calls = []
    real = scipy.optimize.minimize

    def spy(f, x0, **kw):
        calls.append((len(x0), kw))
        return real(f, x0, **kw)

    monkeypatch.setattr(scipy.optimize, "minimize", spy)
    skills = [Place([0.40, 0.20], 0.3)]
    robot, objects = _scene(1, gen)
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(1, 1, 4).clone()
    optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="nelder-mead",
                             scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), project=_resting)
    assert [n for n, _ in calls] == [1, 2, 3]  # x, y, yaw: z is projected away
    assert all(kw["method"] == "Nelder-Mead" and kw["options"]["adaptive"] for _, kw in calls)
    # the evaluation budget (default 400) split over the 3 stages, both tolerances (default 1e-3)
    assert all(kw["options"]["maxfev"] == 400 // 3 and isinstance(kw["options"]["maxfev"], int)
               and kw["options"]["xatol"] == kw["options"]["fatol"] == 1e-3 for _, kw in calls)
    # yaw (the second stage's second coordinate) unbounded, x clipped to the bounds
    assert calls[1][1]["bounds"][1] == (None, None)
    assert calls[1][1]["bounds"][0][0] == pytest.approx((0.15 - 0.5) / 0.05)


@pytest.mark.parametrize("method", ["search", "gradient", "nelder-mead"])
def test_optimisers_cross_the_heading_wrap(method, gen):
    """The optimum heading π − 0.1 lies 0.2 rad from the start −π + 0.1 across ±π; a clamp at −π
    would stop there (c = 5 − (0.1/0.3)²/2 lower than the optimum's 5)."""
    y0 = math.pi - 0.1
    skills = [Place([0.45, 0.10], y0)]
    robot, objects = _scene(2, gen)
    init = torch.tensor([0.45, 0.10, 0.01, -math.pi + 0.1]).expand(2, 1, 4).clone()
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method=method,
                                   scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), steps=150, learning_rate=0.1,
                                   nm_max_evaluations=2000, nm_tolerance=1e-6, generations=25)
    yaw = res.vectors[:, 0, 3]
    assert bool(((yaw >= -math.pi) & (yaw < math.pi)).all())
    gap = wrap_angle(yaw - y0).abs()
    assert bool((gap < 2e-2).all()), yaw
    assert bool((res.confidence > 5.0 - 0.01).all()), res.confidence


def test_nelder_mead_matches_closed_form_with_projection(gen):
    """With z projected, the staged adaptive search still finds the soft-min optimum in x, y, yaw."""
    a, b = torch.tensor([0.40, 0.20]), torch.tensor([0.46, 0.28])
    skills = [Place(a.tolist(), 0.3), Pick(b.tolist(), 0.01)]
    robot, objects = _scene(2, gen)
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(2, 1, 4).clone()
    res = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="nelder-mead",
                                   scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), nm_max_evaluations=2000,
                                   nm_tolerance=1e-7, project=_resting)
    v = res.vectors[:, 0]
    expected = torch.cat([(a + b) / 2, torch.tensor([0.01, 0.3])]).to(v)
    assert bool(((v - expected).abs() < torch.tensor([2e-3, 2e-3, 1e-9, 2e-2], dtype=v.dtype)).all()), v


def test_left_to_right_fit_starts_in_first_state():
    # the first samples of two demonstrations fall in state 1 (a short first segment missed)
    sequences = [torch.tensor([1, 1, 1, 2, 2, 2]), torch.tensor([0, 0, 1, 1, 2, 2]), torch.tensor([1, 1, 2, 2, 2])]
    fitted = HSMMDynamics.fit(sequences, 3, left_to_right=True)
    torch.testing.assert_close(fitted.log_initial.exp(), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    # an unconstrained fit counts the first states (2 of 3 start in state 1) plus the pseudocount
    free = HSMMDynamics.fit(sequences, 3, initial_pseudocount=0.0)
    torch.testing.assert_close(free.log_initial.exp(), torch.tensor([1 / 3, 2 / 3, 0.0], dtype=torch.float64))


def test_baseline_is_the_nelder_mead_method(gen):
    """method='baseline' (the paper's optimiser) is Nelder–Mead under another name: same result."""
    skills = [Place([0.40, 0.20], 0.3)]
    robot, objects = _scene(1, gen)
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(1, 1, 4).clone()
    kw = dict(scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), project=_resting, nm_max_evaluations=60)
    a = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="baseline", **kw)
    b = optimize_free_parameters(skills, robot, objects, [FreeSlot(0, "d")], init, method="nelder-mead", **kw)
    assert torch.equal(a.vectors, b.vectors) and torch.equal(a.confidence, b.confidence)
    assert not torch.equal(a.vectors, init)
