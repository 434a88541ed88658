"""Training benchmark: the whole skill library, and one EM iteration against scikit-learn.

Prints ONE JSON line:

- ``library_train_s``: training of all five skills of ``assets/demos/`` (model selection over the
  candidate K included), ``per_skill_s`` and ``chosen_k`` per skill; when ``assets/demos`` holds no
  ``*.npz`` the run uses synthetic demonstrations (counts as in the paper's Fig. 2) and says so in
  ``demos_source``;
- ``tphsmm_fit_s``: one TP-HSMM fit on the robot manifold, 15 demonstrations × 200 steps, 2
  frames, K = 18 (synthetic smooth trajectories; ``tphsmm_fit_cpu_s`` its CPU time), with
  scikit-learn's GaussianMixture on the same 3000 samples flattened to R^16 as an anchor in the
  same run (``sklearn_gmm_fit_same_samples_s``);
- ``em_iter_ms``: one EM iteration (E-step + M-step) of the Euclidean special case, N = 3000,
  D = 7, K = 18, full covariances, and ``sklearn_em_iter_ms``: one iteration of
  ``sklearn.mixture.GaussianMixture`` on the same data, size and starting parameters (its
  ``_e_step`` + ``_m_step``, the body of its EM loop), timed in alternation in the same run
  (minima of the wall time over ``--repeats`` iterations each); ``em_speedup_vs_sklearn`` is the
  ratio of the minima of their thread CPU times (robust to load, see :func:`time_em`), with the
  wall-time ratios, medians, the load average and the BLAS thread counts alongside.

Both libraries run single-threaded (``torch.set_num_threads(1)``; ``OMP_NUM_THREADS``,
``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` = 1 for NumPy's BLAS, reported as
``em_blas_threads``; our compiled kernels are serial): on the 2 shared cores of the dev machine
extra threads only add contention.

Usage: ``python benchmarks/train.py [--demos assets/demos] [--repeats 200] [--parts library,em,tphsmm]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import json
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tptorch.data import Demonstration, load_library  # noqa: E402
from tptorch.manifolds import Euclidean  # noqa: E402
from tptorch.manifolds.quaternion import quat_multiply, rotvec_to_quat  # noqa: E402
from tptorch.models.tp_gmm import TPGMM, e_step, m_step  # noqa: E402
from tptorch.skill import Skill, SkillSpec  # noqa: E402

#: skill → (O_a, F_a, TP_a, number of demonstrations in the paper).
LIBRARY = {
    "grasp_top": (("o",), (), ("o", "r"), 9),
    "grasp_side": (("o",), (), ("o", "r"), 7),
    "translate": (("o",), ("d",), ("d", "r"), 15),
    "insert": (("o", "b1"), (), ("b1", "r"), 9),
    "drop": (("o", "b2"), (), ("b2", "r"), 6),
}


def _yaw(a):
    return rotvec_to_quat(torch.tensor([0.0, 0.0, float(a)]))


def _smooth(a, b, n):
    s = 0.5 - 0.5 * torch.cos(math.pi * torch.linspace(0, 1, n))[:, None]
    return a + s * (b - a)


def synthetic_demos(name, M, gen):
    """Scripted stand-ins (start → approach the skill's target frame → act → retreat), 50 Hz."""
    objects, free, frames, _ = LIBRARY[name]
    target_name = frames[0]
    down = torch.tensor([0.0, 1.0, 0.0, 0.0])
    demos = []
    for _ in range(M):
        u = lambda *s: torch.rand(*s, generator=gen)
        scene = {n: torch.cat([torch.tensor([0.3, -0.3, 0.0]) + torch.tensor([0.3, 0.6, 0.05]) * u(3),
                               _yaw((u(1).item() - 0.5) * 1.5)]) for n in (*objects, *free)}
        target = scene[target_name]
        start = torch.tensor([0.3, -0.1, 0.3]) + torch.tensor([0.2, 0.3, 0.1]) * u(3)
        q0 = quat_multiply(_yaw(u(1).item() - 0.5), down)
        q1 = quat_multiply(target[3:], down)
        n = [int(40 + 30 * u(1).item()), int(25 + 10 * u(1).item()), 15, int(25 + 10 * u(1).item())]
        above = target[:3] + torch.tensor([0.0, 0.0, 0.1])
        pos = torch.cat([_smooth(start, above, n[0]), _smooth(above, target[:3], n[1]),
                         target[:3].expand(n[2], 3), _smooth(target[:3], above, n[3])])
        pos = pos + 1e-3 * torch.randn(pos.shape, generator=gen)
        from tptorch.manifolds import UnitQuaternion
        S = UnitQuaternion()
        s = (0.5 - 0.5 * torch.cos(math.pi * torch.linspace(0, 1, n[0])))[:, None]
        quat = torch.cat([S.exp(q0.expand(n[0], 4), s * S.log(q0, q1)), q1.expand(sum(n[1:]), 4)])
        g0, g1 = (0.08, 0.03) if name.startswith("grasp") else (0.03, 0.08)
        grip = torch.cat([torch.full((n[0] + n[1], 1), g0), _smooth(torch.tensor([g0]), torch.tensor([g1]), n[2]),
                          torch.full((n[3], 1), g1)])
        robot = torch.cat([pos, quat, grip], -1)
        T = robot.shape[0]
        traj = {o: scene[o].expand(T, 7).clone() for o in objects}
        if target_name != "o":  # the object travels with the hand and ends at the target
            traj["o"] = torch.cat([pos, quat_multiply(quat, down.expand(T, 4))], -1)
            traj["o"][-n[3]:] = traj["o"][-n[3]]
        demos.append(Demonstration(name, robot, traj, 50.0, free_parameters={d: scene[d] for d in free}))
    return demos


def time_library(demos_dir: Path):
    files = sorted(demos_dir.glob("*.npz")) if demos_dir.exists() else []
    if files:
        library = load_library(demos_dir)
        source = str(demos_dir)
    else:
        gen = torch.Generator().manual_seed(0)
        library = {name: synthetic_demos(name, spec[3], gen) for name, spec in LIBRARY.items()}
        source = f"synthetic (no *.npz in {demos_dir})"
    per_skill, chosen_k, n_demos = {}, {}, {}
    t0 = time.perf_counter()
    for name, (objects, free, frames, _) in LIBRARY.items():
        if name not in library:
            continue
        # The shipped specs (configs/skills) for the shipped demonstrations; LIBRARY's for synthetic ones.
        config = ROOT / "configs" / "skills" / f"{name}.yaml"
        options = {}
        if files and config.exists():
            spec = SkillSpec.from_config(config)
            options["candidates"] = yaml.safe_load(config.read_text())["model"]["candidates"]  # as train.py
        else:
            spec = SkillSpec(name, objects, free, frames)
        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _, report = Skill.fit(spec, library[name], **options)
        per_skill[name] = round(time.perf_counter() - t, 4)
        chosen_k[name] = report["chosen_k"]
        n_demos[name] = report["n_demonstrations"]
    total = time.perf_counter() - t0
    missing = [n for n in LIBRARY if n not in library]
    return {"library_train_s": round(total, 4), "per_skill_s": per_skill, "chosen_k": chosen_k,
            "n_demonstrations": n_demos, "demos_source": source, "missing_skills": missing}


def time_em(repeats: int):
    """One EM iteration (E-step + M-step) of ours and of scikit-learn's GaussianMixture on the
    same data, size, dtype and starting parameters, both single-threaded.

    Fair and robust under load: the two are timed in alternation, one iteration each (which one
    goes first alternates too), ``repeats`` times after 5 untimed iterations each, with Python's
    garbage collector off during the timing (as ``timeit``); each iteration's wall time and its
    thread CPU time are recorded. The ratio reported as ``em_speedup_vs_sklearn`` is that of the
    two minima of the CPU time: on a shared machine a 5 ms scikit-learn iteration is preempted
    far more often than a 0.3 ms one, which inflates its wall time (and the wall-time ratio) but
    not its CPU time. Wall-time minima, medians and the load average (before, after) are reported
    alongside."""
    import gc

    from sklearn.mixture import GaussianMixture

    N, D, K = 3000, 7, 18
    rng = np.random.default_rng(0)
    centres = rng.normal(scale=4.0, size=(K, D))
    X = centres[rng.integers(0, K, N)] + rng.normal(size=(N, D))
    gm = GaussianMixture(K, covariance_type="full", max_iter=1, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm.fit(X)  # k-means start + 1 iteration: both libraries then iterate from these parameters
    x = torch.from_numpy(X)[:, None, :]
    model = TPGMM(Euclidean(D), K, 1)
    from tptorch.models.tp_gmm import TPGMMParameters
    model.set_parameters(TPGMMParameters(torch.tensor(np.log(gm.weights_)), torch.tensor(gm.means_)[:, None],
                                         torch.tensor(gm.covariances_)[:, None]))

    def torch_iter():
        resp, _ = e_step(model, x)
        model.set_parameters(m_step(model, x, resp, ridge=1e-6), validate=False)

    def sklearn_iter():  # the body of GaussianMixture's EM loop
        _, log_resp = gm._e_step(X)
        gm._m_step(X, log_resp)

    def one(f):
        w, c = time.perf_counter(), time.thread_time()
        f()
        return time.perf_counter() - w, time.thread_time() - c

    for _ in range(5):
        torch_iter()
        sklearn_iter()
    load_before = os.getloadavg()[0]
    ours, theirs = [], []
    gc_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(repeats):
            if i % 2:
                ours.append(one(torch_iter))
                theirs.append(one(sklearn_iter))
            else:
                theirs.append(one(sklearn_iter))
                ours.append(one(torch_iter))
    finally:
        if gc_enabled:
            gc.enable()
    load_after = os.getloadavg()[0]
    agreement = abs(float(model.log_prob(x).mean()) - float(gm.score(X)))
    wall, cpu = (lambda t: 1e3 * min(a for a, _ in t)), (lambda t: 1e3 * min(b for _, b in t))
    med = lambda t: 1e3 * statistics.median(a for a, _ in t)
    return {"em_iter_ms": round(wall(ours), 4), "sklearn_em_iter_ms": round(wall(theirs), 4),
            "em_speedup_vs_sklearn": round(cpu(theirs) / cpu(ours), 2),
            "em_iter_cpu_ms": round(cpu(ours), 4), "sklearn_em_iter_cpu_ms": round(cpu(theirs), 4),
            "em_speedup_vs_sklearn_wall": round(wall(theirs) / wall(ours), 2),
            "em_iter_median_ms": round(med(ours), 4), "sklearn_em_iter_median_ms": round(med(theirs), 4),
            "em_speedup_vs_sklearn_median_wall": round(med(theirs) / med(ours), 2),
            "em_repeats": repeats, "em_load_avg_1min": [round(load_before, 2), round(load_after, 2)],
            "em_blas_threads": _blas_threads(),
            "em_loglik_abs_diff_after_iterations": agreement}


def _blas_threads():
    """Threads of the BLAS/OpenMP libraries loaded (NumPy's, for scikit-learn; torch's), by
    threadpoolctl (a scikit-learn dependency): all 1 in a fair single-threaded run."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # pragma: no cover
        return None
    return sorted({(i.get("internal_api"), i.get("num_threads")) for i in threadpool_info()})


def time_tphsmm(repeats: int = 3):
    """TP-HSMM fit on the robot manifold: 15 demonstrations × 200 steps seen from 2 frames, K = 18
    (EM on all 3000 samples, then the left-to-right dynamics), best of ``repeats`` after one
    untimed fit (wall clock, and the process's CPU time: on a loaded machine the CPU time is the
    quiet machine's wall time). Anchor in the same run: scikit-learn's GaussianMixture (K = 18,
    full covariances, k-means start) on the same 3000 samples flattened to R^16 (tangent
    coordinates ignored: a flat stand-in, not the same model)."""
    from sklearn.mixture import GaussianMixture

    from tptorch.manifolds import ROBOT
    from tptorch.models.tp_hsmm import TPHSMM

    gen = torch.Generator().manual_seed(0)
    down = torch.tensor([0.0, 1.0, 0.0, 0.0])
    sequences = []
    for _ in range(15):
        frames = []
        for p in range(2):
            a = torch.randn(3, generator=gen) * 0.1
            b = torch.tensor([0.0, 0.0, 0.02 * p]) + torch.randn(3, generator=gen) * 0.01
            pos = _smooth(a, b, 200) + 1e-3 * torch.randn(200, 3, generator=gen)
            q = quat_multiply(_yaw(0.3 * float(torch.randn(1, generator=gen))), down).expand(200, 4)
            q = ROBOT.factors[1].exp(q, 0.02 * torch.randn(200, 3, generator=gen))
            grip = _smooth(torch.tensor([0.08]), torch.tensor([0.03]), 200)
            frames.append(torch.cat([pos, q, grip], -1))
        sequences.append(torch.stack(frames, 1))  # (200, 2, 8)
    times, cpu = [], []
    for _ in range(repeats + 1):  # the first fit loads the compiled kernels: not timed
        t, c = time.perf_counter(), time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            TPHSMM(ROBOT, 18, 2).fit(sequences, generator=torch.Generator().manual_seed(0))
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    times, cpu = times[1:], cpu[1:]
    # The same samples as the fit (every step of every demonstration, both frames side by side).
    X = torch.cat([s.reshape(-1, 16) for s in sequences]).numpy()
    sk = []
    for _ in range(repeats):
        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            GaussianMixture(18, covariance_type="full", max_iter=100, tol=1e-6, random_state=0,
                            reg_covar=1e-6).fit(X)
        sk.append(time.perf_counter() - t)
    return {"tphsmm_fit_s": round(min(times), 4), "tphsmm_fit_cpu_s": round(min(cpu), 4),
            "tphsmm_fit_samples": int(X.shape[0]),
            "sklearn_gmm_fit_same_samples_s": round(min(sk), 4)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demos", type=Path, default=ROOT / "assets" / "demos")
    ap.add_argument("--repeats", type=int, default=200, help="timed EM iterations of each library")
    ap.add_argument("--parts", default="library,em,tphsmm",
                    help="comma-separated parts to run: library, em, tphsmm (default: all)")
    args = ap.parse_args(argv)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(parts) - {"library", "em", "tphsmm"})
    if unknown:
        ap.error(f"--parts: unknown {unknown}; choose from library, em, tphsmm")
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    out = {"benchmark": "train", "torch_threads": torch.get_num_threads()}
    if "library" in parts:
        out.update(time_library(args.demos))
    if "em" in parts:
        out.update(time_em(args.repeats))
    if "tphsmm" in parts:
        out.update(time_tphsmm())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
