"""Gaussian products that converge or say why: the damped fixed-point fallback of
tptorch.gaussian.product where Newton's steps stop shrinking (factors far apart), checked against
a plain fixed-point iteration written here and run to 1e-13, and the continuation across the cut
locus for correlated factors whose product mean lies beyond one (checked against the continued
equation written here in numpy), on both paths (compiled, torch)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tptorch import gaussian
from tptorch.gaussian import PRODUCT_STATS, Gaussian, _fixed_point_residual, product
from tptorch.manifolds import ROBOT, rotvec_to_quat
from tptorch.manifolds.quaternion import quat_multiply
from tptorch.settings import NUMERICS, NumericalWarning
from conftest import random_quaternions, random_spd

M = ROBOT


def _plain_fixed_point(means, precisions, tol=1e-13, max_iter=5000):
    """μ ← exp(μ, H₀⁻¹ Σ_p T_p Λ_p log(μ, m_p)), H₀ = Σ_p T_p Λ_p T_pᵀ, from the first mean
    (the textbook product on a manifold; no damping, no trust region)."""
    mu = means[0].clone()
    for _ in range(max_iter):
        u = M.log(mu.expand_as(means), means)  # (F, n, D): the factors' means seen from μ
        lam = M.transport_bilinear(means, mu, precisions)  # (F, n, D, D)
        step = torch.linalg.solve(lam.sum(0), (lam @ u.unsqueeze(-1)).squeeze(-1).sum(0))
        mu = M.exp(mu, step)
        if float(step.abs().max()) < tol:
            return mu, True
    return mu, False


def _far_apart(n, generator, low=2.3, high=3.0):
    """Pairs of robot-state Gaussians whose orientations are low..high rad apart."""
    q0 = random_quaternions(n, generator)
    axis = torch.randn(n, 3, generator=generator)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = low + (high - low) * torch.rand(n, 1, generator=generator)
    q1 = quat_multiply(rotvec_to_quat(axis * angle), q0)
    means = [torch.cat([torch.randn(n, 3, generator=generator) * 0.2, q,
                        torch.rand(n, 1, generator=generator) * 0.08], -1) for q in (q0, q1)]
    return [Gaussian(M, m, random_spd(n, 7, generator, 0.05)) for m in means]


@pytest.mark.parametrize("path", ["compiled", "torch"])
def test_far_apart_factors_converge_to_the_plain_fixed_point(path, monkeypatch):
    monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
    a, b = _far_apart(400, torch.Generator().manual_seed(0))
    PRODUCT_STATS.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)  # no entry may be left unconverged
        p = product(a, b)
    assert PRODUCT_STATS.entries == 400 and PRODUCT_STATS.not_converged == 0
    fallback = PRODUCT_STATS.fallback
    assert fallback >= 1  # the workload does exercise the fallback (Newton stalls)
    ms, Ps = torch.stack([a.mean, b.mean]), torch.stack([a.precision, b.precision])
    reference, ok = _plain_fixed_point(ms, Ps)
    assert ok
    # Every entry is a fixed point; two far-apart factors may have several, and Newton's (from the
    # first mean) need not be the plain iteration's.
    assert float(_fixed_point_residual(M, ms, Ps, p.mean).max()) < 1e-9
    # The entries where Newton stalls (those left unconverged without the fallback) take the
    # fallback, which finds the plain iteration's fixed point.
    monkeypatch.setattr(gaussian, "FALLBACK_ITERATIONS_PER_ITERATION", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        newton_only = product(a, b)
    stalled = _fixed_point_residual(M, ms, Ps, newton_only.mean) > 1e-8
    assert int(stalled.sum()) == fallback
    assert float(M.dist(p.mean[stalled], reference[stalled]).max()) < 1e-9


def _both_paths(a, b, monkeypatch, **kw):
    """product(a, b, **kw) on the compiled and the torch path → {path: (Gaussian, stats)}."""
    out = {}
    for path in ("compiled", "torch"):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
        PRODUCT_STATS.reset()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            out[path] = (product(a, b, **kw), PRODUCT_STATS.as_dict())
    return out


def test_fallback_entries_equal_on_both_paths(monkeypatch):
    a, b = _far_apart(400, torch.Generator().manual_seed(0))
    out = _both_paths(a, b, monkeypatch)
    assert out["compiled"][1] == out["torch"][1]
    assert float(M.dist(out["compiled"][0].mean, out["torch"][0].mean).max()) < 1e-10
    torch.testing.assert_close(out["compiled"][0].precision, out["torch"][0].precision, rtol=1e-9, atol=1e-9)


def _coupled(n, generator):
    """Factors whose positions and orientations are strongly correlated, world means ~1-3 rad
    apart (as benchmarks/gaussians.py's random frames): for some, the product mean lies beyond a
    factor's cut locus."""
    A = torch.randn(2, n, 7, 7, generator=generator)
    scales = torch.tensor([1e-4, 1e-4, 1e-4, 0.02, 0.02, 0.02, 1e-4]).sqrt()
    cov = scales[:, None] * (A @ A.transpose(-1, -2) / 7 + 0.2 * torch.eye(7)) * scales[None, :]
    means = [torch.cat([torch.rand(n, 3, generator=generator) * 0.5, random_quaternions(n, generator),
                        torch.full((n, 1), 0.04)], -1) for _ in range(2)]
    return [Gaussian(M, means[i], cov[i]) for i in range(2)]


def _continued_equation(means, precisions, mu):
    """Independently of the library (numpy, scipy): with the factors' quaternions put on the first
    factor's hemisphere, the residual r_p = Log(μ ⊗ m_p⁻¹) of the *signed* relative quaternion
    (angle 2·atan2(|u|, w) ∈ [0, 2π)), the transports T_p = rotation by r_p / 2; returns
    G = Σ_p T_p Λ_p r_p, Σ_p T_p Λ_p T_pᵀ and the largest residual angle of each entry."""
    means, precisions, mu = means.numpy(), precisions.numpy(), mu.numpy()
    F, n = means.shape[:2]
    G = np.zeros((n, 7))
    lam = np.zeros((n, 7, 7))
    angle = np.zeros(n)
    for e in range(n):
        q0 = means[0, e, 3:7]
        for p in range(F):
            qp = means[p, e, 3:7] * (1.0 if q0 @ means[p, e, 3:7] >= 0 else -1.0)
            wxyz = _hamilton(mu[e, 3:7], qp * np.array([1, -1, -1, -1]))  # μ ⊗ m_p⁻¹, its own sign
            w, u = wxyz[0], wxyz[1:]
            theta = 2 * np.arctan2(np.linalg.norm(u), w)
            rot = theta * u / np.linalg.norm(u) if np.linalg.norm(u) > 0 else np.zeros(3)
            r = np.r_[mu[e, :3] - means[p, e, :3], rot, mu[e, 7:] - means[p, e, 7:]]
            T = np.eye(7)
            T[3:6, 3:6] = Rotation.from_rotvec(0.5 * rot).as_matrix()
            G[e] += T @ precisions[p, e] @ r
            lam[e] += T @ precisions[p, e] @ T.T
            angle[e] = max(angle[e], theta)
    return G, lam, angle


def _hamilton(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


@pytest.mark.parametrize("path", ["compiled", "torch"])
def test_products_beyond_a_cut_locus_converge_on_the_continued_equation_and_say_so(path, monkeypatch):
    monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
    a, b = _coupled(600, torch.Generator().manual_seed(4))
    PRODUCT_STATS.reset()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        p = product(a, b)
    messages = [str(w.message) for w in caught if issubclass(w.category, NumericalWarning)]
    stats = PRODUCT_STATS.as_dict()
    assert stats["not_converged"] == 0
    ms, Ps = torch.stack([a.mean, b.mean]), torch.stack([a.precision, b.precision])
    residual = _fixed_point_residual(M, ms, Ps, p.mean)
    beyond = residual > 1e-8
    # Every entry solves the principal equation except those counted and reported as beyond a
    # cut locus (this seed has some: the warning path runs).
    assert int(beyond.sum()) == stats["beyond_cut_locus"] >= 1
    assert len(messages) == 1 and f"{stats['beyond_cut_locus']} of 600 have their mean beyond" in messages[0]
    # Those solve the continued equation, with some residual angle past π, and their precision is
    # the sum of the continuously transported precisions.
    G, lam, angle = _continued_equation(ms[:, beyond], Ps[:, beyond], p.mean[beyond])
    scale = np.abs(Ps[:, beyond].numpy()).max()
    assert np.abs(G).max() < 1e-8 * scale
    assert (angle > np.pi).all()
    np.testing.assert_allclose(p.precision[beyond].numpy(), lam, rtol=1e-9, atol=1e-9 * scale)


def test_continued_entries_equal_on_both_paths(monkeypatch):
    """The continuation (and its damped retries) runs the same steps in the compiled kernel and in
    batched torch: same statuses, means and precisions entry by entry."""
    a, b = _coupled(600, torch.Generator().manual_seed(4))
    out = _both_paths(a, b, monkeypatch)
    assert out["compiled"][1] == out["torch"][1] and out["torch"][1]["beyond_cut_locus"] >= 1
    fast, ref = out["compiled"][0], out["torch"][0]
    # The same quaternion sign too: on the continued branch the sign carries the branch.
    torch.testing.assert_close(fast.mean, ref.mean, rtol=0, atol=1e-10)
    torch.testing.assert_close(fast.precision, ref.precision, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(fast.precision_tril, ref.precision_tril, rtol=1e-8, atol=1e-8)


def test_without_the_fallbacks_stalled_entries_are_reported_not_converged(monkeypatch):
    """With no fallback steps allowed, the entries where Newton stalls get the first factor's mean
    and are counted as not converged, on both paths."""
    a, b = _coupled(600, torch.Generator().manual_seed(4))
    monkeypatch.setattr(gaussian, "FALLBACK_ITERATIONS_PER_ITERATION", 0)
    for path in ("compiled", "torch"):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
        PRODUCT_STATS.reset()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            p = product(a, b)
        stats = PRODUCT_STATS.as_dict()
        assert stats["not_converged"] == stats["fallback"] >= 1 and stats["beyond_cut_locus"] == 0
        ms, Ps = torch.stack([a.mean, b.mean]), torch.stack([a.precision, b.precision])
        bad = _fixed_point_residual(M, ms, Ps, p.mean) > 1e-8
        assert int(bad.sum()) == stats["not_converged"]
        assert torch.equal(p.mean[bad], a.mean[bad])
        assert any("not converged" in str(w.message) for w in caught)


@pytest.mark.parametrize("path", ["compiled", "torch"])
def test_tangent_space_start_finds_newtons_fixed_point(path, monkeypatch):
    """Factors 0.2–1.9 rad apart (within TANGENT_START_ANGLE): Newton from the plain fixed-point
    step at the first mean converges to the same fixed point as Newton from the first mean itself
    (the start with the angle set to 0), entry by entry, on both paths."""
    monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
    a, b = _far_apart(300, torch.Generator().manual_seed(2), low=0.2, high=1.9)
    ms, Ps = torch.stack([a.mean, b.mean]), torch.stack([a.precision, b.precision])
    assert bool(gaussian._near_first(M, ms).all())
    out = {}
    for angle in (gaussian.TANGENT_START_ANGLE, 0.0):
        monkeypatch.setattr(gaussian, "TANGENT_START_ANGLE", angle)
        PRODUCT_STATS.reset()
        out[angle] = (product(a, b), PRODUCT_STATS.as_dict())
    (new, new_stats), (old, old_stats) = out.values()
    assert new_stats["not_converged"] == old_stats["not_converged"] == 0
    assert float(_fixed_point_residual(M, ms, Ps, new.mean).max()) < 1e-9
    assert float(M.dist(new.mean, old.mean).max()) < 1e-10
    torch.testing.assert_close(new.precision, old.precision, rtol=1e-9, atol=1e-9)
