"""Values one level above the manifold primitives, each computed a second way (numpy/scipy in
tests/oracle.py, from the demonstrations where the library learns from them) and compared with the
library's public results:

- the product of Gaussians: its precision is Σ_p T_p Λ_p T_pᵀ with the parallel transport T_p
  from each factor's mean to the product mean (derived in the ambient R^4), and its mean is the
  fixed point of the textbook tangent-space iteration;
- the soft minimum of eq. 8 in closed form (−logaddexp(−a, −b));
- eq. 5's trajectory and precondition terms, and eq. 6's effect prediction, from the
  demonstrations (Karcher means, shrunk covariances, frame maps, products — all in numpy);
- the TP-HSMM forward variable by brute-force enumeration with its own duration pmf and its own
  frame-local emission densities.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from scipy.spatial.transform import Rotation
from scipy.special import logsumexp

import oracle
from quick_skills import quick_library
from tptorch import data
from tptorch.gaussian import Gaussian, product
from tptorch.manifolds import POSE, ROBOT
from tptorch.planning import evaluate_sequence
from tptorch.skill import ConfidenceTerms

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# products of Gaussians
# ---------------------------------------------------------------------------------------------


def _anisotropic_cov(rng, D):
    """An SPD matrix with eigenvalues spread over two decades and a random eigenbasis (so that a
    rotation of the orientation block changes it)."""
    Q, _ = np.linalg.qr(rng.normal(size=(D, D)))
    return Q @ np.diag(np.geomspace(0.01, 1.0, D)) @ Q.T


def _factors(rng, manifold_dim, ambient, n_factors, spread):
    """Means spread by rotations of about ``spread`` rad, anisotropic covariances."""
    base = Rotation.random(random_state=rng)
    means, covs = [], []
    for _ in range(n_factors):
        r = Rotation.from_rotvec(spread * rng.normal(size=3) / math.sqrt(3)) * base
        m = np.r_[rng.normal(size=3), oracle.quat(r), rng.normal(size=ambient - 7)]
        means.append(m)
        covs.append(_anisotropic_cov(rng, manifold_dim))
    return means, covs


@pytest.mark.parametrize("manifold", [POSE, ROBOT], ids=["pose", "robot"])
def test_product_precision_is_the_transported_sum_at_the_product_mean(manifold, both_paths):
    rng = np.random.default_rng(7)
    B, F = 5, 3
    cases = [_factors(rng, manifold.dim, manifold.ambient_dim, F, spread=1.2) for _ in range(B)]
    factors = [
        Gaussian(manifold, torch.tensor(np.array([c[0][p] for c in cases])),
                 torch.tensor(np.array([c[1][p] for c in cases])))
        for p in range(F)
    ]
    g = product(*factors)
    mu_lib = g.mean.numpy()
    lam_lib = g.precision.numpy()
    for b, (means, covs) in enumerate(cases):
        # The precision at the library's mean, by the oracle's transport (independent of the mean's
        # own accuracy: the identity must hold at whatever point the library returned).
        expected = sum(oracle.transport(m, mu_lib[b]) @ np.linalg.inv(S) @ oracle.transport(m, mu_lib[b]).T
                       for m, S in zip(means, covs))
        np.testing.assert_allclose(lam_lib[b], expected, rtol=1e-9, atol=1e-9)
        # The transport matters here: the untransported sum differs by far more than the tolerance.
        naive = sum(np.linalg.inv(S) for S in covs)
        assert np.abs(naive - expected).max() > 0.01 * np.abs(expected).max()
        # The mean is the textbook iteration's fixed point (a different algorithm from Newton's).
        mu_ref, lam_ref = oracle.product(means, covs)
        np.testing.assert_allclose(oracle.log(mu_ref, mu_lib[b]), 0.0, atol=1e-9)
        np.testing.assert_allclose(lam_lib[b], lam_ref, rtol=1e-8, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# eq. 8: soft minimum over the sequence
# ---------------------------------------------------------------------------------------------


class _FixedSkill:
    """A skill whose confidence is a given function of the scene and which moves the robot's x."""

    def __init__(self, value, shift):
        self.value, self.shift = value, shift

    def confidence(self, robot, objects, free=None, *, return_terms=False, **_):
        c = self.value(robot)
        return ConfidenceTerms(c, c, {}) if return_terms else c

    def predict(self, robot, objects, free=None, **_):
        out = robot.clone()
        out[:, 0] = out[:, 0] + self.shift
        return out, dict(objects)


