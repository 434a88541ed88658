"""Tests written to kill mutants that survived scripts/mutation.sh (see docs/testing.md).

The S^3 maps switch to Taylor series below a small angle. Near the switch both branches must agree
with the exact functions to a few ulps (the series' next term is < 1e-16 there): checked against
mpmath at 40 digits on both sides of each threshold, so a changed coefficient or threshold fails.
"""

from __future__ import annotations

import math

import mpmath
import pytest
import torch

from tptorch.manifolds import quaternion as Q

mpmath.mp.dps = 40


def _directions(n=5):
    g = torch.Generator().manual_seed(5)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return d / d.norm(dim=-1, keepdim=True)


# angles on both sides of the switches: |v|² = 1e-4 (Exp, Jacobians) and |u|² = 1e-6 (Log)
ANGLES = [1e-9, 1e-5, 3e-3, 0.0099, 0.00999999, 0.01, 0.0100001, 0.0101, 0.05, 1.0, 2.5]


@pytest.mark.parametrize("theta", ANGLES)
def test_exp_at_identity_is_exact_near_the_series_switch(theta):
    v = theta * _directions()
    q = Q.rotvec_to_quat(v)
    h = mpmath.mpf(theta) / 2
    w = float(mpmath.cos(h))
    s = float(mpmath.sin(h) / mpmath.mpf(theta))  # |u| / θ
    torch.testing.assert_close(q[:, 0], torch.full((5,), w, dtype=torch.float64), rtol=0, atol=2.3e-16)
    torch.testing.assert_close(q[:, 1:], s * v, rtol=4e-16, atol=1e-300)


@pytest.mark.parametrize("theta", [1e-9, 1e-5, 1.9e-3, 1.99999e-3, 2e-3, 2.00001e-3, 2.1e-3, 0.05, 1.0, 3.0])
def test_log_at_identity_is_exact_near_the_series_switch(theta):
    """|u| = sin(θ/2): the switch |u|² = 1e-6 is at θ ≈ 2e-3."""
    d = _directions()
    h = mpmath.mpf(theta) / 2
    w, s = float(mpmath.cos(h)), float(mpmath.sin(h))
    q = torch.cat([torch.full((5, 1), w, dtype=torch.float64), s * d], -1)
    v = Q.quat_to_rotvec(q)
    # the exact rotation vector of this (rounded) quaternion: 2 atan2(|u|, w) û, in 40 digits
    for i in range(5):
        u = [mpmath.mpf(float(x)) for x in q[i, 1:]]
        n = mpmath.sqrt(sum(x * x for x in u))
        angle = 2 * mpmath.atan2(n, mpmath.mpf(float(q[i, 0])))
        ref = torch.tensor([float(angle * x / n) for x in u], dtype=torch.float64)
        torch.testing.assert_close(v[i], ref, rtol=4e-16, atol=1e-300)
    # and -q is the same rotation (the hemisphere is picked first)
    torch.testing.assert_close(Q.quat_to_rotvec(-q), v, rtol=0, atol=0)


def _coefficients_mp(theta):
    t = mpmath.mpf(theta)
    a = (1 - mpmath.cos(t)) / t**2
    b = (t - mpmath.sin(t)) / t**3
    c = 1 / t**2 - (1 + mpmath.cos(t)) / (2 * t * mpmath.sin(t))
    return float(a), float(b), float(c)


@pytest.mark.parametrize("theta", ANGLES)
def test_jacobian_coefficients_are_exact_near_the_series_switch(theta):
    """J_l = I + a [v]× + b [v]×² and J_l⁻¹ = I − ½ [v]× + c [v]×² with the exact a, b, c."""
    v = theta * _directions()
    a, b, c = _coefficients_mp(theta)
    H = Q.hat(v)
    H2 = H @ H
    eye = torch.eye(3, dtype=torch.float64)
    # large-angle branches lose digits in (1 − cos θ) and (θ − sin θ): a few ulps of the result
    tol = 1e-15 if theta < 0.01 else 1e-13
    torch.testing.assert_close(Q.left_jacobian(v), eye + a * H + b * H2, rtol=0, atol=tol)
    torch.testing.assert_close(Q.left_jacobian_inverse(v), eye - 0.5 * H + c * H2, rtol=0, atol=tol)
    # the coefficients themselves (in J a changed series coefficient moves entries by only
    # ~θ⁴·1e-8, below any tolerance): the series to a few ulps, the closed forms to 1e-9 relative
    got = Q._angle_coefficients(v)
    for g, ref in zip(got, (a, b, c)):
        torch.testing.assert_close(g.reshape(-1), torch.full((5,), ref, dtype=torch.float64),
                                   rtol=4e-16 if theta < 0.01 else 1e-9, atol=0)
    # and they are inverses of each other
    torch.testing.assert_close(Q.left_jacobian(v) @ Q.left_jacobian_inverse(v), eye.expand(5, 3, 3),
                               rtol=0, atol=1e-13)


