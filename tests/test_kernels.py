"""The compiled kernels (tptorch._kernels) against the torch implementations they replace."""

import math
import warnings

import pytest
import torch

from tptorch import _kernels
from tptorch.frames import Frame
from tptorch.gaussian import Gaussian, product
from tptorch.manifolds import POSE, ROBOT, Euclidean, Product, UnitQuaternion
from tptorch.settings import NUMERICS, NumericalWarning
from conftest import random_quaternions, random_spd

pytestmark = pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba not installed")


def _both(fn, monkeypatch):
    """fn() with the compiled kernels, then on the torch path; warnings recorded for each."""
    out = []
    for compiled in (True, False):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", compiled)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = fn()
        out.append((result, [str(w.message) for w in caught if issubclass(w.category, NumericalWarning)]))
    return out


def _points(M, n, gen, spread):
    if isinstance(M, UnitQuaternion):
        return random_quaternions(n, gen)
    parts = [torch.randn(n, 3, generator=gen) * spread, random_quaternions(n, gen)]
    if M.ambient_dim == 8:
        parts.append(torch.rand(n, 1, generator=gen) * 0.08)
    return torch.cat(parts, -1)


@pytest.mark.parametrize("manifold", [ROBOT, POSE, UnitQuaternion()], ids=["robot", "pose", "s3"])
@pytest.mark.parametrize("n_factors", [2, 3])
def test_product_kernel_equals_torch(manifold, n_factors, gen, monkeypatch):
    n, D = 400, manifold.dim
    gs = [Gaussian(manifold, _points(manifold, n, gen, 0.2), random_spd(n, D, gen, 0.05)) for _ in range(n_factors)]
    for g in gs:
        g.precision
    (fast, w_fast), (ref, w_ref) = _both(lambda: product(*gs), monkeypatch)
    assert torch.allclose(manifold.dist(fast.mean, ref.mean), torch.zeros(n), atol=1e-12)
    assert torch.allclose(fast.precision, ref.precision, rtol=1e-10, atol=1e-10)
    assert torch.allclose(fast.precision_tril, ref.precision_tril, rtol=1e-9, atol=1e-9)
    # Random orientations put some pairs near the cut locus: both report the same entries.
    assert w_fast == w_ref


@pytest.mark.parametrize("iterations", [0, 1, 3])
def test_fixed_iterations_equal_torch(iterations, gen, monkeypatch):
    g1 = Gaussian(ROBOT, _points(ROBOT, 50, gen, 0.2), random_spd(50, 7, gen, 0.05))
    g2 = Gaussian(ROBOT, _points(ROBOT, 50, gen, 0.2), random_spd(50, 7, gen, 0.05))
    (fast, _), (ref, _) = _both(lambda: product(g1, g2, iterations=iterations), monkeypatch)
    assert torch.allclose(ROBOT.dist(fast.mean, ref.mean), torch.zeros(50), atol=1e-12)
    assert torch.allclose(fast.precision, ref.precision, rtol=1e-10, atol=1e-10)


def test_broadcast_batches_and_shapes(gen, monkeypatch):
    """Factors of batch (B, 1) and (1, K), as world components of K states in B scenes."""
    B, K = 5, 4
    g1 = Gaussian(ROBOT, _points(ROBOT, B, gen, 0.2).view(B, 1, 8), random_spd(B, 7, gen, 0.05).view(B, 1, 7, 7))
    g2 = Gaussian(ROBOT, _points(ROBOT, K, gen, 0.2).view(1, K, 8), random_spd(K, 7, gen, 0.05).view(1, K, 7, 7))
    (fast, _), (ref, _) = _both(lambda: product(g1, g2), monkeypatch)
    assert fast.mean.shape == (B, K, 8) and fast.precision.shape == (B, K, 7, 7)
    assert torch.allclose(ROBOT.dist(fast.mean, ref.mean), torch.zeros(B, K), atol=1e-12)
    for b in range(B):  # and equal to the loop over entries
        one = product(g1[b, 0], g2[0, 1])
        assert torch.allclose(ROBOT.dist(one.mean, fast.mean[b, 1]), torch.zeros(()), atol=1e-12)