def test_sequence_confidence_is_the_closed_form_soft_minimum():
    robot = ROBOT.identity((4,)).clone()
    robot[:, 0] = torch.tensor([0.0, 0.1, 0.2, 0.3])
    a = _FixedSkill(lambda r: 3.0 + 2.0 * r[:, 0], shift=0.05)
    b = _FixedSkill(lambda r: 3.3 - 2.0 * r[:, 0], shift=0.0)
    c = _FixedSkill(lambda r: torch.full((r.shape[0],), -1.0), shift=0.0)
    x = robot[:, 0].numpy()
    ca, cb = 3.0 + 2.0 * x, 3.3 - 2.0 * (x + 0.05)  # b sees the state a predicts
    two = evaluate_sequence([a, b], robot, {})
    np.testing.assert_allclose(two.confidence.numpy(), -np.logaddexp(-ca, -cb), rtol=0, atol=1e-12)
    # The values are within 1 nat of each other, so a hard minimum is ≥ log(1 + e⁻¹) = 0.31 off.
    assert np.abs(-np.logaddexp(-ca, -cb) - np.minimum(ca, cb)).min() > 0.3
    three = evaluate_sequence([a, b, c], robot, {})
    np.testing.assert_allclose(three.confidence.numpy(), -np.logaddexp(np.logaddexp(-ca, -cb), 1.0), atol=1e-12)
    one = evaluate_sequence([a], robot, {})
    np.testing.assert_allclose(one.confidence.numpy(), ca, atol=1e-12)


