"""Results do not depend on torch's global default dtype.

The suite runs with ``torch.set_default_dtype(torch.float64)`` (conftest.py), but a user's process
has float32 as its default. Every tensor the library creates must take its dtype from its inputs
or be float64 by design; one created without a dtype would be float32 in a user's process and
round what it holds to 7 digits. So each computation below runs twice from the same inputs
(float64 tensors or plain Python numbers), under float64 and under float32 as the default, and
must give bit-identical results of the same dtypes. (Mutation testing found a few dozen
``dtype=`` arguments that could be dropped without any other test noticing.)"""

import contextlib
from unittest import mock

import numpy as np
import pytest
import torch

from test_planning import make_translate_demos
from test_skill import DOWN, make_grasp_demos
from tptorch.settings import NUMERICS
from tptorch.skill import Skill, SkillSpec

F64 = torch.float64


@contextlib.contextmanager
def default_dtype(dtype):
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def _flatten(x, path="out"):
    """(path, leaf) pairs of nested tuples / lists / dicts / named tuples / objects with tensors."""
    if isinstance(x, torch.Tensor):
        yield path, x
    elif isinstance(x, dict):
        for k in sorted(x):
            yield from _flatten(x[k], f"{path}[{k!r}]")
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            yield from _flatten(v, f"{path}[{i}]")
    elif hasattr(x, "__dict__") and not isinstance(x, type):
        for k, v in vars(x).items():
            if isinstance(v, (torch.Tensor, dict, list, tuple)):
                yield from _flatten(v, f"{path}.{k}")
    else:
        yield path, x


def same_under_both_defaults(fn):
    """fn() under float64 and under float32 as torch's default dtype: identical results."""
    with default_dtype(torch.float64):
        a = fn()
    with default_dtype(torch.float32):
        b = fn()
    fa, fb = list(_flatten(a)), list(_flatten(b))
    assert [p for p, _ in fa] == [p for p, _ in fb]
    n_tensors = 0
    for (path, u), (_, v) in zip(fa, fb):
        if isinstance(u, torch.Tensor):
            n_tensors += 1
            assert u.dtype == v.dtype, f"{path}: {u.dtype} under a float64 default, {v.dtype} under float32"
            assert torch.equal(u, v) or (u.is_floating_point() and torch.equal(u.nan_to_num(7.0), v.nan_to_num(7.0))), \
                f"{path}: differs by {float((u.double() - v.double()).abs().max())} between the two defaults"
        elif isinstance(u, float) and np.isnan(u):
            assert np.isnan(v), path
        else:
            assert u == v, f"{path}: {u!r} vs {v!r}"
    assert n_tensors > 0
    return a


@pytest.fixture(scope="module")
def skills():
    gen = torch.Generator().manual_seed(3)
    grasp, _ = Skill.fit(SkillSpec("grasp_top", ("o",), (), ("o", "r")), make_grasp_demos(9, gen), candidates=(4,))
    translate, _ = Skill.fit(SkillSpec("translate", ("o",), ("d",), ("d", "r")), make_translate_demos(12, gen),
                             candidates=(4,))
    return {"grasp_top": grasp, "translate": translate}


def _scene(B):
    gen = torch.Generator().manual_seed(7)
    robot = torch.cat([torch.tensor([0.45, 0.0, 0.2], dtype=F64).expand(B, 3)
                       + 0.05 * torch.randn(B, 3, generator=gen, dtype=F64),
                       DOWN.to(F64).expand(B, 4), torch.full((B, 1), 0.03, dtype=F64)], -1)
    o = torch.cat([robot[:, :3], torch.tensor([1.0, 0, 0, 0], dtype=F64).expand(B, 4)], -1)
    return robot, {"o": o}


def test_reference_trajectory(skills):
    from tptorch.control import reference_trajectory

    robot, objects = _scene(1)
    robot0 = robot[0].tolist()  # plain Python numbers: converted to float64, not the default dtype
    objs = {k: v[0] for k, v in objects.items()}
    ref = same_under_both_defaults(lambda: reference_trajectory(skills["grasp_top"], robot0, objs))
    assert ref.states.dtype == F64
    d = [0.45, 0.1, 0.01, 0.9239, 0.0, 0.0, 0.3827]
    same_under_both_defaults(lambda: reference_trajectory(skills["translate"], robot0, objs, {"d": d}, horizon=40))


def test_confidence_prediction_and_optimisation(skills):
    from tptorch.planning import FreeSlot, evaluate_sequence, optimize_free_parameters, pose_from_vector
    from tptorch.planning.decision import rough_estimate

    seq = [skills["translate"], skills["grasp_top"]]
    robot, objects = _scene(2)
    slots = [FreeSlot(0, "d")]
    init, scale = rough_estimate(seq, slots, robot, objects)
    same_under_both_defaults(lambda: skills["grasp_top"].predict(robot, objects))
    same_under_both_defaults(lambda: evaluate_sequence(seq, robot, objects, [{"d": pose_from_vector(init[:, 0])}, {}]).confidence)
    for method in ("search", "gradient"):
        res = same_under_both_defaults(lambda: optimize_free_parameters(
            seq, robot, objects, slots, init, method=method, scale=scale, generator=torch.Generator().manual_seed(0),
            n_starts=2, steps=5, population=8, generations=2, elites=2))
        assert res.confidence.dtype == F64
    # candidate starts (the heatmap's shared candidates) scored before the search
    cands = init[0].unsqueeze(0) + torch.tensor([0.0, 0.03, -0.03], dtype=F64)[:, None, None]
    same_under_both_defaults(lambda: optimize_free_parameters(
        seq, robot, objects, slots, init, scale=scale, generator=torch.Generator().manual_seed(0),
        population=8, generations=1, elites=2, candidates=cands))


