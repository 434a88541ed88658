import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from tptorch.frames import Frame
from tptorch.gaussian import Gaussian, product, stack
from tptorch.manifolds import POSE, ROBOT, Euclidean, UnitQuaternion
from conftest import random_quaternions, random_spd

# Every test here runs on the compiled kernels and on the torch path.
pytestmark = pytest.mark.usefixtures("both_paths")


def _pose(n, gen, spread=0.3):
    return torch.cat([torch.randn(n, 3, generator=gen) * spread, random_quaternions(n, gen)], -1)


def test_log_prob_matches_scipy_on_rn(gen):
    E = Euclidean(4)
    mean, cov = torch.randn(3, 4, generator=gen), random_spd(3, 4, gen)
    x = torch.randn(3, 4, generator=gen)
    g = Gaussian(E, mean, cov)
    lp = g.log_prob(x)
    assert lp.shape == (3,)
    for i in range(3):
        assert math.isclose(float(lp[i]), multivariate_normal(mean[i].numpy(), cov[i].numpy()).logpdf(x[i].numpy()), rel_tol=1e-12)


def test_product_matches_closed_form_on_rn(gen):
    E = Euclidean(3)
    gs = [Gaussian(E, torch.randn(5, 3, generator=gen), random_spd(5, 3, gen)) for _ in range(3)]
    p = product(*gs)
    lam = sum(torch.linalg.inv(g.cov) for g in gs)
    cov = torch.linalg.inv(lam)
    mean = (cov @ sum(torch.linalg.inv(g.cov) @ g.mean.unsqueeze(-1) for g in gs)).squeeze(-1)
    assert p.mean.shape == (5, 3) and p.cov.shape == (5, 3, 3)
    assert torch.allclose(p.mean, mean, atol=1e-10)
    assert torch.allclose(p.cov, cov, atol=1e-10)


def test_fit_weighted_equals_sample_statistics_on_rn(gen):
    E = Euclidean(3)
    x = torch.randn(2, 50, 3, generator=gen)
    w = torch.rand(2, 50, generator=gen)
    g = Gaussian.fit(E, x, w, ridge=0.0)
    wn = w / w.sum(-1, keepdim=True)
    mean = (wn[..., None] * x).sum(-2)
    d = x - mean[:, None]
    cov = torch.einsum("bn,bni,bnj->bij", wn, d, d)
    assert torch.allclose(g.mean, mean) and torch.allclose(g.cov, cov, atol=1e-12)
    np.testing.assert_allclose(g.cov[0].numpy(), np.cov(x[0].numpy().T, aweights=w[0].numpy(), bias=True), atol=1e-12)


def test_log_prob_double_cover_invariant(gen):
    mean = _pose(4, gen)
    g = Gaussian(POSE, mean, random_spd(4, 6, gen, 0.05))
    x = _pose(4, gen)
    flipped = x.clone()
    flipped[:, 3:] *= -1
    mean_flipped = mean.clone()
    mean_flipped[:, 3:] *= -1
    assert torch.allclose(g.log_prob(x), g.log_prob(flipped))
    assert torch.allclose(g.log_prob(x), Gaussian(POSE, mean_flipped, g.cov).log_prob(x))


def test_fit_recovers_known_mean_on_pose_manifold(gen):
    mean = _pose(1, gen)[0]
    cov = torch.diag(torch.tensor([1e-4, 2e-4, 1e-4, 0.02, 0.01, 0.03]))
    g = Gaussian(POSE, mean, cov)
    x = g.sample(4000, gen)
    est = Gaussian.fit(POSE, x)
    assert float(POSE.dist(est.mean, mean)) < 0.01
    d = torch.diagonal(cov)
    sampling_std = torch.sqrt((d[:, None] * d[None, :] + cov**2) / 4000)
    assert bool(((est.cov - cov).abs() < 5 * sampling_std).all())


def test_fit_is_karcher_mean(gen):
    """At the fitted mean the weighted average of the log maps vanishes."""
    q = UnitQuaternion().exp(random_quaternions(1, gen).expand(30, 4), torch.randn(30, 3, generator=gen) * 0.8)
    w = torch.rand(30, generator=gen)
    g = Gaussian.fit(UnitQuaternion(), q, w)
    grad = ((w / w.sum())[:, None] * UnitQuaternion().log(g.mean.expand(30, 4), q)).sum(0)
    assert grad.norm() < 1e-9


def _transformed_pair(gen, n=6):
    g1 = Gaussian(ROBOT, torch.cat([_pose(n, gen), torch.rand(n, 1, generator=gen)], -1), random_spd(n, 7, gen, 0.05))
    g2 = Gaussian(ROBOT, torch.cat([_pose(n, gen), torch.rand(n, 1, generator=gen)], -1), random_spd(n, 7, gen, 0.05))
    return g1, g2


def test_product_is_frame_equivariant(gen):
    g1, g2 = _transformed_pair(gen)
    f = Frame.from_pose(_pose(6, gen))
    lhs = product(g1.transform(f), g2.transform(f))
    rhs = product(g1, g2).transform(f)
    assert torch.allclose(ROBOT.dist(lhs.mean, rhs.mean), torch.zeros(6), atol=1e-7)
    assert torch.allclose(lhs.cov, rhs.cov, atol=1e-8)


