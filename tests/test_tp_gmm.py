"""Tests of tptorch.models.tp_gmm: EM against scikit-learn, monotonicity, batching, padding, errors."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

# Two cores shared by several test runs: more than one intra-op thread only adds contention.
torch.set_num_threads(1)

from tptorch.frames import Frame
from tptorch.manifolds import ROBOT, Euclidean
from tptorch.models import tp_gmm
from tptorch.models.tp_gmm import REGULARIZATION, TPGMM, TPGMMParameters, e_step, m_step

from sklearn import mixture as sklearn_mixture  # noqa: E402  (the test extra: required, not skipped)


def _blobs(seed=0, n=200, d=3):
    rng = np.random.default_rng(seed)
    centres = [np.zeros(d), np.r_[3.0, np.zeros(d - 1)], np.r_[0.0, 4.0, np.ones(d - 2)]]
    scales = [1.0, 0.5, 1.5]
    return np.concatenate([rng.normal(size=(n, d)) * s + c for c, s in zip(centres, scales)])


def _sklearn_iterates(X, K, n_iter, seed=0):
    gm = sklearn_mixture.GaussianMixture(K, covariance_type="full", max_iter=1, init_params="random",
                                         random_state=seed, warm_start=True, tol=0.0, reg_covar=1e-6)
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(n_iter + 1):
            gm.fit(X)
            out.append((gm.weights_.copy(), gm.means_.copy(), gm.covariances_.copy(), gm.lower_bound_))
    return out


def test_reproduces_sklearn_iterates_and_final_loglik():
    X = _blobs()
    K = 3
    its = _sklearn_iterates(X, K, 30)
    w0, mu0, cov0, _ = its[0]
    x = torch.tensor(X)[:, None, :]
    model = TPGMM(Euclidean(3), K, 1)
    model.set_parameters(TPGMMParameters(torch.tensor(np.log(w0)), torch.tensor(mu0)[:, None], torch.tensor(cov0)[:, None]))
    for w, mu, cov, lower_bound in its[1:]:
        resp, ll = e_step(model, x)
        # sklearn's lower_bound_ of a fit() call is the E-step value of the parameters it started from.
        assert float(ll.mean()) == pytest.approx(lower_bound, abs=1e-9)
        model.set_parameters(m_step(model, x, resp, ridge=1e-6), validate=False)
        np.testing.assert_allclose(model.log_weights.exp().numpy(), w, atol=1e-9)
        np.testing.assert_allclose(model.means[:, 0].numpy(), mu, atol=1e-8)
        np.testing.assert_allclose(model.covs[:, 0].numpy(), cov, atol=1e-8)
    final = sklearn_mixture.GaussianMixture(K, covariance_type="full")
    final.weights_, final.means_, final.covariances_ = its[-1][:3]
    final.precisions_cholesky_ = np.linalg.cholesky(np.linalg.inv(its[-1][2]))
    assert float(model.log_prob(x).mean()) == pytest.approx(final.score(X), abs=1e-6)


def test_fit_from_sklearn_start_matches_sklearn_fit():
    X = _blobs(seed=3)
    K = 3
    its = _sklearn_iterates(X, K, 0, seed=5)
    w0, mu0, cov0, _ = its[0]
    gm = sklearn_mixture.GaussianMixture(K, covariance_type="full", weights_init=w0, means_init=mu0,
                                         precisions_init=np.linalg.inv(cov0), tol=1e-10, max_iter=500)
    gm.fit(X)
    x = torch.tensor(X)[:, None, :]
    model = TPGMM(Euclidean(3), K, 1)
    model.set_parameters(TPGMMParameters(torch.tensor(np.log(w0)), torch.tensor(mu0)[:, None], torch.tensor(cov0)[:, None]))
    model.fit(x, init=None, ridge=1e-6, tol=1e-12, max_iter=500)
    assert float(model.log_prob(x).mean()) == pytest.approx(gm.score(X), abs=1e-6)
    # both stop on a flat ridge of the likelihood, at slightly different points
    np.testing.assert_allclose(model.means[:, 0].numpy(), gm.means_, atol=1e-3)


def test_em_never_decreases_euclidean_and_robot(gen):
    X = torch.tensor(_blobs(seed=1))[:, None, :]
    m = TPGMM(Euclidean(3), 4, 1).fit(X, init="kmeans", generator=gen, tol=1e-10)
    assert bool((m.history.diff(dim=0) >= -1e-12).all())
    # Robot manifold, two frames: a curved helix with rotating orientation, seen from two frames.
    t = torch.linspace(0, 1, 300)
    pos = torch.stack([0.3 * torch.cos(3 * t), 0.3 * torch.sin(3 * t), 0.2 * t], -1)
    pos = pos + 0.01 * torch.randn(pos.shape, generator=gen)
    from tptorch.manifolds.quaternion import rotvec_to_quat
    quat = rotvec_to_quat(torch.stack([2 * t, torch.zeros_like(t), t], -1) + 0.05 * torch.randn(300, 3, generator=gen))
    robot = torch.cat([pos, quat, 0.04 + 0.01 * torch.randn(300, 1, generator=gen)], -1)
    frames = Frame.from_pose(torch.tensor([[0.0, 0, 0, 1, 0, 0, 0], [0.5, 0.1, 0, 0.8, 0, 0.6, 0]]))
    x = frames.apply_inverse(robot[:, None, :])
    m = TPGMM(ROBOT, 5, 2).fit(x, phase=t.clamp(max=0.999), tol=1e-10, max_iter=60)
    # Generalised EM on the manifold: monotone up to rounding.
    assert bool((m.history.diff(dim=0) >= -1e-12).all()), m.history.diff(dim=0).min()
    assert m.history[-1] > m.history[0]


@pytest.mark.filterwarnings("ignore:TPGMM.fit")
def test_batched_candidates_equal_separate_runs():
    X = torch.tensor(_blobs(seed=2))[:, None, :]
    phase = torch.rand(X.shape[0], generator=torch.Generator().manual_seed(0))
    cands = [2, 3, 4]
    active = torch.arange(4)[None] < torch.tensor(cands)[:, None]
    batch = TPGMM(Euclidean(3), 4, 1, batch_shape=(3,), active=active).fit(X, phase=phase, max_iter=15, tol=0.0)
    for i, k in enumerate(cands):
        single = TPGMM(Euclidean(3), k, 1).fit(X, phase=phase, max_iter=15, tol=0.0)
        sel = batch.select(i)
        torch.testing.assert_close(sel.means, single.means, atol=1e-10, rtol=0)
        torch.testing.assert_close(sel.covs, single.covs, atol=1e-10, rtol=0)
        torch.testing.assert_close(sel.log_weights, single.log_weights, atol=1e-10, rtol=0)
        torch.testing.assert_close(batch.history[:, i], single.history, atol=1e-10, rtol=0)
        # padded components carry no responsibility
        resp, _ = e_step(batch, X)
        assert float(resp[i, :, k:].abs().max() if k < 4 else 0.0) == 0.0


def test_converged_candidates_stop_independently():
    """With a tolerance, candidates converge after different numbers of iterations; each batch
    entry's result equals fitting that candidate alone (so BIC's choice cannot depend on which
    other candidates were in the batch)."""
    X = torch.tensor(_blobs(seed=3))[:, None, :]
    phase = torch.rand(X.shape[0], generator=torch.Generator().manual_seed(1))
    cands = [2, 3, 5]
    active = torch.arange(5)[None] < torch.tensor(cands)[:, None]
    batch = TPGMM(Euclidean(3), 5, 1, batch_shape=(3,), active=active).fit(X, phase=phase, max_iter=300, tol=1e-5)
    iterations = []
    for i, k in enumerate(cands):
        single = TPGMM(Euclidean(3), k, 1).fit(X, phase=phase, max_iter=300, tol=1e-5)
        iterations.append(single.history.shape[0])
        sel = batch.select(i)
        torch.testing.assert_close(sel.means, single.means, atol=1e-10, rtol=0)
        torch.testing.assert_close(sel.covs, single.covs, atol=1e-10, rtol=0)
        torch.testing.assert_close(sel.log_weights, single.log_weights, atol=1e-10, rtol=0)
    assert len(set(iterations)) > 1  # the case is meaningful: they did stop at different times
    assert batch.history.shape[0] == max(iterations)


@pytest.mark.filterwarnings("ignore:TPGMM.fit")
def test_batched_restarts_equal_separate_runs(gen):
    X = torch.tensor(_blobs(seed=4))[:, None, :]
    starts = [TPGMM(Euclidean(3), 3, 1).initialize(X, init="kmeans", generator=gen) for _ in range(3)]
    batch = TPGMM(Euclidean(3), 3, 1, batch_shape=(3,))
    batch.set_parameters(TPGMMParameters(*[torch.stack([getattr(s, n) for s in starts])
                                           for n in ("log_weights", "means", "covs")]))
    batch.fit(X, init=None, max_iter=20, tol=0.0)
    for i, s in enumerate(starts):
        s.fit(X, init=None, max_iter=20, tol=0.0)
        torch.testing.assert_close(batch.select(i).means, s.means, atol=1e-10, rtol=0)
        torch.testing.assert_close(batch.log_prob(X)[i], s.log_prob(X), atol=1e-10, rtol=0)


def test_flat_fast_path_equals_tangent_path(gen):
    X = torch.tensor(_blobs(seed=5))[:, None, :]
    m = TPGMM(Euclidean(3), 3, 1).initialize(X, init="kmeans", generator=gen)
    fast = tp_gmm.component_log_prob(m, X)
    L = torch.linalg.cholesky(m.covs)
    maha = tp_gmm._tangent_mahalanobis(m.manifold, X, m.means[None], L[None], m.active[None])[0]  # (K, P, N)
    ref = (-0.5 * maha - torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)[..., None]).sum(1).T - 1.5 * math.log(2 * math.pi)
    torch.testing.assert_close(fast, ref, atol=1e-9, rtol=0)
    # and against scipy
    from scipy.stats import multivariate_normal
    for k in range(3):
        sp = multivariate_normal(m.means[k, 0].numpy(), m.covs[k, 0].numpy()).logpdf(X[:, 0].numpy())
        np.testing.assert_allclose(fast[:, k].numpy(), sp, atol=1e-9)


def test_fit_select_bic_prefers_true_k():
    X = torch.tensor(_blobs(seed=6, n=300))[:, None, :]
    model, report = TPGMM.fit_select(Euclidean(3), X, 1, [1, 2, 3, 4, 5], init="kmeans", restarts=3,
                                     generator=torch.Generator().manual_seed(1))
    assert report["chosen_k"] == 3 and model.n_components == 3
    assert report["bic"].shape == (5, 3)
    assert model.log_prob(X).shape == (X.shape[0],)


def test_ridge_default_per_dimension():
    r = REGULARIZATION.ridge_for(ROBOT)
    assert r.tolist() == [1e-6] * 3 + [1e-4] * 3 + [1e-6]


def test_bad_input_raises():
    m = TPGMM(ROBOT, 2, 2)
    good = ROBOT.identity((10, 2))
    with pytest.raises(ValueError, match=r"x: expected shape \(N, 2, 8\)"):
        m.fit(good[:, :1])
    bad = good.clone()
    bad[3, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m.fit(bad)
    bad = good.clone()
    bad[3, 1, 3] = 2.0
    with pytest.raises(ValueError, match="unit norm"):
        m.fit(bad)
    with pytest.raises(ValueError, match="cannot support 2 components"):
        m.fit(good[:3])
    with pytest.raises(ValueError, match="n_components"):
        TPGMM(ROBOT, 0, 2)
    with pytest.raises(ValueError, match="init"):
        m.fit(good, init="bogus")


def test_tangent_log_cache_changes_nothing(gen, monkeypatch):
    """EM on the robot manifold with padded candidates: the same fit with the E-step's tangent
    vectors reused by the M-step (and padded components skipped) as with every log recomputed."""
    t = torch.linspace(0, 1, 120)
    pos = torch.stack([0.3 * torch.cos(2 * t), 0.3 * torch.sin(2 * t), 0.2 * t], -1) + 0.01 * torch.randn(120, 3, generator=gen)
    from tptorch.manifolds.quaternion import rotvec_to_quat

    quat = rotvec_to_quat(torch.stack([1.5 * t, torch.zeros_like(t), t], -1) + 0.05 * torch.randn(120, 3, generator=gen))
    robot = torch.cat([pos, quat, 0.04 + 0.01 * torch.randn(120, 1, generator=gen)], -1)
    x = Frame.from_pose(torch.tensor([[0.0, 0, 0, 1, 0, 0, 0], [0.4, 0.1, 0, 0.8, 0, 0.6, 0]])).apply_inverse(robot[:, None, :])
    phase = t.clamp(max=0.999)

    def fit():
        model, _ = TPGMM.fit_select(ROBOT, x, 2, [2, 3, 4], phase=phase, max_iter=15, tol=0.0)
        return model

    cached = fit()

    class NoStore(dict):
        def __setitem__(self, key, value):
            pass

    monkeypatch.setattr(tp_gmm, "_log_cache", NoStore())
    fresh = fit()
    torch.testing.assert_close(cached.means, fresh.means, atol=1e-12, rtol=0)
    torch.testing.assert_close(cached.covs, fresh.covs, atol=1e-12, rtol=0)
