"""The compiled EM kernels (tptorch._em_kernels) against the torch path of tptorch.models.tp_gmm,
entry by entry: E-step, M-step and whole fits, flat and curved, batched with padded components."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

from tptorch.frames import Frame
from tptorch.manifolds import ROBOT, Euclidean
from tptorch.models import tp_gmm
from tptorch.models.tp_gmm import TPGMM, e_step, m_step
from tptorch.settings import NUMERICS


def _paths(monkeypatch, fn):
    out = {}
    for compiled in (True, False):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", compiled)
        tp_gmm._log_cache.clear()
        out[compiled] = fn()
    return out[True], out[False]


def _flat_data(seed=0, n=400, P=2, D=3):
    g = np.random.default_rng(seed)
    centres = g.normal(scale=3.0, size=(4, P, D))
    X = centres[g.integers(0, 4, n)] + g.normal(size=(n, P, D)) * g.uniform(0.3, 1.5, size=(n, 1, 1))
    return torch.tensor(X)


def _padded_flat_model(x, gen):
    P, D = x.shape[1], x.shape[2]
    active = torch.tensor([[True, True, False, False], [True, True, True, True]])[:, None, :].expand(2, 2, 4).clone()
    m = TPGMM(Euclidean(D), 4, P, batch_shape=(2, 2), active=active)
    return m.initialize(x, init="kmeans", generator=gen)


def test_flat_e_and_m_step_equal_torch_path(monkeypatch, gen):
    x = _flat_data()
    model = _padded_flat_model(x, gen)

    def steps():
        resp, ll = e_step(model, x)
        logp = tp_gmm.component_log_prob(model, x)
        params = m_step(model, x, resp, ridge=torch.tensor([1e-6, 1e-5, 1e-4]))
        return resp, ll, logp, params

    (r1, l1, p1, q1), (r0, l0, p0, q0) = _paths(monkeypatch, steps)
    torch.testing.assert_close(r1, r0, atol=1e-12, rtol=0)
    torch.testing.assert_close(l1, l0, atol=1e-10, rtol=0)
    finite = torch.isfinite(p0)
    assert torch.equal(finite, torch.isfinite(p1))  # padded components: −inf on both paths
    torch.testing.assert_close(p1[finite], p0[finite], atol=1e-10, rtol=0)
    assert bool((r1[~finite.expand_as(r1)] == 0).all())
    for a, b in zip(q1, q0):
        assert torch.equal(torch.isfinite(a), torch.isfinite(b))
        torch.testing.assert_close(a[torch.isfinite(a)], b[torch.isfinite(b)], atol=1e-10, rtol=0)


def test_flat_fit_select_equals_torch_path(monkeypatch):
    x = _flat_data(seed=3, P=1, D=4)

    def fit():
        model, report = TPGMM.fit_select(Euclidean(4), x, 1, [2, 3, 4], init="kmeans", restarts=2,
                                         generator=torch.Generator().manual_seed(5), max_iter=40)
        return model, report

    (m1, r1), (m0, r0) = _paths(monkeypatch, fit)
    assert r1["chosen_k"] == r0["chosen_k"]
    assert r1["history"].shape == r0["history"].shape
    torch.testing.assert_close(r1["history"], r0["history"], atol=1e-10, rtol=0)
    for a, b in zip(m1.parameters_, m0.parameters_):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


def test_flat_compiled_path_keeps_errors_and_gradients(monkeypatch):
    x = _flat_data(seed=1, P=1, D=3)
    model = TPGMM(Euclidean(3), 2, 1).initialize(x, init="time")
    covs = model.covs.clone()
    covs[1, 0] = torch.diag(torch.tensor([1.0, -1.0, 1.0]))  # not positive definite
    model.covs = covs
    with pytest.raises(torch.linalg.LinAlgError):
        e_step(model, x)
    # autograd: the torch path runs and gives gradients
    model = TPGMM(Euclidean(3), 2, 1).initialize(x, init="time")
    xg = x.clone().requires_grad_(True)
    e_step(model, xg)[1].sum().backward()
    assert xg.grad is not None and bool(torch.isfinite(xg.grad).all())


def _robot_data(gen, n=150):
    from tptorch.manifolds.quaternion import rotvec_to_quat

    t = torch.linspace(0, 1, n)
    pos = torch.stack([0.3 * torch.cos(2 * t), 0.3 * torch.sin(2 * t), 0.2 * t], -1) + 0.01 * torch.randn(n, 3, generator=gen)
    # rotations up to ~2.5 rad, some near the identity (the Taylor branch of the log)
    rv = torch.stack([2.5 * t, torch.zeros_like(t), t], -1) + 0.05 * torch.randn(n, 3, generator=gen)
    rv[:10] *= 1e-3
    robot = torch.cat([pos, rotvec_to_quat(rv), 0.04 + 0.01 * torch.randn(n, 1, generator=gen)], -1)
    frames = Frame.from_pose(torch.tensor([[0.0, 0, 0, 1, 0, 0, 0], [0.4, 0.1, 0, 0.8, 0, 0.6, 0]]))
    return frames.apply_inverse(robot[:, None, :]), t.clamp(max=0.999)


def test_tangent_e_and_m_step_equal_torch_path(monkeypatch, gen):
    x, phase = _robot_data(gen)
    active = torch.tensor([[True, True, True, False], [True, True, True, True]])
    model = TPGMM(ROBOT, 4, 2, batch_shape=(2,), active=active)
    model.initialize(x, init="time", phase=phase)

    def steps():
        resp, ll = e_step(model, x)
        logp = tp_gmm.component_log_prob(model, x)
        warm = m_step(model, x, resp)
        cold = m_step(model, x, resp, warm_start=False)
        return resp, ll, logp, warm, cold

    (r1, l1, p1, w1, c1), (r0, l0, p0, w0, c0) = _paths(monkeypatch, steps)
    torch.testing.assert_close(r1, r0, atol=1e-12, rtol=0)
    torch.testing.assert_close(l1, l0, atol=1e-10, rtol=0)
    finite = torch.isfinite(p0)
    assert torch.equal(finite, torch.isfinite(p1))
    torch.testing.assert_close(p1[finite], p0[finite], atol=1e-10, rtol=0)
    for q1, q0 in ((w1, w0), (c1, c0)):
        for a, b in zip(q1, q0):
            assert torch.equal(torch.isfinite(a), torch.isfinite(b))
            torch.testing.assert_close(a[torch.isfinite(a)], b[torch.isfinite(b)], atol=1e-10, rtol=0)


def test_tangent_logs_equal_manifold_log(gen):
    """The fused log loop against the manifold's own (torch) log, padded components zero."""
    from tptorch import _em_kernels

    x, _ = _robot_data(gen, n=60)
    mu = ROBOT.exp(ROBOT.identity((3, 2)), 0.5 * torch.randn(3, 2, 7, generator=gen))
    mu[1, 0, 3:7] = x[5, 0, 3:7]  # a mean on a data point: the zero rotation
    active = torch.tensor([True, False, True])
    qa, qt, fa, ft, D = ROBOT.kernel_layout
    v = torch.empty(3, 2, D, 60)
    _em_kernels.tangent_logs(x.permute(1, 2, 0).contiguous().numpy(), mu.numpy(), active.numpy(), qa, qt, fa, ft, v.numpy())
    with torch.no_grad():
        ref = torch.cat([f.log(a, b) for f, a, b in zip(ROBOT.factors, ROBOT.split_point(mu[:, :, None]),
                                                          ROBOT.split_point(x.transpose(0, 1)[None]))], -1)
    got = v.transpose(-1, -2)
    torch.testing.assert_close(got[active], ref[active], atol=1e-12, rtol=0)
    assert bool((got[1] == 0).all())


