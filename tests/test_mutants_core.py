"""Tests written to kill mutants that survived scripts/mutation.sh in frames, gaussian, skill,
planning, control and models (see docs/testing.md, "Mutation testing").

Every expected value is computed a second way: scipy's Rotation, 4×4 homogeneous matrices in
numpy, closed forms.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tptorch.frames import Frame

ROOT = Path(__file__).resolve().parents[1]


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    q = Rotation.random(n, random_state=seed).as_quat()  # x y z w
    q = np.concatenate([q[:, 3:], q[:, :3]], -1)         # w x y z
    return np.concatenate([rng.normal(size=(n, 3)), q], -1)


def _homogeneous(pose):
    T = np.eye(4)
    q = pose[3:]
    T[:3, :3] = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    T[:3, 3] = pose[:3]
    return T


def test_frame_inverse_compose_and_points_match_homogeneous_matrices():
    a, b = _poses(4, 1), _poses(4, 2)
    Fa, Fb = Frame.from_pose(torch.tensor(a)), Frame.from_pose(torch.tensor(b))
    p = np.random.default_rng(3).normal(size=(4, 3))
    inv, comp = Fa.inverse(), Fa.compose(Fb)
    world = Fa.apply_points(torch.tensor(p))
    for i in range(4):
        Ta, Tb = _homogeneous(a[i]), _homogeneous(b[i])
        Ti = np.linalg.inv(Ta)
        np.testing.assert_allclose(inv.position[i].numpy(), Ti[:3, 3], atol=1e-12)
        np.testing.assert_allclose(inv.rotation_matrix[i].numpy(), Ti[:3, :3], atol=1e-12)
        Tc = Ta @ Tb
        np.testing.assert_allclose(comp.position[i].numpy(), Tc[:3, 3], atol=1e-12)
        np.testing.assert_allclose(comp.rotation_matrix[i].numpy(), Tc[:3, :3], atol=1e-12)
        np.testing.assert_allclose(world[i].numpy(), Ta[:3, :3] @ p[i] + Ta[:3, 3], atol=1e-12)


# -- planning/task.py ---------------------------------------------------------------------------

def test_task_from_dict_reads_every_field_and_the_defaults():
    from tptorch.planning.task import Task, load_task

    t = Task.from_dict({"sequence": ["a", "b"]}, source="here")
    assert (t.name, t.sequence, t.alternatives, t.transitions, t.c_min, t.alpha) == \
        ("here", ("a", "b"), (), (), -10.0, 10.0)
    t = Task.from_dict({"name": "n", "sequence": ("a",), "alternatives": [["b", "c"], ["d"]],
                        "transitions": [["e", "f"]], "decision": {"c_min": "-3.5", "alpha": 2},
                        "description": "ignored"})
    assert (t.name, t.sequence, t.alternatives, t.transitions) == ("n", ("a",), (("b", "c"), ("d",)), (("e", "f"),))
    assert (t.c_min, t.alpha) == (-3.5, 2.0) and isinstance(t.alpha, float)
    assert t.skill_names() == {"a", "b", "c", "d", "e", "f"}
    t.check_skills(["a", "b", "c", "d", "e", "f", "g"])
    with pytest.raises(ValueError, match=r"unknown skill\(s\) \['e', 'f'\]"):
        t.check_skills(["a", "b", "c", "d"])
    # the shipped task files: the paper's a_1 / a'_1 and the insertion macro
    t1 = load_task("configs/tasks/task1.yaml")
    assert (t1.name, t1.sequence) == ("task1", ("grasp_top", "drop"))
    assert t1.alternatives == (("grasp_top", "translate", "grasp_top", "drop"),)
    assert t1.transitions == (("grasp_top", "translate"),) and (t1.c_min, t1.alpha) == (-10.0, 10.0)


@pytest.mark.parametrize("d, field", [
    ([], "expected a mapping"),
    ({"sequence": ["a"], "extra": 1}, "unknown key"),
    ({"name": "x"}, "missing 'sequence'"),
    ({"sequence": ["a"], "decision": [1]}, "decision: expected a mapping"),
    ({"sequence": ["a"], "decision": {"beta": 1}}, "decision: unknown key"),
    ({"sequence": ["a"], "decision": {"alpha": 0}}, "decision.alpha"),
    ({"sequence": ["a"], "decision": {"alpha": -1}}, "decision.alpha"),
    ({"sequence": ["a"], "decision": {"c_min": "nan"}}, "decision.c_min"),
    ({"sequence": ["a"], "alternatives": "ab"}, "alternatives: expected a list"),
    ({"sequence": ["a"], "transitions": {"a": 1}}, "transitions: expected a list"),
    ({"sequence": "ab"}, "t.sequence: expected a non-empty list"),
    ({"sequence": []}, "t.sequence: expected a non-empty list"),
    ({"sequence": ["a", ""]}, "t.sequence: expected skill names"),
    ({"sequence": ["a", 3]}, "t.sequence: expected skill names"),
    ({"sequence": ["a"], "alternatives": [["a"], []]}, r"t.alternatives\[1\]"),
    ({"sequence": ["a"], "transitions": [[1]]}, r"t.transitions\[0\]"),
])
def test_task_from_dict_rejects_bad_fields_by_name(d, field):
    from tptorch.planning.task import Task

    with pytest.raises(ValueError, match=field):
        Task.from_dict(d, source="t")


# -- control/reference.py: keep_above ---------------------------------------------------------

def test_keep_above_clamps_without_braking_and_brakes_exponentially():
    from tptorch.control.reference import keep_above

    z = torch.tensor([0.3, -0.2, 0.1, 0.5, -1.0], dtype=torch.float64)
    low = torch.tensor([0.0, 0.0, 0.2, 0.1, 0.0], dtype=torch.float64)
    torch.testing.assert_close(keep_above(z, low, approach_s=0.0), torch.maximum(z, low), rtol=0, atol=0)
    # A drop from 1 m to far below a floor at 0.25 m: the height above the floor decays as
    # k^t with k = exp(-dt / approach_s), dt = 1 / rate.
    rate, tau, T = 40.0, 0.1, 30
    z = torch.cat([torch.ones(1), torch.full((T - 1,), -5.0)]).double()
    low = torch.full((T,), 0.25, dtype=torch.float64)
    out = keep_above(z, low, rate_hz=rate, approach_s=tau)
    k = np.exp(-1.0 / (rate * tau))
    np.testing.assert_allclose(out.numpy(), 0.25 + 0.75 * k ** np.arange(T), rtol=1e-13)
    assert out.dtype == torch.float64
    # rising or level stretches above the floor are kept as they are; a first value below the
    # floor is raised to it
    z = torch.tensor([-1.0, 0.5, 0.6, 0.6, 0.9], dtype=torch.float64)
    out = keep_above(z, torch.zeros(5, dtype=torch.float64), approach_s=0.25)
    torch.testing.assert_close(out, torch.tensor([0.0, 0.5, 0.6, 0.6, 0.9], dtype=torch.float64), rtol=0, atol=0)
    # float32 stays float32
    assert keep_above(z.float(), torch.zeros(5), approach_s=0.25).dtype == torch.float32
    with pytest.raises(ValueError, match="floor_approach_s"):
        keep_above(z, torch.zeros(5), approach_s=-0.1)


def test_expected_horizon_sums_the_mean_durations_at_least_one_step_each():
    from types import SimpleNamespace

    from tptorch.control.reference import expected_horizon

    skill = SimpleNamespace(dynamics=SimpleNamespace(duration_mean=torch.tensor([0.2, 3.4, 10.0], dtype=torch.float64)))
    assert expected_horizon(skill) == 14           # 1 + 3.4 + 10 = 14.4
    assert expected_horizon(skill, scale=1.5) == 22  # 21.6
    assert expected_horizon(skill, scale=0.1) == 1   # 1.44


# -- frames.py: broadcasting, indexing, identities, homogeneous matrices -----------------------

def test_frame_to_pose_and_indexing_broadcast_position_and_rotation():
    a = _poses(1, 4)[0]
    pos = torch.tensor(np.random.default_rng(5).normal(size=(3, 3)))  # 3 origins, one rotation
    f = Frame(pos, torch.tensor(a[3:]))
    pose = f.to_pose()
    assert pose.shape == (3, 7)
    np.testing.assert_array_equal(pose[:, :3].numpy(), pos.numpy())
    np.testing.assert_array_equal(pose[:, 3:].numpy(), np.broadcast_to(a[3:], (3, 4)))
    g = f[1]
    np.testing.assert_array_equal(g.position.numpy(), pos[1].numpy())
    np.testing.assert_array_equal(g.rotation.numpy(), a[3:])
    # one origin, a batch of rotations: the other way round
    q = torch.tensor(_poses(2, 6)[:, 3:])
    h = Frame(pos[0], q)
    assert h.to_pose().shape == (2, 7) and h[1].position.shape == (3,)
    np.testing.assert_array_equal(h[1].rotation.numpy(), q[1].numpy())
    np.testing.assert_allclose(h[1].apply_points(torch.zeros(3)).numpy(), pos[0].numpy(), atol=0)


def test_linear_frame_identity_and_homogeneous_matrix():
    from tptorch.frames import LinearFrame

    f = LinearFrame.identity(4, batch_shape=(2,))
    assert f.A.shape == (2, 4, 4) and f.b.shape == (2, 4)
    np.testing.assert_array_equal(f.A.numpy(), np.broadcast_to(np.eye(4), (2, 4, 4)))
    np.testing.assert_array_equal(f.b.numpy(), np.zeros((2, 4)))
    x = torch.randn(2, 4, dtype=torch.float64)
    torch.testing.assert_close(f.apply(x), x, rtol=0, atol=0)
    rng = np.random.default_rng(7)
    A, b = rng.normal(size=(2, 3, 3)) + 3 * np.eye(3), rng.normal(size=(2, 3))
    M = LinearFrame(torch.tensor(A), torch.tensor(b)).to_matrix().numpy()
    want = np.zeros((2, 4, 4))
    want[:, :3, :3], want[:, :3, 3], want[:, 3, 3] = A, b, 1.0
    np.testing.assert_array_equal(M, want)
    p = rng.normal(size=(2, 3))
    homog = np.einsum("bij,bj->bi", M, np.concatenate([p, np.ones((2, 1))], -1))[:, :3]
    np.testing.assert_allclose(LinearFrame(torch.tensor(A), torch.tensor(b)).apply(torch.tensor(p)).numpy(),
                               homog, rtol=1e-13)


def test_product_manifolds_compare_by_their_factors():
    from tptorch.manifolds import POSE, ROBOT, Euclidean, Product, UnitQuaternion

    assert Product(Euclidean(3), UnitQuaternion()) == POSE
    assert not (Product(Euclidean(3), UnitQuaternion()) != POSE)
    assert POSE != ROBOT and not (POSE == ROBOT)
    assert Product(Euclidean(3), UnitQuaternion(), Euclidean(1)) == ROBOT
    assert Product(UnitQuaternion(), Euclidean(3)) != POSE
    assert POSE != Euclidean(7)


# -- models: GMM.fit_predict against scikit-learn, TP-HSMM likelihood by enumeration -----------

def test_gmm_fit_predict_labels_match_sklearn_up_to_permutation():
    from sklearn.mixture import GaussianMixture

    from tptorch.models.gmm import GMM

    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]])
    X = np.concatenate([c + rng.normal(scale=0.7, size=(60, 2)) for c in centres])
    ours = GMM(3, random_state=0).fit_predict(torch.tensor(X)).numpy()
    theirs = GaussianMixture(3, random_state=0).fit_predict(X)
    assert len(np.unique(ours)) == 3
    # the same partition: a one-to-one map between the label sets
    pairs = set(zip(ours.tolist(), theirs.tolist()))
    assert len(pairs) == 3
    truth = np.repeat(np.arange(3), 60)
    assert len(set(zip(ours.tolist(), truth.tolist()))) == 3


def test_tp_hsmm_log_likelihood_by_enumeration_with_the_documented_duration_support():
    import itertools

    import oracle
    from tptorch.manifolds import ROBOT
    from tptorch.models.hsmm import HSMMDynamics
    from tptorch.models.tp_gmm import TPGMMParameters
    from tptorch.models.tp_hsmm import TPHSMM

    rng = np.random.default_rng(12)
    K, P, T = 3, 2, 5
    mu = np.array([[oracle.exp(np.r_[0, 0, 0, 1, 0, 0, 0, 0.04], 0.3 * rng.normal(size=7)) for _ in range(P)]
                   for _ in range(K)])
    covs = np.array([[np.diag(rng.uniform(0.05, 0.3, size=7)) for _ in range(P)] for _ in range(K)])
    x = np.array([[oracle.exp(mu[t % K, p], 0.2 * rng.normal(size=7)) for p in range(P)] for t in range(T)])
    initial = np.array([0.5, 0.3, 0.2])
    trans = np.array([[0.0, 0.6, 0.4], [0.3, 0.0, 0.7], [0.5, 0.5, 0.0]])
    dmean, dstd = np.array([1.5, 2.2, 1.0]), np.array([1.1, 1.6, 1.3])
    model = TPHSMM(ROBOT, K, P)
    model.gmm.set_parameters(TPGMMParameters(torch.full((K,), 1.0 / K).log(), torch.tensor(mu), torch.tensor(covs)))
    model.dynamics = HSMMDynamics.from_probabilities(initial, trans, dmean, dstd)
    # the default duration support: D = ceil(max_k(mean_k + 4 std_k)) = ceil(2.2 + 6.4) = 9
    D = 9
    pmf = np.exp(-0.5 * ((np.arange(1, D + 1)[None] - dmean[:, None]) / dstd[:, None]) ** 2)
    pmf /= pmf.sum(1, keepdims=True)
    em = np.array([[sum(oracle.logpdf(mu[k, p], covs[k, p], x[t, p]) for p in range(P)) for k in range(K)]
                   for t in range(T)])
    total = 0.0
    for n in range(1, T + 1):
        for durs in itertools.product(range(1, T + 1), repeat=n):
            if sum(durs) != T:
                continue
            for states in itertools.product(range(K), repeat=n):
                p, s0 = initial[states[0]], 0
                for j, (s, d) in enumerate(zip(states, durs)):
                    if j:
                        p *= trans[states[j - 1], s]
                    p *= pmf[s, d - 1] * np.exp(em[s0:s0 + d, s].sum())
                    s0 += d
                total += p
    np.testing.assert_allclose(float(model.log_likelihood(torch.tensor(x))), np.log(total), rtol=1e-10)


def test_frame_identity_is_the_identity_map_in_the_requested_dtype():
    f = Frame.identity((2,), dtype=torch.float32)
    np.testing.assert_array_equal(f.rotation.numpy(), np.tile([1.0, 0, 0, 0], (2, 1)))
    np.testing.assert_array_equal(f.position.numpy(), np.zeros((2, 3)))
    assert f.position.dtype == f.rotation.dtype == torch.float32
    pose = torch.tensor(_poses(2, 8))
    torch.testing.assert_close(Frame.identity((2,)).apply(pose), pose, rtol=0, atol=1e-15)


# -- planning/optimize.py: shared candidates start the search ----------------------------------

def test_search_starts_from_the_best_of_the_estimate_and_the_shared_candidates():
    """With no search generations the result is the best of (the scene's start, every shared
    candidate), by the closed-form confidence of a quadratic toy skill, chunked or not."""
    from test_planning import Place, _scene

    from tptorch.planning import FreeSlot, optimize_free_parameters

    a, y0, sigma, s = np.array([0.40, 0.20]), 0.3, 0.05, 0.3

    def closed_form(v):
        return 5.0 - ((v[..., :2] - a) ** 2).sum(-1) / (2 * sigma**2) - (v[..., 3] - y0) ** 2 / (2 * s**2)

    init = torch.tensor([[0.41, 0.20, 0.02, 0.3],    # better than every candidate
                         [0.70, -0.3, 0.02, 1.0],
                         [0.55, 0.05, 0.02, -0.5]], dtype=torch.float64)[:, None]
    cands = torch.tensor([[0.50, 0.10, 0.02, 0.0], [0.44, 0.25, 0.02, 0.5], [0.30, 0.30, 0.02, 0.2]],
                         dtype=torch.float64)[:, None]
    all_v = np.concatenate([init.numpy()[:, None, 0].repeat(1, 1), np.broadcast_to(cands.numpy()[None, :, 0], (3, 3, 4))], 1)
    want = all_v[np.arange(3), closed_form(all_v).argmax(1)]
    assert want[0].tolist() == init[0, 0].tolist() and want[1].tolist() == cands[1, 0].tolist()
    robot, objects = _scene(3, torch.Generator().manual_seed(0))
    # also with the first scene one whose best is a shared candidate (every chunk evaluated)
    for order in ([0, 1, 2], [1, 0, 2]):
        for chunk in (4096, 2):
            res = optimize_free_parameters([Place(a.tolist(), y0)], robot.double(),
                                           {k: v.double() for k, v in objects.items()}, [FreeSlot(0, "d")],
                                           init[order], candidates=cands, generations=0, chunk_size=chunk)
            np.testing.assert_allclose(res.vectors[:, 0].numpy(), want[order], rtol=0, atol=1e-15)
            np.testing.assert_allclose(res.confidence.numpy(), closed_form(want[order]), rtol=1e-12)


# -- control/lqt.py: observation-free HSMM state marginals by enumeration ---------------------

def _segmentations(T, K, D):
    import itertools

    for n in range(1, T + 1):
        for durs in itertools.product(range(1, min(D, T) + 1), repeat=n):
            if sum(durs) == T:
                for states in itertools.product(range(K), repeat=n):
                    yield states, durs


@pytest.mark.parametrize("final_state, max_duration", [(None, None), (2, None), (None, 4), (1, 3)])
def test_state_marginals_by_enumeration(final_state, max_duration):
    from tptorch.control.lqt import state_marginals
    from tptorch.models.hsmm import HSMMDynamics

    initial = np.array([0.5, 0.3, 0.2])
    trans = np.array([[0.0, 0.6, 0.4], [0.3, 0.0, 0.7], [0.5, 0.5, 0.0]])
    dmean, dstd = np.array([1.5, 2.2, 1.0]), np.array([1.1, 1.6, 1.3])
    dyn = HSMMDynamics.from_probabilities(initial, trans, dmean, dstd)
    T, K, D = 6, 3, 9  # D: the documented default support ceil(max_k(mean_k + 4 std_k))
    if max_duration is not None:  # durations 1 … max_duration, the pmf renormalised on them
        D = max_duration
    pmf = np.exp(-0.5 * ((np.arange(1, D + 1)[None] - dmean[:, None]) / dstd[:, None]) ** 2)
    pmf /= pmf.sum(1, keepdims=True)
    gamma = np.zeros((T, K))
    for states, durs in _segmentations(T, K, D):
        if final_state is not None and states[-1] != final_state:
            continue
        p, t0, cover = initial[states[0]], 0, []
        for j, (s, d) in enumerate(zip(states, durs)):
            if j:
                p *= trans[states[j - 1], s]
            p *= pmf[s, d - 1]
            cover += [s] * d
        gamma[np.arange(T), cover] += p
    gamma /= gamma.sum(1, keepdims=True)
    got = state_marginals(dyn, T, final_state=final_state, max_duration=max_duration)
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), gamma, rtol=1e-12, atol=1e-14)
    for bad in (True, 2.5, 0, -3):
        with pytest.raises(ValueError, match="horizon"):
            state_marginals(dyn, bad)


# -- control/reference.py: the reference of a learned skill ------------------------------------

@functools.lru_cache(maxsize=None)
def _translate_skill():
    """translate (free destination d), fitted as tests/quick_skills.py does, alone."""
    import yaml

    from tptorch import data
    from tptorch.models.conditions import ConditionRegularization
    from tptorch.skill import Skill, SkillSpec

    cfg = ROOT / "configs" / "skills" / "translate.yaml"
    reg = ConditionRegularization(**yaml.safe_load(cfg.read_text())["model"]["condition_regularization"])
    demos = data.load(ROOT / "assets" / "demos" / "translate.npz")
    skill, _ = Skill.fit(SkillSpec.from_config(cfg), demos, n_components=4, max_iter=30, condition_regularization=reg)
    d = demos[0]
    scene = (d.robot[0], {k: v[0] for k, v in d.objects.items()}, {k: v for k, v in d.free_parameters.items()})
    return skill, scene


def test_reference_is_a_double_integrator_path_at_the_rate_and_uses_the_free_destination():
    """Positions of a double integrator with piecewise-constant accelerations satisfy
    x_{t+1} − x_t = dt (v_t + v_{t+1}) / 2 exactly, with dt = 1 / rate; a different destination d
    (a free parameter) moves the end of the reference with it."""
    from tptorch.control.reference import reference_trajectory

    skill, (robot, objects, free) = _translate_skill()
    rate = 50.0
    ref = reference_trajectory(skill, robot, objects, free, rate_hz=rate)
    x, v = ref.states[:, :3].numpy(), ref.velocities[:, :3].numpy()
    np.testing.assert_allclose(np.diff(x, axis=0), (v[1:] + v[:-1]) / (2 * rate), rtol=0, atol=1e-9)
    assert ref.duration_s == pytest.approx(ref.states.shape[0] / rate)
    # the reference ends near the effect model's end pose for this d; moving d by 10 cm in y
    # moves the end by about as much
    moved = {"d": free["d"].clone()}
    moved["d"][1] += 0.10
    ref2 = reference_trajectory(skill, robot, objects, moved, rate_hz=rate)
    shift = ref2.states[-1, :3] - ref.states[-1, :3]
    assert 0.07 < float(shift[1]) < 0.13 and float(shift[:2].norm()) < 0.14


def test_reference_floor_raises_the_path_and_rederives_the_vertical_velocity():
    from tptorch.control.reference import reference_trajectory

    skill, (robot, objects, free) = _translate_skill()
    rate = 50.0
    ref = reference_trajectory(skill, robot, objects, free, rate_hz=rate)
    level = float(ref.states[:, 2].min()) + 0.6 * float(ref.states[:, 2].max() - ref.states[:, 2].min())
    raised = reference_trajectory(skill, robot, objects, free, rate_hz=rate,
                                  floor=lambda xs: torch.full((xs.shape[0],), level), floor_approach_s=0.0)
    z = raised.states[:, 2].numpy()
    np.testing.assert_allclose(z, np.maximum(ref.states[:, 2].numpy(), level), rtol=0, atol=1e-12)
    np.testing.assert_allclose(raised.velocities[:, 2].numpy(), np.gradient(z, 1.0 / rate), rtol=1e-12, atol=1e-12)
    # the other coordinates are the unfloored reference's
    np.testing.assert_array_equal(raised.states[:, :2].numpy(), ref.states[:, :2].numpy())
    with pytest.raises(ValueError, match="floor: expected"):
        reference_trajectory(skill, robot, objects, free, floor=lambda xs: torch.zeros(3))


def test_frame_unsqueeze_inserts_the_axis_where_asked():
    f = Frame(torch.zeros(2, 3, 3, dtype=torch.float64), torch.tensor([1.0, 0, 0, 0], dtype=torch.float64))
    assert f.unsqueeze(-1).batch_shape == (2, 3, 1)
    assert f.unsqueeze(-2).batch_shape == (2, 1, 3)
    assert f.unsqueeze(-3).batch_shape == (1, 2, 3)
    assert f.unsqueeze(0).batch_shape == (1, 2, 3) and f.unsqueeze(1).batch_shape == (2, 1, 3)


def test_pose_and_robot_manifolds_are_built_from_their_factors():
    from tptorch.manifolds import Euclidean, Product, UnitQuaternion
    from tptorch.manifolds.product import pose_manifold, robot_manifold

    pose, robot = pose_manifold(), robot_manifold()
    assert [type(f) for f in pose.factors] == [Euclidean, UnitQuaternion]
    assert [type(f) for f in robot.factors] == [Euclidean, UnitQuaternion, Euclidean]
    assert [f.dim for f in robot.factors] == [3, 3, 1] and robot.dim == 7 and pose.dim == 6
    assert robot == Product(Euclidean(3), UnitQuaternion(), Euclidean(1))


# -- models/tp_gmm.py: sampling a batch of scenes ----------------------------------------------

def test_tp_gmm_samples_follow_the_affinely_mapped_components_in_every_scene():
    from tptorch.frames import LinearFrame
    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_gmm import TPGMM, TPGMMParameters

    mu = torch.tensor([[[0.0, 0.0]], [[3.0, -1.0]]], dtype=torch.float64)            # (K=2, P=1, 2)
    cov = torch.tensor([[[[0.04, 0.01], [0.01, 0.02]]], [[[0.01, 0.0], [0.0, 0.09]]]], dtype=torch.float64)
    w = torch.tensor([0.3, 0.7], dtype=torch.float64)
    model = TPGMM(Euclidean(2), 2, 1)
    model.set_parameters(TPGMMParameters(w.log(), mu, cov))
    A = torch.tensor([[[2.0, 0.0], [0.0, 1.0]], [[0.0, -1.0], [1.0, 0.0]]], dtype=torch.float64)  # 2 scenes
    b = torch.tensor([[1.0, 1.0], [-2.0, 0.5]], dtype=torch.float64)
    n = 4000
    x, k = model.sample(n, [LinearFrame(A, b)], generator=torch.Generator().manual_seed(3))
    assert x.shape == (n, 2, 2) and k.shape == (n, 2)
    for s in range(2):
        for c in range(2):
            sel = x[k[:, s] == c, s].numpy()
            assert abs(len(sel) / n - float(w[c])) < 0.03
            m_world = A[s].numpy() @ mu[c, 0].numpy() + b[s].numpy()
            S_world = A[s].numpy() @ cov[c, 0].numpy() @ A[s].numpy().T
            se = np.sqrt(np.diag(S_world) / len(sel))
            assert np.all(np.abs(sel.mean(0) - m_world) < 5 * se)
            np.testing.assert_allclose(np.cov(sel.T), S_world, rtol=0.15, atol=0.1 * S_world.max())


# -- models/gmm.py: restarts are seeded; time init uses the demonstrations' lengths ------------

def test_gmm_restarts_are_reproducible_from_the_seed_and_differ_across_seeds():
    from tptorch.models.gmm import GMM

    X = torch.rand(300, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    def fit(seed, global_seed):
        torch.manual_seed(global_seed)  # must not matter: the seed alone decides
        return GMM(4, n_init=3, max_iter=1, random_state=seed).fit(X)
    a, b, c = fit(0, 1), fit(0, 2), fit(5, 1)
    np.testing.assert_array_equal(a.means_.numpy(), b.means_.numpy())
    assert not np.array_equal(a.means_.numpy(), c.means_.numpy())


def test_gmm_time_init_splits_each_demonstration_by_its_length():
    import warnings

    from tptorch.models.gmm import GMM

    # two demonstrations of 30 and 20 steps, each going from a cluster near 0 to one near 10
    d1 = np.r_[np.zeros(15), np.full(15, 10.0)][:, None] + 0.01 * np.arange(30)[:, None] % 0.07
    d2 = np.r_[np.zeros(10), np.full(10, 10.0)][:, None] + 0.01 * np.arange(20)[:, None] % 0.05
    X = torch.tensor(np.concatenate([d1, d2]))
    with warnings.catch_warnings():
        # taken as one demonstration (lengths dropped) it warns, and splits it wrongly
        warnings.filterwarnings("error", message=".*ONE demonstration")
        g = GMM(2, init="time", max_iter=1, tol=1e-12).fit(X, lengths=[30, 20])
    # the two clusters (the time-split start is already exact for them)
    np.testing.assert_allclose(sorted(g.means_[:, 0].tolist()),
                               [np.r_[d1[:15, 0], d2[:10, 0]].mean(), np.r_[d1[15:, 0], d2[10:, 0]].mean()], atol=1e-9)


def test_skill_spec_from_config_defaults_to_every_frame(tmp_path):
    from tptorch.skill import SkillSpec

    p = tmp_path / "s.yaml"
    p.write_text("data:\n  skill: carry\n  objects: [o, b]\n  free_parameters: [d]\n")
    spec = SkillSpec.from_config(p)
    assert (spec.name, spec.objects, spec.free_parameters, spec.frames) == ("carry", ("o", "b"), ("d",), ("o", "b", "d", "r"))
    p.write_text("data:\n  skill: carry\n  objects: [o]\n  frames: [r, o]\n")
    assert SkillSpec.from_config(p).frames == ("r", "o")


def test_gmm_defaults_are_scikit_learns():
    from sklearn.mixture import GaussianMixture

    from tptorch.models.gmm import GMM

    ours, theirs = GMM(), GaussianMixture()
    assert (ours.n_components, ours.n_init, ours.max_iter, ours.tol, ours.reg_covar) == \
        (theirs.n_components, theirs.n_init, theirs.max_iter, theirs.tol, theirs.reg_covar)
    assert ours.init == "kmeans" and theirs.init_params == "kmeans"
    with pytest.raises(ValueError, match="n_init"):
        GMM(2, init="time", n_init=2)
    GMM(2, init="time", n_init=1)


def test_product_stats_count_the_entries_of_iterative_products():
    from tptorch.gaussian import PRODUCT_STATS, Gaussian, product
    from tptorch.manifolds import ROBOT

    g = torch.Generator().manual_seed(2)
    mu = ROBOT.exp(ROBOT.identity((2, 5)), 0.2 * torch.randn(2, 5, 7, generator=g, dtype=torch.float64))
    A = torch.randn(2, 5, 7, 7, generator=g, dtype=torch.float64)
    gs = Gaussian(ROBOT, mu, A @ A.transpose(-1, -2) + 0.5 * torch.eye(7, dtype=torch.float64))
    PRODUCT_STATS.reset()
    zero = {"entries": 0, "fallback": 0, "not_converged": 0, "beyond_cut_locus": 0}
    assert PRODUCT_STATS.as_dict() == zero
    product(gs[0], gs[1])
    assert PRODUCT_STATS.as_dict() == {**zero, "entries": 5}
    product(gs[0, :3], gs[1, :3])
    assert PRODUCT_STATS.as_dict()["entries"] == 8
    PRODUCT_STATS.reset()


def test_vector_from_pose_yaw_is_the_heading_of_the_rotated_x_axis_also_when_tilted():
    from tptorch.planning import vector_from_pose

    poses = _poses(50, 9)
    v = vector_from_pose(torch.tensor(poses)).numpy()
    R = Rotation.from_quat(np.c_[poses[:, 4:7], poses[:, 3]]).as_matrix()
    np.testing.assert_allclose(v[:, 3], np.arctan2(R[:, 1, 0], R[:, 0, 0]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(v[:, :3], poses[:, :3])


# -- models/gmr.py: closed-form GMR of a 2-D mixture at 1-D inputs -----------------------------

def test_gmr_of_a_planar_mixture_matches_the_closed_form():
    from scipy.stats import norm

    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import Euclidean
    from tptorch.models.gmr import GMR, condition

    w = np.array([0.35, 0.65])
    mu = np.array([[0.0, 1.0], [2.0, -1.0]])
    S = np.array([[[0.5, 0.3], [0.3, 0.4]], [[0.8, -0.2], [-0.2, 0.3]]])
    x = np.linspace(-1.0, 3.0, 9)
    h = w[:, None] * norm.pdf(x[None], mu[:, :1], np.sqrt(S[:, 0, :1]))
    h /= h.sum(0)
    m_k = mu[:, 1:] + S[:, 1, :1] / S[:, 0, :1] * (x[None] - mu[:, :1])     # (K, N)
    v_k = (S[:, 1, 1] - S[:, 1, 0] ** 2 / S[:, 0, 0])[:, None]
    mean = (h * m_k).sum(0)
    var = (h * (v_k + m_k ** 2)).sum(0) - mean ** 2
    mix = (torch.tensor(w).log(), Gaussian(Euclidean(2), torch.tensor(mu), torch.tensor(S)))
    gmr = GMR(mix, [0])
    assert gmr.manifold is mix[1].manifold and gmr.input_dims == [0]
    for res in (gmr.predict(torch.tensor(x)), gmr.predict(torch.tensor(x)[:, None]),
                condition(*mix, torch.tensor(x), [0])):
        np.testing.assert_allclose(res.mean[:, 0].numpy(), mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(res.cov[:, 0, 0].numpy(), var, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(res.responsibilities.numpy(), h.T, rtol=1e-12, atol=1e-14)


def test_reproduce_defaults_to_the_summed_mean_durations_and_ends_at_the_last_component():
    from tptorch.control.lqt import reproduce
    from tptorch.frames import LinearFrame
    from tptorch.manifolds import Euclidean
    from tptorch.models.hsmm import HSMMDynamics
    from tptorch.models.tp_gmm import TPGMMParameters
    from tptorch.models.tp_hsmm import TPHSMM

    model = TPHSMM(Euclidean(2), 2, 1)
    mu = torch.tensor([[[0.0, 0.0]], [[1.0, 0.5]]], dtype=torch.float64)
    cov = (1e-4 * torch.eye(2, dtype=torch.float64)).expand(2, 1, 2, 2).clone()
    model.gmm.set_parameters(TPGMMParameters(torch.tensor([0.5, 0.5], dtype=torch.float64).log(), mu, cov))
    model.dynamics = HSMMDynamics.from_probabilities(np.array([1.0, 0.0]), np.array([[0.0, 1.0], [1.0, 0.0]]),
                                                     np.array([3.4, 5.2]), np.array([1.0, 1.0]))
    A = torch.tensor([[0.0, -2.0], [2.0, 0.0]], dtype=torch.float64)
    b = torch.tensor([0.3, -0.1], dtype=torch.float64)
    out = reproduce(model, [LinearFrame(A, b)], torch.tensor([0.3, -0.1], dtype=torch.float64))
    assert out.states.shape == (9, 2) and out.state_sequence.shape == (9,)  # round(3.4 + 5.2)
    assert out.state_sequence[0] == 0 and out.state_sequence[-1] == 1
    end = (A @ mu[1, 0] + b).numpy()                                          # (-0.7, 1.9)
    assert np.linalg.norm(out.states[-1].numpy() - end) < 0.05
    assert reproduce(model, [LinearFrame(A, b)], torch.tensor([0.3, -0.1], dtype=torch.float64), horizon=12).states.shape == (12, 2)


def test_lqt_of_one_step_has_no_controls_of_the_input_width():
    from tptorch.control.lqt import double_integrator, lqt

    A, B = double_integrator(3, 0.1)
    z0 = torch.arange(6, dtype=torch.float64)
    z, u = lqt(A, B, torch.eye(6, dtype=torch.float64)[None], torch.zeros(1, 6, dtype=torch.float64),
               torch.eye(3, dtype=torch.float64), z0)
    assert z.shape == (1, 6) and u.shape == (0, 3)
    torch.testing.assert_close(z[0], z0, rtol=0, atol=0)


def test_linear_frame_indexing_keeps_the_offsets():
    from tptorch.frames import LinearFrame

    A = torch.eye(2, dtype=torch.float64).expand(3, 2, 2) * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)[:, None, None]
    b = torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]], dtype=torch.float64)
    f = LinearFrame(A, b)[2]
    np.testing.assert_array_equal(f.A.numpy(), 3 * np.eye(2))
    np.testing.assert_array_equal(f.b.numpy(), [2.0, 2.0])
    np.testing.assert_array_equal(f.apply(torch.tensor([1.0, -1.0], dtype=torch.float64)).numpy(), [5.0, -1.0])


def test_tp_hsmm_kmeans_fit_is_reproducible_from_its_generator_alone():
    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_hsmm import TPHSMM

    # uniform data: k-means ends in a different local optimum for a different start
    rng = np.random.default_rng(4)
    seqs = [torch.tensor(rng.uniform(size=(20, 1, 2))) for _ in range(3)]
    def fit(global_seed):
        torch.manual_seed(global_seed)
        m = TPHSMM(Euclidean(2), 5, 1)
        return m.fit(seqs, init="kmeans", max_iter=1, generator=torch.Generator().manual_seed(0))
    a, b = fit(1), fit(2)
    np.testing.assert_array_equal(a.gmm.means.detach().numpy(), b.gmm.means.detach().numpy())
    torch.manual_seed(1)
    c = TPHSMM(Euclidean(2), 5, 1).fit(seqs, init="kmeans", max_iter=1, generator=torch.Generator().manual_seed(7))
    assert not np.array_equal(a.gmm.means.detach().numpy(), c.gmm.means.detach().numpy())


def test_chain_dynamics_are_the_segment_durations_mean_and_population_std():
    """Three demonstrations of three well separated levels held for known durations: the chain
    topology's durations are their mean and (maximum-likelihood, ddof = 0) standard deviation."""
    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_gmm import TPGMMParameters
    from tptorch.models.tp_hsmm import TPHSMM

    lengths = np.array([[5, 10, 15], [8, 6, 12], [12, 9, 20]])
    rng = np.random.default_rng(0)
    seqs = [torch.tensor(np.concatenate([np.full(n, 10.0 * k) for k, n in enumerate(row)])[:, None, None]
                         + 0.01 * rng.normal(size=(row.sum(), 1, 1))) for row in lengths]
    model = TPHSMM(Euclidean(1), 3, 1)
    model.gmm.set_parameters(TPGMMParameters(torch.full((3,), 1 / 3, dtype=torch.float64).log(),
                                             torch.tensor([[[0.0]], [[10.0]], [[20.0]]], dtype=torch.float64),
                                             torch.full((3, 1, 1, 1), 0.01, dtype=torch.float64)))
    dyn = model.fit_dynamics(seqs, topology="chain")
    np.testing.assert_allclose(dyn.duration_mean.numpy(), lengths.mean(0), rtol=1e-12)
    np.testing.assert_allclose(dyn.duration_std.numpy(), lengths.std(0, ddof=0), rtol=1e-12)


