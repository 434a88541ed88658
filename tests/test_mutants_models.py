"""Tests written against mutants of tptorch.models (tp_gmm, tp_hsmm, gmm, gmr, hsmm) that survived
scripts/mutation.sh (see docs/testing.md, "Mutation testing").

Every expected value is computed a second way: scipy's densities and rotations, scikit-learn-style
closed forms (ML covariances plus the ridge), a hand-written Lloyd step, segment durations counted
by hand, or a documented contract (an option passed on, a default, an error naming the field).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal

from tptorch.manifolds import Euclidean, Product, UnitQuaternion
from tptorch.models.tp_gmm import TPGMM, TPGMMParameters


def _blobs(n=60, seed=0, shift=(4.0, -1.0)):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 1, 2, generator=g) * 0.4
    x[n // 2:] += torch.tensor(shift)
    return x


def _quaternions(n, seed, spread=0.4):
    """Unit quaternions (w, x, y, z) around two rotations."""
    rng = np.random.default_rng(seed)
    centres = Rotation.from_rotvec([[0.0, 0.0, 0.0], [1.2, -0.4, 0.3]])
    rots = [centres[i % 2] * Rotation.from_rotvec(spread * rng.normal(size=3)) for i in range(n)]
    q = np.stack([r.as_quat() for r in rots])  # x y z w
    return torch.tensor(np.concatenate([q[:, 3:], q[:, :3]], -1))[:, None]  # (n, 1, 4)


def _as_rotation(q):
    q = np.asarray(q)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], -1))


def _set(model, lw, mu, cov, validate=False):
    return model.set_parameters(TPGMMParameters(torch.as_tensor(lw, dtype=torch.float64),
                                                torch.as_tensor(mu, dtype=torch.float64),
                                                torch.as_tensor(cov, dtype=torch.float64)), validate=validate)


# --- models.gmm ---------------------------------------------------------------------------------


def test_gmm_reg_covar_reaches_every_m_step_without_the_final_one():
    """One component, one EM iteration, tol 0 (never converged, so no extra M-step after it): the
    covariance is the ML covariance + reg_covar I on the k-means path and the given-start path."""
    from tptorch.models.gmm import GMM

    X = np.random.default_rng(3).normal(size=(150, 2)) @ np.array([[1.0, 0.3], [0.0, 0.5]])
    want = np.cov(X.T, bias=True) + 0.25 * np.eye(2)
    fits = []
    with pytest.warns(Warning, match="not converged"):
        fits.append(GMM(1, reg_covar=0.25, max_iter=1, tol=0.0, random_state=0).fit(X))
    with pytest.warns(Warning, match="not converged"):
        fits.append(GMM(1, reg_covar=0.25, max_iter=1, tol=0.0, weights_init=[1.0], means_init=[[3.0, -2.0]],
                        precisions_init=[np.eye(2).tolist()]).fit(X))
    for m in fits:
        assert not m.converged_
        np.testing.assert_allclose(np.asarray(m.means_)[0], X.mean(0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(m.covariances_)[0], want, rtol=0, atol=1e-10)


# --- models.tp_gmm: inputs, criteria, small contracts --------------------------------------------


def test_tpgmm_input_conversion_of_ints_and_unconvertible_lists():
    M = Euclidean(2)
    m = _set(TPGMM(M, 1, 1), [0.0], [[[0.5, -1.0]]], [[[[2.0, 0.3], [0.3, 1.0]]]])
    xi = torch.tensor([[[1, 2]], [[0, -3]], [[4, 1]]])  # int64 samples
    want = multivariate_normal([0.5, -1.0], [[2.0, 0.3], [0.3, 1.0]]).logpdf(xi[:, 0].numpy().astype(float))
    np.testing.assert_allclose(m.log_prob(xi).numpy(), want, rtol=0, atol=1e-12)
    with pytest.raises(TypeError, match=r"x: expected a tensor or array \(N, 1, 2\)"):
        m.log_prob([[["a", "b"]]])


def test_tpgmm_criteria_keep_the_model_dtype_and_score_each_batch_entry():
    M = Euclidean(2)
    x = _blobs()
    with pytest.warns(Warning):
        m32 = TPGMM(M, 2, 1, dtype=torch.float32).fit(x.float(), init="kmeans", max_iter=3, tol=0.0,
                                                       generator=torch.Generator().manual_seed(0))
    assert m32.aic(x.float()).dtype == torch.float32 and m32.bic(x.float()).dtype == torch.float32
    ll = float(m32.log_prob(x.float()).double().sum())
    assert float(m32.aic(x.float())) == pytest.approx(-2 * ll + 2 * 11, rel=1e-6)
    # a batch of two different mixtures: each entry's own BIC, p = 1 + 2 * 5 = 11 parameters
    b = TPGMM(M, 2, 1, batch_shape=(2,))
    mus = [[[[0.0, 0.0]], [[4.0, -1.0]]], [[[1.0, 1.0]], [[2.0, 0.0]]]]
    covs = torch.eye(2).expand(2, 2, 1, 2, 2) * torch.tensor([0.2, 1.5])[:, None, None, None, None]
    _set(b, torch.log(torch.tensor([[0.5, 0.5], [0.3, 0.7]])), mus, covs)
    for r in range(2):
        w = [0.5, 0.5] if r == 0 else [0.3, 0.7]
        c = 0.2 if r == 0 else 1.5
        dens = sum(w[k] * multivariate_normal(np.asarray(mus[r][k][0]), c * np.eye(2)).pdf(x[:, 0].numpy())
                   for k in range(2))
        assert float(b.bic(x)[r]) == pytest.approx(-2 * np.log(dens).sum() + 11 * math.log(60), abs=1e-8)


def test_tpgmm_predict_of_a_batch_labels_each_entry_by_its_most_probable_component():
    M = Euclidean(1)
    b = _set(TPGMM(M, 2, 1, batch_shape=(2,)), torch.full((2, 2), math.log(0.5)),
             [[[[0.0]], [[5.0]]], [[[5.0]], [[0.0]]]], torch.ones(2, 2, 1, 1, 1))
    x = torch.tensor([[[0.0]], [[5.0]], [[1.0]]])
    assert b.predict(x).tolist() == [[0, 1, 0], [1, 0, 1]]  # nearest mean (equal weights and widths)


def test_tpgmm_sample_of_one():
    m = _set(TPGMM(Euclidean(2), 1, 1), [0.0], [[[3.0, -3.0]]], [[[[1e-8, 0.0], [0.0, 1e-8]]]])
    s, k = m.sample(1, generator=torch.Generator().manual_seed(0))
    assert s.shape == (1, 2) and k.tolist() == [0]
    np.testing.assert_allclose(s.numpy(), [[3.0, -3.0]], atol=1e-3)


def test_tpgmm_select_returns_an_entry_as_stored_even_an_invalid_one():
    """select copies an entry without re-validating it: a degenerate restart can be inspected."""
    M = Euclidean(2)
    b = TPGMM(M, 1, 1, batch_shape=(2,))
    cov = torch.stack([torch.eye(2), torch.diag(torch.tensor([1.0, -1.0]))])[:, None, None]  # entry 1 not PD
    _set(b, torch.zeros(2, 1), torch.zeros(2, 1, 1, 2), cov)
    s = b.select(1)
    assert torch.equal(s.covs[0, 0], torch.diag(torch.tensor([1.0, -1.0])))
    assert torch.equal(b.select(0).covs[0, 0], torch.eye(2))


def test_tpgmm_phase_errors_name_the_range_and_float32_phases_count_in_float64():
    M = Euclidean(1)
    x = torch.linspace(0, 1, 22)[:, None, None]
    with pytest.raises(ValueError, match=r"phase: .*with values in \[0.1, 1.5\]"):
        TPGMM(M, 2, 1).fit(x, phase=torch.linspace(0.1, 1.5, 22), max_iter=0)
    # 0.45454544 (float32) * 11 = 4.99999984 (component 4), but 5.0 when rounded to float32
    p = torch.arange(22, dtype=torch.float32) / 22
    p[10] = float(np.float32(0.45454544))
    a = TPGMM(M, 11, 1).fit(x, phase=p, max_iter=0)
    b = TPGMM(M, 11, 1).fit(x, phase=p.double(), max_iter=0)
    assert torch.equal(a.means, b.means) and torch.equal(a.covs, b.covs)
    # component 4 holds samples 8, 9 and 10 (floor(11 p) = 4), component 5 only sample 11
    np.testing.assert_allclose(a.means[4, 0, 0].item(), float(x[8:11].mean()), rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.means[5, 0, 0].item(), float(x[11]), rtol=0, atol=1e-12)


def test_tpgmm_fit_history_stops_at_the_converged_e_step():
    """One component from the time start: the first M-step is already the ML fit, so the second
    E-step repeats the first's log-likelihood and EM stops: two entries, no extra one."""
    x = _blobs(40, seed=2)
    m = TPGMM(Euclidean(2), 1, 1).fit(x, lengths=[40], tol=1e-6)
    X = x[:, 0].numpy()
    want = multivariate_normal(X.mean(0), np.cov(X.T, bias=True) + 1e-6 * np.eye(2)).logpdf(X).mean()
    assert m.history.shape == (2,)
    np.testing.assert_allclose(m.history.numpy(), [want, want], rtol=0, atol=1e-9)


