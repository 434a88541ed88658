"""Tests of tptorch.models.conditions: precondition/effect Gaussians equal sample statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tptorch.frames import Frame
from tptorch.gaussian import Gaussian
from tptorch.manifolds import POSE
from tptorch.models.conditions import ConditionRegularization, EffectModel, PreconditionModel

torch.set_num_threads(1)

NONE = ConditionRegularization(position=0.0, orientation=0.0, shrinkage=0.0)


def _poses(M, gen, spread=0.3):
    q = torch.randn(M, 4, generator=gen)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.cat([spread * torch.randn(M, 3, generator=gen), q], -1)


def test_precondition_equals_sample_statistics(gen):
    M = 10
    frames = {"b": _poses(M, gen), "r": _poses(M, gen)}
    o = _poses(M, gen)
    model = PreconditionModel(["o"], ["b", "r"]).fit({"o": o}, frames, regularization=NONE)
    assert model.pairs == [("o", "b"), ("o", "r")]
    for i, p in enumerate(["b", "r"]):
        # position block: plain sample statistics of R_pᵀ (x_o − x_p) on R^3 (numpy, ddof = 0)
        R = Frame.from_pose(frames[p]).rotation_matrix.numpy()
        rel = np.einsum("mji,mj->mi", R, (o[:, :3] - frames[p][:, :3]).numpy())
        np.testing.assert_allclose(model.means[i, :3].numpy(), rel.mean(0), atol=1e-12)
        np.testing.assert_allclose(model.covs[i, :3, :3].numpy(), np.cov(rel.T, bias=True), atol=1e-12)
        # the whole 6-D Gaussian: the manifold MLE of the local poses
        ref = Gaussian.fit(POSE, Frame.from_pose(frames[p]).apply_inverse(o), ridge=0.0)
        torch.testing.assert_close(model.covs[i], ref.cov, atol=1e-9, rtol=0)  # Karcher iterations stop at 1e-10
        assert float(POSE.dist(model.means[i], ref.mean)) < 1e-10


def test_effect_in_initial_frames_and_regularisation(gen):
    M = 7
    frames = {"o": _poses(M, gen), "r": _poses(M, gen)}
    final = _poses(M, gen)
    reg = ConditionRegularization(position=1e-4, orientation=1e-2, shrinkage=0.25)
    model = EffectModel(["o"], ["o", "r"]).fit({"o": final}, frames, regularization=reg)
    assert model.pairs == [("o", "o"), ("o", "r")]
    S = Gaussian.fit(POSE, Frame.from_pose(frames["r"]).apply_inverse(final), ridge=0.0).cov
    expected = 0.75 * S + 0.25 * torch.diag(torch.diagonal(S)) + torch.diag(torch.tensor([1e-4] * 3 + [1e-2] * 3))
    torch.testing.assert_close(model.covs[1], expected, atol=1e-9, rtol=0)
    # one frame: the world Gaussian is the local one mapped by the frame
    only_r = EffectModel(["o"], ["r"]).fit({"o": final}, frames)
    F = Frame.from_pose(frames["r"][:3])
    w = only_r.world("o", {"r": F})
    direct = F.apply_gaussian(Gaussian(POSE, only_r.means[0], only_r.covs[0]))
    torch.testing.assert_close(w.cov, direct.cov, atol=1e-10, rtol=0)
    assert float(POSE.dist(w.mean, direct.mean).max()) < 1e-10


def test_bad_input_raises(gen):
    frames = {"r": _poses(2, gen)}
    with pytest.raises(ValueError, match="2 demonstrations cannot support"):
        PreconditionModel(["o"], ["r"]).fit({"o": _poses(2, gen)}, frames)
    frames = {"r": _poses(5, gen)}
    bad = _poses(5, gen)
    bad[1, 4] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        PreconditionModel(["o"], ["r"]).fit({"o": bad}, frames)
    bad = _poses(5, gen)
    bad[1, 3:] *= 1.5
    with pytest.raises(ValueError, match="unit norm"):
        PreconditionModel(["o"], ["r"]).fit({"o": bad}, frames)
    with pytest.raises(ValueError, match="missing pose of 'o'"):
        PreconditionModel(["o"], ["r"]).fit({}, frames)
    with pytest.raises(ValueError, match="shrinkage"):
        PreconditionModel(["o"], ["r"]).fit({"o": _poses(5, gen)}, frames,
                                            regularization=ConditionRegularization(shrinkage=2.0))


def test_local_gaussians_are_remembered_until_the_buffers_change(gen):
    """local() keeps its Gaussians (with their precisions) between calls, and follows every
    change of ``means`` and ``covs``: written in place (as load_state_dict does), replaced, or
    refitted; the world Gaussian of one scene then equals a fresh model's."""
    M = 8
    frames = {"b": _poses(M, gen), "r": _poses(M, gen)}
    model = PreconditionModel(["o"], ["b", "r"]).fit({"o": _poses(M, gen)}, frames)
    first = model.local("o")
    assert [p for p, _ in first] == ["b", "r"]
    assert all(a is b for (_, a), (_, b) in zip(first, model.local("o")))
    for i, (_, g) in enumerate(first):
        torch.testing.assert_close(g.precision, torch.linalg.inv(model.covs[i]), rtol=1e-9, atol=1e-9)

    def check_current():
        for i, (_, g) in enumerate(model.local("o")):
            torch.testing.assert_close(g.mean, model.means[i], rtol=0, atol=0)
            torch.testing.assert_close(g.precision, torch.linalg.inv(model.covs[i]), rtol=1e-9, atol=1e-9)

    other = PreconditionModel(["o"], ["b", "r"]).fit({"o": _poses(M, gen)}, frames)
    model.load_state_dict(other.state_dict())  # in place
    check_current()
    model.covs = model.covs * 2.0  # replaced
    check_current()
    model.fit({"o": _poses(M, gen)}, frames)  # refitted
    check_current()
    scene = {p: Frame.from_pose(f[:1]) for p, f in frames.items()}
    fresh = PreconditionModel(["o"], ["b", "r"])
    fresh.load_state_dict(model.state_dict())
    a, b = model.world("o", scene), fresh.world("o", scene)
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=0)
    torch.testing.assert_close(a.precision, b.precision, rtol=0, atol=0)