def test_product_of_agreeing_orientations_is_the_euclidean_closed_form(gen):
    """All factors share one orientation and have block-diagonal precisions: the product's
    position is the closed-form Euclidean product, its orientation the shared one."""
    n = 30
    q = random_quaternions(n, gen)
    P_pos = [random_spd(n, 3, gen, 0.01) for _ in range(2)]
    x = [torch.randn(n, 3, generator=gen) * 0.1 for _ in range(2)]
    gs = []
    for xi, Pi in zip(x, P_pos):
        cov = torch.zeros(n, 6, 6)
        cov[:, :3, :3] = Pi
        cov[:, 3:, 3:] = 0.02 * torch.eye(3)
        gs.append(Gaussian(POSE, torch.cat([xi, q], -1), cov))
    p = product(*gs)
    L = [torch.linalg.inv(Pi) for Pi in P_pos]
    expect = torch.linalg.solve(L[0] + L[1], (L[0] @ x[0].unsqueeze(-1) + L[1] @ x[1].unsqueeze(-1))).squeeze(-1)
    assert torch.allclose(p.mean[:, :3], expect, atol=1e-12)
    assert torch.allclose(UnitQuaternion().dist(p.mean[:, 3:], q), torch.zeros(n), atol=1e-12)


def test_rotate_kernel_equals_tangent_map(gen, monkeypatch):
    """Frame.apply_gaussian: compiled rotation of precisions and covariances = A X Aᵀ."""
    B, K = 6, 3
    f = Frame(torch.randn(B, 1, 3, generator=gen), random_quaternions(B, gen).view(B, 1, 4))
    for manifold in (ROBOT, POSE):
        D = manifold.dim
        local = Gaussian(manifold, _points(manifold, K, gen, 0.2), random_spd(K, D, gen, 0.05))
        A = f.tangent_map(manifold)
        (fast, _), (ref, _) = _both(lambda: f.apply_gaussian(Gaussian(manifold, local.mean, local.cov)), monkeypatch)
        assert fast.precision.shape == (B, K, D, D)
        assert torch.allclose(fast.precision, ref.precision, atol=1e-10)
        assert torch.allclose(fast.precision, A @ local.precision @ A.transpose(-1, -2), atol=1e-10)
        # A batch larger than the frame's keeps the covariance (rotated, not refactorised).
        big = Gaussian(manifold, _points(manifold, B, gen, 0.2).view(B, 1, -1), random_spd(B, D, gen, 0.05).view(B, 1, D, D))
        (fast, _), (ref, _) = _both(lambda: f.apply_gaussian(big), monkeypatch)
        assert fast._cov is not None
        assert torch.allclose(fast.cov, A @ big.cov @ A.transpose(-1, -2), atol=1e-12)