def test_tangent_fit_select_equals_torch_path_and_never_decreases(monkeypatch, gen):
    x, phase = _robot_data(gen, n=200)

    def fit():
        model, report = TPGMM.fit_select(ROBOT, x, 2, [2, 3, 5], phase=phase, max_iter=25, tol=0.0)
        return model, report

    (m1, r1), (m0, r0) = _paths(monkeypatch, fit)
    assert r1["chosen_k"] == r0["chosen_k"]
    torch.testing.assert_close(r1["history"], r0["history"], atol=1e-10, rtol=0)
    assert bool((r1["history"].diff(dim=0) >= -1e-12).all())  # generalised EM: monotone
    for a, b in zip(m1.parameters_, m0.parameters_):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


def test_compiled_exp_within_two_ulps_of_math_exp():
    """The vectorisable exp of the flat E-step against numpy's, over its whole range, with the
    special values: 0 below −708 (and at −inf), NaN stays NaN, exp(0) = 1 exactly."""
    import numba

    from tptorch import _em_kernels

    @numba.njit
    def apply(d, out):
        for i in range(d.shape[0]):
            out[i] = _em_kernels._exp_nonpositive(d[i])

    g = np.random.default_rng(0)
    d = -np.concatenate([np.linspace(0.0, 708.0, 200_001), g.exponential(2.0, 50_000), [1e-300, 5e-324, 0.0]])
    out = np.empty_like(d)
    apply(d, out)
    ref = np.exp(d)
    assert np.all(np.abs(out - ref) <= 2 * np.spacing(ref))
    assert out[-1] == 1.0
    special = np.array([-708.5, -745.0, -1e300, -np.inf, np.nan])
    out = np.empty_like(special)
    apply(special, out)
    assert list(out[:4]) == [0.0, 0.0, 0.0, 0.0] and np.isnan(out[4])


