"""LASA handwriting: TP-GMR and TP-HSMM + LQT against the `gmr` library, and fit time against
scikit-learn, measured in the same run.

For every shape given (default: all 30), each of the 7 demonstrations is first moved by its own
random rigid transform of the plane (angle uniform, offset up to ±100 mm), so that no single
coordinate system explains all of them. Leave-one-out over the demonstrations, the RMSE (mm)
between the held-out demonstration and

- ``tp_gmr``: a TP-GMM on (time, x, y) in the start and end frames
  (:func:`tptorch.datasets.lasa.start_end_frames`, time-extended), conditioned on time for the
  held-out demonstration's frames (:class:`tptorch.models.gmr.GMR`);
- ``tp_hsmm_lqt``: a TP-HSMM on (x, y, ẋ, ẏ) in the same frames (:func:`tptorch.datasets.lasa.with_velocity`,
  the recorded velocities), reproduced by its most likely state sequence of the held-out
  demonstration's length and LQT from the held-out start tracking position and velocity with the
  states' full precisions (:func:`tptorch.control.reproduce` with ``velocity=True``, default
  control cost rule :func:`tptorch.control.default_velocity_control_cost`, ``timing="viterbi"``),
  at the model's rate (every ``subsample``-th sample); ``tp_hsmm_lqt_marginal`` /
  ``tp_hsmm_lqt_auto``: the same model with ``timing="marginal"`` (the moment-matched state
  mixture under the state marginals given the horizon, its covariance as time-varying Q) /
  ``timing="auto"``;
- ``tp_hsmm_lqt_position``: the previous pipeline, a TP-HSMM on (x, y) only, LQT on positions
  (:func:`tptorch.control.default_control_cost`), ``timing="auto"`` (marginals where the training
  durations vary by more than 14 %, else Viterbi);
- ``gmr_end_frame``: the `gmr` library's GMM (same K, k-means++ start) on (time, x, y) in the end
  frame only, its GMR mapped back with the held-out end frame.

Fit quality and time: on 80 % of each shape's original (unmoved, full-rate) (time, x, y)
samples, drawn at random, tptorch's :class:`~tptorch.models.gmm.GMM` and scikit-learn's
``GaussianMixture`` (same K, tol 1e-3, k-means starts, the same ``--n-init`` restarts on both
sides: batched in tptorch, one after the other in scikit-learn; each keeps the restart of
highest training log-likelihood; 1 thread each); held-out log-likelihood per sample on the
other 20 % (per shape and its mean gap, tptorch − scikit-learn), training log-likelihood and fit
seconds. Each side draws its own k-means starts, so a gap there is partly which local optima the
restarts found; ``*_same_starts``: tptorch's EM from scikit-learn's own ``n_init`` k-means starts
(:func:`sklearn_starts`, the exact starts ``GaussianMixture(random_state=seed)`` draws), the
like-for-like comparison of the EM itself.

Prints one JSON line.
"""

from __future__ import annotations

import os

os.environ.setdefault("TPTORCH_NUM_THREADS", "1")
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from tptorch.datasets import lasa  # noqa: E402
from tptorch.models.gmm import GMM  # noqa: E402


def gmr_end_frame(train, held_out, dt, K, subsample, seed):
    from gmr import GMM as GmrGMM

    X = []
    for d in train:
        end = lasa.start_end_frames(d.position)[1]
        t = torch.arange(d.position.shape[0], dtype=torch.float64)[:, None] * dt
        X.append(torch.cat([t, end.apply_inverse(d.position)], -1)[::subsample].numpy())
    gm = GmrGMM(n_components=K, random_state=np.random.RandomState(seed))
    gm.from_samples(np.concatenate(X), init_params="kmeans++")
    T = held_out.position.shape[0]
    t = np.arange(T, dtype=np.float64)[:, None] * dt
    local = torch.from_numpy(gm.predict(np.array([0]), t))
    end = lasa.start_end_frames(held_out.position)[1]
    return lasa.rmse(end.apply(local), held_out.position)


def sklearn_starts(X, K, n_init, seed, reg_covar=1e-6):
    """The ``n_init`` starts scikit-learn's ``GaussianMixture(init_params="kmeans", random_state=seed)``
    draws (its KMeans labels from one RandomState, in order), as (weights (n_init, K), means
    (n_init, K, D), precisions (n_init, K, D, D)): the hard-assignment M-step with ``reg_covar``."""
    from sklearn.cluster import KMeans

    rs = np.random.RandomState(seed)
    ws, mus, precs = [], [], []
    for _ in range(n_init):
        labels = KMeans(n_clusters=K, n_init=1, random_state=rs).fit(X).labels_
        resp = np.eye(K)[labels]
        nk = resp.sum(0) + 10 * np.finfo(float).eps
        mu = resp.T @ X / nk[:, None]
        cov = np.stack([(resp[:, k, None] * (X - mu[k])).T @ (X - mu[k]) / nk[k] + reg_covar * np.eye(X.shape[1])
                        for k in range(K)])
        ws.append(nk / len(X))
        mus.append(mu)
        precs.append(np.linalg.inv(cov))
    return np.stack(ws), np.stack(mus), np.stack(precs)