@pytest.mark.parametrize("frame_shape, position_shape, mean_shape, matrix_shape", [
    ((5, 1), (5, 1), (3,), (3,)),  # scenes × components, as a skill's frames see its model
    ((4,), (4,), (4,), (4,)),  # one frame per Gaussian
    ((), (), (3,), (3,)),  # one frame for every Gaussian
    ((2, 1), (1, 1), (2, 3), (3,)),  # a frame's position and rotation, a mean and its matrix, batched apart
    ((1,), (1,), (6, 1, 2), (6, 1, 2)),  # a Gaussian batch larger than the frame's: the covariance kept
])
def test_frame_gaussians_kernel_equals_torch(frame_shape, position_shape, mean_shape, matrix_shape, gen, monkeypatch):
    """Frame.apply_gaussian in one compiled call (tptorch._kernels.frame_gaussians) gives the
    torch path's mean and matrix on poses and robot states, for every way the frame's and the
    Gaussian's batch shapes broadcast: the quaternion product bit for bit (the same operations),
    positions and matrices to rounding."""
    calls = []
    kernel = _kernels.frame_gaussians
    monkeypatch.setattr(_kernels, "frame_gaussians", lambda *a: calls.append(1) or kernel(*a))
    for manifold in (ROBOT, POSE):
        D, A = manifold.dim, manifold.ambient_dim
        n_m, n_x = math.prod(mean_shape), math.prod(matrix_shape)
        mean = _points(manifold, n_m, gen, 0.2).view(*mean_shape, A)
        cov = random_spd(n_x, D, gen, 0.05).view(*matrix_shape, D, D)
        f = Frame(torch.randn(*position_shape, 3, generator=gen),
                  random_quaternions(math.prod(frame_shape), gen).view(*frame_shape, 4))
        (fast, _), (ref, _) = _both(lambda: f.apply_gaussian(Gaussian(manifold, mean, cov, validate=False)), monkeypatch)
        batch = torch.broadcast_shapes(mean_shape, matrix_shape, frame_shape, position_shape)
        assert fast.mean.shape == ref.mean.shape == (*batch, A)
        assert (fast._cov is None) == (ref._cov is None)
        assert torch.equal(fast.mean[..., 3:], ref.mean[..., 3:])
        torch.testing.assert_close(fast.mean[..., :3], ref.mean[..., :3], rtol=0, atol=1e-15)
        X, Y = (fast._cov, ref._cov) if ref._cov is not None else (fast._precision, ref._precision)
        torch.testing.assert_close(X, Y, rtol=0, atol=1e-13)
        # and what the frame means: R p + t, a ⊗ q, the gripper untouched, A Σ Aᵀ
        R = f.rotation_matrix
        m = mean.expand(*batch, A)
        expect = (R @ m[..., :3].unsqueeze(-1)).squeeze(-1) + f.position
        torch.testing.assert_close(fast.mean[..., :3], expect.expand(*batch, 3), rtol=0, atol=1e-12)
        torch.testing.assert_close(fast.mean[..., 7:], m[..., 7:])
        T = f.tangent_map(manifold)
        torch.testing.assert_close(fast.cov, T @ cov @ T.transpose(-1, -2), rtol=1e-10, atol=1e-12)
    assert len(calls) == 2  # the compiled call, once per manifold (the torch path's run does not call it)
    assert ROBOT.pose_layout and POSE.pose_layout
    assert not any(M.pose_layout for M in (UnitQuaternion(), Euclidean(3), Product(Euclidean(2), UnitQuaternion()),
                                           Product(UnitQuaternion(), Euclidean(3))))


def test_autograd_takes_the_torch_path(gen):
    """Inputs that need gradients bypass the kernels and still get gradients."""
    assert NUMERICS.compiled_kernels
    mean = _points(ROBOT, 4, gen, 0.2).requires_grad_(True)
    g1 = Gaussian(ROBOT, mean, random_spd(4, 7, gen, 0.05))
    g2 = Gaussian(ROBOT, _points(ROBOT, 4, gen, 0.2), random_spd(4, 7, gen, 0.05))
    f = Frame.from_pose(_points(POSE, 4, gen, 0.2))
    p = product(f.apply_gaussian(g1), g2, iterations=4)
    p.mean.sum().backward()
    assert mean.grad is not None and torch.isfinite(mean.grad).all() and mean.grad.abs().sum() > 0


def test_quaternion_log_kernel_equals_torch(gen, monkeypatch):
    """S^3 log on broadcast batches, near the identity, at antipodal points and for -q."""
    Q = UnitQuaternion()
    x = random_quaternions(40, gen).view(40, 1, 4)
    small = Q.exp(x[:5, 0], torch.randn(5, 3, generator=gen) * 1e-5)  # Taylor branch
    far = Q.exp(x[:5, 0], torch.tensor([[0.0, 0.0, 3.14159]]).expand(5, 3))  # near the cut locus
    y = torch.cat([random_quaternions(7, gen), -x[:1, 0]]).view(1, 8, 4)
    for a, b in ((x, y), (x[:5, 0], small), (x[:5, 0], far), (x[:5, 0], -x[:5, 0])):
        (fast, _), (ref, _) = _both(lambda: Q.log(a, b), monkeypatch)
        assert fast.shape == ref.shape
        assert torch.allclose(fast, ref, atol=1e-13, rtol=0)


