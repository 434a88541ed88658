import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tptorch.manifolds import (
    POSE, ROBOT, Euclidean, Product, UnitQuaternion, quat_multiply, quat_to_matrix, rotvec_to_quat,
)
from conftest import random_quaternions

# Every test here runs on the compiled kernels and on the torch path.
pytestmark = pytest.mark.usefixtures("both_paths")

S3 = UnitQuaternion()


def _rot(q):  # w-x-y-z torch -> scipy Rotation
    return Rotation.from_quat(q.numpy()[..., [1, 2, 3, 0]])


def test_log_matches_scipy_relative_rotation(gen):
    x, y = random_quaternions(200, gen), random_quaternions(200, gen)
    v = S3.log(x, y)
    expected = (_rot(y) * _rot(x).inv()).as_rotvec()
    np.testing.assert_allclose(v.numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(S3.dist(x, y).numpy(), (_rot(y) * _rot(x).inv()).magnitude(), atol=1e-12)
    assert bool((S3.dist(x, y) <= math.pi + 1e-12).all())


def test_exp_log_identities(gen):
    x, y = random_quaternions(100, gen), random_quaternions(100, gen)
    back = S3.exp(x, S3.log(x, y))
    assert torch.allclose((back * y).sum(-1).abs(), torch.ones(100), atol=1e-12)
    v = torch.randn(100, 3, generator=gen)
    v = v / v.norm(dim=-1, keepdim=True) * torch.rand(100, 1, generator=gen) * (math.pi - 1e-3)
    assert torch.allclose(S3.log(x, S3.exp(x, v)), v, atol=1e-10)


def test_double_cover_invariance(gen):
    x, y = random_quaternions(50, gen), random_quaternions(50, gen)
    assert torch.allclose(S3.log(x, y), S3.log(x, -y), atol=1e-12)
    assert torch.allclose(S3.log(x, y), S3.log(-x, y), atol=1e-12)
    assert torch.allclose(S3.dist(x, -x), torch.zeros(50), atol=1e-7)
    assert torch.allclose(S3.dist(x, y), S3.dist(y, x), atol=1e-12)


def test_transport_is_parallel_transport_of_round_sphere(gen):
    """Independent oracle: transport on S^3 ⊂ R^4 by the great-circle formula, mapped to rotation vectors."""
    x, y = random_quaternions(50, gen), random_quaternions(50, gen)
    y = torch.where(((x * y).sum(-1, keepdim=True) < 0), -y, y)  # same hemisphere: geodesic in S^3
    v = torch.randn(50, 3, generator=gen)
    # tangent at x in R^4 of the world rotation vector v: d/dt Exp(t v) ⊗ x = (0, v/2) ⊗ x
    pure = torch.cat([torch.zeros(50, 1), v / 2], -1)
    u = quat_multiply(pure, x)
    xy = (x * y).sum(-1, keepdim=True)
    u_t = u - ((y * u).sum(-1, keepdim=True) / (1 + xy)) * (x + y)
    y_inv = y * torch.tensor([1.0, -1, -1, -1])
    back = quat_multiply(u_t, y_inv)
    assert torch.allclose(back[:, 0], torch.zeros(50), atol=1e-12)
    assert torch.allclose(S3.transport(x, y, v), 2 * back[:, 1:], atol=1e-10)


def test_transport_preserves_inner_products_and_geodesic_velocity(gen):
    x, y = random_quaternions(50, gen), random_quaternions(50, gen)
    u, v = torch.randn(50, 3, generator=gen), torch.randn(50, 3, generator=gen)
    tu, tv = S3.transport(x, y, u), S3.transport(x, y, v)
    assert torch.allclose((tu * tv).sum(-1), (u * v).sum(-1), atol=1e-12)
    assert torch.allclose(S3.transport(x, y, S3.log(x, y)), -S3.log(y, x), atol=1e-10)
    T = S3.transport_matrix(x, y)
    assert torch.allclose(T @ T.transpose(-1, -2), torch.eye(3).expand(50, 3, 3), atol=1e-12)


def test_product_manifold_sizes_and_dispatch(gen):
    assert (POSE.ambient_dim, POSE.dim) == (7, 6)
    assert (ROBOT.ambient_dim, ROBOT.dim) == (8, 7)
    x = torch.cat([torch.randn(10, 3, generator=gen), random_quaternions(10, gen), torch.rand(10, 1, generator=gen)], -1)
    y = torch.cat([torch.randn(10, 3, generator=gen), random_quaternions(10, gen), torch.rand(10, 1, generator=gen)], -1)
    v = ROBOT.log(x, y)
    assert v.shape == (10, 7)
    assert torch.allclose(v[:, :3], y[:, :3] - x[:, :3])
    assert torch.allclose(v[:, 3:6], S3.log(x[:, 3:7], y[:, 3:7]))
    assert torch.allclose(v[:, 6], y[:, 7] - x[:, 7])
    back = ROBOT.exp(x, v)
    assert torch.allclose(ROBOT.dist(back, y), torch.zeros(10), atol=1e-7)
    P = torch.eye(7).expand(10, 7, 7) * torch.arange(1.0, 8.0)
    T = ROBOT.transport_matrix(x, y)
    assert torch.allclose(ROBOT.transport_bilinear(x, y, P), T @ P @ T.transpose(-1, -2), atol=1e-12)


def test_batched_equals_loop(gen):
    x, y = random_quaternions(8, gen).reshape(2, 4, 4), random_quaternions(8, gen).reshape(2, 4, 4)
    batched = S3.log(x, y)
    for i in range(2):
        for j in range(4):
            assert torch.allclose(batched[i, j], S3.log(x[i, j], y[i, j]))


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 1e-2])
def test_no_nan_gradients_near_identity(scale, gen):
    x = random_quaternions(4, gen)
    v = (torch.randn(4, 3, generator=gen) * scale).requires_grad_()
    y = S3.exp(x, v)
    S3.log(x, y).sum().backward()
    assert torch.isfinite(v.grad).all()
    # d/dv log(x, exp(x, v)) = I near the identity
    assert torch.allclose(v.grad, torch.ones(4, 3), atol=1e-6)
    w = (torch.randn(4, 3, generator=gen) * scale).requires_grad_()
    S3.dist(x, S3.exp(x, w)).sum().backward()
    assert torch.isfinite(w.grad).all()


