"""The compiled HSMM recursions (tptorch._kernels.hsmm_forward / hsmm_viterbi) against the torch
recursion they replace (tptorch.models.hsmm._explicit_duration_recursion, kept as the reference
and used wherever autograd is needed)."""

from __future__ import annotations

import math
import warnings
import zlib

import pytest
import torch

from tptorch import _kernels
from tptorch.models import hsmm
from tptorch.models.hsmm import HSMMDynamics
from tptorch.settings import NUMERICS

pytestmark = pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba not installed")

DTYPE = torch.float64


def _both(fn, monkeypatch):
    out = []
    for compiled in (True, False):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", compiled)
        out.append(fn())
    return out


def _model(K, kind, generator, mean, std):
    if kind == "chain":  # strict left-to-right: each state has one predecessor
        return HSMMDynamics.left_to_right(K, mean, std)
    if kind == "left_to_right":  # as fitted skills: every later state allowed, pseudocounts
        initial = torch.zeros(K, dtype=DTYPE)
        initial[0] = 1.0
        transition = torch.rand(K, K, generator=generator, dtype=DTYPE).triu(1) * 1e-2
        transition += torch.diag(torch.ones(K - 1, dtype=DTYPE), 1)
        transition[-1] = 0.0
        sums = transition.sum(1, keepdim=True)
        transition = torch.where(sums > 0, transition / sums.clamp(min=1e-300), transition)
    else:
        initial = torch.rand(K, generator=generator, dtype=DTYPE) + 0.1
        transition = (torch.rand(K, K, generator=generator, dtype=DTYPE) + 0.1) * (1 - torch.eye(K, dtype=DTYPE))
        transition = transition / transition.sum(1, keepdim=True)
        initial = initial / initial.sum()
    means = mean * (0.5 + torch.rand(K, generator=generator, dtype=DTYPE))
    stds = std * (0.5 + torch.rand(K, generator=generator, dtype=DTYPE))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return HSMMDynamics.from_probabilities(initial, transition, means, stds.clamp(min=1.0))


CASES = [
    # K, T, kind, duration mean, std, emission scale, fraction of -inf emissions
    (3, 40, "ergodic", 4.0, 1.5, 1.0, 0.0),
    (6, 150, "ergodic", 12.0, 3.0, 30.0, 0.05),
    (8, 200, "left_to_right", 25.0, 4.0, 10.0, 0.0),
    (5, 300, "left_to_right", 30.0, 1.0, 300.0, 0.1),
    (10, 250, "chain", 20.0, 2.0, 3000.0, 0.0),
    (4, 120, "chain", 10.0, 5.0, 1.0, 0.2),
    (7, 90, "ergodic", 40.0, 2.0, 0.0, 0.0),  # observation-free
    (2, 1, "ergodic", 3.0, 1.0, 1.0, 0.0),  # a single step
]


def _emission(case, generator, batch=(3,)):
    K, T, _, _, _, scale, dead = case
    e = torch.randn(*batch, T, K, generator=generator, dtype=DTYPE) * scale
    if dead:
        e[torch.rand(*batch, T, K, generator=generator) < dead] = -math.inf
    return e


@pytest.mark.parametrize("case", CASES, ids=[f"{c[2]}-K{c[0]}-T{c[1]}-s{c[5]}" for c in CASES])
def test_forward_and_likelihood_equal_torch(case, monkeypatch):
    generator = torch.Generator().manual_seed(zlib.crc32(repr(case).encode()))
    K, T, kind, mean, std = case[:5]
    model = _model(K, kind, generator, mean, std)
    e = _emission(case, generator)
    for D in (None, 3, model.max_duration + 7):
        fast, ref = _both(lambda: hsmm.forward_log(model, e, D), monkeypatch)
        assert torch.equal(torch.isinf(fast), torch.isinf(ref))
        assert not torch.isnan(fast).any()
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)
        fast, ref = _both(lambda: hsmm.forward_log(model, e, D, normalise=True), monkeypatch)
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)
        fast, ref = _both(lambda: hsmm.log_likelihood(model, e, D), monkeypatch)
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("case", CASES, ids=[f"{c[2]}-K{c[0]}-T{c[1]}-s{c[5]}" for c in CASES])
def test_viterbi_equals_torch(case, monkeypatch):
    generator = torch.Generator().manual_seed(zlib.crc32(repr(case).encode()) + 1)
    K, T, kind, mean, std = case[:5]
    model = _model(K, kind, generator, mean, std)
    e = _emission(case, generator, batch=(2, 2))
    for final_state in (None, K - 1):
        fast, ref = _both(lambda: hsmm.viterbi(model, e, final_state=final_state), monkeypatch)
        assert torch.equal(fast.states, ref.states)
        torch.testing.assert_close(fast.log_joint, ref.log_joint, rtol=1e-12, atol=1e-10)