@pytest.mark.parametrize("manifold", [ROBOT, POSE], ids=["robot", "pose"])
def test_product_log_kernel_equals_torch(manifold, gen, monkeypatch):
    """Product.log with one or both sides broadcast, as EM uses it: (K, P, 1, A) against (P, N, A)."""
    K, P, N = 4, 2, 9
    mu = _points(manifold, K * P, gen, 0.3).view(K, P, 1, -1)
    x = _points(manifold, P * N, gen, 0.3).view(P, N, -1)
    for a, b in ((mu, x), (x, mu), (x[0], x[1]), (mu[:, :, 0], mu[0, 0])):
        (fast, _), (ref, _) = _both(lambda: manifold.log(a, b), monkeypatch)
        assert fast.shape == ref.shape
        assert torch.allclose(fast, ref, atol=1e-13, rtol=0)


@pytest.mark.parametrize("manifold", [ROBOT, POSE], ids=["robot", "pose"])
def test_log_prob_kernel_equals_torch_and_scipy(manifold, gen, monkeypatch):
    """Gaussian.log_prob of a Gaussian given by its precision (as products return them): one
    compiled pass against the torch path and against scipy's normal density of the log map,
    with the points, the means and the factors broadcast as the skills' confidence uses them,
    and with a diagonal whose product overflows (the kernel then sums logarithms)."""
    import numpy as np
    from scipy.stats import multivariate_normal

    B, K, D = 5, 3, manifold.dim
    mean = _points(manifold, B * K, gen, 0.3).view(B, K, -1)
    P = random_spd(B * K, D, gen, 0.05).inverse().view(B, K, D, D)
    x = _points(manifold, B, gen, 0.3).view(B, 1, -1)
    huge = torch.diag_embed(torch.full((D,), 1e120, dtype=torch.float64))  # Π L_ii = 1e(60·D) > 1e300
    cases = ((mean, P, x, True), (mean[0], P[0], x[0], True), (mean, P[0], x[0, 0], True),
             (mean[:1], huge.expand(1, K, D, D), x, False))
    calls = []
    real = _kernels._gaussian_log_prob
    monkeypatch.setattr(_kernels, "_gaussian_log_prob", lambda *a: calls.append(1) or real(*a))
    for m, prec, pt, with_scipy in cases:
        calls.clear()
        (fast, _), (ref, _) = _both(lambda: Gaussian(manifold, m, None, precision=prec, validate=False).log_prob(pt),
                                    monkeypatch)
        assert calls == [1], "the compiled log-density was not used"
        assert fast.shape == ref.shape == torch.broadcast_shapes(m.shape[:-1], prec.shape[:-2], pt.shape[:-1])
        torch.testing.assert_close(fast, ref, rtol=1e-13, atol=1e-10)
        v = manifold.log(m, pt).expand(*fast.shape, D).reshape(-1, D)
        covs = torch.linalg.inv(prec).expand(*fast.shape, D, D).reshape(-1, D, D)
        if with_scipy:  # (a covariance of 1e-180 is below what scipy factorises)
            expected = [multivariate_normal(np.zeros(D), c.numpy()).logpdf(u.numpy()) for u, c in zip(v, covs)]
            np.testing.assert_allclose(fast.reshape(-1).numpy(), expected, rtol=1e-9, atol=1e-9)

_PARALLEL_CHECK = """
import torch
from tptorch import _kernels
from tptorch.gaussian import Gaussian, product
from tptorch.manifolds import ROBOT
n = 1200
g = torch.Generator().manual_seed(7)
def factor():
    mean = ROBOT.exp(ROBOT.identity((n,), dtype=torch.float64), 0.3 * torch.randn(n, 7, generator=g, dtype=torch.float64))
    a = torch.randn(n, 7, 7, generator=g, dtype=torch.float64)
    return Gaussian(ROBOT, mean, 0.05 * (a @ a.transpose(-1, -2) / 7 + torch.eye(7, dtype=torch.float64)))
gs = [factor(), factor()]
import os
os.environ.pop("TPTORCH_PARALLEL_PRODUCTS", None)
assert _kernels.chunk_count(n) == 1
serial = product(*gs)
os.environ["TPTORCH_PARALLEL_PRODUCTS"] = "2"
assert _kernels.chunk_count(n) > 1 and _kernels.chunk_count(100) == 1
parallel = product(*gs)
assert torch.equal(serial.mean, parallel.mean), "means differ"
assert torch.equal(serial.precision, parallel.precision), "precisions differ"
print("same")
"""


