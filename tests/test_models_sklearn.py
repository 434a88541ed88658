"""tptorch.models.GMM and the scikit-learn-style TP-GMM methods, with scikit-learn as the oracle."""

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
from sklearn.mixture import GaussianMixture

from tptorch.control.lqt import (default_control_cost, default_velocity_control_cost, double_integrator, lqt, reproduce,
                                 track_gaussians, track_state_gaussians)
from tptorch.frames import Frame, local_coordinates
from tptorch.manifolds import POSE, Euclidean
from tptorch.models.gmm import GMM
from tptorch.models.tp_gmm import TPGMM, demonstration_phase
from tptorch.models.tp_hsmm import TPHSMM


def _blobs(n, seed):
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0, 0], [4, 1, 0], [0, 5, 2], [3, -3, 4]])
    X = np.concatenate([rng.normal(size=(n, 3)) @ rng.normal(size=(3, 3)) * 0.7 + c for c in centres])
    return X[rng.permutation(len(X))]


def test_fit_quality_matches_sklearn_held_out():
    X = _blobs(300, 0)
    train, test = X[:900], X[900:]
    ours = GMM(4, n_init=3, random_state=0).fit(train)
    sk = GaussianMixture(4, n_init=3, random_state=0).fit(train)
    assert abs(ours.score(test) - sk.score(test)) < 0.05
    assert ours.converged_ and 0 < ours.n_iter_ < 100


def _sklearn_kmeans_start(X, K, seed):
    """scikit-learn's own k-means start of GaussianMixture(random_state=seed) as parameters."""
    from sklearn.cluster import KMeans

    labels = KMeans(K, n_init=1, random_state=np.random.RandomState(seed)).fit(X).labels_
    resp = np.eye(K)[labels]
    nk = resp.sum(0) + 10 * np.finfo(float).eps
    mu = resp.T @ X / nk[:, None]
    cov = np.stack([(resp[:, k, None] * (X - mu[k])).T @ (X - mu[k]) / nk[k] + 1e-6 * np.eye(X.shape[1])
                    for k in range(K)])
    return nk / len(X), mu, np.linalg.inv(cov)