def test_observation_free_weights_and_states_equal_torch(monkeypatch):
    model = _model(18, "left_to_right", torch.Generator().manual_seed(0), 11.0, 3.0)
    fast, ref = _both(lambda: hsmm.log_state_probabilities(model, 200), monkeypatch)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(fast.exp().sum(-1), torch.ones(200, dtype=DTYPE))
    for method in ("viterbi", "forward"):
        fast, ref = _both(lambda: hsmm.most_likely_states(model, 200, method=method), monkeypatch)
        assert torch.equal(fast, ref)


def test_impossible_sequences_agree(monkeypatch):
    model = HSMMDynamics.left_to_right(2, 2.0, 1.0)
    e = torch.zeros(10, 2, dtype=DTYPE)
    (fast, ref) = _both(lambda: hsmm.forward_log(model, e, 3), monkeypatch)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)
    assert (fast[6:] == -math.inf).all()
    (fast, ref) = _both(lambda: hsmm.viterbi(model, e, 3), monkeypatch)
    assert fast.log_joint == ref.log_joint == -math.inf
    assert (fast.states == -1).all() and (ref.states == -1).all()


def test_long_sequences_where_old_segments_fall_out_of_the_window(monkeypatch):
    """Mass far below the window's offset, tiny duration probabilities: the fallbacks."""
    generator = torch.Generator().manual_seed(7)
    model = _model(5, "ergodic", generator, 30.0, 1.0)  # std 1: p(d) down to e^-1000 at long d
    e = torch.randn(2, 400, 5, generator=generator, dtype=DTYPE) * 50.0
    e[:, 100:300, 0] = -1e4  # state 0 nearly impossible for a while, then possible again
    fast, ref = _both(lambda: hsmm.forward_log(model, e, 120), monkeypatch)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)


def test_compiled_path_follows_changed_buffers(monkeypatch):
    generator = torch.Generator().manual_seed(3)
    a = _model(4, "ergodic", generator, 5.0, 2.0)
    b = _model(4, "ergodic", generator, 8.0, 1.5)
    e = torch.randn(30, 4, generator=generator, dtype=DTYPE)
    hsmm.forward_log(a, e, 20)  # fills a's cache for this maximum duration (the key)
    a.load_state_dict(b.state_dict())  # in-place copies: version counters change
    fast, ref = _both(lambda: hsmm.forward_log(a, e, 20), monkeypatch)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(fast, hsmm.forward_log(b, e, 20), rtol=1e-12, atol=1e-10)


def test_gradients_take_the_torch_path():
    model = _model(3, "ergodic", torch.Generator().manual_seed(2), 4.0, 1.5)
    e = torch.randn(12, 3, dtype=DTYPE, requires_grad=True)
    value = hsmm.log_likelihood(model, e)
    value.backward()
    assert e.grad is not None and torch.isfinite(e.grad).all()
    with torch.no_grad():
        torch.testing.assert_close(hsmm.log_likelihood(model, e), value.detach(), rtol=1e-12, atol=1e-10)


def test_default_max_duration_follows_changed_buffers(monkeypatch):
    """The default D is kept between calls only while the duration buffers are unchanged."""
    model = HSMMDynamics.left_to_right(3, torch.tensor([4.0, 5.0, 6.0], dtype=DTYPE), torch.ones(3, dtype=DTYPE))
    e = torch.zeros(40, 3, dtype=DTYPE)
    first = hsmm.forward_log(model, e)
    assert hsmm._resolve_max_duration(model, None) == model.max_duration
    with torch.no_grad():
        model.duration_mean.mul_(3.0)  # in place: D grows
    assert hsmm._resolve_max_duration(model, None) == model.max_duration > 12
    (fast, ref) = _both(lambda: hsmm.forward_log(model, e), monkeypatch)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-10)
    assert not torch.equal(torch.isfinite(fast), torch.isfinite(first))  # long states: no early segment ends