def fit_quality(shape, K, seed, n_init):
    from sklearn.mixture import GaussianMixture

    T = shape.demos[0].position.shape[0]
    t = np.arange(T)[:, None] * shape.dt
    data = np.concatenate([np.concatenate([t, d.position.numpy()], 1) for d in shape.demos])
    perm = np.random.default_rng(seed).permutation(len(data))
    cut = int(0.8 * len(data))
    train, test = data[perm[:cut]], data[perm[cut:]]
    kw = dict(tol=1e-3, max_iter=200, n_init=n_init)
    t0 = time.perf_counter()
    ours = GMM(K, random_state=seed, **kw).fit(train)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    sk = GaussianMixture(K, covariance_type="full", random_state=seed, **kw).fit(train)
    t_sk = time.perf_counter() - t0
    # the reference spread: scikit-learn against itself from its next seed's starts
    sk_next = GaussianMixture(K, covariance_type="full", random_state=seed + 1, **kw).fit(train)
    # the same starts on both sides: scikit-learn's own k-means starts (it draws exactly these)
    w, mu, prec = sklearn_starts(train, K, n_init, seed)
    same = GMM(K, weights_init=w if n_init > 1 else w[0], means_init=mu if n_init > 1 else mu[0],
               precisions_init=prec if n_init > 1 else prec[0], **kw).fit(train)
    return {
        "heldout_loglik_tptorch": ours.score(test), "heldout_loglik_sklearn": float(sk.score(test)),
        "heldout_loglik_tptorch_same_starts": same.score(test),
        "heldout_loglik_sklearn_next_seed": float(sk_next.score(test)),
        "train_loglik_tptorch": ours.score(train), "train_loglik_sklearn": float(sk.score(train)),
        "train_loglik_tptorch_same_starts": same.score(train),
        "fit_s_tptorch": t_ours, "fit_s_sklearn": t_sk,
        "n_init": n_init,
        "iterations_tptorch": ours.n_iter_, "iterations_sklearn": int(sk.n_iter_),
    }


