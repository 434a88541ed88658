import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tptorch.frames import Frame
from tptorch.gaussian import Gaussian
from tptorch.manifolds import POSE, ROBOT
from conftest import random_quaternions, random_spd

# Every test here runs on the compiled kernels and on the torch path.
pytestmark = pytest.mark.usefixtures("both_paths")


def _pose(n, gen):
    return torch.cat([torch.randn(n, 3, generator=gen), random_quaternions(n, gen)], -1)


def test_apply_matches_scipy(gen):
    f = Frame.from_pose(_pose(10, gen))
    local = _pose(10, gen)
    world = f.apply(local)
    R = Rotation.from_quat(f.rotation.numpy()[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(world[:, :3].numpy(), R.apply(local[:, :3].numpy()) + f.position.numpy(), atol=1e-12)
    expected_q = (R * Rotation.from_quat(local[:, [4, 5, 6, 3]].numpy())).as_quat()[:, [3, 0, 1, 2]]
    assert torch.allclose(POSE.dist(world, torch.cat([world[:, :3], torch.from_numpy(expected_q)], -1)), torch.zeros(10), atol=1e-7)


def test_inverse_and_compose(gen):
    f, g = Frame.from_pose(_pose(5, gen)), Frame.from_pose(_pose(5, gen))
    x = _pose(5, gen)
    assert torch.allclose(POSE.dist(f.apply_inverse(f.apply(x)), x), torch.zeros(5), atol=1e-7)
    assert torch.allclose(POSE.dist(f.compose(g).apply(x), f.apply(g.apply(x))), torch.zeros(5), atol=1e-7)
    ident = f.compose(f.inverse())
    assert torch.allclose(ident.position, torch.zeros(5, 3), atol=1e-12)
    assert torch.allclose(ident.rotation[:, 0].abs(), torch.ones(5), atol=1e-12)


def test_robot_state_gripper_untouched(gen):
    f = Frame.from_pose(_pose(3, gen))
    x = torch.cat([_pose(3, gen), torch.tensor([[0.01], [0.04], [0.08]])], -1)
    y = f.apply(x)
    assert y.shape == (3, 8)
    assert torch.equal(y[:, 7], x[:, 7])
    assert torch.allclose(y[:, :7], f.apply(x[:, :7]))


def test_gaussian_transform_is_pushforward(gen):
    """The density of the transformed Gaussian at f(x) equals the original density at x (rigid maps)."""
    f = Frame.from_pose(_pose(4, gen))
    g = Gaussian(ROBOT, torch.cat([_pose(4, gen), torch.rand(4, 1, generator=gen)], -1), random_spd(4, 7, gen, 0.1))
    x = torch.cat([_pose(4, gen), torch.rand(4, 1, generator=gen)], -1)
    assert torch.allclose(g.transform(f).log_prob(f.apply(x)), g.log_prob(x), atol=1e-9)
    back = f.apply_inverse_gaussian(g.transform(f))
    assert torch.allclose(back.cov, g.cov, atol=1e-12)
    g.precision
    assert torch.allclose(g.transform(f).precision, torch.linalg.inv(g.transform(f).cov), atol=1e-8)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="pose: expected shape"):
        Frame.from_pose(torch.zeros(6))
    with pytest.raises(ValueError, match="rotation: quaternions must have unit norm"):
        Frame.from_pose(torch.tensor([0, 0, 0, 0.5, 0, 0, 0]))
    f = Frame.identity()
    with pytest.raises(ValueError, match="trailing size"):
        f.apply(torch.zeros(5))