def test_unfloor_in_place_equals_torch():
    x = torch.tensor([[0.0, hsmm.LOG_ZERO, hsmm._ZERO_THRESHOLD, hsmm._ZERO_THRESHOLD * 0.999, -5.0]], dtype=DTYPE)
    ref = hsmm._unfloor(x)
    out = x.clone()
    _kernels.unfloor_inplace(out.numpy(), hsmm._ZERO_THRESHOLD)
    assert torch.equal(out, ref)


def test_bad_log_emission_still_named(monkeypatch):
    model = HSMMDynamics.left_to_right(2, torch.tensor([3.0, 3.0], dtype=DTYPE), torch.ones(2, dtype=DTYPE))
    e = torch.zeros(10, 2, dtype=DTYPE)
    e[3, 1] = -math.inf  # allowed
    assert torch.isfinite(hsmm.forward_log(model, e)).any()
    e[4, 0] = math.nan
    with pytest.raises(ValueError, match="log_emission: expected no NaN"):
        hsmm.forward_log(model, e)
    e[4, 0] = math.inf
    with pytest.raises(ValueError, match=r"log_emission: expected log-densities < \+inf"):
        hsmm.forward_log(model, e)


def test_vectorised_exp_and_logsumexp_rows():
    """The kernels' exp (no library call) within a few ulps of libm, floors as torch's."""
    import numpy as np

    x = np.concatenate([-np.logspace(-6, np.log10(699.0), 3000), np.linspace(-1.0, 30.0, 500), [0.0, -700.0, -800.0, -1e300]])
    out = np.empty_like(x)
    _kernels._exp_rows(x, out, len(x), -700.0, np.empty(len(x), dtype=np.int64))
    ref = np.exp(np.maximum(x, -700.0))
    assert np.max(np.abs(out - ref) / ref) < 1e-15
    assert out[np.nonzero(x == 0.0)[0][0]] == 1.0
    g = torch.Generator().manual_seed(4)
    for scale in (1.0, 100.0, 1e4):
        row = torch.randn(5, 30, generator=g, dtype=DTYPE) * scale
        row[:, :3] = hsmm.LOG_ZERO
        ref = hsmm._logsumexp(row, dim=-1)
        for r, v in zip(row, ref):
            got = _kernels._lse_clamped_rows(r.numpy().copy(), 30, NUMERICS.log_floor, np.empty(31), np.empty(31, dtype=np.int64), 0)
            assert got == pytest.approx(float(v), rel=1e-14, abs=1e-12)
    assert _kernels._lse_clamped_rows(np.full(4, hsmm.LOG_ZERO), 4, NUMERICS.log_floor, np.empty(5),
                                      np.empty(5, dtype=np.int64), 0) == hsmm.LOG_ZERO


def test_logsumexp_rows_with_floored_entries_counted():
    """Entries that are floored log 0 may be left out and counted: the same value."""
    import numpy as np

    g = torch.Generator().manual_seed(6)
    full = torch.randn(12, generator=g, dtype=DTYPE) * 300.0
    full[[1, 4, 5, 9]] = full[[1, 4, 5, 9]] + hsmm.LOG_ZERO  # a_ji = 0: floored log 0 added
    kept = full[[0, 2, 3, 6, 7, 8, 10, 11]]
    scratch = lambda: (np.empty(13), np.empty(13, dtype=np.int64))  # noqa: E731
    a = _kernels._lse_clamped_rows(full.numpy().copy(), 12, NUMERICS.log_floor, *scratch(), 0)
    b = _kernels._lse_clamped_rows(kept.numpy().copy(), 8, NUMERICS.log_floor, *scratch(), 4)
    assert a == pytest.approx(b, rel=1e-15, abs=1e-12)
    assert a == pytest.approx(float(hsmm._logsumexp(full, dim=-1)), rel=1e-14, abs=1e-12)
