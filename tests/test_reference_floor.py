"""The reference floor (issue 15): learned references raised above the support surfaces, and
descents towards them braked (tptorch.control.reference.keep_above)."""

import math

import pytest
import torch

from tptorch.control.reference import keep_above


def test_a_drop_below_the_floor_becomes_the_exponential_approach_in_closed_form():
    # A reference that jumps from 1 m to 0.1 m below a floor at 0: the output sinks as
    # k^t (k = exp(-dt / tau)) and never below the floor.
    T, rate, tau = 60, 50.0, 0.25
    z = torch.full((T,), -0.1, dtype=torch.float64)
    z[0] = 1.0
    out = keep_above(z, torch.zeros(T, dtype=torch.float64), rate, tau)
    k = math.exp(-1.0 / (rate * tau))
    expected = torch.tensor([k**t for t in range(T)], dtype=torch.float64)
    assert torch.allclose(out, expected, rtol=1e-12, atol=0)


def test_rises_and_level_stretches_above_the_floor_are_untouched_and_target_reached():
    t = torch.linspace(0.0, 1.0, 51, dtype=torch.float64)
    low = torch.full_like(t, 0.01)
    rising = 0.02 + 0.1 * t
    assert torch.equal(keep_above(rising, low), rising)
    # A slow descent onto a grasp height 5 mm above the floor (under the braking limit) is kept too.
    slow = 0.015 + 0.005 * (1 - t)
    assert torch.equal(keep_above(slow, low), slow)
    # A fast descent to the same height arrives later but does arrive, and never sinks faster
    # than height / tau.
    fast = torch.where(t < 0.5, 0.2 - 0.37 * t, torch.full_like(t, 0.015))
    out = keep_above(fast, low, 50.0, 0.25)
    assert bool((out >= fast - 1e-15).all()) and abs(float(out[-1]) - 0.015) < 1e-4
    sink = out[:-1] - out[1:]
    bound = (out[:-1] - low[1:]) * (1 - math.exp(-1 / 12.5))
    assert bool((sink <= bound + 1e-15).all())
    assert float(sink.max()) < float((fast[:-1] - fast[1:]).max())


def test_plain_clamp_and_bad_time_constant():
    z = torch.tensor([0.05, -0.02, 0.03], dtype=torch.float64)
    low = torch.tensor([0.0, 0.01, 0.0], dtype=torch.float64)
    assert torch.equal(keep_above(z, low, 50.0, 0.0), torch.tensor([0.05, 0.01, 0.03], dtype=torch.float64))
    with pytest.raises(ValueError, match="floor_approach_s"):
        keep_above(z, low, 50.0, -1.0)