def test_linear_frame_without_offset_is_linear():
    from tptorch.frames import LinearFrame

    A = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=torch.float64)
    f = LinearFrame(A)
    assert f.b.shape == (2,) and f.batch_shape == ()
    np.testing.assert_array_equal(f.apply(torch.tensor([2.0, 1.0], dtype=torch.float64)).numpy(), [-1.0, 2.0])
    g = LinearFrame(A.expand(3, 2, 2))
    assert g.b.shape == (3, 2) and not g.b.any()


def test_covariance_symmetry_is_checked_relative_to_its_scale():
    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import Euclidean

    mean = torch.zeros(2, dtype=torch.float64)
    big = torch.tensor([[1e6, 1.0], [1.0 + 1e-4, 2e6]], dtype=torch.float64)     # asymmetric by 1e-10 relative
    Gaussian(Euclidean(2), mean, big)
    small = torch.tensor([[1e-6, 0.0], [1e-13, 2e-6]], dtype=torch.float64)     # by 1e-7 relative
    with pytest.raises(ValueError, match="symmetric"):
        Gaussian(Euclidean(2), mean, small)


# -- planning/decision.py: the JSON of a candidate (plan.py's output) -------------------------

def test_candidate_json_reports_each_skill_the_predicted_states_and_the_free_parameters():
    """Toy skills with closed-form confidences (tests/test_planning.py): the inserted candidate
    place → pick, its free destination d, every skill's confidence at the predicted states."""
    from test_planning import Pick, Place, _scene

    from tptorch.planning import plan_task, pose_from_vector
    from tptorch.planning.task import Task

    pick, place = Pick([0.45, 0.25], 0.01, c0=5.0), Place([0.45, 0.25], 0.0, sigma=0.3, c0=5.0)
    task = Task(name="t", sequence=("pick",), transitions=(("place",),))
    robot, _ = _scene(1, torch.Generator().manual_seed(0))
    o = pose_from_vector(torch.tensor([[0.2, -0.3, 0.01, 0.0]]))
    d = plan_task(task, {"pick": pick, "place": place}, robot, {"o": o}, method="gradient", steps=60)
    cand = next(c for c in d.candidates if c.sequence == ("place", "pick"))
    js = cand.to_json(0)
    assert js["sequence"] == ["place", "pick"] and js["kind"] == "inserted" and js["insert_at"] == 0
    v = cand.free_vectors[0, 0]
    dest = pose_from_vector(v)
    fp = js["free_parameters"]
    assert list(fp) == [cand.slots[0].key]
    (entry,) = fp.values()
    np.testing.assert_allclose(entry["position"], v[:3].numpy(), atol=1e-4)
    assert entry["yaw"] == pytest.approx(float(v[3]), abs=1e-4) and len(entry["position"]) == 3
    np.testing.assert_allclose(entry["pose"], dest.numpy(), atol=1e-5)
    # per skill: place at d (closed form), then pick with o moved to d
    c_place = float(place.confidence(robot, {"o": o}, {"d": dest[None]}))
    c_pick = float(pick.confidence(robot, {"o": dest[None]}, {}))
    assert [s["skill"] for s in js["per_skill"]] == ["place", "pick"]
    assert js["per_skill"][0]["confidence"] == pytest.approx(c_place, abs=1e-9)
    assert js["per_skill"][1]["confidence"] == pytest.approx(c_pick, abs=1e-9)
    assert js["per_skill"][1]["trajectory_term"] == pytest.approx(c_pick, abs=1e-9)
    assert js["confidence"] == pytest.approx(float(cand.confidence[0]))
    # predicted states: the start, after place (o at d), after pick (unchanged)
    assert len(js["predicted_states"]) == 3
    np.testing.assert_allclose(js["predicted_states"][0]["objects"]["o"], o[0].numpy(), atol=1e-4)
    np.testing.assert_allclose(js["predicted_states"][1]["objects"]["o"], dest.numpy(), atol=1e-4)
    np.testing.assert_allclose(js["predicted_states"][2]["robot"], robot[0].numpy(), atol=1e-4)
    assert d.candidates[0].to_json(0)["free_parameters"] == {}