def test_sequence_confidence_of_real_skills_chains_predictions(skills, config):
    """grasp_top · translate · grasp_side · insert (a'_2) on a few scenes: the sequence value is
    the closed-form soft minimum of each skill's own confidence at the state predicted by the
    skills before it."""
    from tptorch.experiments.scenes import box_pose, planning_scene

    skills = [skills[n] for n in ("grasp_top", "translate", "grasp_side", "insert")]
    poses = torch.stack([box_pose(config, 0.5, 0.0), box_pose(config, 0.45, 0.1, 0.5), box_pose(config, 0.55, -0.1, 1.0)])
    robot, objects = planning_scene(config, poses)
    d = skills[1].demonstrated_initial_pose("d")[0].expand(3, 7)
    free = [{}, {"d": d}, {}, {}]
    ev = evaluate_sequence(skills, robot, objects, free)
    r, objs = robot, objects
    per_skill = []
    for s, f in zip(skills, free):
        per_skill.append(s.confidence(r, objs, f).numpy())
        r, objs = s.predict(r, objs, f)
    expected = -logsumexp(-np.stack(per_skill, -1), axis=-1)
    np.testing.assert_allclose(ev.confidence.numpy(), expected, rtol=1e-10, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# eq. 5 and eq. 6 from the demonstrations
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def skills():
    return quick_library()


def _regularisation(name):
    cfg = yaml.safe_load((ROOT / "configs" / "skills" / f"{name}.yaml").read_text())
    r = cfg["model"]["condition_regularization"]
    return np.r_[[r["position"]] * 3, [r["orientation"]] * 3], r["shrinkage"]


def _frame_pose(name, robot, objects, free):
    if name == "r":
        return robot[:7]
    return free[name] if name in free else objects[name]


def _condition_gaussian(samples, ridge, shrinkage):
    """The library's documented estimate: (1 − λ) S + λ diag(S) + diag(ridge) at the Karcher mean."""
    mu, S = oracle.karcher_fit(samples)
    return mu, (1 - shrinkage) * S + shrinkage * np.diag(np.diag(S)) + np.diag(ridge)


def _world_product(local_fits, frame_poses):
    """Map (mean, cov) pairs by their frames and multiply them (numpy)."""
    means = [oracle.frame_apply(f, m) for (m, _), f in zip(local_fits, frame_poses)]
    covs = [oracle.frame_apply_cov(f, S) for (_, S), f in zip(local_fits, frame_poses)]
    mu, lam = oracle.product(means, covs)
    return mu, np.linalg.inv(lam)


def _demo_scenes(demos):
    """Initial scenes of the demonstrations as numpy: robot (8,), objects {name: (7,)}, free."""
    return [(d.robot[0].numpy(), {k: v[0].numpy() for k, v in d.objects.items()},
             {k: v.numpy() for k, v in d.free_parameters.items()}) for d in demos]


def _perturbed(scene, rng):
    robot, objects, free = scene
    objects = dict(objects)
    o = objects["o"].copy()
    o[:2] += rng.normal(scale=0.02, size=2)
    o[3:7] = oracle.quat(Rotation.from_rotvec([0, 0, rng.normal(scale=0.2)]) * oracle.rot(o[3:7]))
    objects["o"] = o
    return robot, objects, free


def _batch(scenes, skill):
    robot = torch.tensor(np.array([s[0] for s in scenes]))
    objects = {k: torch.tensor(np.array([s[1][k] for s in scenes])) for k in scenes[0][1]}
    free = {k: torch.tensor(np.array([s[2][k] for s in scenes])) for k in skill.spec.free_parameters}
    return robot, objects, free


@pytest.mark.parametrize("name", ["grasp_side", "translate", "insert"])
def test_confidence_terms_from_the_demonstrations(skills, name):
    """Eq. 5 for scenes near the demonstrated ones: every precondition term is log N(p_o | ·) of
    the product over TP_a \\ {o} of the frame-mapped Gaussians of o's initial pose in each
    frame's initial pose, fitted here in numpy from the demonstration file; the trajectory term
    is log Σ_k π_k N(ξ | Π_p frame_p(μ_kp, Σ_kp)) with the learned components; the total is their
    sum."""
    skill = skills[name]
    spec = skill.spec
    demos = data.load(ROOT / "assets" / "demos" / f"{name}.npz")
    ridge, shrinkage = _regularisation(name)
    demo_scenes = _demo_scenes(demos)
    rng = np.random.default_rng(0)
    scenes = demo_scenes[:2] + [_perturbed(s, rng) for s in demo_scenes[:3]]

    # preconditions, fitted from the demonstrations
    fits = {}
    for o in spec.targets:
        frames = [p for p in spec.frames if p != o]
        fits[o] = (frames, [
            _condition_gaussian([oracle.frame_apply_inverse(_frame_pose(p, *s), _frame_pose(o, *s))
                                 for s in demo_scenes], ridge, shrinkage)
            for p in frames])
    assert any(fits[o][0] for o in spec.targets)
    means = skill.trajectory.gmm.means.numpy()  # (K, P, 8)
    covs = skill.trajectory.gmm.covs.numpy()
    log_pi = skill.log_priors.numpy()

    expected_pre = {o: [] for o in spec.targets if fits[o][0]}
    expected_traj = []
    for s in scenes:
        for o in expected_pre:
            frames, local = fits[o]
            mu, cov = _world_product(local, [_frame_pose(p, *s) for p in frames])
            expected_pre[o].append(oracle.logpdf(mu, cov, _frame_pose(o, *s)))
        frame_poses = [_frame_pose(p, *s) for p in spec.frames]
        comp = []
        for k in range(len(log_pi)):
            mu, cov = _world_product(list(zip(means[k], covs[k])), frame_poses)
            comp.append(log_pi[k] + oracle.logpdf(mu, cov, s[0]))
        expected_traj.append(logsumexp(comp))

    terms = skill.confidence(*_batch(scenes, skill), return_terms=True)
    assert sorted(terms.precondition_terms) == sorted(expected_pre)
    for o, v in expected_pre.items():
        np.testing.assert_allclose(terms.precondition_terms[o].numpy(), v, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(terms.trajectory_term.numpy(), expected_traj, rtol=1e-8, atol=1e-6)
    expected_total = np.array(expected_traj) + sum(np.array(v) for v in expected_pre.values())
    np.testing.assert_allclose(terms.total.numpy(), expected_total, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(skill.confidence(*_batch(scenes, skill)).numpy(), expected_total, rtol=1e-8, atol=1e-6)


@pytest.mark.parametrize("name", ["grasp_top", "grasp_side", "translate", "insert", "drop"])
def test_effect_prediction_from_the_demonstrations(skills, name):
    """Eq. 6: each object's predicted final pose is the mean of the product over TP_a of the
    frame-mapped Gaussians of its final pose in each frame's initial pose (numpy, from the
    demonstrations); the robot's likewise, with the demonstrations' mean final gripper opening.
    At the demonstrated scenes the prediction is also near what actually happened there."""
    skill = skills[name]
    spec = skill.spec
    demos = data.load(ROOT / "assets" / "demos" / f"{name}.npz")
    ridge, shrinkage = _regularisation(name)
    scenes = _demo_scenes(demos)
    finals = {o: [d.objects[o][-1].numpy() for d in demos] for o in spec.objects}
    q = [d.robot[-1, 3:7].numpy() for d in demos]
    finals["robot"] = [np.r_[d.robot[-1, :3].numpy(), qi / np.linalg.norm(qi)] for d, qi in zip(demos, q)]
    gripper = np.mean([d.robot[-1, 7].item() for d in demos])
    local = {t: [_condition_gaussian([oracle.frame_apply_inverse(_frame_pose(p, *s), f)
                                      for s, f in zip(scenes, finals[t])], ridge, shrinkage)
                 for p in spec.frames] for t in finals}

    robot_pred, objects_pred = skill.predict(*_batch(scenes, skill))
    errors = {t: [] for t in finals}
    for m, s in enumerate(scenes):
        frame_poses = [_frame_pose(p, *s) for p in spec.frames]
        for t in finals:
            mu, _ = _world_product(local[t], frame_poses)
            got = robot_pred[m, :7].numpy() if t == "robot" else objects_pred[t][m].numpy()
            np.testing.assert_allclose(oracle.log(mu, got), 0.0, atol=1e-9)
            errors[t].append(oracle.log(finals[t][m], got))
        assert robot_pred[m, 7].item() == pytest.approx(gripper, abs=1e-12)
    # What happened in each demonstration, from its own initial scene. The prediction pools all
    # demonstrations, so it is not exactly demonstration m's outcome; the bounds are the spread of
    # the scripted teacher's outcomes relative to the frames: objects that come to rest (the
    # platform, b1, b2, a placed or inserted box) within 3 mm and 3°; the robot and a box in hand
    # end at a lift/retreat height that varies by up to 3 cm (over x, y still 3 mm); a dropped box
    # lands anywhere in the container (2.5 cm, 25°), the robot's release pose follows it.
    held = {"grasp_top": ("o", "robot"), "grasp_side": ("o", "robot"), "drop": ("o", "robot")}.get(name, ("robot",))
    for t, e in errors.items():
        e = np.abs(np.array(e))
        horizontal, vertical, angle = 0.003, 0.003, 3.0
        if t in held:
            vertical = 0.03
        if name == "drop" and t in ("o", "robot"):
            horizontal, angle = 0.025, 25.0
        assert e[:, :2].max() < horizontal, (t, e[:, :2].max())
        assert e[:, 2].max() < vertical, (t, e[:, 2].max())
        assert np.degrees(np.linalg.norm(e[:, 3:6], axis=1)).max() < angle, t
    for o in set(scenes[0][1]) - set(spec.objects):  # objects the skill does not act on
        np.testing.assert_array_equal(objects_pred[o].numpy(), np.array([s[1][o] for s in scenes]))


# ---------------------------------------------------------------------------------------------
# TP-HSMM forward variable: brute force with its own duration pmf and emissions
# ---------------------------------------------------------------------------------------------


def test_tp_hsmm_forward_variable_by_enumeration():
    from tptorch.models.hsmm import HSMMDynamics
    from tptorch.models.tp_gmm import TPGMMParameters
    from tptorch.models.tp_hsmm import TPHSMM

    rng = np.random.default_rng(11)
    K, P, T, D = 3, 2, 5, 3
    mu = np.array([[oracle.exp(np.r_[0, 0, 0, 1, 0, 0, 0, 0.04], 0.3 * rng.normal(size=7)) for _ in range(P)]
                   for _ in range(K)])
    covs = np.array([[_anisotropic_cov(rng, 7) for _ in range(P)] for _ in range(K)])
    x = np.array([[oracle.exp(mu[0, p], 0.3 * rng.normal(size=7)) for p in range(P)] for _ in range(T)])
    initial = np.array([0.6, 0.3, 0.1])
    trans = np.array([[0.0, 0.7, 0.3], [0.2, 0.0, 0.8], [0.5, 0.5, 0.0]])
    dmean, dstd = np.array([1.5, 2.2, 1.0]), np.array([1.1, 1.6, 1.3])

    model = TPHSMM(ROBOT, K, P)
    model.gmm.set_parameters(TPGMMParameters(torch.full((K,), 1.0 / K).log(), torch.tensor(mu), torch.tensor(covs)))
    model.dynamics = HSMMDynamics.from_probabilities(initial, trans, dmean, dstd)
    log_alpha = model.forward_log(torch.tensor(x), max_duration=D).numpy()

    # p(d) ∝ N(d | mean, std) on d = 1..D, renormalised there
    pmf = np.exp(-0.5 * ((np.arange(1, D + 1)[None] - dmean[:, None]) / dstd[:, None]) ** 2)
    pmf /= pmf.sum(1, keepdims=True)
    # emission: the product over frames of each frame-local density
    em = np.array([[sum(oracle.logpdf(mu[k, p], covs[k, p], x[t, p]) for p in range(P)) for k in range(K)]
                   for t in range(T)])
    alpha = np.zeros((T, K))
    for t in range(1, T + 1):
        for n in range(1, t + 1):
            for durs in itertools.product(range(1, D + 1), repeat=n):
                if sum(durs) != t:
                    continue
                for states in itertools.product(range(K), repeat=n):
                    p = initial[states[0]]
                    s0 = 0
                    for j, (s, d) in enumerate(zip(states, durs)):
                        if j:
                            p *= trans[states[j - 1], s]
                        p *= pmf[s, d - 1] * np.exp(em[s0:s0 + d, s].sum())
                        s0 += d
                    alpha[t - 1, states[-1]] += p
    np.testing.assert_allclose(log_alpha, np.log(alpha), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("path", ["compiled", "torch"])
def test_products_where_newton_stalls_are_fixed_points_by_the_oracle(path, monkeypatch):
    """Strongly position–orientation-correlated factors about 1–3 rad apart (as
    benchmarks/gaussians.py's random frames): where Newton from the first mean stalls and a
    fallback (fixed-point iteration, other starts, damping) finds a principal fixed point, the
    oracle's textbook condition holds there (Σ_p L_p log(μ, m_p) = 0 with L_p = T_p Λ_p T_pᵀ, T_p
    derived in the ambient R^4) and the precision is Σ_p L_p."""
    from tptorch import gaussian
    from tptorch.gaussian import _fixed_point_residual
    from tptorch.settings import NUMERICS, NumericalWarning
    from test_product_convergence import _coupled

    monkeypatch.setattr(NUMERICS, "compiled_kernels", path == "compiled")
    a, b = _coupled(600, torch.Generator().manual_seed(4))
    ms, Ps = torch.stack([a.mean, b.mean]), torch.stack([a.precision, b.precision])
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        g = product(a, b)
        monkeypatch.setattr(gaussian, "FALLBACK_ITERATIONS_PER_ITERATION", 0)
        newton_only = product(a, b)
    stalled = _fixed_point_residual(ROBOT, ms, Ps, newton_only.mean) > 1e-8
    rescued = stalled & (_fixed_point_residual(ROBOT, ms, Ps, g.mean) < 1e-8)
    assert int(rescued.sum()) >= 3
    covs = [a.cov.numpy(), b.cov.numpy()]
    means = [a.mean.numpy(), b.mean.numpy()]
    for e in rescued.nonzero().flatten().tolist():
        mu = g.mean[e].numpy()
        T = [oracle.transport(m[e], mu) for m in means]
        L = [Tp @ np.linalg.inv(S[e]) @ Tp.T for Tp, S in zip(T, covs)]
        eta = sum(Lp @ oracle.log(mu, m[e]) for Lp, m in zip(L, means))
        lam = sum(L)
        np.testing.assert_allclose(np.linalg.solve(lam, eta), 0.0, atol=1e-8)
        np.testing.assert_allclose(g.precision[e].numpy(), lam, rtol=1e-8, atol=1e-8 * np.abs(lam).max())