def test_near_antipodal_values_are_finite(gen):
    x = random_quaternions(10, gen)
    axis = torch.randn(10, 3, generator=gen)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    y = S3.exp(x, axis * (math.pi - 1e-9))
    v = S3.log(x, y)
    assert torch.isfinite(v).all()
    assert torch.allclose(v.norm(dim=-1), torch.full((10,), math.pi - 1e-9), atol=1e-7)


def test_gradcheck_exp_log():
    x = torch.tensor([[0.9, 0.1, -0.3, 0.2]])
    x = x / x.norm()
    v = torch.tensor([[0.3, -0.2, 0.5]], requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: S3.log(x, S3.exp(x, v) * 1.0) + S3.exp(x, v)[..., 1:], (v,))


def test_rotation_matrix_agrees_with_scipy(gen):
    q = random_quaternions(20, gen)
    np.testing.assert_allclose(quat_to_matrix(q).numpy(), _rot(q).as_matrix(), atol=1e-12)
    v = torch.randn(20, 3, generator=gen)
    np.testing.assert_allclose(rotvec_to_quat(v).numpy()[:, [1, 2, 3, 0]] * np.sign(_rot(rotvec_to_quat(v)).as_quat()[:, 3:]),
                               Rotation.from_rotvec(v.numpy()).as_quat() * np.sign(Rotation.from_rotvec(v.numpy()).as_quat()[:, 3:]), atol=1e-12)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="unit norm"):
        S3.check_point(torch.tensor([1.0, 0.1, 0.0, 0.0]), "q")
    with pytest.raises(ValueError, match=r"\(\.\.\., 8\)"):
        ROBOT.check_point(torch.zeros(3, 7), "state")
    with pytest.raises(ValueError, match="NaN"):
        Euclidean(2).check_point(torch.tensor([0.0, float("nan")]), "p")
    with pytest.raises(ValueError, match="n:"):
        Euclidean(0)
    with pytest.raises(TypeError, match="factors"):
        Product(Euclidean(1), "S3")


def test_so3_jacobians_match_autograd(gen):
    from tptorch.manifolds.quaternion import hat, left_jacobian, left_jacobian_inverse, quat_to_rotvec

    for scale in (1e-5, 0.3, 2.0):
        r = torch.randn(3, generator=gen) * scale
        f = lambda d: quat_to_rotvec(quat_multiply(rotvec_to_quat(d), rotvec_to_quat(r)))
        J = torch.autograd.functional.jacobian(f, torch.zeros(3))
        assert torch.allclose(J, left_jacobian_inverse(r), atol=1e-9)
        w = torch.randn(3, generator=gen)
        g = lambda phi: quat_to_matrix(rotvec_to_quat(phi)) @ w
        J2 = torch.autograd.functional.jacobian(g, r)
        assert torch.allclose(J2, -hat(quat_to_matrix(rotvec_to_quat(r)) @ w) @ left_jacobian(r), atol=1e-9)
        assert torch.allclose(left_jacobian(r) @ left_jacobian_inverse(r), torch.eye(3), atol=1e-9)


def test_broadcast_shapes_helper_equals_torch():
    from itertools import product as cartesian

    from tptorch.manifolds.base import broadcast_shapes

    dims = [(), (1,), (3,), (2, 1), (1, 3), (2, 3), (4, 1, 1), (0,), (0, 3)]
    for a, b in cartesian(dims, dims):
        try:
            expect = torch.broadcast_shapes(a, b)
        except RuntimeError:
            with pytest.raises(RuntimeError):
                broadcast_shapes(a, b)
            continue
        assert broadcast_shapes(a, b) == expect
