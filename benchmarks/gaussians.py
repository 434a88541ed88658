"""Throughput of Gaussian products on the robot manifold R^3 × S^3 × R.

Each configuration: two local Gaussians (as in one TP-HSMM component seen from two frames), each
first moved to the world by its own frame, then multiplied (iterative product to tolerance).
Frames are drawn so that the two world means disagree by a random rigid error (positions ~5 cm,
rotations ~0.5 rad), like a model evaluated in scenes it was not demonstrated in; a second
scenario uses independent, uniformly random frames (world means up to π apart).

Baseline: the same algorithm (Newton on the product's fixed-point equation) in a plain numpy loop, one configuration at a time (the shape of
code that evaluates scenes one by one), measured on a subset in the same run.

``products_per_s``: the library's default (the product kernel on the calling thread;
``TPTORCH_PARALLEL_PRODUCTS=2`` runs it on two threads), ``products_per_cpu_s`` the same per second
of process CPU time (steadier on a shared machine). ``beyond_cut_locus``:
products whose mean lies beyond a factor's cut locus (solved on the continued branch, see
``tptorch.gaussian.product``); ``not_converged``: products where nothing converged. Prints one
JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from tptorch.frames import Frame
from tptorch.gaussian import PRODUCT_STATS, Gaussian, product
from tptorch.manifolds import ROBOT, rotvec_to_quat


def _random_quaternions(n, g):
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def make_problem(n: int, seed: int, scenario: str):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(2, 7, 7, generator=g, dtype=torch.float64)
    scales = torch.tensor([1e-4, 1e-4, 1e-4, 0.02, 0.02, 0.02, 1e-4], dtype=torch.float64).sqrt()
    cov = scales[:, None] * (A @ A.transpose(-1, -2) / 7 + 0.2 * torch.eye(7)) * scales[None, :]
    means = torch.cat([torch.randn(2, 3, generator=g) * 0.1, _random_quaternions(2, g), torch.full((2, 1), 0.04)], -1)
    local = [Gaussian(ROBOT, means[i], cov[i]) for i in range(2)]
    f1 = Frame(torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.5, _random_quaternions(n, g))
    if scenario == "random":
        f2 = Frame(torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.5, _random_quaternions(n, g))
    else:
        # f2 ∘ local2 = Δ ∘ f1 ∘ local1 with a random rigid error Δ.
        delta = Frame(torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.05,
                      rotvec_to_quat(torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.5))
        la, lb = Frame.from_pose(means[0, :7]), Frame.from_pose(means[1, :7])
        f2 = delta.compose(f1).compose(la).compose(lb.inverse())
    return local, (f1, f2)


def batched(local, frames):
    return product(local[0].transform(frames[0]), local[1].transform(frames[1]))


# ---- numpy baseline: one configuration at a time -----------------------------------------
def _np_log_q(x, y):  # world rotation vector of y relative to x (w-x-y-z)
    rx = Rotation.from_quat(x[[1, 2, 3, 0]])
    ry = Rotation.from_quat(y[[1, 2, 3, 0]])
    return (ry * rx.inv()).as_rotvec()


def _np_exp_q(x, v):
    q = (Rotation.from_rotvec(v) * Rotation.from_quat(x[[1, 2, 3, 0]])).as_quat()
    return q[[3, 0, 1, 2]]


def _np_log(x, y):
    return np.concatenate([y[:3] - x[:3], _np_log_q(x[3:7], y[3:7]), y[7:] - x[7:]])


def _np_exp(x, v):
    return np.concatenate([x[:3] + v[:3], _np_exp_q(x[3:7], v[3:6]), x[7:] + v[6:]])


def _np_hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _np_jl(v, inverse=False):
    th = np.linalg.norm(v)
    H = _np_hat(v)
    if th < 1e-6:
        return np.eye(3) + (-0.5 if inverse else 0.5) * H + (1 / 12 if inverse else 1 / 6) * H @ H
    if inverse:
        return np.eye(3) - 0.5 * H + (1 / th**2 - (1 + np.cos(th)) / (2 * th * np.sin(th))) * H @ H
    return np.eye(3) + (1 - np.cos(th)) / th**2 * H + (th - np.sin(th)) / th**3 * H @ H


def numpy_loop(local, frames, n, tol=1e-10, max_iter=50):
    """The same algorithm as tptorch.gaussian.product (Newton on the fixed-point equation), one
    configuration at a time with numpy/scipy."""
    m_loc = [g.mean.numpy() for g in local]
    P_loc = [np.linalg.inv(g.cov.numpy()) for g in local]
    pos = [f.position.numpy() for f in frames]
    rot = [f.rotation.numpy() for f in frames]
    out = np.empty((n, 8))
    for i in range(n):
        ms, Ps = [], []
        for k in range(2):
            R = Rotation.from_quat(rot[k][i][[1, 2, 3, 0]])
            m = m_loc[k]
            q = (R * Rotation.from_quat(m[[4, 5, 6, 3]])).as_quat()[[3, 0, 1, 2]]
            ms.append(np.concatenate([R.apply(m[:3]) + pos[k][i], q, m[7:]]))
            A = np.eye(7)
            A[:3, :3] = A[3:6, 3:6] = R.as_matrix()
            Ps.append(A @ P_loc[k] @ A.T)
        mu = ms[0]
        best, stalled = np.inf, 0
        for _ in range(max_iter):
            H = np.zeros((7, 7))
            G = np.zeros(7)
            for m, P in zip(ms, Ps):
                r = _np_log(m, mu)
                w = P @ r
                T = np.eye(7)
                T[3:6, 3:6] = Rotation.from_rotvec(0.5 * r[3:6]).as_matrix()
                J = np.eye(7)
                J[3:6, 3:6] = _np_jl(r[3:6], inverse=True)
                Hp = T @ P @ J
                Hp[3:6, 3:6] += -0.5 * _np_hat(T[3:6, 3:6] @ w[3:6]) @ _np_jl(0.5 * r[3:6]) @ J[3:6, 3:6]
                H += Hp
                G += T @ w
            step = -np.linalg.solve(H, G)
            rn = np.linalg.norm(step[3:6])
            if rn > np.pi / 2:
                step[3:6] *= (np.pi / 2) / rn
            size = np.abs(step).max()
            if size < tol:
                break
            stalled = 0 if size < 0.5 * best else stalled + 1
            best = min(best, size)
            if stalled >= 4:
                break
            mu = _np_exp(mu, step)
        out[i] = mu
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="configurations per batched call")
    ap.add_argument("--baseline-n", type=int, default=500, help="configurations timed in the numpy loop")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    result = {"n": args.n, "manifold": str(ROBOT), "torch_threads": torch.get_num_threads(),
              "product_threads": os.environ.get("TPTORCH_PARALLEL_PRODUCTS", "1") or "1"}
    for scenario in ("disagreeing", "random"):
        local, frames = make_problem(args.n, 0, scenario)
        for g in local:
            g.precision  # local precisions are model statistics, computed once
        batched(local, frames)  # warm-up
        times = []
        key = "" if scenario == "disagreeing" else "random_frames_"
        PRODUCT_STATS.reset()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            batched(local, frames)
        # Entries where Newton stalled and a fallback took over, those solved with a factor's log
        # continued across its cut locus (no principal fixed point), and those where nothing converged.
        result[f"{key}fallback"] = PRODUCT_STATS.fallback
        result[f"{key}beyond_cut_locus"] = PRODUCT_STATS.beyond_cut_locus
        result[f"{key}not_converged"] = PRODUCT_STATS.not_converged
        warnings.simplefilter("ignore")
        cpu = []
        for _ in range(args.repeats):
            t, c = time.perf_counter(), time.process_time()
            p = batched(local, frames)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        best = min(times)
        # Per second of this process's CPU time: less sensitive to other processes sharing the
        # cores than the wall-clock rate.
        result[f"{key}products_per_cpu_s"] = round(args.n / min(cpu))
        t = time.perf_counter()
        ref = numpy_loop(local, frames, args.baseline_n)
        loop_s = time.perf_counter() - t
        diff = ROBOT.dist(p.mean[: args.baseline_n], torch.from_numpy(ref))
        result[f"{key}products_per_s"] = round(args.n / best)
        result[f"{key}baseline_products_per_s"] = round(args.baseline_n / loop_s)
        result[f"{key}speedup"] = round((args.n / best) / (args.baseline_n / loop_s), 1)
        result[f"{key}agree_with_baseline_fraction"] = float((diff < 1e-6).double().mean())
        result[f"{key}median_mean_difference_vs_baseline"] = float(diff.median())
    print(json.dumps(result))


if __name__ == "__main__":
    main()
