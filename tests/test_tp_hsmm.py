"""Tests of tptorch.models.tp_hsmm: recovery of a known TP-HSMM on the robot manifold, the forward
variable against brute-force enumeration, monotone state sequences, errors."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from tptorch.frames import Frame
from tptorch.gaussian import Gaussian
from tptorch.manifolds import ROBOT
from tptorch.manifolds.quaternion import rotvec_to_quat
from tptorch.models.hsmm import HSMMDynamics
from tptorch.models.tp_gmm import TPGMMParameters
from tptorch.models.tp_hsmm import TPHSMM

# Two cores shared by several test runs: more than one intra-op thread only adds contention.
torch.set_num_threads(1)

K_TRUE = 3
DUR_MEAN = torch.tensor([20.0, 30.0, 25.0])
DUR_STD = torch.tensor([2.0, 3.0, 2.0])


def _pose(pos, rotvec):
    return torch.cat([torch.as_tensor(pos, dtype=torch.float64), rotvec_to_quat(torch.as_tensor(rotvec, dtype=torch.float64))])


def _truth():
    means = torch.stack([
        torch.cat([_pose([0.0, 0.0, 0.2], [0.0, 0.0, 0.0]), torch.tensor([0.08])]),
        torch.cat([_pose([0.2, 0.0, 0.1], [0.0, 0.5, 0.0]), torch.tensor([0.08])]),
        torch.cat([_pose([0.2, 0.2, 0.0], [0.3, 0.5, 0.2]), torch.tensor([0.02])]),
    ])
    std = torch.tensor([0.005] * 3 + [0.05] * 3 + [0.002])
    covs = torch.diag_embed(std**2).expand(K_TRUE, 7, 7).clone()
    G = Frame.from_pose(_pose([0.3, -0.1, 0.05], [0.0, 0.0, 0.8]))  # frame B = A ∘ G
    return means, covs, G


def _sample(M, gen):
    means, covs, G = _truth()
    local = Gaussian(ROBOT, means, covs)
    seqs = []
    for _ in range(M):
        durations = (DUR_MEAN + DUR_STD * torch.randn(K_TRUE, generator=gen)).round().clamp(min=2).long()
        states = torch.repeat_interleave(torch.arange(K_TRUE), durations)
        xa = local.sample(int(states.shape[0]), generator=gen)[torch.arange(states.shape[0]), states]  # (T, 8)
        A = Frame.from_pose(_pose(torch.rand(3, generator=gen) - 0.5, 2 * torch.randn(3, generator=gen)))
        world = A.apply(xa)
        B = A.compose(G)
        seqs.append(torch.stack([A.apply_inverse(world), B.apply_inverse(world)], 1))
    return seqs


@pytest.fixture(scope="module")
def fitted():
    gen = torch.Generator().manual_seed(7)
    seqs = _sample(12, gen)
    model = TPHSMM(ROBOT, K_TRUE, 2).fit(seqs, subsample=2)
    return model, seqs


def test_recovers_known_model(fitted):
    model, _ = fitted
    means, covs, G = _truth()
    mu = model.gmm.means
    # frame A: the generating Gaussians (~120 samples per state after subsampling: standard
    # errors 0.5 mm and 0.005 rad; bounds at ~4-5 of them)
    err = ROBOT.log(means, mu[:, 0])
    assert float(err[:, :3].abs().max()) < 2e-3 and float(err[:, 3:6].norm(dim=-1).max()) < 0.025
    torch.testing.assert_close(model.gmm.covs[:, 0].diagonal(dim1=-2, dim2=-1),
                               covs.diagonal(dim1=-2, dim2=-1), rtol=0.35, atol=2e-6)
    # frame B sees the same Gaussians through G⁻¹
    expected_b = G.apply_inverse_gaussian(Gaussian(ROBOT, means, covs))
    err = ROBOT.log(expected_b.mean, mu[:, 1])
    assert float(err[:, :3].norm(dim=-1).max()) < 5e-3 and float(err[:, 3:6].norm(dim=-1).max()) < 0.025
    torch.testing.assert_close(model.gmm.log_weights.exp(), DUR_MEAN / DUR_MEAN.sum(), atol=0.05, rtol=0)
    # durations (50 Hz steps) and a left-to-right chain
    torch.testing.assert_close(model.dynamics.duration_mean, DUR_MEAN, atol=2.0, rtol=0)
    assert model.dynamics.is_left_to_right
    assert float(model.dynamics.log_initial.exp()[0]) > 0.99


def test_training_state_sequences_are_monotone(fitted):
    model, seqs = fitted
    for s in seqs:
        states = model.state_sequence(s)
        assert states[0] == 0 and states[-1] == K_TRUE - 1
        assert bool((states.diff() >= 0).all())
        horizon = model.most_likely_states(s.shape[0])
        assert bool((horizon.diff() >= 0).all())


def _brute_force_alpha(init, trans, dur_pmf, emission, t_end, state):
    """α_t(i) by enumerating every segmentation whose last segment (state i) ends at t_end."""
    K, D = dur_pmf.shape
    total = 0.0
    for n_seg in range(1, t_end + 1):
        for durs in itertools.product(range(1, D + 1), repeat=n_seg):
            if sum(durs) != t_end:
                continue
            for states in itertools.product(range(K), repeat=n_seg):
                if states[-1] != state:
                    continue
                p = float(init[states[0]])
                t = 0
                for j, (s, d) in enumerate(zip(states, durs)):
                    if j > 0:
                        p *= float(trans[states[j - 1], s])
                    p *= float(dur_pmf[s, d - 1])
                    for _ in range(d):
                        p *= math.exp(float(emission[t, s]))
                        t += 1
                total += p
    return total


def test_forward_variable_equals_brute_force(gen):
    # tiny TP-HSMM on R^3 × S^3 × R: 2 states, 2 frames, 4 time steps
    K, P, T = 2, 2, 4
    model = TPHSMM(ROBOT, K, P)
    mu = ROBOT.exp(ROBOT.identity((K, P)), 0.3 * torch.randn(K, P, 7, generator=gen))
    covs = torch.diag_embed(torch.rand(K, P, 7, generator=gen) + 0.5)
    model.gmm.set_parameters(TPGMMParameters(torch.tensor([0.4, 0.6]).log(), mu, covs))
    model.dynamics = HSMMDynamics.from_probabilities([0.7, 0.3], [[0.0, 1.0], [0.0, 0.0]], [1.5, 2.0], [1.0, 1.0])
    x = ROBOT.exp(ROBOT.identity((T, P)), 0.3 * torch.randn(T, P, 7, generator=gen))
    log_alpha = model.forward_log(x, max_duration=3)
    emission = model.log_emission(x)
    init = model.dynamics.log_initial.exp()
    trans = model.dynamics.log_transition.exp()
    pmf = model.dynamics.log_duration_probabilities(3).exp()
    for t in range(1, T + 1):
        for i in range(K):
            bf = _brute_force_alpha(init, trans, pmf, emission, t, i)
            if bf == 0.0:
                assert log_alpha[t - 1, i] == -math.inf
            else:
                assert float(log_alpha[t - 1, i]) == pytest.approx(math.log(bf), abs=1e-10)
    # the emission is the product over frames of the frame-local densities
    g = Gaussian(ROBOT, mu, covs)
    ref = g.log_prob(x[:, None]).sum(-1)  # (T, K)
    torch.testing.assert_close(emission, ref, atol=1e-10, rtol=0)


def test_bad_sequences_raise():
    model = TPHSMM(ROBOT, 3, 2)
    with pytest.raises(ValueError, match="sequences: expected a non-empty list"):
        model.fit(torch.zeros(5, 2, 8))
    with pytest.raises(ValueError, match=r"sequences\[0\]: expected shape"):
        model.fit([torch.zeros(5, 3)])
    with pytest.raises(ValueError, match="fewer than K = 3 samples"):
        model.fit([ROBOT.identity((8, 2))], subsample=5)
    bad = ROBOT.identity((30, 2)).clone()
    bad[4, 1, 3] = 3.0
    with pytest.raises(ValueError, match="unit norm"):
        model.fit([bad])


def test_em_on_shipped_demonstrations_is_monotone():
    """Every candidate K of a real skill (grasp_side: robot manifold, three frames): the mean
    log-likelihood never decreases over the EM iterations (generalised EM step on S^3; before
    it, the tangent-space M-step dipped by up to 0.02 nats per sample here)."""
    from pathlib import Path

    from tptorch import data
    from tptorch.skill import Skill, SkillSpec

    root = Path(__file__).resolve().parents[1]
    spec = SkillSpec.from_config(root / "configs" / "skills" / "grasp_side.yaml")
    _, report = Skill.fit(spec, data.load(root / "assets" / "demos" / "grasp_side.npz"),
                          candidates=list(range(3, 13)), tol=1e-6, max_iter=200)
    history = report["loglik_history"]  # (iterations, candidates, restarts)
    assert history.shape[0] > 5
    assert bool((history.diff(dim=0) >= -1e-12).all()), float(history.diff(dim=0).min())
    assert bool((history[-1] > history[0]).all())


def test_default_topology_is_left_to_right(fitted):
    """fit_dynamics and from_mixture default to the left-to-right topology (the one fit uses)."""
    model, seqs = fitted
    a, b = model.fit_dynamics(seqs), model.fit_dynamics(seqs, topology="left_to_right")
    assert torch.equal(a.log_transition, b.log_transition) and torch.equal(a.duration_mean, b.duration_mean)
    lower = torch.ones_like(a.log_transition, dtype=torch.bool).tril()
    assert bool(torch.isinf(a.log_transition[lower]).all())  # no transition back or to itself
    x = torch.cat(seqs)
    phase = torch.cat([torch.arange(s.shape[0], dtype=x.dtype) / s.shape[0] for s in seqs])
    m = TPHSMM.from_mixture(model.gmm, x, phase, seqs)
    assert torch.equal(m.dynamics.log_transition, model.fit_dynamics(seqs, topology="left_to_right").log_transition)