@pytest.mark.parametrize("C, G, N", [(1, 4, 7), (2, 3, 5), (5, 10, 33), (7, 36, 4100), (18, 36, 3000)])
def test_flat_products_equal_numpy(C, G, N):
    """The register-blocked products (tiles of 3 × 4, remainders, blocks of samples) against
    numpy's matrix products: logits W FT and weighted sums RT FTᵀ."""
    from tptorch import _em_kernels

    g = np.random.default_rng(C * 1000 + G)
    W, FT, RT = g.normal(size=(C, G)), g.normal(size=(G, N)), g.random((C, N))
    L = np.full((C, N), np.nan)
    _em_kernels.flat_logits(W, FT, L)
    assert np.all(np.abs(L - W @ FT) <= 1e-13 * (np.abs(W) @ np.abs(FT)))
    S = np.full((C, G), np.nan)
    _em_kernels.weighted_feature_sums(RT, FT, S)
    assert np.all(np.abs(S - RT @ FT.T) <= 1e-13 * (RT @ np.abs(FT.T)))


def test_flat_responsibilities_equal_softmax():
    """Per batch entry: responsibilities = softmax over its K rows (floored at exp(log_zero)),
    loglik = logsumexp; −inf rows (padded components) get 0; a sample impossible under every
    component of an entry, or a NaN, is reported (the caller falls back to the torch path)."""
    from tptorch import _em_kernels

    g = np.random.default_rng(3)
    R, K, N = 2, 5, 301
    logits = g.normal(scale=40.0, size=(R * K, N))
    logits[3] = -np.inf  # a padded component of entry 0
    logits[5:, 7] += 600.0  # far from the origin: exp would overflow without the shift
    L = logits.copy()
    loglik = np.empty((R, N))
    threshold = math.exp(NUMERICS.log_zero)
    assert _em_kernels.flat_responsibilities(L, K, threshold, loglik) == -1
    t = torch.from_numpy(logits).view(R, K, N)
    ref_ll = torch.logsumexp(t, 1)
    ref = torch.softmax(t, 1)
    ref = torch.where(ref > threshold, ref, torch.zeros_like(ref))
    torch.testing.assert_close(torch.from_numpy(loglik), ref_ll, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.from_numpy(L).view(R, K, N), ref, atol=1e-15, rtol=0)
    assert bool((torch.from_numpy(L)[3] == 0).all())
    bad = logits.copy()
    bad[K:, 11] = -np.inf  # sample 11 impossible in entry 1
    assert _em_kernels.flat_responsibilities(bad, K, threshold, np.empty((R, N))) == 1
    bad = logits.copy()
    bad[1, 4] = np.nan
    assert _em_kernels.flat_responsibilities(bad, K, threshold, np.empty((R, N))) == 0


def test_flat_e_step_view_and_copies_give_the_same_m_step(gen):
    """The compiled E-step returns its component-major buffer transposed (a view); the M-step
    gives the same parameters from that view and from a contiguous copy (its copy path)."""
    x = _flat_data(seed=2)
    model = _padded_flat_model(x, gen)
    resp, _ = e_step(model, x)
    assert resp.shape == (2, 2, 400, 4) and resp.stride()[-2:] == (1, 400)
    a = m_step(model, x, resp, ridge=1e-6)
    b = m_step(model, x, resp.contiguous(), ridge=1e-6)
    for u, v in zip(a, b):
        assert torch.equal(u, v)