def test_load_task_names_the_task_file_in_its_errors(tmp_path):
    from tptorch.planning.task import load_task

    with pytest.raises(FileNotFoundError, match=r"^task file .*missing\.yaml does not exist"):
        load_task(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="is a directory; expected a YAML task file$"):
        load_task(tmp_path)  # a directory


# -- results must not depend on torch's default dtype (the tests run with float64; users' is float32)

@pytest.fixture
def float32_default():
    torch.set_default_dtype(torch.float32)
    try:
        yield
    finally:
        torch.set_default_dtype(torch.float64)


def _dtype_sensitive_results():
    from tptorch.control.lqt import state_marginals, track_gaussians
    from tptorch.manifolds import Euclidean
    from tptorch.models.gmm import GMM
    from tptorch.models.hsmm import HSMMDynamics

    dyn = HSMMDynamics.from_probabilities(np.array([0.5, 0.3, 0.2]), np.array([[0.0, 0.6, 0.4], [0.3, 0.0, 0.7], [0.5, 0.5, 0.0]]),
                                          np.array([1.5, 2.2, 1.0]), np.array([1.1, 1.6, 1.3]))
    gamma = state_marginals(dyn, 6, final_state=2)
    means = torch.tensor([[0.0, 0.0], [1.0, 0.5], [2.0, -0.3]], dtype=torch.float64)
    prec = torch.tensor([1e4, 3e3, 1e4], dtype=torch.float64)[:, None, None] * torch.eye(2, dtype=torch.float64)
    track = track_gaussians(Euclidean(2), means, prec, torch.tensor([0, 0, 1, 1, 1, 2, 2]),
                            torch.zeros(2, dtype=torch.float64), dt=0.1, control_cost=1e-3)
    X = torch.rand(200, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 1.000001
    g = GMM(3, max_iter=3, random_state=0).fit(X)
    # inputs as Python lists (their dtype is the default one unless the code asks for float64)
    from tptorch.control.lqt import track_state_gaussians

    seq = [0, 0, 1, 1, 1, 2, 2]
    means4 = [[0.0, 0.0, 0.1, 0.0], [1.0, 0.5, 0.0, 0.1], [2.0, -0.3, 0.0, 0.0]]
    prec4 = (torch.tensor([1e4, 3e3, 1e4], dtype=torch.float64)[:, None, None] * torch.eye(4, dtype=torch.float64)).tolist()
    st = track_state_gaussians(means4, prec4, seq, [0.1, 0.0], dt=0.1, control_cost=0.3, v0=[0.1, -0.2])
    stw = track_state_gaussians(means4, prec4, seq, [0.1, 0.0], dt=0.1, control_cost=0.3,
                                weights=[[0.7, 0.2, 0.1]] * 7)
    track2 = track_gaussians(Euclidean(2), means, prec.tolist(), torch.tensor(seq), torch.zeros(2, dtype=torch.float64),
                             dt=0.1, control_cost=1e-3)
    return gamma, track.states, g.means_, st.states, st.velocities, stw.states, track2.states


def test_results_do_not_depend_on_the_default_dtype(float32_default):
    in32 = _dtype_sensitive_results()
    torch.set_default_dtype(torch.float64)
    in64 = _dtype_sensitive_results()
    for a, b in zip(in32, in64):
        assert a.dtype == b.dtype == torch.float64
        torch.testing.assert_close(a, b, rtol=1e-14, atol=1e-14)


def test_manifold_names_round_trip():
    from tptorch.manifolds import POSE, ROBOT, Euclidean, UnitQuaternion
    from tptorch.models.tp_gmm import manifold_from_name, manifold_name

    for m, name in ((ROBOT, "robot"), (POSE, "pose"), (Euclidean(5), "euclidean(5)"), (UnitQuaternion(), "quaternion")):
        assert manifold_name(m) == name
        assert repr(manifold_from_name(name)) == repr(m)


def test_load_library_reads_the_saved_skills(tmp_path):
    from tptorch.skill import load_library

    skill, (robot, objects, free) = _translate_skill()
    skill.save(tmp_path / "translate.skill")
    lib = load_library(tmp_path)
    assert list(lib) == ["translate"]
    r, o, f = robot[None], {k: v[None] for k, v in objects.items()}, {k: v[None] for k, v in free.items()}
    torch.testing.assert_close(lib["translate"].confidence(r, o, f), skill.confidence(r, o, f), rtol=0, atol=0)


# -- planning/batch.py: the shared search's starts, through plan_scenes' calls of plan_task -----


def _box_scenes(config, n, seed):
    from tptorch.experiments.scenes import box_pose

    g = torch.Generator().manual_seed(seed)
    return box_pose(config, 0.35 + 0.25 * torch.rand(n, generator=g), -0.15 + 0.3 * torch.rand(n, generator=g),
                    torch.rand(n, generator=g) - 0.5)


def _plan_scenes_calls(task, library, robot, objects, stop_after=None, **kw):
    """plan_scenes' output and every plan_task call it made: (robot, kwargs, decision); with
    stop_after=k, plan_scenes is stopped at its (k+1)-th call (output None)."""
    from unittest import mock

    import tptorch.planning as planning
    from tptorch.planning.batch import plan_scenes

    real, calls = planning.plan_task, []

    class Stop(Exception):
        pass

    def spy(task, skills, robot, objects, **options):
        if stop_after is not None and len(calls) == stop_after:
            raise Stop
        d = real(task, skills, robot, objects, **options)
        calls.append((robot.clone(), options, d))
        return d

    with mock.patch.object(planning, "plan_task", spy):
        try:
            out = list(plan_scenes(task, library, robot, objects, progress=False, **kw))
        except Stop:
            out = None
    return out, calls


def _greedy_distinct(vectors, position_tol, yaw_tol):
    """numpy: keep a (S, 4) vector unless some kept one is within both tolerances on every slot
    (headings compared modulo a turn)."""
    kept = []
    for v in vectors:
        close = [all(np.linalg.norm(v[s, :3] - k[s, :3]) < position_tol
                     and abs((v[s, 3] - k[s, 3] + np.pi) % (2 * np.pi) - np.pi) < yaw_tol for s in range(len(v)))
                 for k in kept]
        if not any(close):
            kept.append(v)
    return np.stack(kept)


def test_shared_plan_scenes_start_every_chunk_from_the_distinct_coarse_optima(library, config):
    """6 scenes that are 2 scenes repeated 3 times (duplicates by construction, so the coarse
    search finds each optimum several times). With share=True, plan_scenes makes one full
    search on the scenes (all of them: fewer than SHARE_COARSE_SCENES), then one plan_task per
    chunk whose `candidates` are that search's optima over every candidate sequence, greedily
    de-duplicated at SHARE_TOLERANCE (recomputed here in numpy), in order, at most
    SHARE_MAX_CANDIDATES; with the refinement (REFINE) and the bound. Without sharing (share=False,
    and the default for so few scenes) every call is a plain per-chunk plan_task."""
    from tptorch.experiments.scenes import planning_scene, resting_projection
    from tptorch.planning import load_task
    from tptorch.planning import batch

    task = load_task("configs/tasks/task2.yaml")
    poses = _box_scenes(config, 2, seed=6).repeat(3, 1)
    robot, objects = planning_scene(config, poses)
    project = resting_projection(config)
    out, calls = _plan_scenes_calls(task, library, robot, objects, chunk=3, share=True, seed=2,
                                    project=project, search=False)
    assert len(out) == 6 and len(calls) == 3
    coarse_robot, coarse_options, coarse = calls[0]
    assert "candidates" not in coarse_options and torch.equal(coarse_robot, robot)
    found = np.concatenate([c.free_vectors.numpy() for c in coarse.candidates if c.free_vectors is not None])
    assert found.shape == (6, 1, 4)  # task 2 without the insertion search: one sequence with one free slot
    expected = _greedy_distinct(found, *batch.SHARE_TOLERANCE)[: batch.SHARE_MAX_CANDIDATES]
    assert 1 <= len(expected) < len(found)  # duplicates were merged
    for k, (r, options, _) in enumerate(calls[1:]):
        assert torch.equal(r, robot[3 * k : 3 * k + 3])
        np.testing.assert_array_equal(options["candidates"].numpy(), expected)
        assert options["bound_tolerance"] == batch.BOUND_TOLERANCE
        assert {key: options[key] for key in batch.REFINE} == batch.REFINE
    for share in (False, None):  # None: sharing only from SHARE_MIN_SCENES scenes on
        _, plain = _plan_scenes_calls(task, library, robot[:4], {k: v[:4] for k, v in objects.items()},
                                      chunk=2, share=share, seed=2, project=project, search=False)
        assert len(plain) == 2 and all("candidates" not in o and "bound_tolerance" not in o for _, o, _ in plain)


def test_shared_plan_scenes_coarse_search_spreads_over_many_scenes(library, config):
    """With more scenes than SHARE_COARSE_SCENES the full search runs on SHARE_COARSE_SCENES of
    them, evenly spread from the first to the last scene (rows round(i (N - 1) / (n - 1)))."""
    from tptorch.experiments.scenes import planning_scene, resting_projection
    from tptorch.planning import load_task
    from tptorch.planning import batch

    task = load_task("configs/tasks/task1.yaml")
    N, n = 41, batch.SHARE_COARSE_SCENES
    poses = _box_scenes(config, N, seed=3)
    robot, objects = planning_scene(config, poses)
    from unittest import mock

    import tptorch.planning as planning

    def first_call(method=None):
        seen = []

        def stop(task, skills, robot, objects, **options):
            seen.append((robot.clone(), options))
            raise KeyboardInterrupt  # (not an Exception: nothing on the way may catch it)

        kw = {} if method is None else {"method": method}
        with mock.patch.object(planning, "plan_task", stop), pytest.raises(KeyboardInterrupt):
            list(batch.plan_scenes(task, library, robot, objects, chunk=64, share=True, seed=1, progress=False, **kw))
        assert len(seen) == 1 and "candidates" not in seen[0][1]
        return seen[0][0]

    rows = [int(np.floor(i * (N - 1) / (n - 1) + 0.5)) for i in range(n)]
    assert len(set(rows)) == n and rows[0] == 0 and rows[-1] == N - 1
    torch.testing.assert_close(first_call(), robot[rows], rtol=0, atol=0)
    # the shared search is for method="search" only: another method plans the chunk directly
    torch.testing.assert_close(first_call("gradient"), robot, rtol=0, atol=0)


def test_batch_planning_rejects_malformed_scenes_with_the_shape_named(library, config):
    from tptorch.planning import load_task
    from tptorch.planning.batch import fixed_confidences, plan_scenes

    task = load_task("configs/tasks/task1.yaml")
    robot = torch.zeros(3, 8)
    for bad_robot, got in (([[0.0] * 8], "got list"), (torch.zeros(3, 7), r"got \(3, 7\)"),
                           (torch.zeros(0, 8), r"got \(0, 8\)"), (torch.zeros(8), r"got \(8,\)")):
        with pytest.raises(ValueError, match=rf"robot: expected a tensor of shape \(N, 8\) with N >= 1, {got}"):
            list(plan_scenes(task, library, bad_robot, {}, progress=False))
    for bad, got in ((np.zeros((3, 7)), "got ndarray"), (torch.zeros(2, 7), r"got \(2, 7\)"),
                     (torch.zeros(3, 6), r"got \(3, 6\)")):
        with pytest.raises(ValueError, match=rf"objects\['o'\]: expected a tensor of shape \(3, 7\) .*{got}"):
            fixed_confidences(task, library, robot, {"o": bad})


def test_fixed_confidences_per_scene_equal_the_batch(library, config):
    """Each scene's row of fixed_confidences is evaluate_sequence on that scene alone at the
    rough estimate (a batch of one), whatever the chunk."""
    from tptorch.experiments.scenes import planning_scene
    from tptorch.planning import load_task
    from tptorch.planning.batch import fixed_confidences
    from tptorch.planning.decision import _slots, rough_estimate
    from tptorch.planning.free_parameters import pose_from_vector
    from tptorch.planning.sequence import evaluate_sequence

    task = load_task("configs/tasks/task2.yaml")
    robot, objects = planning_scene(config, _box_scenes(config, 3, seed=9))
    seqs, c = fixed_confidences(task, library, robot, objects, chunk=2)
    seqs1, c1 = fixed_confidences(task, library, robot, objects)
    assert seqs == seqs1 and seqs[0] == tuple(task.sequence) and seqs[1:] == [tuple(a) for a in task.alternatives]
    torch.testing.assert_close(c, c1, rtol=1e-12, atol=1e-12)
    for i in range(3):
        r, o = robot[i : i + 1], {k: v[i : i + 1] for k, v in objects.items()}
        for k, seq in enumerate(seqs):
            sks = [library[n] for n in seq]
            slots, free = _slots(sks), None
            if slots:
                init, _ = rough_estimate(sks, slots, r, o)
                free = [{} for _ in sks]
                for s, slot in enumerate(slots):
                    free[slot.step][slot.name] = pose_from_vector(init)[:, s]
            expected = evaluate_sequence(sks, r, o, free).confidence
            torch.testing.assert_close(c[i, k : k + 1], expected, rtol=1e-9, atol=1e-9)


# -- models/hsmm.py: sampled segments last their duration ---------------------------------------


def test_sampled_state_sequences_have_segments_of_the_duration():
    """With (nearly) deterministic durations, a cycle 0 → 1 → 0 with durations 2 and 3 is sampled
    as 0 0 1 1 1 0 0 1 1 1 …; a left-to-right chain stays in its terminal state."""
    from tptorch.models.hsmm import HSMMDynamics, sample_states

    g = torch.Generator().manual_seed(0)
    cyc = HSMMDynamics.from_probabilities(torch.tensor([1.0, 0.0]), torch.tensor([[0.0, 1.0], [1.0, 0.0]]),
                                          torch.tensor([2.0, 3.0]), torch.tensor([1e-3, 1e-3]), min_duration_std=1e-3)
    expected = torch.tensor([0, 0, 1, 1, 1] * 3)
    assert torch.equal(sample_states(cyc, 15, g), expected)
    assert torch.equal(sample_states(cyc, 15, g, num_sequences=4), expected.expand(4, 15))
    chain = HSMMDynamics.left_to_right(3, torch.tensor([1.0, 4.0, 2.0]), 1e-3, min_duration_std=1e-3)
    assert sample_states(chain, 9, g).tolist() == [0, 1, 1, 1, 1, 2, 2, 2, 2]


def test_gmm_rejects_bad_tol_and_reg_covar_by_name():
    from tptorch.models.gmm import GMM

    for bad in (True, -1e-3, "1e-3"):
        with pytest.raises(ValueError, match="tol"):
            GMM(2, tol=bad)
    for bad in (-1e-6, "0.1", None):
        with pytest.raises(ValueError, match="reg_covar"):
            GMM(2, reg_covar=bad)


def test_lqt_rejects_state_sequences_outside_the_states_and_names_x0():
    from tptorch.control.lqt import track_gaussians, track_state_gaussians
    from tptorch.manifolds import Euclidean

    K, d = 3, 2
    means, prec = torch.zeros(K, 2 * d, dtype=torch.float64), torch.eye(2 * d, dtype=torch.float64).expand(K, -1, -1)
    x0 = torch.zeros(d, dtype=torch.float64)
    for seq in ([0, -1, 1], [0, 3, 1], [K, 0]):
        with pytest.raises(ValueError, match="state_sequence"):
            track_state_gaussians(means, prec, torch.tensor(seq), x0)
        with pytest.raises(ValueError, match="state_sequence"):
            track_gaussians(Euclidean(d), means[:, :d], prec[:, :d, :d], torch.tensor(seq), x0)
    track_state_gaussians(means, prec, torch.tensor([0, K - 1]), x0)  # the last state is allowed
    from tptorch.manifolds import UnitQuaternion

    q = torch.tensor([[1.0, 0, 0, 0]] * K, dtype=torch.float64)
    with pytest.raises(ValueError, match="x0"):
        track_gaussians(UnitQuaternion(), q, torch.eye(3, dtype=torch.float64).expand(K, -1, -1),
                        torch.tensor([0, 1, 2]), torch.tensor([2.0, 0, 0, 0], dtype=torch.float64))


def test_linear_frame_identity_defaults_to_three_dimensions():
    from tptorch.frames import LinearFrame

    f = LinearFrame.identity()
    assert f.A.shape == (3, 3) and f.b.shape == (3,)
    torch.testing.assert_close(f.A, torch.eye(3, dtype=torch.float64), rtol=0, atol=0)


def test_product_layout_of_a_product_built_at_test_time():
    # Products built here, not at import (the library's ROBOT and POSE are built once at import):
    # ambient and tangent slices, and the compiled kernels' layout, written out by hand.
    from tptorch.manifolds import Euclidean, Product, UnitQuaternion

    M = Product(Euclidean(2), UnitQuaternion(), Euclidean(3))
    assert (M.ambient_dim, M.dim) == (9, 8)
    assert M.ambient_slices == [slice(0, 2), slice(2, 6), slice(6, 9)]
    assert M.tangent_slices == [slice(0, 2), slice(2, 5), slice(5, 8)]
    qa, qt, flat_a, flat_t, D = M.kernel_layout
    assert (qa, qt, D) == (2, 2, 8)
    assert flat_a.tolist() == [0, 1, 6, 7, 8] and flat_t.tolist() == [0, 1, 5, 6, 7]
    assert flat_a.dtype == np.int64 and flat_t.dtype == np.int64
    q_first = Product(UnitQuaternion(), Euclidean(1))
    assert q_first.kernel_layout[:2] == (0, 0) and q_first.kernel_layout[2].tolist() == [4]
    assert q_first.kernel_layout[3].tolist() == [3] and q_first.kernel_layout[4] == 4
    assert Product(Euclidean(2), Euclidean(1)).kernel_layout is None  # no S^3
    assert Product(UnitQuaternion(), UnitQuaternion()).kernel_layout is None  # two S^3
    # the compiled log with that layout equals the factor-by-factor log
    g = torch.Generator().manual_seed(3)
    x = M.exp(M.identity((5,)), 0.3 * torch.randn(5, 8, generator=g, dtype=torch.float64))
    y = M.exp(x, 0.3 * torch.randn(5, 8, generator=g, dtype=torch.float64))
    expected = torch.cat([y[:, :2] - x[:, :2], UnitQuaternion().log(x[:, 2:6], y[:, 2:6]), y[:, 6:] - x[:, 6:]], -1)
    from tptorch import _kernels

    assert _kernels.AVAILABLE  # numba is a required dependency
    torch.testing.assert_close(_kernels.log(M.kernel_layout, x, y), expected, rtol=0, atol=1e-12)


def test_demonstrated_initial_pose_statistics_of_tilted_boxes():
    # The initial (x, y, z) std and the yaw spread (RMS of each yaw's wrapped difference from the
    # circular mean) of a skill's target, recomputed with numpy and scipy's ZYX Euler yaw from
    # demonstrations whose boxes start tilted (roll and pitch 0.2-0.4 rad: x·y ≠ 0 in the quaternion).
    import dataclasses

    from test_skill import SPEC, make_grasp_demos
    from tptorch.skill import Skill

    demos = make_grasp_demos(6, torch.Generator().manual_seed(4))
    skill, _ = Skill.fit(SPEC, demos, candidates=(4,))
    rng = np.random.default_rng(7)
    tilted = []
    for d in demos:
        o = d.objects["o"].clone()
        r0 = Rotation.from_quat(o[0, [4, 5, 6, 3]].numpy())
        tilt = Rotation.from_euler("XY", rng.uniform(0.2, 0.4, 2) * rng.choice([-1, 1], 2))
        q = (r0 * tilt).as_quat()  # x, y, z, w
        o[0, 3:7] = torch.as_tensor(q[[3, 0, 1, 2]], dtype=o.dtype)
        tilted.append(dataclasses.replace(d, objects={**d.objects, "o": o}))
    s = Skill.from_trajectory(SPEC, tilted, skill.trajectory)
    _, std = s.demonstrated_initial_pose("o")
    starts = torch.stack([d.objects["o"][0] for d in tilted]).numpy()
    yaw = Rotation.from_quat(starts[:, [4, 5, 6, 3]]).as_euler("ZYX")[:, 0]
    mean = np.arctan2(np.sin(yaw).mean(), np.cos(yaw).mean())
    dyaw = (yaw - mean + np.pi) % (2 * np.pi) - np.pi
    expected = np.concatenate([starts[:, :3].std(0), [np.sqrt((dyaw**2).mean())]])
    np.testing.assert_allclose(std.numpy(), expected, rtol=1e-9, atol=1e-12)


def test_decision_rule_boundaries_and_its_own_alpha():
    from tptorch.planning.decision import DecisionRule

    floor = DecisionRule(c_min=-10.0, alpha=10.0)
    # a below c_min, a' better by exactly alpha: "more than alpha" is not met; a little more is
    got = floor.prefer_alternative(torch.tensor([-20.0, -19.0, -20.0]), torch.tensor([-30.0, -30.0, -5.0]))
    assert got.tolist() == [False, True, False]  # the last: RI = (-20 + 5) / 10 < 1, a above c_min
    # the rule's own alpha (not the function's default 10): RI = (5 - 0) / 4 > 1
    small = DecisionRule(c_min=-10.0, alpha=4.0, mode="paper")
    assert small.prefer_alternative(torch.tensor([5.0]), torch.tensor([0.0])).tolist() == [True]
    assert float(small.relative_improvement(torch.tensor(5.0), torch.tensor(0.0))) == 1.25
    assert DecisionRule(alpha=0.5).alpha == 0.5  # any positive alpha is allowed
    with pytest.raises(ValueError, match="alpha"):
        DecisionRule(alpha=0.0)


def test_gmm_from_parameters_checks_the_weights_and_reads_like_sklearn():
    from scipy.stats import multivariate_normal

    from tptorch.models.gmm import GMM

    means = np.array([[0.0, 0.0], [1.0, 2.0]])
    covs = np.array([[[1.0, 0.3], [0.3, 0.5]], [[0.4, 0.0], [0.0, 0.2]]])
    for bad in ([1.2, -0.2], [0.5, 0.4], [0.6, 0.6]):  # a negative weight; sums 0.9 and 1.2
        with pytest.raises(ValueError, match="weights"):
            GMM.from_parameters(bad, means, covs)
    g = GMM.from_parameters([0.3, 0.7], means, covs)
    assert g.converged_ is True and g.n_iter_ == 0 and math.isnan(g.lower_bound_)
    x = np.array([[0.2, -0.1], [1.1, 1.8], [3.0, 0.0]])
    dens = 0.3 * multivariate_normal(means[0], covs[0]).pdf(x) + 0.7 * multivariate_normal(means[1], covs[1]).pdf(x)
    np.testing.assert_allclose(g.score_samples(torch.as_tensor(x)).numpy(), np.log(dens), rtol=1e-12)


# --- control.lqt (mutation survivors of the fifth session) --------------------------------------


def _tracking_problem(K=3, seed=0):
    from tptorch.manifolds import ROBOT

    g = torch.Generator().manual_seed(seed)
    means = ROBOT.exp(ROBOT.identity((K,)), 0.2 * torch.randn(K, 7, generator=g))
    A = torch.randn(K, 7, 7, generator=g)
    prec = A @ A.transpose(-1, -2) + torch.eye(7)
    seq = torch.arange(K).repeat_interleave(4)
    return ROBOT, means, prec, seq


def test_state_marginals_of_a_one_step_horizon_in_closed_form():
    """horizon 1: γ_0(i) ∝ π_i p_i(1) (every sequence is one segment of length 1)."""
    from tptorch.control.lqt import state_marginals
    from tptorch.models.hsmm import HSMMDynamics

    dyn = HSMMDynamics.from_probabilities(np.array([0.3, 0.7]), np.array([[0.0, 1.0], [1.0, 0.0]]),
                                          np.array([1.5, 2.5]), np.array([1.0, 1.0]))
    p1 = dyn.log_duration_probabilities()[:, 0].exp()
    want = torch.tensor([0.3, 0.7]) * p1
    torch.testing.assert_close(state_marginals(dyn, 1), (want / want.sum())[None], rtol=0, atol=1e-15)
    torch.testing.assert_close(state_marginals(dyn, 1, final_state=1), torch.tensor([[0.0, 1.0]]), rtol=0, atol=0)


def test_tracking_checks_its_arguments_and_returns_its_sequence():
    from tptorch.control.lqt import track_gaussians, track_state_gaussians

    M, means, prec, seq = _tracking_problem()
    out = track_gaussians(M, means, prec, seq, means[0], dt=0.1)
    assert torch.equal(out.state_sequence, seq)
    for bad in (seq.reshape(2, 6), seq[:1]):  # not 1-D (with 12 entries), too short
        with pytest.raises(ValueError, match="state_sequence"):
            track_gaussians(M, means, prec, bad, means[0], dt=0.1)
    with pytest.raises(ValueError, match="control_cost"):
        track_gaussians(M, means, prec, seq, means[0], dt=0.1, control_cost=0.0)
    sm = torch.randn(3, 4, generator=torch.Generator().manual_seed(1))
    sp = torch.eye(4).expand(3, 4, 4) * 2.0
    st = track_state_gaussians(sm, sp, seq, sm[0, :2], dt=0.1)
    assert torch.equal(st.state_sequence, seq)
    with pytest.raises(ValueError, match="state_sequence"):
        track_state_gaussians(sm, sp, seq.reshape(2, 6), sm[0, :2], dt=0.1)
    with pytest.raises(ValueError, match="dt"):
        track_state_gaussians(sm, sp, seq, sm[0, :2], dt=0.0)
    w = torch.full((12, 3), 1 / 3)
    w[0] = torch.tensor([1.5, -0.5, 0.0])  # rows sum to 1, one weight negative
    with pytest.raises(ValueError, match="weights"):
        track_state_gaussians(sm, sp, seq, sm[0, :2], dt=0.1, weights=w)
    # only the symmetric part of a precision counts: an asymmetric one gives the same tracking
    skew = torch.zeros(4, 4)
    skew[0, 1], skew[1, 0] = 0.3, -0.3
    a = track_state_gaussians(sm, sp + skew, seq, sm[0, :2], dt=0.1)
    torch.testing.assert_close(a.states, st.states, rtol=0, atol=1e-12)


def test_reproduce_defaults_and_start_velocity():
    """reproduce's default dt is 1 (model time steps) and its default horizon the sum of the mean
    durations (each at least 1 step); v0 is the start velocity of the (position, velocity) model."""
    from tptorch.control.lqt import reproduce
    from tptorch.frames import LinearFrame
    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_hsmm import TPHSMM

    demos = []
    for m in range(4):
        t = torch.linspace(0, 1, 12)[:, None]
        pv = torch.cat([t * torch.tensor([0.3, 0.1 * m]), torch.tensor([0.3, 0.1 * m]).expand(12, 2)], -1)
        demos.append(pv[:, None, :] + 1e-3 * torch.randn(12, 1, 4, generator=torch.Generator().manual_seed(m)))
    model = TPHSMM(Euclidean(4), 4, 1).fit(demos, generator=torch.Generator().manual_seed(0))
    frames = [LinearFrame.identity(4)]
    x0 = torch.zeros(2)
    a = reproduce(model, frames, x0, velocity=True)
    torch.testing.assert_close(a[0], reproduce(model, frames, x0, velocity=True, dt=1.0)[0], rtol=0, atol=0)
    want = max(int(round(float(model.dynamics.duration_mean.clamp_min(1.0).sum()))), 4)
    assert a[0].shape[0] == want
    v0 = torch.tensor([0.05, -0.02])
    b = reproduce(model, frames, x0, velocity=True, v0=v0)
    torch.testing.assert_close(b.velocities[0], v0, rtol=0, atol=1e-12)
    # timing="marginal" tracks the state marginals' moment-matched mixture: a different target
    c = reproduce(model, frames, x0, velocity=True, timing="marginal")
    assert float((c[0] - a[0]).abs().max()) > 1e-6


# --- error messages name the field (mutation survivors: field names built by helpers) ----------


def _field_cases():
    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import ROBOT
    from tptorch.models.hsmm import HSMMDynamics

    pi, A = np.array([0.5, 0.5]), np.array([[0.0, 1.0], [1.0, 0.0]])
    mean, std = np.array([2.0, 3.0]), np.array([1.0, 1.0])
    g = Gaussian(ROBOT, ROBOT.identity(()), torch.eye(7))
    return [
        (lambda: Frame(torch.zeros(2), torch.tensor([1.0, 0, 0, 0])), ValueError, r"^position: .* for frame origins"),
        (lambda: g.log_prob(torch.zeros(3)), ValueError, r"^x: expected shape \(\.\.\., 8\)"),
        (lambda: HSMMDynamics.from_probabilities(pi, A, mean, "std"), TypeError, r"^duration_std: "),
        (lambda: HSMMDynamics.from_probabilities("pi", A, mean, std), TypeError, r"^initial: "),
        (lambda: HSMMDynamics(torch.tensor([0.1, 0.1]), torch.tensor(A).log(), mean, std), ValueError,
         r"^log_initial: "),
        (lambda: HSMMDynamics.left_to_right(0, 2.0, 1.0), ValueError, r"^n_states: "),
        (lambda: HSMMDynamics.fit([torch.tensor([0, 0, 1])], 2, transition_pseudocount=-1.0), ValueError,
         r"^transition_pseudocount: expected >= 0"),
        (lambda: HSMMDynamics.from_probabilities(pi, np.array([[0.0, 0.5], [1.0, 0.0]]), mean, std), ValueError,
         r"^log_transition: row 0 exp\(\) must sum to 1 \(or 0 for a terminal state\)"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_bad_input_errors_name_the_field(case):
    fn, error, pattern = _field_cases()[case]
    with pytest.raises(error, match=pattern):
        fn()


# --- boundaries that are part of the contract (mutation survivors: < vs <=, flags passed on) -----


def test_validate_false_is_passed_on_and_true_checks():
    bad = torch.tensor([0.1, 0.2, 0.3, 1.1, 0.0, 0.0, 0.0])  # |q| = 1.1: not a unit quaternion
    with pytest.raises(ValueError, match="rotation"):
        Frame.from_pose(bad)
    f = Frame.from_pose(bad, validate=False)  # the caller vouches for it: no check
    assert torch.equal(f.rotation, bad[3:])


def test_skill_unbatched_inputs_and_validate_flag():
    """Skill.evaluate/predict on one unbatched scene (plain lists) equal the batched call's entry;
    validate=True rejects a non-unit quaternion there, validate=False passes it on unchecked."""
    from quick_skills import quick_library

    lib = quick_library()
    sk = lib["translate"]
    robot = [0.45, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0, 0.03]
    objects = {"o": [0.45, 0.0, 0.15, 1.0, 0.0, 0.0, 0.0]}
    free = {"d": [0.5, 0.1, 0.02, 1.0, 0.0, 0.0, 0.0]}
    terms, (r1, o1) = sk.evaluate(robot, objects, free)
    bt, (rb, ob) = sk.evaluate(torch.tensor([robot]), {"o": torch.tensor([objects["o"]])},
                               {"d": torch.tensor([free["d"]])})
    assert terms.total.shape == () and r1.shape == (8,)
    torch.testing.assert_close(terms.total, bt.total[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(r1, rb[0], rtol=0, atol=1e-12)
    r2, o2 = sk.predict(robot, objects, free)
    torch.testing.assert_close(r2, r1, rtol=0, atol=1e-12)
    torch.testing.assert_close(o2["o"], o1["o"], rtol=0, atol=1e-12)
    off = {"o": [0.45, 0.0, 0.15, 1.1, 0.0, 0.0, 0.0]}
    for call in (sk.predict, sk.evaluate):
        with pytest.raises(ValueError, match="rotation|quaternion"):
            call(robot, off, free)
        call(robot, off, free, validate=False)  # no check, no error


def test_zero_weights_and_zero_regularisation_boundaries():
    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import Euclidean
    from tptorch.models.gmm import GMM
    from tptorch.models.hsmm import HSMMDynamics
    from tptorch.models.tp_gmm import TPGMM
    from tptorch.settings import NUMERICS

    x = torch.randn(20, 2, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="weights"):
        Gaussian.fit(Euclidean(2), x, torch.zeros(20))  # no mass at all
    GMM(1, reg_covar=0.0)  # no regularisation is allowed
    # one state only: responsibilities (T, 1)
    dyn = HSMMDynamics.fit_from_responsibilities([torch.ones(5, 1), torch.ones(3, 1)])
    assert dyn.n_states == 1 and float(dyn.duration_mean[0]) == 4.0
    # ridge 0 (no regularisation) on both EM paths
    xs = torch.randn(200, 1, 2, generator=torch.Generator().manual_seed(1))
    xs[100:] += 5.0
    from unittest import mock

    for compiled in (True, False):
        with mock.patch.object(NUMERICS, "compiled_kernels", compiled):
            m = TPGMM(Euclidean(2), 2, 1).fit(xs, ridge=torch.zeros(2), init="kmeans", max_iter=3, tol=1e30,
                                              generator=torch.Generator().manual_seed(0))
            assert bool(torch.isfinite(m.covs).all())


def test_bound_tolerance_zero_is_allowed():
    from test_nelder_mead import Place, _resting, _scene
    from tptorch.planning import FreeSlot, optimize_free_parameters

    robot, objects = _scene(1, torch.Generator().manual_seed(0))
    init = torch.tensor([0.5, 0.0, 0.01, 0.0]).expand(1, 1, 4).clone()
    res = optimize_free_parameters([Place([0.40, 0.20], 0.3)], robot, objects, [FreeSlot(0, "d")], init,
                                   scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), project=_resting,
                                   bound_tolerance=0.0, generations=2, population=8, elites=2)
    assert bool(torch.isfinite(res.confidence).all())
    with pytest.raises(ValueError, match="bound_tolerance"):
        optimize_free_parameters([Place([0.40, 0.20], 0.3)], robot, objects, [FreeSlot(0, "d")], init,
                                 bound_tolerance=-1.0)


def test_unfitted_gmm_and_product_tolerance_and_base_transport():
    from tptorch.gaussian import Gaussian, product
    from tptorch.manifolds import ROBOT, UnitQuaternion
    from tptorch.manifolds.base import Manifold
    from tptorch.models.gmm import GMM

    with pytest.raises(RuntimeError, match="not fitted yet"):
        GMM(2).score_samples(np.zeros((3, 2)))
    # product(tol=...): a loose tolerance stops the Newton iteration earlier than the default
    g = torch.Generator().manual_seed(5)
    mu = ROBOT.exp(ROBOT.identity((3,)), 0.8 * torch.randn(3, 7, generator=g))
    A = torch.randn(3, 7, 7, generator=g)
    gs = Gaussian(ROBOT, mu, A @ A.transpose(-1, -2) + 0.1 * torch.eye(7))
    tight, loose = product(gs[0], gs[1], gs[2]), product(gs[0], gs[1], gs[2], tol=0.5)
    assert 1e-9 < float((tight.mean - loose.mean).abs().max()) < 0.5
    torch.testing.assert_close(product(gs[0], gs[1], gs[2], tol=1e-12).mean, tight.mean, rtol=0, atol=1e-9)
    # the base class's transport (Γ v from transport_matrix) on S^3 equals S^3's own
    S = UnitQuaternion()
    x, y = S.exp(S.identity((4,)), 0.5 * torch.randn(4, 3, generator=g)), S.exp(S.identity((4,)), torch.randn(4, 3, generator=g))
    v = torch.randn(4, 3, generator=g)
    torch.testing.assert_close(Manifold.transport(S, x, y, v), S.transport(x, y, v), rtol=0, atol=1e-12)


def test_hsmm_and_tp_hsmm_small_contracts():
    from tptorch.manifolds import Euclidean
    from tptorch.models.hsmm import HSMMDynamics, viterbi
    from tptorch.models.tp_hsmm import TPHSMM

    dyn = HSMMDynamics.from_probabilities(np.array([0.5, 0.5]), np.array([[0.0, 1.0], [1.0, 0.0]]),
                                          np.array([2.0, 2.0]), np.array([1.0, 1.0]))
    em = torch.randn(6, 2, generator=torch.Generator().manual_seed(0))
    assert int(viterbi(dyn, em, final_state=0).states[-1]) == 0  # state 0 is a valid final state
    # an unfitted TP-HSMM: a left-to-right chain with unit durations (documented)
    m = TPHSMM(Euclidean(2), 3, 1)
    assert torch.equal(m.dynamics.duration_mean, torch.ones(3))
    # log_prob is the mixture's
    seqs = [torch.linspace(0, 1, 9)[:, None, None].expand(9, 1, 2) * torch.tensor([1.0, 2.0]) + 0.01 * k
            for k in range(3)]
    seqs = [s + 1e-3 * torch.randn(s.shape, generator=torch.Generator().manual_seed(k)) for k, s in enumerate(seqs)]
    m.fit(seqs, generator=torch.Generator().manual_seed(0))
    x = torch.cat(seqs)
    torch.testing.assert_close(m.log_prob(x), m.gmm.log_prob(x), rtol=0, atol=0)
    # the chain topology with one demonstration: durations are its segments, std 1 (no spread to fit)
    one = TPHSMM(Euclidean(2), 3, 1).fit(seqs[:1], generator=torch.Generator().manual_seed(0), topology="chain")
    assert torch.equal(one.dynamics.duration_std, torch.ones(3))
    assert float(one.dynamics.duration_mean.sum()) == 9.0
    bad = [seqs[0].clone()]
    bad[0][2, 0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"^sequences\[0\]"):
        TPHSMM(Euclidean(2), 3, 1).fit(bad)


def test_search_respects_projection_and_counts_evaluations():
    from test_nelder_mead import Place, _resting, _scene
    from tptorch.planning import FreeSlot, optimize_free_parameters

    robot, objects = _scene(2, torch.Generator().manual_seed(0))
    init = torch.tensor([0.5, 0.0, 0.05, 0.0]).expand(2, 1, 4).clone()
    kw = dict(scale=torch.tensor([0.05, 0.05, 0.01, 0.3]), generations=3, population=8, elites=2)
    res = optimize_free_parameters([Place([0.40, 0.20], 0.3)], robot, objects, [FreeSlot(0, "d")], init,
                                   project=_resting, **kw)
    assert bool((res.vectors[..., 2] == 0.01).all())  # z projected onto the table, every candidate
    assert res.evaluations >= 2 * 8 * 3  # scenes × population × generations, at least


def test_fixed_confidences_chunk_checks_and_one_scene(library, config):
    from tptorch.experiments.scenes import planning_scene
    from tptorch.planning import load_task
    from tptorch.planning.batch import fixed_confidences

    task = load_task("configs/tasks/task2.yaml")
    robot, objects = planning_scene(config, _box_scenes(config, 1, seed=9))
    seqs, c1 = fixed_confidences(task, library, robot, objects, chunk=1)  # one scene, chunks of one
    assert c1.shape == (1, len(seqs)) and bool(torch.isfinite(c1).all())
    for bad in (0, "4", True):
        with pytest.raises(ValueError, match="chunk"):
            fixed_confidences(task, library, robot, objects, chunk=bad)


def test_skill_loading_refuses_missing_and_retyped_tensors(tmp_path):
    """A skill file with one tensor missing, or one tensor of another kind (integers for a float
    buffer), is a SkillFormatError naming the tensor, not a half-loaded skill."""
    from quick_skills import quick_library
    from tptorch.skill import Skill, SkillFormatError

    sk = quick_library()["drop"]
    good = tmp_path / "drop.pt"
    sk.save(good)
    payload = torch.load(good, weights_only=True)
    key = next(k for k, v in payload["state_dict"].items() if v.is_floating_point())
    missing = dict(payload, state_dict={k: v for k, v in payload["state_dict"].items() if k != key})
    torch.save(missing, tmp_path / "missing.pt")
    with pytest.raises(SkillFormatError, match=key.replace(".", r"\.")):
        Skill.load(tmp_path / "missing.pt")
    retyped = dict(payload, state_dict=dict(payload["state_dict"], **{key: payload["state_dict"][key].long()}))
    torch.save(retyped, tmp_path / "retyped.pt")
    with pytest.raises(SkillFormatError, match=rf"tensor '{key}' has dtype torch.int64"):
        Skill.load(tmp_path / "retyped.pt")


def test_skill_demonstration_checks_and_initial_frame_poses():
    from quick_skills import ROOT as QROOT
    from tptorch import data
    from tptorch.skill import Skill, SkillSpec, demo_frame_poses

    demos = data.load(QROOT / "assets" / "demos" / "drop.npz")
    spec = SkillSpec.from_config(QROOT / "configs" / "skills" / "drop.yaml")
    for bad in (demos[0], {"a": demos[0]}, "demos"):
        with pytest.raises(TypeError, match="demos: expected a list"):
            Skill.fit(spec, bad)
    poses = demo_frame_poses(spec, demos)
    for n, p in poses.items():
        want = torch.stack([d.robot[0, :7] if n == "r" else d.objects[n][0] for d in demos])
        assert torch.equal(p, want), n


def test_paper_robot_prediction_is_the_last_components_mean(monkeypatch):
    """ROBOT_PREDICTION = 'last_component' (the paper's eq. 6): the robot's predicted final state is
    the world mean of the last HSMM component, from predict and from evaluate alike."""
    import tptorch.skill as skill_mod
    from quick_skills import quick_library

    sk = quick_library()["grasp_top"]
    robot = torch.tensor([[0.45, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0, 0.08]])
    objects = {"o": torch.tensor([[0.5, 0.05, 0.02, 1.0, 0.0, 0.0, 0.0]])}
    monkeypatch.setattr(skill_mod, "ROBOT_PREDICTION", "last_component")
    want = sk.world_components(robot, objects).mean[:, -1]
    r_pred, _ = sk.predict(robot, objects)
    _, (r_eval, _) = sk.evaluate(robot, objects)
    torch.testing.assert_close(r_pred, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(r_eval, want, rtol=0, atol=1e-12)
    assert float((want - sk.world_components(robot, objects).mean[:, -2]).abs().max()) > 1e-3


def test_hsmm_argument_contracts():
    from tptorch.models.hsmm import HSMMDynamics, forward_log, log_state_probabilities

    one = HSMMDynamics.left_to_right(1, 3.0, 1.0)  # a single state is a valid chain
    assert one.n_states == 1
    dyn = HSMMDynamics.left_to_right(3, torch.tensor([2.0, 4.0, 3.0]), torch.tensor([1.0, 2.0, 1.0]))
    em = torch.randn(9, 3, generator=torch.Generator().manual_seed(0))
    # emissions of another dtype are converted to the dynamics' (float64), not kept
    a = forward_log(dyn, em.float())
    assert a.dtype == torch.float64 and torch.equal(a, forward_log(dyn, em.float().double()))
    # the observation-free weighting with an explicit duration support D differs from the default's
    short = log_state_probabilities(dyn, 9, max_duration=3)
    assert float((short.exp() - log_state_probabilities(dyn, 9).exp()).nan_to_num().abs().max()) > 1e-3
    torch.testing.assert_close(short, forward_log(dyn, torch.zeros(9, 3), 3, normalise=True), rtol=0, atol=0)
    # state sequences must be integers; responsibilities a list of (T, K) tensors; options passed on
    with pytest.raises((TypeError, ValueError), match=r"state_sequences\[0\]"):
        HSMMDynamics.fit([torch.tensor([True, False, True])], 2)
    for bad in ({"a": torch.ones(3, 2)}, torch.ones(3, 2), [torch.ones(3)]):
        with pytest.raises(ValueError, match="responsibilities"):
            HSMMDynamics.fit_from_responsibilities(bad)
    gam = [torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.9, 0.1], [0.1, 0.9]])]
    assert HSMMDynamics.fit_from_responsibilities(gam, left_to_right=True).is_left_to_right
    assert not HSMMDynamics.fit_from_responsibilities(gam).is_left_to_right


# --- models.tp_gmm -------------------------------------------------------------------------------


def _two_blobs(n=120, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 1, 2, generator=g) * 0.3
    x[n // 2:] += torch.tensor([3.0, -1.0])
    return x


def test_ridge_layout_of_products():
    """The first R^3 factor of a product is a position, later R^n factors (a second R^3 too) gripper-like."""
    from tptorch.manifolds import Euclidean, Product
    from tptorch.models.tp_gmm import Regularization

    reg = Regularization(position=1.0, orientation=2.0, gripper=3.0, euclidean=4.0)
    assert reg.ridge_for(Product(Euclidean(1), Euclidean(3))).tolist() == [3.0, 1.0, 1.0, 1.0]
    assert reg.ridge_for(Product(Euclidean(3), Euclidean(3))).tolist() == [1.0] * 3 + [3.0] * 3


def test_tpgmm_inputs_parameters_and_criteria():
    import warnings

    from scipy.stats import multivariate_normal

    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_gmm import TPGMM, TPGMMParameters

    M = Euclidean(2)
    assert TPGMM(M, 3, 1, active=torch.tensor([1, 1, 0])).active.dtype == torch.bool
    x = _two_blobs()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # converges: no "not converged" warning
        m = TPGMM(M, 2, 1).fit(x, init="kmeans", tol=1e-6, max_iter=200, generator=torch.Generator().manual_seed(0))
    # numpy and float32 inputs give the float64 tensor's fit
    for other, atol in ((x.numpy(), 0.0), (x.float(), 1e-6)):  # (float32 rounds the data)
        o = TPGMM(M, 2, 1).fit(other, init="kmeans", tol=1e-6, max_iter=200, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(o.means, m.means, rtol=0, atol=atol)
    # log-likelihood against scipy, for two different inputs of the same shape in turn (no stale cache)
    w = m.log_weights.exp()
    for y in (x, x.flip(0) + 0.5):
        want = np.log(sum(float(w[k]) * multivariate_normal(m.means[k, 0].numpy(), m.covs[k, 0].numpy()).pdf(y[:, 0].numpy())
                          for k in range(2)))
        np.testing.assert_allclose(m.log_prob(y).numpy(), want, rtol=0, atol=1e-9)
    # AIC / BIC with p = (K - 1) + K (D + D (D + 1) / 2) = 1 + 2 * 5 = 11 free parameters
    ll = float(m.log_prob(x).sum())
    assert float(m.aic(x)) == pytest.approx(-2 * ll + 22, abs=1e-9)
    assert float(m.bic(x)) == pytest.approx(-2 * ll + 11 * math.log(120), abs=1e-9)
    # parameters of another dtype are converted to the model's
    p = TPGMMParameters(m.log_weights, m.means, m.covs)
    m2 = TPGMM(M, 2, 1).set_parameters(TPGMMParameters(*(t.float() for t in p)))
    assert m2.means.dtype == m2.covs.dtype == m2.log_weights.dtype == torch.float64
    # sampling is reproducible from its generator
    a = m.sample(5, generator=torch.Generator().manual_seed(3))
    b = m.sample(5, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_tpgmm_fit_argument_checks():
    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_gmm import TPGMM

    M, x = Euclidean(2), _two_blobs()
    for tol in (-1.0, "1e-3"):
        with pytest.raises(ValueError, match="tol"):
            TPGMM(M, 2, 1).fit(x, tol=tol)
    demos = [x[:60], x[60:]]
    TPGMM(M, 2, 1).fit(demos, lengths=[60, 60], max_iter=2, tol=1e30)  # lengths that match the demos
    with pytest.raises(ValueError, match="lengths"):
        TPGMM(M, 2, 1).fit(demos, lengths=[50, 70], max_iter=2)
    with pytest.raises(ValueError, match="candidates"):
        TPGMM.fit_select(M, x, 1, [0, 2])


def test_gradients_flow_from_any_one_tracked_input():
    """The compiled kernels carry no gradients: a tensor that needs one sends the computation down
    the torch path, whichever of the inputs it is (data, means, covariances)."""
    from tptorch.gaussian import Gaussian, product
    from tptorch.manifolds import ROBOT, Euclidean
    from tptorch.models.tp_gmm import TPGMM

    m = TPGMM(Euclidean(2), 2, 1).fit(_two_blobs(), init="kmeans", max_iter=5, tol=1e30,
                                      generator=torch.Generator().manual_seed(0))
    x = _two_blobs(20, seed=1).requires_grad_(True)
    m.log_prob(x).sum().backward()
    assert x.grad is not None and float(x.grad.abs().sum()) > 0
    means = m.means.clone().requires_grad_(True)
    m.means = means
    m.log_prob(_two_blobs(20, seed=1)).sum().backward()
    assert means.grad is not None and float(means.grad.abs().sum()) > 0
    # a product whose only tracked input is one factor's covariance
    g = torch.Generator().manual_seed(2)
    mu = ROBOT.exp(ROBOT.identity((2,)), 0.3 * torch.randn(2, 7, generator=g))
    cov = (torch.eye(7) * 0.1).expand(2, 7, 7).clone().requires_grad_(True)
    p = product(Gaussian(ROBOT, mu[0], cov[0]), Gaussian(ROBOT, mu[1], 0.2 * torch.eye(7)))
    assert p.mean.requires_grad
    p.mean[:3].sum().backward()
    assert cov.grad is not None and float(cov.grad.abs().sum()) > 0


# --- gaussian and frames ---------------------------------------------------------------------------


def test_product_of_a_list_and_its_statistics():
    from tptorch.gaussian import PRODUCT_STATS, Gaussian, product
    from tptorch.manifolds import ROBOT

    g = torch.Generator().manual_seed(8)
    mu = ROBOT.exp(ROBOT.identity((2, 3)), 0.2 * torch.randn(2, 3, 7, generator=g))
    gs = [Gaussian(ROBOT, mu[i], 0.1 * torch.eye(7).expand(3, 7, 7)) for i in range(2)]
    PRODUCT_STATS.reset()
    a = product(gs)  # one list argument is the list of factors
    assert PRODUCT_STATS.as_dict() == {**PRODUCT_STATS.as_dict(), "entries": 3, "not_converged": 0,
                                       "beyond_cut_locus": 0, "fallback": 0}
    b = product(*gs)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.precision, b.precision)


def test_linear_frames_closed_forms_and_checks():
    from tptorch.frames import LinearFrame
    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import Euclidean

    g = torch.Generator().manual_seed(9)
    A = torch.randn(3, 3, generator=g) + 3 * torch.eye(3)
    b = torch.randn(3, generator=g)
    f = LinearFrame(A, b)
    C = torch.eye(3) * 0.2 + 0.05
    mu = torch.randn(3, generator=g)
    R3 = Euclidean(3)
    w = f.apply_gaussian(Gaussian(R3, mu, C))
    torch.testing.assert_close(w.mean, A @ mu + b, rtol=0, atol=1e-12)
    torch.testing.assert_close(w.cov, A @ C @ A.T, rtol=1e-12, atol=1e-12)
    assert w.manifold is R3
    y = torch.randn(4, 3, generator=g)
    torch.testing.assert_close(f.apply_inverse(f.apply_points(y)), y, rtol=0, atol=1e-12)
    with pytest.raises(ValueError):
        f.apply_inverse(torch.zeros(4, 2))
    planar = LinearFrame.rigid_2d(0.3, [0.1, 0.2])
    torch.testing.assert_close(planar.b, torch.tensor([0.1, 0.2]), rtol=0, atol=0)
    with pytest.raises(ValueError):  # batch shapes (2,) and (3,) do not broadcast
        LinearFrame(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="singular"):  # condition number 1e13 with the largest value 1e6
        LinearFrame(torch.diag(torch.tensor([1e6, 1e-7])), torch.zeros(2))
    # the manifold given to a pose frame's apply_inverse is honoured: R^4 data are refused, not
    # taken for quaternions because they have four entries
    with pytest.raises(ValueError, match=r"cannot act on data on Euclidean\(4\)"):
        Frame.identity().apply_inverse(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), Euclidean(4))
    # a pose frame on an empty batch of points
    assert Frame.identity().apply(torch.zeros(0, 7)).shape == (0, 7)


# --- second round (survivors of the fifth session's first re-run) --------------------------------


def test_reproduce_default_horizon_counts_short_states_as_one_step():
    from tptorch.control.lqt import reproduce
    from tptorch.frames import LinearFrame
    from tptorch.manifolds import Euclidean
    from tptorch.models.hsmm import HSMMDynamics
    from tptorch.models.tp_hsmm import TPHSMM

    demos = [torch.linspace(0, 1, 12)[:, None, None].expand(12, 1, 2) * torch.tensor([1.0, 0.5 + 0.1 * k])
             + 1e-3 * torch.randn(12, 1, 2, generator=torch.Generator().manual_seed(k)) for k in range(4)]
    model = TPHSMM(Euclidean(2), 4, 1).fit(demos, generator=torch.Generator().manual_seed(0))
    model.dynamics = HSMMDynamics.left_to_right(4, torch.tensor([0.6, 1.4, 3.0, 3.0]), torch.ones(4))
    out = reproduce(model, [LinearFrame.identity(2)], torch.zeros(2))
    assert out.states.shape[0] == round(1.0 + 1.4 + 3.0 + 3.0)  # each mean at least one step: 8


def test_reference_with_a_floor_stays_above_it():
    from quick_skills import quick_library
    from tptorch.control import reference_trajectory

    sk = quick_library()["grasp_top"]
    robot0 = torch.tensor([0.45, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0, 0.08])
    objects = {"o": torch.tensor([0.5, 0.05, 0.02, 1.0, 0.0, 0.0, 0.0])}
    free_ref = reference_trajectory(sk, robot0, objects)
    level = float(free_ref.states[:, 2].min()) + 0.03  # a floor the free reference dips below
    ref = reference_trajectory(sk, robot0, objects, floor=lambda xs: torch.full((xs.shape[0],), level))
    assert float(ref.states[:, 2].min()) >= level - 1e-12
    assert float((ref.states[:, 2] - free_ref.states[:, 2]).abs().max()) > 0.01
    # the floor changes heights only: x, y and the orientation are the free reference's
    torch.testing.assert_close(ref.states[:, :2], free_ref.states[:, :2], rtol=0, atol=1e-12)
    # a floor that never binds changes nothing, velocities included (the LQT's own)
    low = reference_trajectory(sk, robot0, objects, floor=lambda xs: torch.full((xs.shape[0],), -1.0))
    assert torch.equal(low.states, free_ref.states) and torch.equal(low.velocities, free_ref.velocities)


def test_linear_frame_gaussians_given_by_precision_and_manifold_checks():
    from tptorch.frames import LinearFrame
    from tptorch.gaussian import Gaussian
    from tptorch.manifolds import Euclidean

    g = torch.Generator().manual_seed(10)
    A = torch.randn(3, 3, generator=g) + 3 * torch.eye(3)
    f = LinearFrame(A, torch.randn(3, generator=g))
    R3 = Euclidean(3)
    P = torch.eye(3) * 4.0 + 0.5
    mu = torch.randn(3, generator=g)
    w = f.apply_gaussian(Gaussian(R3, mu, None, precision=P, validate=False))  # (the products' form)
    Ai = torch.linalg.inv(A)
    assert w.manifold is R3
    torch.testing.assert_close(w.mean, A @ mu + f.b, rtol=0, atol=1e-12)
    torch.testing.assert_close(w.precision, Ai.T @ P @ Ai, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):  # a 3-D frame cannot act on R^2
        f.apply_inverse(torch.zeros(4, 3), Euclidean(2))


def test_gmm_reg_covar_is_added_to_the_covariance():
    """One component: the fitted covariance is the data's ML covariance + reg_covar I, on both the
    k-means and the given-start path."""
    from tptorch.models.gmm import GMM

    X = np.random.default_rng(3).normal(size=(200, 2)) @ np.array([[1.0, 0.3], [0.0, 0.5]])
    want = np.cov(X.T, bias=True) + 0.25 * np.eye(2)
    a = GMM(1, reg_covar=0.25, max_iter=5).fit(X)
    b = GMM(1, reg_covar=0.25, max_iter=5, weights_init=[1.0], means_init=[[0.0, 0.0]],
            precisions_init=[np.eye(2).tolist()]).fit(X)
    for m in (a, b):
        np.testing.assert_allclose(np.asarray(m.covariances_)[0], want, rtol=0, atol=1e-10)


def test_gmr_accepts_a_flat_input_for_one_input_dimension():
    from tptorch.models.gmm import GMM
    from tptorch.models.gmr import GMR

    rng = np.random.default_rng(4)
    t = rng.uniform(0, 1, 300)
    X = np.stack([t, np.sin(3 * t) + 0.01 * rng.normal(size=300)], -1)
    gmr = GMR(GMM(3, random_state=0).fit(X), [0])
    q = np.linspace(0.1, 0.9, 5)
    a, b = gmr.predict(q), gmr.predict(q[:, None])
    assert torch.equal(a.mean, b.mean) and a.mean.shape == (5, 1)
    # a batch of query sets (*B, N, d_in): each set's result
    c = gmr.predict(np.stack([q, q[::-1]])[..., None])
    assert c.mean.shape == (2, 5, 1)
    torch.testing.assert_close(c.mean[1], gmr.predict(q[::-1].copy()).mean, rtol=0, atol=1e-12)


def test_tp_hsmm_fit_passes_its_options_on(monkeypatch):
    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_hsmm import TPHSMM

    seen = {}
    real = TPHSMM.fit_select.__func__

    def spy(cls, manifold, sequences, candidates, **kw):
        seen.update(kw)
        return real(cls, manifold, sequences, candidates, **kw)

    monkeypatch.setattr(TPHSMM, "fit_select", classmethod(spy))
    seqs = [torch.linspace(0, 1, 9)[:, None, None].expand(9, 1, 2) + 0.01 * k for k in range(3)]
    TPHSMM(Euclidean(2), 2, 1).fit(seqs, n_init=2, init="kmeans", tol=1e-3, ridge=1e-4,
                                   generator=torch.Generator().manual_seed(0))
    assert seen["tol"] == 1e-3 and seen["ridge"] == 1e-4 and seen["restarts"] == 2
    seen.clear()
    TPHSMM(Euclidean(2), 2, 1).fit(seqs)
    assert seen["max_iter"] == 100 and seen["tol"] == 1e-6 and seen["restarts"] == 1  # the documented defaults


def test_em_on_new_data_of_the_same_shape_and_log_prob_without_grad():
    """Fitting a second data set of the same shape uses its own features (no stale memo), equal to
    the torch path's fit; log_prob under no_grad accepts a tensor that requires grad."""
    from unittest import mock

    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_gmm import TPGMM
    from tptorch.settings import NUMERICS

    x1, x2 = _two_blobs(seed=0), _two_blobs(seed=5) * 1.3
    kw = dict(init="kmeans", max_iter=20, tol=0.0, generator=None)

    def fit(x, compiled):
        with mock.patch.object(NUMERICS, "compiled_kernels", compiled), pytest.warns(Warning):
            return TPGMM(Euclidean(2), 2, 1).fit(x, **dict(kw, generator=torch.Generator().manual_seed(0)))
    fit(x1, True)
    a, b = fit(x2, True), fit(x2, False)
    torch.testing.assert_close(a.means, b.means, rtol=0, atol=1e-9)
    xg = x1.clone().requires_grad_(True)
    with torch.no_grad():
        lp = a.log_prob(xg)
    torch.testing.assert_close(lp, a.log_prob(x1), rtol=0, atol=0)


def test_plan_scenes_progress_chunks_and_reproducible_sharing(library, config, capsys):
    """plan_scenes shows a bar with the scene count by default, yields every scene once when the
    last chunk is short, and the shared search draws from its own seeded generator."""
    from tptorch.experiments.scenes import planning_scene
    from tptorch.planning import load_task
    from tptorch.planning.batch import plan_scenes

    task = load_task("configs/tasks/task1.yaml")
    robot, objects = planning_scene(config, _box_scenes(config, 3, seed=4))
    out = list(plan_scenes(task, library, robot, objects, chunk=2, share=False, search=False))
    assert [r["scene"] for r in out] == [0, 1, 2]
    err = capsys.readouterr().err
    assert "plan task1" in err and "3/3" in err
    kw = dict(chunk=3, share=True, search=False, progress=False, seed=2)
    torch.manual_seed(0)
    def key(r):
        return r["chosen"], r["decision"], [c.get("free_parameters") for c in r["candidates"]]
    a = [key(r) for r in plan_scenes(task, library, robot, objects, **kw)]
    torch.manual_seed(1)  # the global generator must not matter
    b = [key(r) for r in plan_scenes(task, library, robot, objects, **kw)]
    assert a == b and any(fp for r in a for fp in r[2])


def test_tp_hsmm_fit_select_passes_its_options_to_the_mixture(monkeypatch):
    from tptorch.manifolds import Euclidean
    from tptorch.models.tp_gmm import TPGMM
    from tptorch.models.tp_hsmm import TPHSMM

    seen = {}
    real = TPGMM.fit_select.__func__

    def spy(cls, manifold, x, n_frames, candidates, **kw):
        seen.update(kw)
        return real(cls, manifold, x, n_frames, candidates, **kw)

    monkeypatch.setattr(TPGMM, "fit_select", classmethod(spy))
    seqs = [torch.linspace(0, 1, 9)[:, None, None].expand(9, 1, 2) + 0.01 * k for k in range(3)]
    TPHSMM.fit_select(Euclidean(2), seqs, [2], ridge=1e-4, tol=1e-3)
    assert seen["ridge"] == 1e-4 and seen["tol"] == 1e-3 and seen["max_iter"] == 100


def test_skill_candidates_up_to_the_shortest_demonstration_and_float32_skills():
    from test_skill import SPEC, make_grasp_demos
    from tptorch.models.conditions import TaskParameterizedGaussians
    from tptorch.skill import Skill, demo_sequences

    demos = make_grasp_demos(6, torch.Generator().manual_seed(0))
    n = min(s.shape[0] for s in demo_sequences(SPEC, demos))
    sub = n // 4  # the shortest demonstration keeps exactly 4 samples (or a few more)
    shortest = n // sub
    _, rep = Skill.fit(SPEC, demos, candidates=(shortest, shortest + 1), subsample=sub, max_iter=3)
    assert rep["candidates"] == [shortest]  # a candidate equal to the shortest length is kept
    sk = Skill(SPEC, 3, dtype=torch.float32)  # every buffer in the asked dtype (the HSMM dynamics: float64 always)
    assert {v.dtype for k, v in sk.state_dict().items() if v.is_floating_point() and ".dynamics." not in k} == {torch.float32}
    tp = TaskParameterizedGaussians([("o", "r")], dtype=torch.float32)
    assert {v.dtype for v in tp.state_dict().values() if v.is_floating_point()} == {torch.float32}
