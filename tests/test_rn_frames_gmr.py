"""R^n frames, GMR and the TP-GMM world mixture, against numpy / closed forms."""

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from tptorch.frames import Frame, LinearFrame, local_coordinates
from tptorch.gaussian import Gaussian
from tptorch.manifolds import POSE, ROBOT, Euclidean, Product, UnitQuaternion
from tptorch.models.gmr import GMR, condition
from tptorch.models.tp_gmm import TPGMM, TPGMMParameters
from conftest import random_quaternions, random_spd


def _invertible(n, batch, gen):
    return torch.randn(*batch, n, n, generator=gen) + 2.0 * torch.eye(n)


@pytest.mark.parametrize("n", [1, 2, 5])
def test_linear_frame_matches_numpy(n, gen):
    A, b = _invertible(n, (4,), gen), torch.randn(4, n, generator=gen)
    f = Frame.from_matrix(A, b)
    x = torch.randn(4, n, generator=gen)
    expected = np.einsum("bij,bj->bi", A.numpy(), x.numpy()) + b.numpy()
    np.testing.assert_allclose(f.apply(x).numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(f.apply_inverse(f.apply(x)).numpy(), x.numpy(), atol=1e-10)
    g = Frame.from_matrix(_invertible(n, (4,), gen), torch.randn(4, n, generator=gen))
    np.testing.assert_allclose(f.compose(g).apply(x).numpy(), f.apply(g.apply(x)).numpy(), atol=1e-10)
    # Gaussians: mean A μ + b, covariance A Σ Aᵀ; the density is the push-forward (Jacobian |det A|).
    cov = random_spd(4, n, gen)
    G = Gaussian(Euclidean(n), x, cov)
    W = f.apply_gaussian(G)
    An = A.numpy()
    np.testing.assert_allclose(W.cov.numpy(), An @ cov.numpy() @ An.transpose(0, 2, 1), atol=1e-10)
    y = torch.randn(4, n, generator=gen)
    logdet = np.log(np.abs(np.linalg.det(An)))
    np.testing.assert_allclose(W.log_prob(f.apply(y)).numpy(), G.log_prob(y).numpy() - logdet, atol=1e-9)
    # the precision path (a Gaussian known by its precision) gives the same world Gaussian
    P = Gaussian(Euclidean(n), x, None, precision=torch.linalg.inv(cov), validate=False)
    np.testing.assert_allclose(f.apply_gaussian(P).cov.numpy(), W.cov.numpy(), atol=1e-8)
    back = f.apply_inverse_gaussian(W)
    np.testing.assert_allclose(back.cov.numpy(), cov.numpy(), atol=1e-9)


def test_linear_frame_batches_broadcast(gen):
    f = LinearFrame.rigid_2d(torch.tensor([0.3, -1.2, 2.0]), torch.randn(3, 2, generator=gen))
    x = torch.randn(5, 1, 2, generator=gen)
    out = f.apply(x)  # (5, 3, 2)
    assert out.shape == (5, 3, 2)
    c, s = math.cos(-1.2), math.sin(-1.2)
    R = np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(out[:, 1].numpy(), x[:, 0].numpy() @ R.T + f.b[1].numpy(), atol=1e-12)
    assert f.unsqueeze(-1).batch_shape == (3, 1)
    assert f[1].batch_shape == ()


def test_wrong_manifold_raises_naming_both(gen):
    pose = Frame.from_pose(torch.tensor([0.1, 0, 0, 1.0, 0, 0, 0]))
    g2 = Gaussian(Euclidean(2), torch.zeros(2), torch.eye(2))
    with pytest.raises(ValueError, match=r"pose Frame.*Euclidean\(2\)"):
        pose.apply_gaussian(g2)
    with pytest.raises(ValueError, match=r"Frame.*Euclidean\(4\)"):
        pose.apply(torch.tensor([0.3, 0.2, 1.0, -1.0]))  # (x, y, vx, vy) is not a quaternion
    with pytest.raises(ValueError, match=r"Euclidean\(4\)"):
        pose.apply(torch.tensor([1.0, 0, 0, 0]), Euclidean(4))
    q = random_quaternions(3, gen)
    assert torch.allclose(pose.apply(q), pose.apply(q, UnitQuaternion()))  # unit 4-vectors stay quaternions
    lin = Frame.from_matrix(torch.eye(2), torch.ones(2))
    with pytest.raises(ValueError, match=r"LinearFrame\(R\^2.*trailing size 2"):
        lin.apply(torch.zeros(3))
    g8 = Gaussian(ROBOT, ROBOT.identity(), torch.eye(7))
    with pytest.raises(ValueError, match=r"LinearFrame\(R\^2.*not on Euclidean\(3\) × UnitQuaternion"):
        lin.apply_gaussian(g8)
    with pytest.raises(ValueError, match="A: must be invertible"):
        Frame.from_matrix(torch.tensor([[1.0, 2.0], [2.0, 4.0]]))
    with pytest.raises(ValueError, match="b: expected"):
        Frame.from_matrix(torch.eye(2), torch.zeros(3))


def _np_conditional(w, mu, S, x, i, o):
    """Direct Gaussian conditioning (numpy/scipy), for one query x."""
    h = np.array([w[k] * multivariate_normal(mu[k][i], S[k][np.ix_(i, i)]).pdf(x) for k in range(len(w))])
    h /= h.sum()
    ms, Cs = [], []
    for k in range(len(w)):
        Sii_inv = np.linalg.inv(S[k][np.ix_(i, i)])
        ms.append(mu[k][o] + S[k][np.ix_(o, i)] @ Sii_inv @ (x - mu[k][i]))
        Cs.append(S[k][np.ix_(o, o)] - S[k][np.ix_(o, i)] @ Sii_inv @ S[k][np.ix_(i, o)])
    m = sum(h[k] * ms[k] for k in range(len(w)))
    C = sum(h[k] * (Cs[k] + np.outer(ms[k], ms[k])) for k in range(len(w))) - np.outer(m, m)
    return m, C, h


@pytest.mark.parametrize("inputs", [[0], [0, 2]])
def test_gmr_two_components_matches_direct_conditioning(inputs, gen):
    D = 4
    mu = torch.randn(2, D, generator=gen)
    S = random_spd(2, D, gen)
    w = torch.tensor([0.35, 0.65])
    x = torch.randn(6, len(inputs), generator=gen)
    res = condition(w.log(), Gaussian(Euclidean(D), mu, S), x, inputs)
    out = [d for d in range(D) if d not in inputs]
    for n in range(6):
        m, C, h = _np_conditional(w.numpy(), mu.numpy(), S.numpy(), x[n].numpy(), inputs, out)
        np.testing.assert_allclose(res.mean[n].numpy(), m, atol=1e-10)
        np.testing.assert_allclose(res.cov[n].numpy(), C, atol=1e-10)
        np.testing.assert_allclose(res.responsibilities[n].numpy(), h, atol=1e-10)


def test_gmr_batched_mixtures_match_one_by_one(gen):
    mu, S = torch.randn(3, 2, 3, generator=gen), random_spd(6, 3, gen).reshape(3, 2, 3, 3)
    lw = torch.log_softmax(torch.randn(3, 2, generator=gen), -1)
    x = torch.randn(5, 1, generator=gen)
    batch = condition(lw, Gaussian(Euclidean(3), mu, S), x, [1])
    for b in range(3):
        one = condition(lw[b], Gaussian(Euclidean(3), mu[b], S[b]), x, [1])
        torch.testing.assert_close(batch.mean[b], one.mean)
        torch.testing.assert_close(batch.cov[b], one.cov)


def test_riemannian_gmr_single_component_is_tangent_conditioning(gen):
    M = Product(Euclidean(1), UnitQuaternion())
    q = random_quaternions(1, gen)[0]
    mu = torch.cat([torch.tensor([0.5]), q])
    S = random_spd(1, 4, gen, 0.05)[0]
    t = torch.tensor([[0.9], [0.1]])
    res = condition(torch.zeros(1), Gaussian(M, mu[None], S[None]), t, [0])
    gain = S[1:, :1] / S[0, 0]
    for n in range(2):
        expected = UnitQuaternion().exp(q, (gain * (t[n] - 0.5)).squeeze(-1))
        assert float(UnitQuaternion().dist(res.mean[n], expected)) < 1e-9
        # the Schur complement, moved by parallel transport to the tangent space at the new mean
        schur = S[1:, 1:] - gain @ S[:1, 1:]
        torch.testing.assert_close(res.cov[n], UnitQuaternion().transport_bilinear(q, expected, schur), atol=1e-9, rtol=0)
        assert not torch.allclose(res.cov[n], schur, atol=1e-4)  # the transport matters here


def test_riemannian_gmr_symmetric_components_average_to_the_middle(gen):
    """Two equally likely components whose outputs are mirror images about q0 regress to q0,
    with the spread between them in the covariance (a Euclidean average of quaternions would not
    stay on S^3 and would not give the geodesic middle for large offsets)."""
    M = Product(Euclidean(1), UnitQuaternion())
    S3 = UnitQuaternion()
    q0 = random_quaternions(1, gen)[0]
    v = torch.tensor([0.9, -0.4, 0.6])
    q1, q2 = S3.exp(q0, v), S3.exp(q0, -v)
    mu = torch.stack([torch.cat([torch.zeros(1), q1]), torch.cat([torch.zeros(1), q2])])
    S = torch.eye(4).expand(2, 4, 4) * 0.01
    res = condition(torch.log(torch.tensor([0.5, 0.5])), Gaussian(M, mu, S), torch.zeros(1, 1), [0])
    assert float(S3.dist(res.mean[0], q0)) < 1e-8
    expected = 0.01 * torch.eye(3) + torch.outer(v, v)  # both offsets ±v seen from q0
    torch.testing.assert_close(res.cov[0], expected, atol=1e-6, rtol=0)


def test_tp_gmm_world_is_the_product_over_linear_frames(gen):
    K, P, n = 2, 2, 3
    mu = torch.randn(K, P, n, generator=gen)
    cov = random_spd(K * P, n, gen).reshape(K, P, n, n)
    m = TPGMM(Euclidean(n), K, P).set_parameters(TPGMMParameters(torch.tensor([0.3, 0.7]).log(), mu, cov))
    frames = [Frame.from_matrix(_invertible(n, (), gen), torch.randn(n, generator=gen)) for _ in range(P)]
    lw, world = m.world(frames)
    for k in range(K):
        precs, etas = [], []
        for p, f in enumerate(frames):
            A, b = f.A.numpy(), f.b.numpy()
            Sw = A @ cov[k, p].numpy() @ A.T
            Lw = np.linalg.inv(Sw)
            precs.append(Lw)
            etas.append(Lw @ (A @ mu[k, p].numpy() + b))
        C = np.linalg.inv(sum(precs))
        np.testing.assert_allclose(world.cov[k].numpy(), C, atol=1e-9)
        np.testing.assert_allclose(world.mean[k].numpy(), C @ sum(etas), atol=1e-9)
    # GMR through the TP-GMM equals conditioning the world mixture
    t = torch.randn(4, 1, generator=gen)
    a = GMR(m, [0]).predict(t, frames)
    b = condition(lw, world, t, [0])
    torch.testing.assert_close(a.mean, b.mean)
    # frames batched over B scenes give each scene's mixture
    fb = [Frame.from_matrix(torch.stack([f.A, 2 * f.A]), torch.stack([f.b, -f.b])) for f in frames]
    _, wb = m.world(fb)
    torch.testing.assert_close(wb.mean[0], world.mean)
    assert wb.batch_shape == (2, K)


def test_local_coordinates_and_pose_frames_unchanged(gen):
    pose = Frame.from_pose(torch.cat([torch.randn(3, generator=gen), random_quaternions(1, gen)[0]]))
    x = torch.cat([torch.randn(5, 3, generator=gen), random_quaternions(5, gen)], -1)
    loc = local_coordinates([pose, Frame.identity()], x)
    assert loc.shape == (5, 2, 7)
    assert torch.allclose(POSE.dist(pose.apply(loc[:, 0]), x), torch.zeros(5), atol=1e-9)