def run_shape(name, K, subsample, seed, folds, n_init):
    shape = lasa.load(name)
    demos = lasa.moved_demonstrations(shape, torch.Generator().manual_seed(seed))
    dt = shape.dt
    out = {"tp_gmr": [], "tp_hsmm_lqt": [], "tp_hsmm_lqt_marginal": [], "tp_hsmm_lqt_auto": [],
           "tp_hsmm_lqt_position": [], "gmr_end_frame": []}
    t_fit = []
    for j in range(min(folds, len(demos))):
        held = demos[j]
        train = [d for m, d in enumerate(demos) if m != j]
        start, end = lasa.start_end_frames(held.position)
        T = held.position.shape[0]
        t0 = time.perf_counter()
        tpgmm = lasa.fit_tp_gmr(train, dt, K, subsample)
        t_fit.append(time.perf_counter() - t0)
        out["tp_gmr"].append(lasa.rmse(lasa.predict_tp_gmr(tpgmm, start, end, T, dt).mean, held.position))
        ref = held.position[::subsample]
        hsmm = lasa.fit_tp_hsmm(train, K, subsample)
        for key, timing in (("tp_hsmm_lqt", "viterbi"), ("tp_hsmm_lqt_marginal", "marginal"),
                            ("tp_hsmm_lqt_auto", "auto")):
            rep = lasa.reproduce_tp_hsmm(hsmm, start, end, held.position[0], T // subsample, dt * subsample,
                                         timing=timing)
            out[key].append(lasa.rmse(rep.states, ref[: rep.states.shape[0]]))
        hsmm = lasa.fit_tp_hsmm(train, K, subsample, velocity=False)
        rep = lasa.reproduce_tp_hsmm(hsmm, start, end, held.position[0], T // subsample, dt * subsample)
        out["tp_hsmm_lqt_position"].append(lasa.rmse(rep.states, ref[: rep.states.shape[0]]))
        out["gmr_end_frame"].append(gmr_end_frame(train, held, dt, K, subsample, seed))
    res = {f"{k}_rmse_mm": float(np.mean(v)) for k, v in out.items()}
    res["tp_gmm_fit_s"] = float(np.mean(t_fit))
    res["fit_vs_sklearn"] = fit_quality(shape, K, seed, n_init)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", nargs="*", default=None, help="LASA shape names (default: all)")
    ap.add_argument("--components", type=int, default=lasa.N_COMPONENTS)
    ap.add_argument("--subsample", type=int, default=lasa.SUBSAMPLE)
    ap.add_argument("--folds", type=int, default=7, help="held-out demonstrations per shape (first n)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-init", type=int, default=5, help="EM restarts of the GMM fit-quality comparison")
    args = ap.parse_args(argv)
    names = args.shapes or lasa.names()
    t0 = time.perf_counter()
    shapes = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # EM convergence notes of individual folds
        for n in names:
            shapes[n] = run_shape(n, args.components, args.subsample, args.seed, args.folds, args.n_init)
    keys = ("tp_gmr_rmse_mm", "tp_hsmm_lqt_rmse_mm", "tp_hsmm_lqt_marginal_rmse_mm", "tp_hsmm_lqt_auto_rmse_mm",
            "tp_hsmm_lqt_position_rmse_mm", "gmr_end_frame_rmse_mm")
    mean = {k: float(np.mean([s[k] for s in shapes.values()])) for k in keys}
    fq = [s["fit_vs_sklearn"] for s in shapes.values()]
    ll_gap = [f["heldout_loglik_tptorch"] - f["heldout_loglik_sklearn"] for f in fq]
    same_gap = [f["heldout_loglik_tptorch_same_starts"] - f["heldout_loglik_sklearn"] for f in fq]
    sk_gap = [f["heldout_loglik_sklearn_next_seed"] - f["heldout_loglik_sklearn"] for f in fq]
    speed = [f["fit_s_sklearn"] / f["fit_s_tptorch"] for f in fq]
    summary = {
        "benchmark": "lasa", "n_shapes": len(names), "components": args.components, "subsample": args.subsample,
        "folds": args.folds, "seed": args.seed, "torch_threads": torch.get_num_threads(),
        "mean": mean,
        "tp_gmr_beats_gmr_end_frame": mean["tp_gmr_rmse_mm"] < mean["gmr_end_frame_rmse_mm"],
        "tp_hsmm_lqt_over_tp_gmr": mean["tp_hsmm_lqt_rmse_mm"] / mean["tp_gmr_rmse_mm"],
        "tp_hsmm_lqt_marginal_over_tp_gmr": mean["tp_hsmm_lqt_marginal_rmse_mm"] / mean["tp_gmr_rmse_mm"],
        "tp_hsmm_lqt_auto_over_tp_gmr": mean["tp_hsmm_lqt_auto_rmse_mm"] / mean["tp_gmr_rmse_mm"],
        "tp_hsmm_lqt_position_over_tp_gmr": mean["tp_hsmm_lqt_position_rmse_mm"] / mean["tp_gmr_rmse_mm"],
        "tp_hsmm_lqt_within_10pct_of_tp_gmr_on_average": mean["tp_hsmm_lqt_rmse_mm"] <= 1.1 * mean["tp_gmr_rmse_mm"],
        "tp_hsmm_lqt_within_10pct_of_tp_gmr": int(sum(s["tp_hsmm_lqt_rmse_mm"] <= 1.1 * s["tp_gmr_rmse_mm"]
                                                      for s in shapes.values())),
        "heldout_loglik_gap_nats_min": float(np.min(ll_gap)), "heldout_loglik_gap_nats_max": float(np.max(ll_gap)),
        "heldout_loglik_gap_nats_mean": float(np.mean(ll_gap)),
        "heldout_loglik_gap_nats_per_shape": {n: float(g) for n, g in zip(names, ll_gap)},
        "heldout_loglik_within_0.05_nats": int(sum(abs(g) <= 0.05 for g in ll_gap)),
        "heldout_loglik_at_least_sklearn_minus_0.05": int(sum(g >= -0.05 for g in ll_gap)),
        "same_starts_heldout_loglik_gap_nats_min": float(np.min(same_gap)),
        "same_starts_heldout_loglik_gap_nats_max": float(np.max(same_gap)),
        "same_starts_heldout_loglik_gap_nats_mean": float(np.mean(same_gap)),
        "same_starts_heldout_loglik_at_least_sklearn_minus_0.05": int(sum(g >= -0.05 for g in same_gap)),
        "sklearn_next_seed_heldout_loglik_gap_nats_min": float(np.min(sk_gap)),
        "sklearn_next_seed_heldout_loglik_gap_nats_max": float(np.max(sk_gap)),
        "sklearn_next_seed_heldout_loglik_within_0.05_nats": int(sum(abs(g) <= 0.05 for g in sk_gap)),
        "sklearn_next_seed_heldout_loglik_at_least_sklearn_minus_0.05": int(sum(g >= -0.05 for g in sk_gap)),
        "train_loglik_gap_nats_mean": float(np.mean([f["train_loglik_tptorch"] - f["train_loglik_sklearn"] for f in fq])),
        "fit_speedup_vs_sklearn_median": float(np.median(speed)),
        "wall_s": time.perf_counter() - t0,
        "shapes": shapes,
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