@pytest.mark.slow  # runs a command in a fresh interpreter
def test_parallel_product_kernel_equals_serial():
    """TPTORCH_PARALLEL_PRODUCTS=2 runs the product kernel in blocks on numba threads: the same
    entries, the same results as the serial kernel. In a child process: once numba's thread pool
    has started it slows every later compiled call of the test process."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _PARALLEL_CHECK], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("same")


def test_products_constant_across_the_first_batch_dimension(gen):
    """Factors that are the same in every scene (first batch dimension): computed once, the
    result and the counts as if computed scene by scene; a batch that differs in one scene is
    computed entry by entry, its other scenes equal to those."""
    from tptorch.gaussian import PRODUCT_STATS

    B, K = 6, 3
    gs = [Gaussian(ROBOT, _points(ROBOT, K, gen, 0.2), random_spd(K, 7, gen, 0.05)) for _ in range(2)]
    one = product(*gs)
    scenes = [Gaussian(ROBOT, g.mean.expand(B, K, 8), None, precision=g.precision.expand(B, K, 7, 7), validate=False)
              for g in gs]
    PRODUCT_STATS.reset()
    p = product(*scenes)
    assert PRODUCT_STATS.entries == B * K
    assert p.mean.shape == (B, K, 8) and p.precision.shape == (B, K, 7, 7) and p.precision_tril.shape == (B, K, 7, 7)
    torch.testing.assert_close(p.mean, one.mean.expand(B, K, 8), rtol=0, atol=1e-14)
    torch.testing.assert_close(p.precision, one.precision.expand(B, K, 7, 7), rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(p.cov, one.cov.expand(B, K, 7, 7), rtol=1e-12, atol=1e-14)
    moved = scenes[0].mean.clone()
    moved[-1, :, :3] += 0.05
    q = product(Gaussian(ROBOT, moved, None, precision=scenes[0].precision, validate=False), scenes[1])
    assert torch.equal(q.mean[:-1], p.mean[:-1]) and torch.equal(q.precision[:-1], p.precision[:-1])
    assert float(ROBOT.dist(q.mean[-1], p.mean[-1]).min()) > 1e-3


@pytest.mark.parametrize("manifold", [ROBOT, POSE], ids=["robot", "pose"])
def test_tuple_and_array_layouts_give_the_same_products(manifold, gen):
    """With the layout as tuples (``newton_product``'s default: loops of compile-time length) the
    kernel is compiled per number of flat coordinates; with arrays once for all. Both run the same
    operations in the same order: the same means, precisions, factors and statuses to the bit,
    also on entries that need the fallbacks (uniformly random orientations, 3 factors)."""
    import math

    import numpy as np

    from tptorch.gaussian import CONTINUATION_DAMPING, TANGENT_START_ANGLE

    n, F = 300, 3
    gs = [Gaussian(manifold, _points(manifold, n, gen, 0.3), random_spd(n, manifold.dim, gen, 0.05))
          for _ in range(F)]
    means = torch.stack([g.mean for g in gs]).numpy()
    precisions = torch.stack([g.precision for g in gs]).numpy()
    qa, qt, flat_a, flat_t = manifold.kernel_layout[:4]
    perm, fa = _kernels._product_layout(qt, flat_a, flat_t)
    assert isinstance(perm, tuple) and isinstance(fa, tuple)
    results = []
    for layout in ((perm, fa), (np.asarray(perm, dtype=np.int64), np.asarray(fa, dtype=np.int64))):
        out = (np.empty((n, manifold.ambient_dim)), np.empty((n, manifold.dim, manifold.dim)),
               np.empty((n, manifold.dim, manifold.dim)), np.empty(n, dtype=np.int64))
        _kernels._product_entries(means, precisions, qa, *layout, 1e-10, 50, -1, 1000,
                                  np.asarray(CONTINUATION_DAMPING), math.cos(0.5 * TANGENT_START_ANGLE), 0, n, *out)
        results.append(out)
    assert set(results[0][3].tolist()) - {0}, "no entry took a fallback: the test covers only Newton's path"
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)

