"""Tests written against mutants of scripts/mutation.sh that survived in gaussian, frames, the
product manifold, the reference and skill (see docs/testing.md, "Mutation testing").

The Gaussian product runs one algorithm on two paths, compiled per entry and batched torch, that
take the same steps; on workloads large enough to reach every branch (the tangent-space start,
Newton, the damped fixed-point fallback, the continuation across the cut locus) the two agree to
rounding — 1e-14 on the means, far below the iteration tolerance — and count the same entries in
``PRODUCT_STATS``. A changed start, stopping threshold or give-up rule on either path moves means
by 1e-13 or more (measured: 1.4e-13 … 1.8), so the comparison is an independent check of each.
Other expected values: closed forms (a Gaussian's log-density from its eigendecomposition), the
documented contracts (the first factor's mean where nothing converges, warnings that point at the
caller and name the manifold, options passed on), and cross-validation recomputed by hand.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import pytest
import torch

from tptorch import gaussian
from tptorch.frames import Frame
from tptorch.gaussian import PRODUCT_STATS, Gaussian, product
from tptorch.manifolds import ROBOT, Euclidean, UnitQuaternion
from tptorch.manifolds.product import Product
from tptorch.settings import NUMERICS, NumericalWarning
from test_product_convergence import _both_paths, _coupled, _far_apart

G = torch.Generator
# mutmut (scripts/mutation.sh) wraps every function in a trampoline, one more stack frame between
# the caller and the library: a warning's stacklevel then points inside the library by design, so
# where a warning points is checked only outside mutmut's runs.
_POINTS_AT_CALLER = "MUTANT_UNDER_TEST" not in os.environ


def _assert_same_steps(out, mean_atol=2e-14, prec_rtol=1e-10):
    (fast, fast_stats), (ref, ref_stats) = out["compiled"], out["torch"]
    assert fast_stats == ref_stats
    assert float((fast.mean - ref.mean).abs().max()) <= mean_atol
    scale = 1.0 + fast.precision.abs()
    assert float(((fast.precision - ref.precision).abs() / scale).max()) <= prec_rtol


# -- the product's branches, on both paths -----------------------------------------------------

@pytest.mark.parametrize("workload", ["near", "coupled", "far"])
def test_product_paths_take_the_same_steps(workload, monkeypatch):
    """near: factors 0.2-1.9 rad apart (the tangent-space start, then Newton; no fallback);
    coupled: correlated factors (fallback, continuation, entries beyond the cut locus);
    far: 1.5-3.1 rad apart (Newton stalls: the damped fixed-point fallback, and its give-up rule).
    Unmutated, the means agree to 3.2e-15 at most here."""
    if workload == "near":
        a, b = _far_apart(300, G().manual_seed(2), low=0.2, high=1.9)
    elif workload == "coupled":
        a, b = _coupled(2000, G().manual_seed(5))
    else:
        a, b = _far_apart(2000, G().manual_seed(1), low=1.5, high=3.1)
    out = _both_paths(a, b, monkeypatch)
    stats = out["torch"][1]
    if workload == "near":
        assert stats == {"entries": 300, "fallback": 0, "not_converged": 0, "beyond_cut_locus": 0}
    elif workload == "coupled":
        assert stats["fallback"] > stats["beyond_cut_locus"] >= 20 and stats["not_converged"] == 0
    else:
        assert stats["fallback"] >= 5 and stats["not_converged"] == stats["beyond_cut_locus"] == 0
    _assert_same_steps(out)


def test_product_far_apart_second_seed_takes_the_same_steps(monkeypatch):
    """A second far-apart workload: here the continuation (Newton from the other factor's mean,
    undamped) is what finds some entries' fixed point."""
    a, b = _far_apart(2000, G().manual_seed(2), low=1.5, high=3.1)
    _assert_same_steps(_both_paths(a, b, monkeypatch))


def test_product_tolerance_is_honoured_on_the_torch_path(monkeypatch):
    """A loose ``tol`` stops Newton earlier on both paths alike; the result moves away from the
    default tolerance's by more than rounding."""
    a, b = _far_apart(300, G().manual_seed(2), low=0.2, high=1.9)
    loose = _both_paths(a, b, monkeypatch, tol=1e-2)
    _assert_same_steps(loose)
    tight = _both_paths(a, b, monkeypatch)
    assert float((loose["torch"][0].mean - tight["torch"][0].mean).abs().max()) > 1e-9