def test_fit_select_and_timed_fit_pass_their_options_on():
    from tptorch.models.tp_gmm import timed_fit

    M, x = Euclidean(2), _blobs()
    phase = torch.arange(60, dtype=torch.float64) / 60
    xs = x[torch.randperm(60, generator=torch.Generator().manual_seed(0))]  # the time start is poor
    _, rep = TPGMM.fit_select(M, xs, 1, [1, 2], phase=phase, tol=1e30)
    assert rep["history"].shape[0] == 2  # a huge tol stops at the first comparison
    with pytest.warns(Warning, match="not converged"):
        model, seconds = timed_fit(TPGMM(M, 2, 1), x, init="kmeans", max_iter=3, tol=0.0,
                                   generator=torch.Generator().manual_seed(0))
    assert model.history.shape[0] == 4 and seconds > 0.0  # 3 iterations + the final E-step


def test_restart_scores_are_the_final_log_likelihoods_and_the_best_is_kept():
    x = _blobs(seed=4)
    with pytest.warns(Warning, match="not converged"):
        m = TPGMM(Euclidean(2), 3, 1).fit(x, init="kmeans", n_init=4, max_iter=2, tol=0.0,
                                          generator=torch.Generator().manual_seed(1))
    final = m.score(x)  # this model's mean log-likelihood per sample
    assert float(final) == pytest.approx(float(m.restart_scores.max()), abs=1e-12)
    assert float(m.history[-1]) == pytest.approx(float(final), abs=1e-12)


