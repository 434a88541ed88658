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


@pytest.mark.parametrize("manifold", [ROBOT, POSE], ids=["robot", "pose"])
@pytest.mark.parametrize("iterations", [None, 2])
@pytest.mark.filterwarnings("ignore:Gaussian product")  # random frames: some means beyond a cut locus
def test_mapped_product_equals_the_product_of_mapped_gaussians(manifold, iterations, gen, monkeypatch):
    """mapped_product writes the mapped factors straight into the product's input where the
    kernels serve them: the same means and precisions, to the bit, as product() of
    apply_gaussian's results; also where a factor's covariance is mapped (one scene: then it
    takes that path itself) and with three factors, one of them precision-given."""
    from tptorch import frames as frames_module
    from tptorch import gaussian as gaussian_module
    from tptorch.gaussian import product
    from tptorch.settings import NUMERICS

    K, D = 4, manifold.dim
    pts = lambda n: torch.cat([_pose(n, gen)] + ([torch.rand(n, 1, generator=gen) * 0.08] if D == 7 else []), -1)
    locals_ = [Gaussian(manifold, pts(K), random_spd(K, D, gen, 0.05)) for _ in range(3)]
    locals_[2] = Gaussian(manifold, locals_[2].mean, None, precision=locals_[2].precision, validate=False)
    calls = []  # product() calls inside mapped_product: none where it fused
    real = gaussian_module.product
    monkeypatch.setattr(gaussian_module, "product", lambda *a, **k: calls.append(1) or real(*a, **k))
    for B, F in ((6, 2), (6, 3), (1, 2)):
        fs = [Frame.from_pose(_pose(B, gen)).unsqueeze(-1) for _ in range(F)]
        pairs = list(zip(fs, [Gaussian(manifold, g.mean, g._cov, precision=g._precision, validate=False)
                              for g in locals_[:F]]))
        calls.clear()
        got = frames_module.mapped_product(pairs, iterations=iterations)
        fused = not calls
        want = product(*[f.apply_gaussian(g) for f, g in pairs], iterations=iterations)
        assert got.mean.shape == (B, K, manifold.ambient_dim) and got.precision.shape == (B, K, D, D)
        assert torch.equal(got.mean, want.mean) and torch.equal(got.precision, want.precision)
        assert torch.equal(got.precision_tril, want.precision_tril)
        # fused on the compiled path for batches of scenes; one scene maps covariances (K ≥ 1)
        assert fused == (NUMERICS.compiled_kernels and B > K)