@pytest.mark.parametrize("max_iter", [1, 7])
def test_from_sklearns_start_the_em_iterates_are_sklearns(max_iter):
    X = _blobs(150, 5)
    w, mu, prec = _sklearn_kmeans_start(X, 4, 3)
    kw = dict(max_iter=max_iter, tol=0.0, weights_init=w, means_init=mu, precisions_init=prec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sk = GaussianMixture(4, **kw).fit(X)
        ours = GMM(4, **kw).fit(X)
    np.testing.assert_allclose(ours.means_.numpy(), sk.means_, atol=1e-10)
    np.testing.assert_allclose(ours.covariances_.numpy(), sk.covariances_, atol=1e-10)
    np.testing.assert_allclose(ours.weights_.numpy(), sk.weights_, atol=1e-12)


def test_tol_semantics_and_n_init_starts_are_sklearns():
    """Stopping at tol: the same number of M-steps and the same parameters as scikit-learn; with
    scikit-learn's n_init k-means starts given as a batch, the same chosen fit as its n_init."""
    X = _blobs(150, 6)
    w, mu, prec = _sklearn_kmeans_start(X, 4, 2)
    sk = GaussianMixture(4, tol=1e-3, weights_init=w, means_init=mu, precisions_init=prec).fit(X)
    ours = GMM(4, tol=1e-3, weights_init=w, means_init=mu, precisions_init=prec).fit(X)
    assert ours.converged_ and ours.n_iter_ == sk.n_iter_
    np.testing.assert_allclose(ours.means_.numpy(), sk.means_, atol=1e-10)
    rs = np.random.RandomState(7)
    from sklearn.cluster import KMeans

    starts = []
    for _ in range(3):
        labels = KMeans(4, n_init=1, random_state=rs).fit(X).labels_
        resp = np.eye(4)[labels]
        nk = resp.sum(0) + 10 * np.finfo(float).eps
        m = resp.T @ X / nk[:, None]
        c = np.stack([(resp[:, k, None] * (X - m[k])).T @ (X - m[k]) / nk[k] + 1e-6 * np.eye(3) for k in range(4)])
        starts.append((nk / len(X), m, np.linalg.inv(c)))
    W, M, Pr = (np.stack(v) for v in zip(*starts))
    sk = GaussianMixture(4, n_init=3, tol=1e-3, random_state=7).fit(X)
    ours = GMM(4, n_init=3, tol=1e-3, weights_init=W, means_init=M, precisions_init=Pr).fit(X)
    assert ours.score(X) == pytest.approx(sk.score(X), abs=1e-9)
    assert ours.n_iter_ == sk.n_iter_ and ours.lower_bound_ == pytest.approx(sk.lower_bound_, abs=1e-9)
    with pytest.raises(ValueError, match="n_init"):
        GMM(4, n_init=2, weights_init=w, means_init=mu, precisions_init=prec).fit(X)
    with pytest.raises(ValueError, match="give all three"):
        GMM(4, means_init=mu)
    with pytest.raises(ValueError, match=r"means_init: expected shape \(4, 3\)"):
        GMM(4, weights_init=w, means_init=mu[:, :2], precisions_init=prec).fit(X)


def test_predict_proba_score_bic_equal_sklearn_for_the_same_parameters():
    X = _blobs(100, 1)
    sk = GaussianMixture(4, random_state=0).fit(X)
    ours = GMM.from_parameters(sk.weights_, sk.means_, sk.covariances_)
    np.testing.assert_allclose(ours.predict_proba(X).numpy(), sk.predict_proba(X), atol=1e-9)
    np.testing.assert_allclose(ours.score_samples(X).numpy(), sk.score_samples(X), atol=1e-9)
    assert ours.score(X) == pytest.approx(sk.score(X), abs=1e-10)
    assert ours.bic(X) == pytest.approx(sk.bic(X), rel=1e-12)
    assert ours.aic(X) == pytest.approx(sk.aic(X), rel=1e-12)
    np.testing.assert_array_equal(ours.predict(X).numpy(), sk.predict(X))


def test_accepts_numpy_float32_and_tensors_alike():
    X = _blobs(60, 2)
    a = GMM(3, random_state=5).fit(X.astype(np.float32))
    b = GMM(3, random_state=5).fit(torch.tensor(X.astype(np.float32)).double())
    torch.testing.assert_close(a.means_, b.means_)
    assert a.means_.dtype == torch.float64
    with pytest.raises(ValueError, match=r"X: expected shape \(N, A\)"):
        GMM(2).fit(X[:, 0])


def test_n_init_restarts_run_as_one_batch_and_keep_the_best():
    X = _blobs(80, 3)
    g = GMM(4, n_init=6, random_state=1).fit(X)
    scores = g.model_.restart_scores
    assert scores.shape == (6,)
    assert g.lower_bound_ == pytest.approx(float(scores.max()), abs=1e-12)
    assert g.score(X) == pytest.approx(float(scores.max()), abs=1e-6)
    with pytest.raises(ValueError, match="n_init"):
        GMM(2, n_init=2, init="time")


def test_sample_matches_the_mixture_moments():
    X = _blobs(100, 4)
    g = GMM(4, random_state=0).fit(X)
    x, k = g.sample(40000, generator=torch.Generator().manual_seed(0))
    w, mu, S = g.weights_, g.means_, g.covariances_
    mean = (w[:, None] * mu).sum(0)
    cov = (w[:, None, None] * (S + mu[:, :, None] * mu[:, None, :])).sum(0) - torch.outer(mean, mean)
    counts = torch.bincount(k, minlength=4).double() / 40000
    assert torch.allclose(counts, w, atol=0.01)
    assert torch.allclose(x.mean(0), mean, atol=0.05 * float(cov.diagonal().sqrt().max()))
    assert torch.allclose(torch.cov(x.T), cov, rtol=0.05, atol=0.05)


def test_time_init_uses_each_demonstrations_phase():
    # two demonstrations of different length: per-demonstration phase, not index / N
    assert torch.allclose(demonstration_phase([2, 4]), torch.tensor([0, 0.5, 0, 0.25, 0.5, 0.75]))
    gen = torch.Generator().manual_seed(0)
    t1, t2 = torch.linspace(0, 1, 30), torch.linspace(0, 1, 90)
    d1 = torch.stack([t1, torch.sin(3 * t1)], -1)[:, None] + 0.01 * torch.randn(30, 1, 2, generator=gen)
    d2 = torch.stack([t2, torch.sin(3 * t2)], -1)[:, None] + 0.01 * torch.randn(90, 1, 2, generator=gen)
    a = TPGMM(Euclidean(2), 3, 1).initialize(torch.cat([d1, d2]), phase=demonstration_phase([30, 90]))
    b = TPGMM(Euclidean(2), 3, 1).fit([d1, d2], max_iter=1)  # a list of demonstrations
    c = TPGMM(Euclidean(2), 3, 1).fit(torch.cat([d1, d2]), lengths=[30, 90], max_iter=1)
    torch.testing.assert_close(b.history[0], c.history[0])
    assert float(b.history[0]) == pytest.approx(float(a.score(torch.cat([d1, d2]))), abs=1e-12)
    # with the global index the first component would hold all of d1 and d2's beginning instead
    assert torch.allclose(a.means[:, 0, 0], torch.tensor([1 / 6, 0.5, 5 / 6]), atol=0.03)
    with pytest.warns(UserWarning, match="ONE demonstration"):
        TPGMM(Euclidean(2), 3, 1).fit(torch.cat([d1, d2]), max_iter=2)


def test_tp_hsmm_subsamples_only_when_asked():
    gen = torch.Generator().manual_seed(1)
    seqs = [torch.cumsum(torch.ones(40, 1, 2) * 0.1, 0) + 0.01 * torch.randn(40, 1, 2, generator=gen) for _ in range(3)]
    _, rep = TPHSMM.fit_select(Euclidean(2), seqs, [3])
    assert rep["n_samples"] == 120 and rep["subsample"] == 1
    _, rep = TPHSMM.fit_select(Euclidean(2), [s.numpy().astype(np.float32) for s in seqs], [3], subsample=4)
    assert rep["n_samples"] == 30


def test_lqt_reaches_a_held_target_and_the_cost_rule_is_scale_free():
    means = torch.tensor([[1.0, 2.0], [3.0, -1.0]])
    prec = torch.stack([torch.eye(2) * 4.0, torch.diag(torch.tensor([1.0, 9.0]))])
    seq = torch.cat([torch.zeros(30, dtype=torch.long), torch.ones(60, dtype=torch.long)])
    x0 = torch.zeros(2)
    tr = track_gaussians(Euclidean(2), means, prec, seq, x0, dt=0.1)
    assert torch.allclose(tr.states[-1], means[1], atol=0.15)  # settles near the last target
    assert torch.allclose(tr.states[0], x0)
    assert tr.control_cost == pytest.approx(default_control_cost(prec, seq, 0.1))
    # data in other units (× 1000): the same motion, scaled — the default cost follows the units
    big = track_gaussians(Euclidean(2), 1000 * means, prec / 1e6, seq, x0, dt=0.1)
    torch.testing.assert_close(big.states, 1000 * tr.states, rtol=1e-8, atol=1e-8)
    # a slower sampling of the same sequence (every 2nd step, dt doubled) gives nearly the same path
    half = track_gaussians(Euclidean(2), means, prec, seq[::2], x0, dt=0.2)
    assert float((half.states - tr.states[::2]).norm(dim=-1).max()) < 0.15


def test_lqt_with_a_full_state_precision_matches_the_one_step_closed_form():
    """Two steps: z_1 = A z_0 + B u_0 and the cost (z_1 − z̄)ᵀ Q (z_1 − z̄) + u_0ᵀ R u_0 (+ the
    pinned z_0's constant) is minimised by u_0 = (Bᵀ Q B + R)⁻¹ Bᵀ Q (z̄ − A z_0), with Q coupling
    position and velocity."""
    A, B = double_integrator(2, 0.3)
    L = torch.tensor([[2.0, 0, 0, 0], [0.5, 1.0, 0, 0], [-0.3, 0.2, 1.5, 0], [0.1, -0.4, 0.3, 0.8]], dtype=torch.float64)
    Q1 = L @ L.T
    Q = torch.stack([torch.eye(4, dtype=torch.float64), Q1])
    zbar = torch.tensor([[0.0, 0, 0, 0], [1.0, -2.0, 0.5, 3.0]], dtype=torch.float64)
    R = torch.diag(torch.tensor([0.2, 0.05], dtype=torch.float64))
    z0 = torch.tensor([0.3, 0.1, -1.0, 0.4], dtype=torch.float64)
    z, u = lqt(A, B, Q, zbar, R, z0)
    u0 = torch.linalg.solve(B.T @ Q1 @ B + R, B.T @ Q1 @ (zbar[1] - A @ z0))
    torch.testing.assert_close(u[0], u0)
    torch.testing.assert_close(z[1], A @ z0 + B @ u0)


def test_velocity_tracking_follows_position_and_velocity_and_its_cost_rule_is_scale_free():
    # two states moving right at 1 unit/s then up at 2 units/s, tracked from the origin
    means = torch.tensor([[0.5, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, 2.0]], dtype=torch.float64)
    cov = torch.stack([torch.diag(torch.tensor([0.04, 0.04, 0.01, 0.01])), torch.diag(torch.tensor([0.04, 0.09, 0.01, 0.04]))])
    prec = torch.linalg.inv(cov).double()
    seq = torch.cat([torch.zeros(20, dtype=torch.long), torch.ones(20, dtype=torch.long)])
    x0 = torch.zeros(2, dtype=torch.float64)
    tr = track_state_gaussians(means, prec, seq, x0, dt=0.05)
    assert tr.control_cost == pytest.approx(default_velocity_control_cost(prec, seq, 0.05))
    assert torch.allclose(tr.states[0], x0)
    assert torch.allclose(tr.velocities[10], means[0, 2:], atol=0.1)  # follows the demonstrated velocity
    assert torch.allclose(tr.velocities[-1], means[1, 2:], atol=0.1)
    # other units (× 1000): the same motion, scaled
    big = track_state_gaussians(1000 * means, prec / 1e6, seq, 1000 * x0, dt=0.05)
    torch.testing.assert_close(big.states, 1000 * tr.states, rtol=1e-8, atol=1e-6)
    # the same motion at half the speed (time × 2, velocities / 2, velocity precisions × 4)
    S = torch.diag(torch.tensor([1.0, 1.0, 0.5, 0.5], dtype=torch.float64))
    slow = track_state_gaussians(means @ S, torch.linalg.inv(S) @ prec @ torch.linalg.inv(S), seq, x0, dt=0.1)
    torch.testing.assert_close(slow.states, tr.states, rtol=1e-8, atol=1e-8)
    with pytest.raises(ValueError, match=r"x0: expected the start position \(2,\)"):
        track_state_gaussians(means, prec, seq, torch.zeros(4), dt=0.05)
    with pytest.raises(ValueError, match="means: expected \\(K, 2d\\)"):
        track_state_gaussians(means[:, :3], prec[:, :3, :3], seq, x0, dt=0.05)


def test_reproduce_any_tp_hsmm_on_poses():
    """A TP-HSMM on poses with pose frames, reproduced by LQT from the demonstrations' start:
    the reference follows the demonstrated path (positions and orientations)."""
    gen = torch.Generator().manual_seed(2)
    f1 = Frame.from_pose(torch.tensor([0.2, 0.0, 0.1, 1.0, 0, 0, 0]))
    f2 = Frame.from_pose(torch.tensor([0.5, 0.3, 0.1, 0.9238795, 0, 0, 0.3826834]))
    seqs, worlds = [], []
    for _ in range(3):
        s = torch.linspace(0, 1, 40)[:, None]
        pos = torch.cat([0.2 + 0.3 * s, 0.3 * s ** 2, 0.1 + 0.0 * s], -1) + 0.003 * torch.randn(40, 3, generator=gen)
        quat = torch.cat([torch.cos(0.3 * s), 0 * s, 0 * s, torch.sin(0.3 * s)], -1)
        world = torch.cat([pos, quat], -1)
        worlds.append(world)
        seqs.append(local_coordinates([f1, f2], world, POSE))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = TPHSMM(POSE, 5, 2).fit(seqs)
        out = reproduce(m, [f1, f2], worlds[0][0], horizon=40, dt=0.02)
    assert out.states.shape == (40, 7) and out.state_sequence[-1] == 4
    assert torch.allclose(out.states[0], worlds[0][0])
    mean_demo = torch.stack(worlds).mean(0)
    err = POSE.dist(out.states, POSE.canonicalize(mean_demo))
    # the path spans 0.4 m and 0.6 rad; the end lags (the last state is the mean of the last segment)
    assert float(err.mean()) < 0.03 and float(err[:30].max()) < 0.05


@pytest.mark.slow  # runs a command in a fresh interpreter
def test_library_reads_tptorch_num_threads():
    code = "import torch; import tptorch.gaussian; print(torch.get_num_threads())"
    env = dict(os.environ, TPTORCH_NUM_THREADS="1", PYTHONPATH=os.getcwd())
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
    env["TPTORCH_NUM_THREADS"] = "many"
    bad = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert bad.returncode != 0 and "TPTORCH_NUM_THREADS" in bad.stderr


def test_tp_models_have_the_scikit_learn_methods():
    gen = torch.Generator().manual_seed(3)
    frames = [Frame.from_matrix(torch.tensor([[0.0, -1.0], [1.0, 0.0]]), torch.tensor([1.0, 2.0])),
              Frame.from_matrix(2 * torch.eye(2), torch.tensor([-1.0, 0.0]))]
    seqs = []
    for _ in range(3):
        s = torch.linspace(0, 1, 50)[:, None]
        world = torch.cat([s, torch.sin(3 * s)], -1) + 0.02 * torch.randn(50, 2, generator=gen)
        seqs.append(local_coordinates(frames, world).numpy().astype(np.float32))  # numpy float32 accepted
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = TPHSMM(Euclidean(2), 3, 2)
        assert m.fit(seqs) is m
        x = torch.cat([torch.from_numpy(s).double() for s in seqs])
        torch.testing.assert_close(m.predict_proba(x).sum(-1), torch.ones(150))
        assert float(m.score(x)) == pytest.approx(float(m.score_samples(x).mean()))
        k = 3 + 2 * (2 + 3) * 3 - 1  # free parameters: 2 priors + K P (D + D(D+1)/2)
        assert float(m.bic(x)) == pytest.approx(-2 * float(m.score_samples(x).sum()) + k * np.log(150))
        with pytest.raises(ValueError, match="n_init"):
            m.fit(seqs, n_init=2)
        m.fit(seqs, init="kmeans", n_init=3, generator=gen)
    # samples of the world mixture for the frames: their mean is the mixture's
    xs, comp = m.sample(20000, frames, generator=gen)
    lw, world = m.gmm.world(frames)
    expected = (lw.exp()[:, None] * world.mean).sum(0)
    assert xs.shape == (20000, 2) and torch.allclose(xs.mean(0), expected, atol=0.02)


def test_chain_dynamics_visit_every_state_and_add_up_to_a_demonstration():
    """A stroke that returns over itself: with left-to-right dynamics a demonstration may skip
    states; the chain fit sees every state in every demonstration, so the mean durations add up to
    the demonstrations' length and the planned sequence visits all states."""
    gen = torch.Generator().manual_seed(4)
    seqs = []
    for T in (60, 66, 72):
        s = torch.linspace(0, 1, T)[:, None]
        xy = torch.cat([torch.sin(2 * np.pi * s), torch.sin(4 * np.pi * s)], -1)  # a figure eight
        seqs.append((xy + 0.01 * torch.randn(T, 2, generator=gen))[:, None])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = TPHSMM(Euclidean(2), 6, 1).fit(seqs, topology="chain")
    d = m.dynamics
    assert float(d.duration_mean.sum()) == pytest.approx(66.0, abs=1e-9)  # the mean length, exactly
    trans = d.log_transition.exp()
    torch.testing.assert_close(trans[:-1].argmax(-1), torch.arange(1, 6))
    seq = m.most_likely_states(66, final_state=5)
    assert torch.equal(torch.unique_consecutive(seq), torch.arange(6))
    with pytest.raises(ValueError, match="topology"):
        m.fit_dynamics(seqs, topology="ring")


def test_max_iter_zero_keeps_the_start_and_bad_values_name_the_field():
    """max_iter=0 returns the given start (its log-likelihood from scipy), no IndexError; negative
    or non-integer max_iter and a negative tol are refused with the field named."""
    from scipy.stats import multivariate_normal as mvn

    X = np.random.default_rng(0).normal(size=(200, 2))
    w = np.array([0.3, 0.7])
    m = np.array([[0.0, 0.0], [1.0, 1.0]])
    P = np.stack([np.eye(2), 2 * np.eye(2)])
    g = GMM(2, max_iter=0, weights_init=w, means_init=m, precisions_init=P).fit(X)
    ref = np.log(w[0] * mvn(m[0], np.eye(2)).pdf(X) + w[1] * mvn(m[1], np.eye(2) / 2).pdf(X)).mean()
    assert g.score(X) == pytest.approx(ref, abs=1e-12)
    assert g.n_iter_ == 0
    for kw, field in (({"max_iter": -1}, "max_iter"), ({"max_iter": 2.5}, "max_iter"), ({"tol": -1e-3}, "tol")):
        with pytest.raises(ValueError, match=field):
            GMM(2, **kw)