def test_tracking_and_reproduction():
    from tptorch.control.lqt import double_integrator, reproduce, track_gaussians, track_state_gaussians
    from tptorch.manifolds import ROBOT, Euclidean
    from tptorch.models.tp_hsmm import TPHSMM

    gen = torch.Generator().manual_seed(0)
    K, T = 3, 12
    means = ROBOT.exp(ROBOT.identity((K,), dtype=F64), 0.2 * torch.randn(K, 7, generator=gen, dtype=F64))
    A = torch.randn(K, 7, 7, generator=gen, dtype=F64)
    prec = A @ A.transpose(-1, -2) + torch.eye(7, dtype=F64)
    seq = torch.tensor([0] * 4 + [1] * 4 + [2] * 4)
    x0 = means[0].tolist()
    w = torch.softmax(torch.randn(T, K, generator=gen, dtype=F64), -1)
    same_under_both_defaults(lambda: track_gaussians(ROBOT, means, prec, seq, x0, dt=0.02))
    same_under_both_defaults(lambda: track_gaussians(ROBOT, means, prec, seq, x0, dt=0.02, weights=w))
    sm = torch.randn(K, 6, generator=gen, dtype=F64)
    B6 = torch.randn(K, 6, 6, generator=gen, dtype=F64)
    sp = B6 @ B6.transpose(-1, -2) + torch.eye(6, dtype=F64)
    same_under_both_defaults(lambda: track_state_gaussians(sm, sp, seq, sm[0, :3].tolist(), dt=0.02))
    same_under_both_defaults(lambda: track_state_gaussians(sm, sp, seq, sm[0, :3].tolist(), dt=0.02, weights=w))
    # a float32 double integrator when asked for one, whatever the default
    A32, B32 = double_integrator(3, 0.1, dtype=torch.float32)
    assert A32.dtype == B32.dtype == torch.float32
    # a TP-HSMM on R^3 in two frames, reproduced from a list start
    demos = []
    for m in range(4):
        t = torch.linspace(0, 1, 20, dtype=F64)[:, None]
        demos.append(torch.cat([t * torch.tensor([0.3, 0.1 * m, 0.0], dtype=F64),
                                t * torch.tensor([0.2, 0.0, 0.1 * m], dtype=F64)], -1).reshape(20, 2, 3))
    model = TPHSMM(Euclidean(3), 3, 2).fit(demos, generator=torch.Generator().manual_seed(0))
    from tptorch.frames import Frame

    frames = Frame.identity((2,), dtype=F64)
    same_under_both_defaults(lambda: reproduce(model, frames, [0.0, 0.0, 0.0], dt=0.02))


def test_models_built_and_fitted():
    from tptorch.manifolds import POSE, ROBOT
    from tptorch.models.conditions import ConditionRegularization, TaskParameterizedGaussians
    from tptorch.models.gmm import GMM
    from tptorch.models.hsmm import HSMMDynamics, forward_log
    from tptorch.models.tp_gmm import TPGMM, Regularization

    gen = torch.Generator().manual_seed(2)
    same_under_both_defaults(lambda: Regularization().ridge_for(ROBOT))
    same_under_both_defaults(lambda: ConditionRegularization().ridge(F64, None))
    same_under_both_defaults(lambda: dict(TaskParameterizedGaussians([("o", "r")]).state_dict()))
    same_under_both_defaults(lambda: dict(Skill(SkillSpec("s", ("o",), (), ("o", "r")), 3).state_dict()))
    dyn = same_under_both_defaults(lambda: HSMMDynamics.left_to_right(4, 3.0, 1.0))
    assert dyn.log_transition.dtype == F64
    em = torch.randn(10, 4, generator=gen, dtype=F64)
    same_under_both_defaults(lambda: forward_log(dyn, em))
    # condition models fitted to poses with the ridge of their regularisation
    t = POSE.exp(POSE.identity((6,), dtype=F64), 0.3 * torch.randn(6, 6, generator=gen, dtype=F64))
    f = POSE.exp(POSE.identity((6,), dtype=F64), 0.3 * torch.randn(6, 6, generator=gen, dtype=F64))

    def fit_conditions():
        m = TaskParameterizedGaussians([("o", "r")])
        m.fit({"o": t}, {"r": f}, regularization=ConditionRegularization())
        return dict(m.state_dict())
    same_under_both_defaults(fit_conditions)
    # a TP-GMM with a float ridge, its samples, and the scikit-learn-like GMM from Python lists
    x = torch.randn(60, 2, 3, generator=gen, dtype=F64)
    from tptorch.manifolds import Euclidean

    R3 = Euclidean(3)
    def fit_tpgmm():
        m = TPGMM(R3, 2, 2).fit(x, init="kmeans", ridge=1e-3, max_iter=5, tol=0.0,
                                generator=torch.Generator().manual_seed(0))
        from tptorch.frames import LinearFrame

        frames = [LinearFrame.identity(3, dtype=F64), LinearFrame(2 * torch.eye(3, dtype=F64), torch.ones(3, dtype=F64))]
        return dict(m.state_dict()), m.sample(5, frames, generator=torch.Generator().manual_seed(1))
    for compiled in (True, False):  # the compiled EM kernels and the torch path
        with mock.patch.object(NUMERICS, "compiled_kernels", compiled), pytest.warns(Warning):  # (tol 0)
            same_under_both_defaults(fit_tpgmm)
    same_under_both_defaults(lambda: TPGMM(R3, 2, 2).fit(x, init="time", phase=(np.arange(60) / 60).tolist(),
                                                         max_iter=3, tol=1e30).means)
    X = np.random.default_rng(0).normal(size=(80, 2))
    same_under_both_defaults(lambda: GMM.from_parameters([0.3, 0.7], [[0.1, 0.2], [1.0, -1.0]],
                                                         [np.eye(2).tolist(), (2 * np.eye(2)).tolist()]).score_samples(X))
    same_under_both_defaults(lambda: GMM(2, weights_init=[0.5, 0.5], means_init=[[0.1, 0.2], [1.0, -1.0]],
                                                         precisions_init=[np.eye(2).tolist()] * 2, max_iter=5).fit(X).means_)


