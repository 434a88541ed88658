"""Compile the numba kernels ahead of first use: ``python -m tptorch.warmup [--jobs 2]``.

numba compiles each kernel the first time a process calls it and caches the machine code on
disk (``tptorch/__pycache__``); every later process loads it from there. In a fresh checkout the
first calls therefore take seconds to minutes (the Gaussian product's kernel alone about half a
minute per manifold layout), and processes started at the same moment, such as a process pool's
workers or a test suite's, each compile the same kernels. This command compiles them once, the
groups below spread over ``--jobs`` processes, on tiny synthetic inputs of the types the library
passes (kernels met later with other array types still compile on demand). It prints one line
per group to stderr and exits 0; with numba missing or the kernels disabled it says so and
does nothing (errors and Ctrl-C as every command line here, :mod:`tptorch.cli`).
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from .cli import ArgumentParser, command


def _quaternions(n: int, gen):
    import torch

    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def _products(manifold, n: int = 4) -> None:
    """Products of two Gaussians mapped by frames (the frame rotation kernels too), converged and
    with a fixed number of iterations."""
    import torch

    from .frames import Frame
    from .gaussian import Gaussian, product

    gen = torch.Generator().manual_seed(0)
    dim = manifold.dim
    A = torch.randn(2, dim, dim, generator=gen, dtype=torch.float64)
    cov = 0.01 * (A @ A.transpose(-1, -2) / dim + torch.eye(dim, dtype=torch.float64))
    parts = []
    for _ in range(2):
        mean = _point(manifold, 2, gen)
        frame = Frame(0.1 * torch.randn(n, 1, 3, generator=gen, dtype=torch.float64), _quaternions(n, gen)[:, None])
        parts.append(frame.apply_gaussian(Gaussian(manifold, mean, cov, validate=False)))
    g = product(*parts)
    g.log_prob(g.mean)
    product(*parts, iterations=3)
    # frames of the batch's own shape, and one frame for a batch of Gaussians
    frame = Frame(0.1 * torch.randn(2, 3, generator=gen, dtype=torch.float64), _quaternions(2, gen))
    local = Gaussian(manifold, _point(manifold, 2, gen), cov, validate=False)
    frame.apply_gaussian(local).log_prob(local.mean)
    frame[0].apply_gaussian(local)
    frame.apply_inverse_gaussian(local)


def _point(manifold, n: int, gen):
    """``n`` points of a product of R^k and S^3 factors (the manifolds the kernels serve)."""
    import torch

    from .manifolds import UnitQuaternion

    factors = getattr(manifold, "factors", (manifold,))
    cols = []
    for f in factors:
        if isinstance(f, UnitQuaternion):
            cols.append(_quaternions(n, gen))
        else:
            cols.append(0.1 * torch.randn(n, f.dim, generator=gen, dtype=torch.float64))
    return torch.cat(cols, -1)


def _robot_products() -> None:
    from .manifolds import ROBOT

    _products(ROBOT)


def _pose_products() -> None:
    from .manifolds import POSE

    _products(POSE)


def _quaternion_products() -> None:
    from .manifolds import UnitQuaternion

    _products(UnitQuaternion())


def _models() -> None:
    """EM of a TP-HSMM on robot states and of a TP-GMM on poses (log maps, E- and M-step kernels),
    the HSMM recursions, and EM on R^n."""
    import torch

    from .manifolds import POSE, ROBOT
    from .models.gmm import GMM
    from .models.hsmm import forward_log, log_state_probabilities, viterbi
    from .models.tp_gmm import TPGMM
    from .models.tp_hsmm import TPHSMM

    gen = torch.Generator().manual_seed(0)
    sequences = []
    for _ in range(3):
        t = torch.linspace(0, 1, 40, dtype=torch.float64)[:, None]
        frames = [torch.cat([t * torch.randn(1, 3, generator=gen, dtype=torch.float64),
                             ROBOT.factors[1].exp(_quaternions(1, gen).expand(40, 4),
                                                  0.05 * torch.randn(40, 3, generator=gen, dtype=torch.float64)),
                             0.08 - 0.05 * t], -1) for _ in range(2)]
        sequences.append(torch.stack(frames, 1))  # (40, 2, 8)
    model = TPHSMM(ROBOT, 3, 2).fit(sequences, max_iter=3, generator=torch.Generator().manual_seed(0))
    TPHSMM.fit_select(ROBOT, sequences, [2, 3], max_iter=3, generator=torch.Generator().manual_seed(0))
    log_emission = torch.randn(40, 3, generator=gen, dtype=torch.float64)
    forward_log(model.dynamics, log_emission)
    viterbi(model.dynamics, log_emission)
    log_state_probabilities(model.dynamics, 40)
    poses = _point(POSE, 12, gen)
    x = torch.stack([poses, poses.flip(0)], 1)
    TPGMM(POSE, 2, 2).fit(x, init="kmeans", max_iter=3, generator=torch.Generator().manual_seed(0))
    TPGMM.fit_select(POSE, x, 2, [1, 2], max_iter=3, generator=torch.Generator().manual_seed(0))
    GMM(3, max_iter=3).fit(torch.randn(30, 4, generator=gen, dtype=torch.float64))


def _controller() -> None:
    """The simulation's compiled control period and inverse kinematics
    (:mod:`tptorch.sim._control_kernel`; neither PyBullet nor pytorch-kinematics is imported)."""
    import numpy as np

    from .sim import _control_kernel as ck

    pre = np.broadcast_to(np.eye(4), (7, 4, 4)).copy()
    pre[:, 2, 3] = 0.1
    post = np.eye(4)
    scalars = np.array([600.0, 49.0, 60.0, 5.0, 1.0, 0.5, 0.05, 30.0, 0.15, 1.0])
    joints = np.zeros((4, 7))
    joints[1], joints[2], joints[3] = -2.0, 2.0, 80.0
    q = np.full(9, 0.1)
    ref = np.array([[0.0, 0.0, 0.7]]), np.array([[1.0, 0.0, 0.0, 0.0]]), np.zeros((1, 6))
    pose, J, tau = np.empty(7), np.empty((6, 7)), np.empty(7)
    ck.tcp_pose(pre, post, q, pose, J)
    ck.impedance_step(pre, post, scalars, joints, q, np.zeros(9), np.zeros(9), *ref, 0, pose, J, tau)
    ck.inverse_kinematics(pre, post, ref[0][0], ref[1][0], q[:7].copy(), q[:7], joints[1], joints[2], 3)
    ck.widen_margins(pre, post, ref[0][0], ref[1][0], q[:7], joints[1], joints[2], 0.3, 3, np.empty(7))


#: (description, function): the groups, the longest to compile first (pool.map hands them out in order).
GROUPS = (
    ("Gaussian products on robot states", _robot_products),
    ("Gaussian products on poses", _pose_products),
    ("EM, log maps and HSMM recursions", _models),
    ("Gaussian products on S^3", _quaternion_products),
    ("simulation controller and inverse kinematics", _controller),
)


def _run(index: int) -> tuple[str, float]:
    import warnings

    import torch

    torch.set_num_threads(1)
    name, fn = GROUPS[index]
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # EM stopped after 3 iterations, and the like
        with torch.no_grad():
            fn()
    return name, time.perf_counter() - t


@command("python -m tptorch.warmup")
def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m tptorch.warmup", description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2, help="processes compiling at once (default: %(default)s)")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs: expected a positive number of processes, got {args.jobs}")
    from . import _kernels
    from .settings import NUMERICS

    if not (_kernels.AVAILABLE and NUMERICS.compiled_kernels):
        print("warmup: the compiled kernels are not in use (numba missing or disabled); nothing to do", file=sys.stderr)
        return 0
    t = time.perf_counter()
    jobs = min(args.jobs, len(GROUPS))
    if jobs == 1:
        _report(map(_run, range(len(GROUPS))))
    else:
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
            _report(pool.map(_run, range(len(GROUPS))))
    print(f"warmup: kernels compiled and cached in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return 0


def _report(results) -> None:
    for name, seconds in results:  # as each group finishes, in GROUPS' order
        print(f"warmup: {name}: {seconds:.1f} s", file=sys.stderr, flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