# --- models.tp_gmm: compiled E-step edge cases ----------------------------------------------------


@pytest.mark.parametrize("manifold", ["flat", "curved"])
def test_a_mixture_of_zero_weights_gives_minus_inf_not_nan(manifold):
    """Every sample is impossible (all weights 0): log p = log 0 = -inf on both kinds of manifold."""
    if manifold == "flat":
        M, x, mu = Euclidean(2), _blobs(20), torch.zeros(2, 1, 2)
    else:
        M, x = UnitQuaternion(), _quaternions(20, 0)
        mu = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(2, 1, 4)
    m = _set(TPGMM(M, 2, 1), torch.full((2,), -math.inf), mu, torch.eye(M.dim).expand(2, 1, M.dim, M.dim), validate=True)
    lp = m.log_prob(x)
    assert bool((lp == -math.inf).all())


@pytest.mark.parametrize("bad", [0, 1])
def test_a_covariance_that_is_not_positive_definite_raises_whichever_component(bad):
    M = Euclidean(2)
    cov = torch.eye(2).expand(2, 1, 2, 2).clone()
    cov[bad, 0] = torch.diag(torch.tensor([1.0, -0.5]))
    m = _set(TPGMM(M, 2, 1), torch.full((2,), math.log(0.5)), [[[0.0, 0.0]], [[3.0, 0.0]]], cov)
    with pytest.raises(RuntimeError):  # torch.linalg's Cholesky error
        m.log_prob(_blobs(10))