def test_frames_and_products():
    from conftest import random_spd
    from tptorch.frames import Frame, LinearFrame
    from tptorch.gaussian import Gaussian, product
    from tptorch.manifolds import ROBOT

    gen = torch.Generator().manual_seed(4)
    lf = LinearFrame(torch.randn(2, 3, 3, generator=gen, dtype=F64) + 3 * torch.eye(3, dtype=F64),
                     torch.randn(2, 3, generator=gen, dtype=F64))
    same_under_both_defaults(lambda: lf.to_matrix())
    same_under_both_defaults(lambda: LinearFrame.rigid_2d(0.3, [0.1, 0.2]).b)
    mu = ROBOT.exp(ROBOT.identity((3, 4), dtype=F64), 0.4 * torch.randn(3, 4, 7, generator=gen, dtype=F64))
    cov = random_spd(12, 7, gen).reshape(3, 4, 7, 7).to(F64)
    gs = Gaussian(ROBOT, mu, cov)
    fr = Frame.from_pose(ROBOT.exp(ROBOT.identity((4,), dtype=F64), 0.5 * torch.randn(4, 7, generator=gen, dtype=F64))[..., :7])

    def run():
        p = product(fr.apply_gaussian(gs[0]), gs[1], gs[2])
        return p.mean, p.cov, p.precision, p.precision_tril, p.log_prob(mu[0])
    same_under_both_defaults(run)


def test_recursions_criteria_decisions_and_batch_confidences(config):
    from quick_skills import quick_library
    from tptorch.experiments.scenes import box_pose, planning_scene
    from tptorch.manifolds import Euclidean
    from tptorch.models.hsmm import HSMMDynamics, forward_log, viterbi
    from tptorch.models.tp_gmm import TPGMM
    from tptorch.planning import load_task
    from tptorch.planning.batch import fixed_confidences
    from tptorch.planning.decision import DecisionRule
    from tptorch.settings import NUMERICS

    dyn = HSMMDynamics.left_to_right(3, torch.tensor([2.0, 3.0, 2.5], dtype=F64), torch.ones(3, dtype=F64))
    em = torch.randn(8, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    with mock.patch.object(NUMERICS, "compiled_kernels", False):  # the torch recursions
        same_under_both_defaults(lambda: forward_log(dyn, em))
        same_under_both_defaults(lambda: viterbi(dyn, em).states)
    x = torch.randn(50, 1, 2, generator=torch.Generator().manual_seed(1), dtype=F64)
    m = TPGMM(Euclidean(2), 2, 1).fit(x, init="kmeans", max_iter=30, generator=torch.Generator().manual_seed(0))
    same_under_both_defaults(lambda: (m.aic(x), m.bic(x)))
    rule = DecisionRule()
    same_under_both_defaults(lambda: rule.prefer_alternative(torch.tensor([5.0, -2.0], dtype=F64), [-5.5, -3.1234567891]))
    # (plain numbers for both sides, at the threshold: tests/test_reliability.py)
    task = load_task("configs/tasks/task2.yaml")
    robot, objects = planning_scene(config, box_pose(config, torch.tensor([0.45, 0.5], dtype=F64),
                                                     torch.tensor([0.1, -0.1], dtype=F64), torch.tensor([0.2, -0.3], dtype=F64)))
    same_under_both_defaults(lambda: fixed_confidences(task, quick_library(), robot, objects)[1])
