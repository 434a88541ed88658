import pytest
import torch

torch.set_default_dtype(torch.float64)
# Small batched ops: one intra-op thread is faster than two on a loaded 2-core machine.
torch.set_num_threads(1)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def random_quaternions(n, generator, dtype=torch.float64):
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    return q / q.norm(dim=-1, keepdim=True)


def random_spd(n, d, generator, scale=1.0):
    A = torch.randn(n, d, d, generator=generator)
    return scale * (A @ A.transpose(-1, -2) / d + 0.1 * torch.eye(d))


@pytest.fixture(params=["compiled", "torch"])
def both_paths(request, monkeypatch):
    """Run a test with the compiled kernels (tptorch._kernels) and again on the torch path."""
    from tptorch.settings import NUMERICS

    monkeypatch.setattr(NUMERICS, "compiled_kernels", request.param == "compiled")
    return request.param