def test_hat_is_the_cross_product():
    g = torch.Generator().manual_seed(1)
    v, w = torch.randn(2, 7, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close((Q.hat(v) @ w.unsqueeze(-1)).squeeze(-1), torch.linalg.cross(v, w))
    torch.testing.assert_close(Q._hat_squared(v), Q.hat(v) @ Q.hat(v))


def test_canonicalize_keeps_w_nonnegative_and_the_rotation():
    """Only w < 0 is flipped: canonical points (w ≥ 0, also w = 0) are left alone, so the map is
    idempotent."""
    q = torch.tensor([[-0.5, 0.5, -0.5, 0.5], [0.0, -1.0, 0.0, 0.0], [0.6, 0.0, 0.8, 0.0]], dtype=torch.float64)
    c = Q.canonicalize_quaternion(q)
    torch.testing.assert_close(c, torch.tensor([[0.5, -0.5, 0.5, -0.5], [0.0, -1.0, 0.0, 0.0], [0.6, 0.0, 0.8, 0.0]],
                                               dtype=torch.float64))
    assert math.isclose(float(Q.UnitQuaternion().dist(q[:1], c[:1])), 0.0, abs_tol=1e-12)
    torch.testing.assert_close(Q.canonicalize_quaternion(c), c, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------
# planning/sequence.py: evaluate_sequence passes its options on, and checks its input
# ---------------------------------------------------------------------------------------------


class _Recorder:
    """A skill without ``evaluate`` (the confidence + predict path) that records its keywords."""

    def __init__(self, value):
        self.value, self.calls = value, []

    def confidence(self, robot, objects, free=None, **kw):
        from tptorch.skill import ConfidenceTerms

        self.calls.append(("confidence", robot, dict(objects), free, kw))
        c = torch.full((robot.shape[0],), self.value, dtype=torch.float64)
        return ConfidenceTerms(c, c, {}) if kw.get("return_terms") else c

    def predict(self, robot, objects, free=None, **kw):
        self.calls.append(("predict", robot, dict(objects), free, kw))
        return robot + 1.0, {**objects, "o": objects["o"] + 2.0}


class _EvaluateRecorder(_Recorder):
    """The same with ``evaluate`` (what tptorch.skill.Skill offers)."""

    def evaluate(self, robot, objects, free=None, **kw):
        self.calls.append(("evaluate", robot, dict(objects), free, kw))
        c = torch.full((robot.shape[0],), self.value, dtype=torch.float64)
        from tptorch.skill import ConfidenceTerms

        return ConfidenceTerms(c, c, {}), (robot + 1.0, {**objects, "o": objects["o"] + 2.0})


@pytest.mark.parametrize("kind", [_Recorder, _EvaluateRecorder])
@pytest.mark.parametrize("iterations, validate", [(None, True), (3, False)])
def test_evaluate_sequence_passes_state_free_parameters_and_options(kind, iterations, validate):
    from tptorch.manifolds import ROBOT
    from tptorch.planning import evaluate_sequence

    robot = ROBOT.identity((2,)).clone()
    objects = {"o": torch.zeros(2, 7, dtype=torch.float64)}
    a, b = kind(1.0), kind(2.0)
    free = [{"d": torch.ones(2, 7)}, {}]
    ev = evaluate_sequence([a, b], robot, objects, free, product_iterations=iterations, validate=validate)
    for skill, h in ((a, 0), (b, 1)):
        assert skill.calls, "every skill is evaluated"
        for name, r, objs, f, kw in skill.calls:
            assert kw["product_iterations"] == iterations and kw["validate"] is validate, (name, kw)
            torch.testing.assert_close(r, robot + h)  # the state predicted by the skills before
            torch.testing.assert_close(objs["o"], objects["o"] + 2.0 * h)
            assert f is free[h]
    torch.testing.assert_close(ev.per_skill, torch.tensor([[1.0, 2.0]] * 2, dtype=torch.float64))
    assert len(ev.states) == 3 and [float(t.total[0]) for t in ev.terms] == [1.0, 2.0]
    torch.testing.assert_close(ev.states[2][0], robot + 2.0)


def test_evaluate_sequence_rejects_bad_input_with_the_field_named():
    from tptorch.manifolds import ROBOT
    from tptorch.planning import evaluate_sequence

    robot = ROBOT.identity((2,)).clone()
    objects = {"o": torch.zeros(2, 7, dtype=torch.float64)}
    with pytest.raises(ValueError, match="^skills: a sequence needs at least one skill$"):
        evaluate_sequence([], robot, objects)
    with pytest.raises(ValueError, match=r"^free: expected one dict per skill \(2\), got 1$"):
        evaluate_sequence([_Recorder(0.0), _Recorder(0.0)], robot, objects, [{}])
    # validate defaults to True and reaches the skills
    rec = _EvaluateRecorder(0.0)
    evaluate_sequence([rec], robot, objects)
    assert rec.calls[0][4]["validate"] is True


# ---------------------------------------------------------------------------------------------
# manifolds: identities, dtypes and batch shapes
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identities_are_the_identity_in_the_requested_dtype(dtype):
    from tptorch.manifolds import Euclidean, UnitQuaternion

    e = UnitQuaternion().identity((2, 3), dtype=dtype)
    assert e.dtype == dtype and e.shape == (2, 3, 4)
    torch.testing.assert_close(e, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype).expand(2, 3, 4))
    # exp at the identity is the rotation vector's own quaternion
    v = torch.tensor([0.3, -0.2, 0.5], dtype=dtype)
    torch.testing.assert_close(UnitQuaternion().exp(e[0, 0], v), Q.rotvec_to_quat(v))
    z = Euclidean(4).identity((3,), dtype=dtype)
    assert z.dtype == dtype and z.shape == (3, 4) and not bool(z.any())
    x = torch.zeros(2, 1, 4, dtype=dtype)
    y = torch.ones(1, 5, 4, dtype=dtype)
    T = Euclidean(4).transport_matrix(x, y)
    assert T.dtype == dtype and T.shape == (2, 5, 4, 4)
    torch.testing.assert_close(T, torch.eye(4, dtype=dtype).expand(2, 5, 4, 4))


def test_quat_rotate_broadcasts_over_any_batch():
    g = torch.Generator().manual_seed(2)
    q = torch.randn(2, 1, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    v = torch.randn(5, 3, generator=g, dtype=torch.float64)
    out = Q.quat_rotate(q, v)
    assert out.shape == (2, 5, 3)
    torch.testing.assert_close(out, (Q.quat_to_matrix(q) @ v.unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(Q.quat_rotate(q[0, 0], v[0]), Q.quat_to_matrix(q[0, 0]) @ v[0])


def test_jacobians_keep_the_input_dtype():
    """float32 in, float32 out (the test session's default dtype is float64)."""
    v = torch.tensor([[0.3, -0.2, 0.5], [1e-4, 0.0, 0.0]], dtype=torch.float32)
    for f in (Q.hat, Q._hat_squared, Q.left_jacobian, Q.left_jacobian_inverse, Q.rotvec_to_quat):
        assert f(v).dtype == torch.float32, f.__name__
    J = Q.left_jacobian(v.double())
    torch.testing.assert_close(Q.left_jacobian(v), J.float())
    torch.testing.assert_close(Q.left_jacobian_inverse(v), torch.linalg.inv(J).float(), rtol=1e-5, atol=1e-6)


def test_unit_quaternion_checks_name_the_argument_and_the_fix():
    from tptorch.manifolds import Euclidean, UnitQuaternion

    S3 = UnitQuaternion()
    with pytest.raises(ValueError, match=r"^q: expected shape \(\.\.\., 4\) for unit quaternions \(w, x, y, z\), got"):
        S3.check_point(torch.zeros(2, 3), "q")
    with pytest.raises(ValueError, match=r"^q: contains NaN or inf \(unit quaternions w, x, y, z\)$"):
        S3.check_point(torch.tensor([[1.0, float("nan"), 0.0, 0.0]]), "q")
    with pytest.raises(ValueError, match=r"^q: quaternions must have unit norm within .*; the worst has norm "
                                         r"1\.1 or 0\.9\. Normalise them"):
        S3.check_point(torch.tensor([[1.1, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]), "q")
    S3.check_point(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), "q")  # a unit quaternion passes
    q = torch.tensor([[-0.6, 0.0, 0.8, 0.0]])
    torch.testing.assert_close(S3.canonicalize(q), -q)
    # R^n: transport is the identity, broadcast over the batch
    v = torch.tensor([1.0, 2.0])
    out = Euclidean(2).transport(torch.zeros(3, 2), torch.ones(5, 1, 2), v)
    assert out.shape == (5, 3, 2)  # the batch of x, y and v together
    torch.testing.assert_close(out, v.expand(5, 3, 2))
    out = Euclidean(2).transport(torch.zeros(3, 2), torch.ones(3, 2), torch.ones(4, 1, 2))
    assert out.shape == (4, 3, 2)
    P = torch.eye(2) * 3.0
    assert Euclidean(2).transport_bilinear(torch.zeros(2), torch.ones(2), P) is P
    with pytest.raises(ValueError, match=r"^n: expected a positive int"):
        Euclidean(0)
    assert repr(Euclidean(3)) == "Euclidean(3)"


# ---------------------------------------------------------------------------------------------
# gaussian.py: indexing, stacking, sampling, the closed-form start of the Fréchet mean
# ---------------------------------------------------------------------------------------------


def _pose_gaussians(n, seed):
    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import POSE

    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    mean = torch.cat([torch.randn(n, 3, generator=g, dtype=torch.float64), q / q.norm(dim=-1, keepdim=True)], -1)
    A = torch.randn(n, 6, 6, generator=g, dtype=torch.float64)
    return Gaussian(POSE, mean, A @ A.transpose(-1, -2) / 6 + 0.1 * torch.eye(6, dtype=torch.float64))


def test_indexing_a_gaussian_built_from_a_precision_or_a_covariance():
    from tptorch.gaussian import product
    from tptorch.manifolds import POSE

    a, b = _pose_gaussians(3, 0), _pose_gaussians(3, 1)
    p = product(a, b)  # built from its precision
    for i in range(3):
        gi = p[i]
        assert gi.manifold is POSE and gi.batch_shape == ()
        torch.testing.assert_close(gi.mean, p.mean[i], rtol=0, atol=0)
        torch.testing.assert_close(gi.precision, p.precision[i], rtol=1e-13, atol=0)
        torch.testing.assert_close(gi.cov, p.cov[i])
        torch.testing.assert_close(gi.log_prob(a.mean[i]), p.log_prob(a.mean)[i])
    sub = a[1:]
    assert sub.batch_shape == (2,) and sub.manifold is POSE
    torch.testing.assert_close(sub.cov, a.cov[1:], rtol=0, atol=0)


@pytest.mark.parametrize("dim", [0, 1, -1, -2])
def test_stack_puts_the_new_axis_where_asked(dim):
    from tptorch.gaussian import stack
    from tptorch.manifolds import POSE

    gs = [_pose_gaussians(3, s) for s in range(4)]
    st = stack(gs, dim)
    assert st.manifold is POSE
    expected_mean = torch.stack([g.mean for g in gs], dim if dim >= 0 else dim - 1)
    expected_cov = torch.stack([g.cov for g in gs], dim if dim >= 0 else dim - 2)
    torch.testing.assert_close(st.mean, expected_mean, rtol=0, atol=0)
    torch.testing.assert_close(st.cov, expected_cov, rtol=0, atol=0)
    assert st.batch_shape == expected_mean.shape[:-1]
    assert stack(gs).mean.shape == (4, 3, 7)  # default: a new leading axis


def test_sampling_is_reproducible_and_keeps_the_dtype():
    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import POSE

    g = _pose_gaussians(2, 3)
    s1 = g.sample(5, torch.Generator().manual_seed(9))
    s2 = g.sample(5, torch.Generator().manual_seed(9))
    assert s1.shape == (5, 2, 7)
    torch.testing.assert_close(s1, s2, rtol=0, atol=0)
    assert not torch.equal(s1, g.sample(5, torch.Generator().manual_seed(10)))
    g32 = Gaussian(POSE, g.mean.float(), g.cov.float())
    assert g32.sample(3, torch.Generator().manual_seed(1)).dtype == torch.float32


def test_initial_mean_aligns_each_batch_entry_on_its_own_heaviest_sample():
    """Quaternion samples given with mixed signs: the closed-form start flips every sample onto
    the hemisphere of that batch entry's heaviest sample before averaging."""
    import numpy as np

    from tptorch.gaussian import initial_mean
    from tptorch.manifolds import UnitQuaternion

    g = torch.Generator().manual_seed(4)
    base = torch.randn(2, 1, 4, generator=g, dtype=torch.float64)
    x = base + 0.1 * torch.randn(2, 5, 4, generator=g, dtype=torch.float64)
    x = x / x.norm(dim=-1, keepdim=True)
    x = x * torch.tensor([1, -1, 1, -1, -1], dtype=torch.float64)[None, :, None]  # mixed signs
    w = torch.tensor([[0.1, 0.5, 0.1, 0.2, 0.1], [0.1, 0.1, 0.1, 0.1, 0.6]], dtype=torch.float64)
    got = initial_mean(UnitQuaternion(), x, w)
    for b in range(2):
        xb, wb = x[b].numpy(), w[b].numpy()
        ref = xb[wb.argmax()]
        aligned = np.where((xb @ ref)[:, None] < 0, -xb, xb)
        m = (wb[:, None] * aligned).sum(0)
        torch.testing.assert_close(got[b], torch.tensor(m / np.linalg.norm(m)), rtol=1e-14, atol=1e-14)


def test_weighted_mean_honours_max_iter_and_tol_and_warns_with_the_numbers():
    import warnings

    from tptorch.gaussian import weighted_mean
    from tptorch.manifolds import UnitQuaternion

    g = torch.Generator().manual_seed(6)
    v = 1.2 * torch.randn(7, 3, generator=g, dtype=torch.float64)
    x = Q.rotvec_to_quat(v)
    w = torch.full((7,), 1 / 7, dtype=torch.float64)
    converged = weighted_mean(UnitQuaternion(), x, w)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        one = weighted_mean(UnitQuaternion(), x, w, max_iter=1)
    messages = [str(c.message) for c in caught]
    assert any("not converged after 1 iterations" in m and "last step" in m for m in messages), messages
    assert float(UnitQuaternion().dist(one, converged)) > 1e-6  # one step is not the answer
    loose = weighted_mean(UnitQuaternion(), x, w, tol=1e-2)
    assert 1e-12 < float(UnitQuaternion().dist(loose, converged)) < 1e-2


def test_gaussian_repr_and_fit_messages():
    from tptorch.gaussian import Gaussian, stack
    from tptorch.manifolds import POSE

    g = _pose_gaussians(3, 7)
    assert repr(g) == f"Gaussian({POSE}, batch_shape=(3,))"
    with pytest.raises(ValueError, match=r"^x: expected shape \(\.\.\., N, 7\)"):
        Gaussian.fit(POSE, g.mean[0])
    # stacking batches of two dimensions along a negative axis
    gs = [Gaussian(POSE, h.mean.reshape(3, 1, 7).expand(3, 2, 7), h.cov.reshape(3, 1, 6, 6).expand(3, 2, 6, 6))
          for h in (_pose_gaussians(3, s) for s in range(4))]
    st = stack(gs, -2)
    torch.testing.assert_close(st.cov, torch.stack([h.cov for h in gs], -4), rtol=0, atol=0)
    assert st.batch_shape == (3, 4, 2)


def test_initial_mean_hemisphere_test_is_the_inner_product():
    """A sample on the heaviest one's hemisphere (positive inner product) whose componentwise
    ratios to it sum to a negative number: it must not be flipped."""
    from tptorch.gaussian import initial_mean
    from tptorch.manifolds import UnitQuaternion

    ref = torch.tensor([0.99, 0.01, 0.1, 0.1], dtype=torch.float64)
    x1 = torch.tensor([0.9, -0.3, 0.2, 0.2], dtype=torch.float64)
    x = torch.stack([ref / ref.norm(), x1 / x1.norm()])
    assert float(x[0] @ x[1]) > 0 and float((x[1] / x[0]).sum()) < 0
    w = torch.tensor([0.6, 0.4], dtype=torch.float64)
    m = 0.6 * x[0] + 0.4 * x[1]
    torch.testing.assert_close(initial_mean(UnitQuaternion(), x, w), m / m.norm(), rtol=1e-15, atol=1e-15)