def test_unconverged_entries_get_the_first_mean_and_are_counted_per_call(monkeypatch):
    """One Newton iteration and one fallback step (``FALLBACK_ITERATIONS_PER_ITERATION = 1``,
    ``max_iter = 1``): the entries where nothing converges get the first factor's mean, exactly,
    as documented, on both paths; ``PRODUCT_STATS.not_converged`` adds up over calls; the warning
    points at the caller's line."""
    monkeypatch.setattr(gaussian, "FALLBACK_ITERATIONS_PER_ITERATION", 1)
    a, b = _far_apart(200, G().manual_seed(0), low=0.3, high=2.5)
    for path in ("compiled", "torch"):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
        PRODUCT_STATS.reset()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            p = product(a, b, max_iter=1)
        once = PRODUCT_STATS.not_converged
        assert once >= 100
        ms, Ps = torch.stack([a.mean, b.mean]), torch.stack([a.precision, b.precision])
        bad = gaussian._fixed_point_residual(ROBOT, ms, Ps, p.mean) > 1e-8
        assert int(bad.sum()) == once
        assert torch.equal(p.mean[bad], a.mean[bad])
        ours = [w for w in caught if issubclass(w.category, NumericalWarning)]
        assert len(ours) == 1
        if _POINTS_AT_CALLER:
            assert ours[0].filename == __file__, (path, ours[0].filename)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            product(a, b, max_iter=1)
        assert PRODUCT_STATS.not_converged == 2 * once


def test_cut_locus_warning_names_the_manifold_and_points_at_the_caller(monkeypatch):
    a, b = _coupled(600, G().manual_seed(4))
    for path in ("compiled", "torch"):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            product(a, b)
        beyond = [w for w in caught if "cut locus" in str(w.message)]
        assert len(beyond) == 1
        assert str(beyond[0].message).startswith(f"Gaussian product on {ROBOT}: ")
        if _POINTS_AT_CALLER:
            assert beyond[0].filename == __file__


def test_the_fixed_point_fallback_follows_its_give_up_rule():
    """``_fixed_point_fallback`` against a scalar re-implementation of its documented rule, entry
    by entry: a step is taken while the next one is less than twice as long (else the damping is
    halved; doubled back after a success), an entry is finished once its step is below ``tol``,
    and gives up when its step has not halved (relative to the best so far) within ``patience``
    tries. Compared: converged or not, the last step size and the mean where each entry stopped —
    which depend on exactly when it gave up."""
    M = ROBOT
    a, b = _coupled(2000, G().manual_seed(5))
    ms, Ps = torch.stack([a.mean, b.mean]), torch.stack([a.precision, b.precision])
    tol, max_steps, patience = 1e-10, 60, 3
    _, done, _ = gaussian._fixed_point_fallback(M, ms, Ps, tol, max_steps, patience)
    pick = torch.cat([(~done).nonzero().flatten()[:16], done.nonzero().flatten()[:8]])  # mostly give-ups
    ms, Ps = ms[:, pick], Ps[:, pick]
    mu, done, size = gaussian._fixed_point_fallback(M, ms, Ps, tol, max_steps, patience)

    def step_at(x, i):
        return gaussian._fixed_point_step(M, x[None], ms[:, i:i + 1], Ps[:, i:i + 1])[0]

    gave_up = 0
    for i in range(ms.shape[1]):
        x = ms[0, i].clone()
        s = step_at(x, i)
        sz = float(s.abs().max())
        damping, best, since, ok = 1.0, sz, 0, False
        for _ in range(max_steps):
            if not math.isfinite(sz) or since >= patience:
                break
            if sz < tol:
                x, ok = M.exp(x, s), True
                break
            trial = M.exp(x, damping * s)
            ts = step_at(trial, i)
            tsz = float(ts.abs().max())
            since += 1
            if tsz < 0.5 * best:
                best, since = tsz, 0
            if tsz < 2 * sz:
                x, s, sz, damping = trial, ts, tsz, min(1.0, 2 * damping)
            else:
                damping *= 0.5
                if damping < 1e-6:
                    break
        gave_up += not ok
        assert bool(done[i]) == ok, i
        assert float(size[i]) == pytest.approx(sz, rel=1e-9, abs=1e-300), i
        torch.testing.assert_close(mu[i], x, rtol=0, atol=1e-12)
    assert gave_up == 16  # both outcomes occur


def test_a_product_that_is_not_positive_definite_raises_torchs_error(monkeypatch):
    """Indefinite precisions (given unchecked): the product's Cholesky factor fails, and the
    compiled path raises torch's own error (as the torch path does), not an AttributeError."""
    m = torch.cat([torch.zeros(2, 3), torch.tensor([[1.0, 0, 0, 0]] * 2), torch.zeros(2, 1)], -1)
    P = torch.diag(torch.tensor([1.0, 1, 1, -1, -1, -1, 1])).expand(2, 7, 7)
    g = Gaussian(ROBOT, m, None, precision=P, validate=False)
    for path in ("compiled", "torch"):
        monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
        for iterations in (None, 1):
            with pytest.raises(torch.linalg.LinAlgError, match="positive-definite"):
                product(g, g, iterations=iterations)