def test_product_is_stationary_point_and_matches_fixed_iterations(gen):
    g1, g2 = _transformed_pair(gen)
    p = product(g1, g2)
    # fixed point: sum of transported precisions times log maps vanishes at the product mean
    eta = 0
    for g in (g1, g2):
        Pt = ROBOT.transport_bilinear(g.mean, p.mean, g.precision)
        eta = eta + (Pt @ ROBOT.log(p.mean, g.mean).unsqueeze(-1)).squeeze(-1)
    assert eta.abs().max() < 1e-6
    q = product(g1, g2, iterations=40)
    assert torch.allclose(ROBOT.dist(p.mean, q.mean), torch.zeros(6), atol=1e-7)
    assert torch.allclose(p.cov, q.cov, atol=1e-8)


def test_product_of_identical_factors_halves_covariance(gen):
    g, _ = _transformed_pair(gen)
    p = product(g, g)
    assert torch.allclose(ROBOT.dist(p.mean, g.mean), torch.zeros(6), atol=1e-7)
    assert torch.allclose(p.cov, g.cov / 2, atol=1e-10)


def test_batched_product_equals_loop(gen):
    g1, g2 = _transformed_pair(gen)
    p = product(g1, g2)
    for i in range(6):
        pi = product(g1[i], g2[i])
        assert torch.allclose(ROBOT.dist(pi.mean, p.mean[i]), torch.zeros(()), atol=1e-7)
        assert torch.allclose(pi.cov, p.cov[i], atol=1e-8)


def test_gradcheck_log_prob_and_product(gen):
    g1, g2 = _transformed_pair(gen, n=1)
    x = torch.cat([_pose(1, gen), torch.rand(1, 1, generator=gen)], -1)
    shift = torch.zeros(1, 7, requires_grad=True)

    def f(shift):
        a = Gaussian(ROBOT, ROBOT.exp(g1.mean, shift), g1.cov, validate=False)
        p = product(a, g2, iterations=8)
        return p.log_prob(x) + g1.log_prob(ROBOT.exp(x, shift))

    assert torch.autograd.gradcheck(f, (shift,))


def test_documented_shapes(gen):
    g = Gaussian(ROBOT, ROBOT.identity((2, 3)), 0.1 * torch.eye(7).expand(2, 3, 7, 7))
    assert g.batch_shape == (2, 3)
    assert g.log_prob(ROBOT.identity((2, 3))).shape == (2, 3)
    assert g.log_prob(ROBOT.identity((5, 1, 1))).shape == (5, 2, 3)
    assert g.sample(4, gen).shape == (4, 2, 3, 8)
    x = torch.cat([_pose(12, gen), torch.rand(12, 1, generator=gen)], -1).reshape(3, 4, 8)
    assert Gaussian.fit(ROBOT, x).mean.shape == (3, 8)
    assert stack([g[0], g[1]], dim=0).batch_shape == (2, 3)


def test_bad_input_raises(gen):
    with pytest.raises(ValueError, match="mean.*unit norm"):
        Gaussian(POSE, torch.tensor([0, 0, 0, 2.0, 0, 0, 0]), torch.eye(6))
    with pytest.raises(ValueError, match=r"cov: expected shape \(\.\.\., 6, 6\)"):
        Gaussian(POSE, POSE.identity(), torch.eye(7))
    with pytest.raises(ValueError, match="positive definite"):
        Gaussian(POSE, POSE.identity(), -torch.eye(6))
    with pytest.raises(ValueError, match="NaN"):
        Gaussian(POSE, POSE.identity(), torch.full((6, 6), float("nan")))
    with pytest.raises(ValueError, match="weights"):
        Gaussian.fit(Euclidean(2), torch.zeros(5, 2), torch.ones(4))
    with pytest.raises(ValueError, match="differs"):
        product(Gaussian(POSE, POSE.identity(), torch.eye(6)), Gaussian(ROBOT, ROBOT.identity(), torch.eye(7)))


def test_product_far_apart_factors_converge_or_warn(gen):
    """Factors whose orientations disagree by up to π: no NaN; either converged or reported."""
    import warnings

    from tptorch.settings import NumericalWarning

    n = 300
    cov = torch.diag(torch.tensor([1e-3, 1e-3, 1e-3, 0.05, 0.05, 0.05, 1e-4]))
    state = lambda: torch.cat([torch.randn(n, 3, generator=gen) * 0.1, random_quaternions(n, gen), torch.rand(n, 1, generator=gen)], -1)
    g1, g2 = Gaussian(ROBOT, state(), cov), Gaussian(ROBOT, state(), 2 * cov)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        p = product(g1, g2)
    assert torch.isfinite(p.mean).all() and torch.isfinite(p.cov).all()
    eta = 0
    for g in (g1, g2):
        Pt = ROBOT.transport_bilinear(g.mean, p.mean, g.precision)
        eta = eta + (Pt @ ROBOT.log(p.mean, g.mean).unsqueeze(-1)).squeeze(-1)
    converged = eta.abs().amax(-1) < 1e-6
    n_reported = sum(int(str(w.message).split(": ")[1].split(" of ")[0]) for w in caught
                     if issubclass(w.category, NumericalWarning))
    assert converged.float().mean() > 0.9
    assert n_reported >= int((~converged).sum())


def test_product_newton_converges_in_few_iterations(gen):
    """Factors ~1 rad apart: six Newton steps reach the tolerance solution (plain iteration needs ~20)."""
    g1, _ = _transformed_pair(gen)
    v = torch.randn(6, 7, generator=gen) * torch.tensor([0.05, 0.05, 0.05, 0.6, 0.6, 0.6, 0.01])
    g2 = Gaussian(ROBOT, ROBOT.exp(g1.mean, v), random_spd(6, 7, gen, 0.05))
    exact = product(g1, g2)
    few = product(g1, g2, iterations=6)
    assert torch.allclose(ROBOT.dist(exact.mean, few.mean), torch.zeros(6), atol=1e-8)