def test_m_step_with_log_weights_that_require_grad_equals_the_plain_one():
    """The flat M-step reads the model's buffers without autograd: log-weights that require grad
    (being optimised elsewhere, say) give the same parameters, N_k / N weights included."""
    from tptorch.models.tp_gmm import e_step, m_step

    x = _blobs(30, seed=1)
    m = _set(TPGMM(Euclidean(2), 2, 1), torch.full((2,), math.log(0.5)), [[[0.0, 0.0]], [[4.0, -1.0]]],
             0.3 * torch.eye(2).expand(2, 1, 2, 2))
    resp = e_step(m, x)[0].clone()
    want = m_step(m, x, resp, ridge=1e-6)
    m.log_weights = m.log_weights.clone().requires_grad_(True)
    got = m_step(m, x, resp, ridge=1e-6)
    for a, b in zip(got, want):
        torch.testing.assert_close(a.detach(), b, rtol=0, atol=1e-12)
    Nk = resp.sum(0).numpy()
    np.testing.assert_allclose(got.log_weights.detach().numpy(), np.log(Nk / 30), rtol=0, atol=1e-12)


def test_m_step_reads_responsibilities_whose_storage_was_replaced_in_place():
    """E-step responsibilities swapped in place for others (Tensor.set_): the M-step uses the
    values the tensor holds now, as for a fresh tensor of those values."""
    from tptorch.models.tp_gmm import e_step, m_step

    x = _blobs(30, seed=3)
    m = _set(TPGMM(Euclidean(2), 2, 1), torch.full((2,), math.log(0.5)), [[[0.0, 0.0]], [[4.0, -1.0]]],
             0.3 * torch.eye(2).expand(2, 1, 2, 2))
    resp = e_step(m, x)[0]
    other = torch.full((30, 2), 0.5)
    resp.set_(other.clone())
    got = m_step(m, x, resp, ridge=1e-6)
    # equal responsibilities: both components get the data's mean and ML covariance, weight 1/2
    X = x[:, 0].numpy()
    for k in range(2):
        np.testing.assert_allclose(got.means[k, 0].numpy(), X.mean(0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.covs[k, 0].numpy(), np.cov(X.T, bias=True) + 1e-6 * np.eye(2), rtol=0, atol=1e-10)


def test_log_prob_of_new_data_in_a_reused_buffer():
    """Data rewritten into one numpy buffer and wrapped afresh each time (same address, same
    version counter, often the same object id): every call sees its own values."""
    m = _set(TPGMM(Euclidean(2), 1, 1), [0.0], [[[0.0, 0.0]]], [[[[1.0, 0.0], [0.0, 1.0]]]])
    ref = multivariate_normal(np.zeros(2), np.eye(2))
    rng = np.random.default_rng(0)
    buf = np.empty((30, 1, 2))
    for s in range(20):
        buf[...] = rng.normal(size=(30, 1, 2)) + 0.2 * s
        np.testing.assert_allclose(m.log_prob(torch.from_numpy(buf)).numpy(), ref.logpdf(buf[:, 0]), rtol=0, atol=1e-10)


def test_component_log_prob_of_float32_data_on_a_curved_manifold():
    from tptorch.models.tp_gmm import component_log_prob

    M, q = UnitQuaternion(), _quaternions(20, 1)
    mu = torch.tensor([[[1.0, 0.0, 0.0, 0.0]], [[0.0, 1.0, 0.0, 0.0]]])
    m = _set(TPGMM(M, 2, 1), torch.full((2,), math.log(0.5)), mu, 0.2 * torch.eye(3).expand(2, 1, 3, 3))
    q32 = q.float()
    got = component_log_prob(m, q32)
    # scipy: a normal density of the rotation vector of q mu^-1 (the tangent vector at mu)
    qd = q32.double()[:, 0].numpy()
    for k in range(2):
        v = (_as_rotation(qd) * _as_rotation(mu[k, 0].numpy()).inv()).as_rotvec()
        want = multivariate_normal(np.zeros(3), 0.2 * np.eye(3)).logpdf(v)
        np.testing.assert_allclose(got[:, k].numpy(), want, rtol=0, atol=1e-9)


# --- models.tp_gmm: M-step on S^3 -------------------------------------------------------------------


def _s3_model_and_resp():
    from tptorch.models.tp_gmm import e_step

    M, q = UnitQuaternion(), _quaternions(40, 2)
    mu = torch.tensor(np.stack([[1.0, 0.0, 0.0, 0.0],
                                np.roll(Rotation.from_rotvec([0.6, 0.2, 0.0]).as_quat(), 1)]))[:, None]
    m = _set(TPGMM(M, 2, 1), torch.full((2,), math.log(0.5)), mu, 0.3 * torch.eye(3).expand(2, 1, 3, 3))
    return M, q, m, e_step(m, q)[0]


def test_warm_m_step_takes_one_karcher_step_from_the_current_means():
    """The documented default: one Karcher step per warm M-step, mu' = exp(mu, sum_n w_n log(mu, q_n))."""
    from tptorch.models.tp_gmm import m_step

    M, q, m, resp = _s3_model_and_resp()
    new = m_step(m, q, resp, ridge=1e-6)
    w = (resp / (resp.sum(0) + 10 * torch.finfo(torch.float64).eps)).numpy()  # (N, K)
    Rq = _as_rotation(q[:, 0].numpy())
    for k in range(2):
        Rm = _as_rotation(m.means[k, 0].numpy())
        step = (w[:, k:k + 1] * (Rq * Rm.inv()).as_rotvec()).sum(0)
        want = Rotation.from_rotvec(step) * Rm
        got = _as_rotation(new.means[k, 0].numpy())
        assert (want.inv() * got).magnitude() < 1e-9  # the same rotation (either quaternion sign)
        assert np.linalg.norm(step) > 1e-3  # and a real step


def test_m_step_without_mean_iterations_keeps_gaussians_that_would_get_worse():
    """mean_iterations=0 and a ridge far above the spread: the new covariances lower the EM
    objective, so every Gaussian keeps its old parameters; the weights are N_k / N."""
    from tptorch.models.tp_gmm import e_step, m_step

    M, q, m, resp = _s3_model_and_resp()
    new = m_step(m, q, resp, ridge=25.0, mean_iterations=0)
    assert torch.equal(new.means, m.means) and torch.equal(new.covs, m.covs)
    Nk = resp.sum(0) + 10 * torch.finfo(torch.float64).eps
    torch.testing.assert_close(new.log_weights, torch.log(Nk / 40), rtol=0, atol=1e-12)
    # the E-step after it sees the kept means (its tangent vectors are the stored ones)
    m2 = _set(TPGMM(M, 2, 1), new.log_weights, new.means, new.covs)
    torch.testing.assert_close(e_step(m2, q)[1], e_step(_set(TPGMM(M, 2, 1), new.log_weights, m.means.clone(),
                                                              m.covs.clone()), q)[1], rtol=0, atol=1e-12)


# --- models.tp_gmm: k-means start ----------------------------------------------------------------


def _lloyd_data():
    rng = np.random.default_rng(7)
    return torch.tensor(rng.uniform(0, 1, size=(40, 1, 2)) ** 2)


def _standardised(x):
    f = x.reshape(x.shape[0], -1).numpy()
    return (f - f.mean(0)) / f.std(0)


def test_kmeans_start_runs_ten_lloyd_iterations_by_default():
    from tptorch.models.tp_gmm import _kmeans_labels

    x = torch.tensor(np.random.default_rng(5).uniform(0, 1, size=(100, 1, 2)))  # slow to converge
    active = torch.ones(1, 4, dtype=torch.bool)

    def labels(**kw):
        return _kmeans_labels(Euclidean(2), x, active, torch.Generator().manual_seed(3), **kw)
    assert not torch.equal(labels(n_iter=10), labels(n_iter=11))  # not converged after 10: the count matters
    assert torch.equal(labels(), labels(n_iter=10))


@pytest.mark.parametrize("R", [1, 3])
def test_kmeans_lloyd_step_moves_each_centre_to_its_cluster_mean(R):
    """Labels after n + 1 iterations are the nearest of the means of the clusters after n
    (standardised coordinates), singletons included, for every batch entry."""
    from tptorch.models.tp_gmm import _kmeans_labels

    x = _lloyd_data()
    K = 8
    active = torch.ones(R, K, dtype=torch.bool)
    f = _standardised(x)
    singletons = 0
    for n in range(1, 6):
        a = _kmeans_labels(Euclidean(2), x, active, torch.Generator().manual_seed(5), n_iter=n).numpy()
        b = _kmeans_labels(Euclidean(2), x, active, torch.Generator().manual_seed(5), n_iter=n + 1).numpy()
        for r in range(R):
            counts = np.bincount(a[r], minlength=K)
            if (counts == 0).any():
                continue
            singletons += int((counts == 1).sum())
            centres = np.stack([f[a[r] == k].mean(0) for k in range(K)])
            want = ((f[:, None, :] - centres[None]) ** 2).sum(-1).argmin(-1)
            assert (b[r] == want).all()
    assert singletons > 0  # the data exercise one-sample clusters


# --- models.gmr ------------------------------------------------------------------------------------


def test_gmr_output_of_two_factors_keeps_both():
    """Inputs R^1, outputs R^3 x S^3: the output manifold is the product of both factors. One
    component, position linearly tied to the input: m = mu_p + S_pi / S_ii (t - mu_t), the
    orientation its mean (no cross-covariance), covariance the Schur complement."""
    from tptorch.gaussian import Gaussian
    from tptorch.models.gmr import GMR

    M = Product(Euclidean(1), Euclidean(3), UnitQuaternion())
    q0 = np.roll(Rotation.from_rotvec([0.2, -0.1, 0.4]).as_quat(), 1)
    mu = torch.tensor([[0.5, 1.0, 2.0, 3.0, *q0]])
    C = torch.eye(7) * 0.1
    C[0, 1] = C[1, 0] = 0.05
    res = GMR((torch.zeros(1), Gaussian(M, mu, C[None])), [0]).predict(torch.tensor([[1.5]]))
    assert res.mean.shape == (1, 7) and res.cov.shape == (1, 6, 6)
    np.testing.assert_allclose(res.mean[0, :3].numpy(), [1.0 + 0.5 * 1.0, 2.0, 3.0], rtol=0, atol=1e-12)
    assert (_as_rotation(res.mean[0, 3:].numpy()).inv() * _as_rotation(q0)).magnitude() < 1e-9
    want = C[1:, 1:].numpy() - np.outer(C[1:, 0].numpy(), C[0, 1:].numpy()) / 0.1
    np.testing.assert_allclose(res.cov[0].numpy(), want, rtol=0, atol=1e-12)


# --- models.hsmm ------------------------------------------------------------------------------------


def test_float32_emissions_with_impossible_entries_are_computed_in_float64():
    from tptorch.models import hsmm
    from tptorch.models.hsmm import HSMMDynamics

    dyn = HSMMDynamics.left_to_right(3, 2.0, 1.0)
    le = torch.randn(7, 3, generator=torch.Generator().manual_seed(0)).float()
    le[2, 1] = -math.inf
    for fn in (hsmm.forward_log, hsmm.log_likelihood):
        a, b = fn(dyn, le), fn(dyn, le.double())
        assert a.dtype == torch.float64 and torch.equal(a, b)
    a, b = hsmm.viterbi(dyn, le), hsmm.viterbi(dyn, le.double())
    assert torch.equal(a.states, b.states) and torch.equal(a.log_joint, b.log_joint)


# --- models.tp_hsmm ---------------------------------------------------------------------------------


def _two_state_hsmm():
    """A TP-HSMM on R^1 whose mixture is fixed: components at 0 and 10, unit variance."""
    from tptorch.models.tp_hsmm import TPHSMM

    model = TPHSMM(Euclidean(1), 2, 1)
    _set(model.gmm, torch.full((2,), math.log(0.5)), [[[0.0]], [[10.0]]], torch.ones(2, 1, 1, 1))
    return model


def _demo(*values):
    return torch.tensor([float(v) for v in values])[:, None, None]


def test_fit_dynamics_caps_durations_at_ceil_of_the_longest_over_k_plus_one():
    """40 demonstrations (0, 0, 10, 10) keep the rough durations short (mean 2.24, std 1.54:
    max_duration 9); the longest, 12 samples near 0 then 8 near 10, must fit segments of at most
    ceil(20 / 2) + 1 = 11: Viterbi moves one sample to state 1, durations (11, 9)."""
    model = _two_state_hsmm()
    demos = [_demo(0, 0, 10, 10)] * 40 + [_demo(*([0] * 12 + [10] * 8))]
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*backward")
        warnings.filterwarnings("ignore", message="duration_std")
        dyn = model.fit_dynamics(demos)
    np.testing.assert_allclose(dyn.duration_mean.numpy(), [(40 * 2 + 11) / 41, (40 * 2 + 9) / 41], rtol=0, atol=1e-12)
    assert dyn.is_left_to_right


def test_fit_dynamics_rough_model_is_left_to_right():
    """0 x 5, 10 x 5, 0 x 5: a left-to-right model cannot return to state 0, so the last five
    samples stay in state 1: durations 5 and 10, no backward transition to drop (no warning)."""
    model = _two_state_hsmm()
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*backward")
        warnings.filterwarnings("ignore", message="duration_std")
        dyn = model.fit_dynamics([_demo(*([0] * 5 + [10] * 5 + [0] * 5))])
    np.testing.assert_allclose(dyn.duration_mean.numpy(), [5.0, 10.0], rtol=0, atol=1e-12)


def test_fit_dynamics_keeps_the_argmax_segmentation_when_viterbi_finds_none():
    """State 1 can emit nothing (an inactive component: log-density -inf), so every sample is in
    state 0. Twenty demonstrations of 4 samples and one of 20 give rough durations of mean 4.76
    and std 3.41 (max_duration 19): no segmentation covers the 20 samples, Viterbi finds none, and
    the arg-max states are kept: state 0's durations are the demonstrations' lengths."""
    from tptorch.models.tp_gmm import component_log_prob
    from tptorch.models.tp_hsmm import TPHSMM

    model = TPHSMM(Euclidean(1), 2, 1)
    model.gmm = TPGMM(Euclidean(1), 2, 1, active=torch.tensor([True, False]))
    demos = [_demo(0, 0.5, -0.5, 0)] * 20 + [_demo(*np.linspace(-1, 1, 20))]
    assert bool((component_log_prob(model.gmm, demos[-1])[:, 1] == -math.inf).all())
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="duration_std")
        warnings.filterwarnings("ignore", message=".*never occur")
        dyn = model.fit_dynamics(demos)
    assert float(dyn.duration_mean[0]) == pytest.approx((20 * 4 + 20) / 21, abs=1e-12)


def test_tp_hsmm_sequences_that_are_not_arrays_are_named():
    from tptorch.models.tp_hsmm import TPHSMM

    with pytest.raises(ValueError, match=r"sequences\[1\]: expected shape"):
        TPHSMM.fit_select(Euclidean(1), [torch.zeros(4, 1, 1), "abc"], [1])