# -- manifolds and frames of unusual shapes ----------------------------------------------------

def test_a_product_manifold_of_one_sphere_is_the_sphere():
    """Product(S^3) has no Euclidean factor: its compiled log (an empty index list) equals the
    sphere's own log and a product of Gaussians on it equals the one on S^3."""
    M = Product(UnitQuaternion())
    x = torch.tensor([[1.0, 0, 0, 0], [0.6, 0.0, 0.8, 0.0]])
    y = torch.tensor([[0.8, 0.6, 0, 0], [0.0, 0.0, 0.6, 0.8]])
    torch.testing.assert_close(M.log(x, y), UnitQuaternion().log(x, y), rtol=0, atol=1e-15)
    got = product(Gaussian(M, x[:1], 0.1 * torch.eye(3)), Gaussian(M, y[:1], 0.2 * torch.eye(3)))
    want = product(Gaussian(UnitQuaternion(), x[:1], 0.1 * torch.eye(3)),
                   Gaussian(UnitQuaternion(), y[:1], 0.2 * torch.eye(3)))
    torch.testing.assert_close(got.mean, want.mean, rtol=0, atol=1e-14)


def test_a_pose_frame_on_data_without_a_3d_block_rotates_nothing():
    """A pose frame acting on R^2 × R^1 data: no factor is a 3-D position or a rotation, so the
    covariance is unchanged (the compiled rotation gets an empty list of blocks)."""
    M = Product(Euclidean(2), Euclidean(1))
    f = Frame.from_pose(torch.tensor([0.1, 0.2, 0.3, math.cos(0.4), 0.0, 0.0, math.sin(0.4)]))
    cov = torch.tensor([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 0.5]])
    out = f.apply_gaussian(Gaussian(M, torch.zeros(3), cov))
    torch.testing.assert_close(out.cov, cov, rtol=0, atol=0)


def test_frames_apply_to_an_empty_batch_of_quaternions():
    f = Frame.from_pose(torch.tensor([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0]))
    assert f.apply(torch.empty(0, 4)).shape == (0, 4)
    assert f.apply(torch.empty(0, 7)).shape == (0, 7)


# -- control/reference.py ----------------------------------------------------------------------

def test_reference_control_cost_scales_with_the_mean_precision_diagonal(monkeypatch):
    """R = control_cost · I · (mean of the diagonals of the components' precisions, moved to the
    start's tangent space): computed here from the skill's world components and checked against
    the R handed to the LQT solver."""
    from tptorch.control import reference
    from test_mutants_core import _translate_skill

    skill, (robot, objects, free) = _translate_skill()
    seen = {}
    real = reference.lqt

    def spy(A, B, Q, z_target, R, z0):
        seen["R"] = R.clone()
        return real(A, B, Q, z_target, R, z0)

    monkeypatch.setattr(reference, "lqt", spy)
    reference.reference_trajectory(skill, robot, objects, free, settle_s=0.0, control_cost=3e-5)
    world = skill.world_components(robot[None].double(), {k: v[None].double() for k, v in objects.items()},
                                   {k: v[None].double() for k, v in free.items()})
    K = world.mean.shape[1]
    prec = ROBOT.transport_bilinear(world.mean[0], robot.double().expand(K, 8), world.precision[0]).numpy()
    expected = 3e-5 * np.mean([np.diag(prec[k]) for k in range(K)])
    np.testing.assert_allclose(seen["R"].numpy(), expected * np.eye(7), rtol=1e-12, atol=0)


# -- skill.py ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def grasp_demos():
    from test_skill import make_grasp_demos

    return make_grasp_demos(6, torch.Generator().manual_seed(3))


def test_choose_frames_scores_every_subset_by_held_out_folds(grasp_demos):
    """Without candidates every non-empty subset of {o, r} is scored; K is BIC's choice with all
    frames at the given subsampling; each fold's score is the held-out log-likelihood of a skill
    trained on the other demonstrations (recomputed here for one candidate and fold)."""
    from tptorch.skill import Skill, SkillSpec, choose_frames, heldout_world_loglik

    spec = SkillSpec("grasp_top", ("o",), (), ("o", "r"))
    sub = 3
    _, report = choose_frames(spec, grasp_demos, folds=2, subsample=sub, max_iter=20)
    assert set(report["scores"]) == {("o",), ("r",), ("o", "r")}
    _, rep = Skill.fit(spec.replace_frames(("o", "r")), grasp_demos, subsample=sub, max_iter=20)
    assert report["n_components"] == rep["chosen_k"]
    K = report["n_components"]
    held_out = [d for j, d in enumerate(grasp_demos) if j % 2 == 1]
    train = [d for j, d in enumerate(grasp_demos) if j % 2 == 0]
    sk, _ = Skill.fit(spec.replace_frames(("o", "r")), train, K, subsample=sub, max_iter=20)
    expected = float(heldout_world_loglik(sk, held_out, subsample=sub).mean())
    assert report["per_fold"][("o", "r")][1] == pytest.approx(expected, rel=1e-9)
    assert report["scores"][("o", "r")] == pytest.approx(sum(report["per_fold"][("o", "r")]) / 2, rel=1e-12)


def test_skill_fit_passes_restarts_on(grasp_demos, monkeypatch):
    from tptorch import skill as skill_module
    from tptorch.skill import Skill, SkillSpec

    seen = {}
    real = skill_module.TPHSMM.fit_select

    def spy(*args, **kw):
        seen.update(kw)
        return real(*args, **kw)

    monkeypatch.setattr(skill_module.TPHSMM, "fit_select", spy)
    Skill.fit(SkillSpec("grasp_top", ("o",), (), ("o", "r")), grasp_demos, 3, restarts=2, max_iter=5,
              generator=torch.Generator().manual_seed(0))
    assert seen["restarts"] == 2


def test_prediction_passes_product_iterations_to_the_effect_models():
    """``predict(..., product_iterations=1)``: the robot's and the objects' predicted poses are the
    effect models' products after one iteration (which differ from the converged ones here)."""
    from test_mutants_core import _translate_skill

    skill, (robot, objects, free) = _translate_skill()
    r, o, f = robot[None].double(), {k: v[None].double() for k, v in objects.items()}, \
        {k: v[None].double() for k, v in free.items()}
    frames = skill.frames(r, o, f)
    robot_one, objects_one = skill.predict(r, o, f, product_iterations=1)
    robot_conv, objects_conv = skill.predict(r, o, f)
    pose = skill.robot_effect.world("robot", frames, product_iterations=1).mean
    torch.testing.assert_close(robot_one[..., :7], pose, rtol=0, atol=1e-14)
    assert float((robot_one - robot_conv).abs().max()) > 1e-9
    for name in skill.spec.objects:
        want = skill.effect.world(name, frames, product_iterations=1).mean
        torch.testing.assert_close(objects_one[name], want, rtol=0, atol=1e-14)
        assert float((objects_one[name] - objects_conv[name]).abs().max()) > 1e-9


def test_continuation_reports_principal_fixed_points_as_principal(monkeypatch):
    """Entries where Newton from the second factor's mean fails within ``max_iter`` (the first
    factor is 100× more precise, the orientations 2.3–2.7 rad apart) and the continued equation,
    from the first factor's mean, finds the fixed point: every residual angle is below π there
    (rotations about one axis, isotropic precisions: the product's angle is the precision-weighted
    mean, so the residuals are θ/101 and 100θ/101 of each pair's angle θ), so each is a principal
    fixed point (status 4), not one beyond a cut locus (5) — judged per entry, not over the batch."""
    from tptorch.manifolds import rotvec_to_quat
    from tptorch.manifolds.quaternion import quat_multiply

    monkeypatch.setattr(gaussian, "CONTINUATION_DAMPING", (1.0,))
    n = 3
    q0 = torch.tensor([[1.0, 0, 0, 0]] * n)
    theta = torch.tensor([2.3, 2.5, 2.7])
    q1 = quat_multiply(rotvec_to_quat(torch.tensor([[0.0, 0, 1]]) * theta[:, None]), q0)
    ms = torch.stack([torch.cat([torch.zeros(n, 3), q0, torch.zeros(n, 1)], -1),
                      torch.cat([torch.full((n, 3), 0.1), q1, torch.zeros(n, 1)], -1)])
    Ps = torch.stack([100 * torch.eye(7).expand(n, 7, 7), torch.eye(7).expand(n, 7, 7)])
    mu, status = gaussian._continuation(ROBOT, ms, Ps, 1e-10, 2, 60)
    assert status.tolist() == [4, 4, 4]
    assert float(gaussian._fixed_point_residual(ROBOT, ms, Ps, mu).max()) < 1e-12
    angles = ROBOT.log(mu.expand_as(ms), ms)[..., 3:6].norm(dim=-1)
    torch.testing.assert_close(angles, torch.stack([theta / 101, 100 * theta / 101]), rtol=0, atol=1e-9)
