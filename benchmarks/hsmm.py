"""HSMM recursions: our forward variable (and Viterbi) against a plain numpy recursion and against
hmmlearn's HMM forward pass, measured in the same run.

Workloads:

- ``skill``: a left-to-right HSMM with K = 18 states fitted (``HSMMDynamics.fit``, as a skill is)
  to 15 sampled state sequences of 200 steps, forward variable on 200 steps of log-emissions,
  the model's default ``max_duration``. Baseline: the same recursion written as a plain numpy loop
  over time steps (vectorised over states and durations, ``scipy.special.logsumexp``).
- ``long``: an ergodic HSMM with K = 10 states, durations 10–40 steps (std a quarter of the mean),
  fitted to sampled sequences, forward variable on 1000 steps, default ``max_duration``.
  Baseline: hmmlearn's forward pass (``hmmlearn._hmmc.forward_log``, the C++ routine behind
  ``CategoricalHMM/GaussianHMM.score``) of a K = 10 HMM on the same 1000 × 10 log-emissions. An
  HSMM does O(T·K·(K + D)) work against the HMM's O(T·K²); the target is within 5× anyway.

Every timing is the best of ``--repeats`` calls of the public function (validation included),
one torch thread. ``*_max_abs_difference`` compares our values with the baseline's where both
compute the same thing (the numpy recursion) — a check that the timed code is right.

Prints one JSON line. Usage: ``python benchmarks/hsmm.py [--repeats 50]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from scipy.special import logsumexp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tptorch.models import hsmm  # noqa: E402
from tptorch.models.hsmm import HSMMDynamics  # noqa: E402
from tptorch.settings import NUMERICS  # noqa: E402


def _best(fn, repeats):
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _fitted(K, T, n_demos, mean, std, left_to_right, seed):
    """A model fitted to state sequences sampled from a known one (as a skill's dynamics are)."""
    g = torch.Generator().manual_seed(seed)
    if left_to_right:
        truth = HSMMDynamics.left_to_right(K, mean, std)
    else:
        transition = (torch.rand(K, K, generator=g, dtype=torch.float64) + 0.2) * (1 - torch.eye(K, dtype=torch.float64))
        truth = HSMMDynamics.from_probabilities(torch.full((K,), 1.0 / K, dtype=torch.float64),
                                                transition / transition.sum(1, keepdim=True), mean, std)
    states = hsmm.sample_states(truth, T, g, num_sequences=n_demos)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return HSMMDynamics.fit(list(states), K, left_to_right=left_to_right)


def _emission(T, K, seed):
    """Log-emissions like a Gaussian model's: one state fits each step well, the rest poorly."""
    g = np.random.default_rng(seed)
    e = -0.5 * g.chisquare(7, size=(T, K)) * g.uniform(1, 20, size=(T, K))
    return torch.from_numpy(e)


def numpy_forward(model: HSMMDynamics, log_emission: np.ndarray, max_duration: int) -> np.ndarray:
    """The explicit-duration forward variable as a plain numpy loop over time (log space)."""
    T, K = log_emission.shape
    D = min(max_duration, T)
    log_dur = model.log_duration_probabilities(max_duration).numpy()[:, :D]  # (K, D)
    log_pi = model.log_initial.numpy()
    log_a = model.log_transition.numpy()
    cum = np.vstack([np.zeros(K), np.cumsum(log_emission, axis=0)])  # emissions of s..t = cum[t+1] - cum[s]
    alpha = np.full((T, K), -np.inf)
    enter = np.full((T, K), -np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for t in range(T):
            enter[t] = log_pi if t == 0 else logsumexp(alpha[t - 1][:, None] + log_a, axis=0)
            d = np.arange(1, min(D, t + 1) + 1)
            start = t - d + 1
            segment = enter[start] + (cum[t + 1] - cum[start]) + log_dur[:, d - 1].T
            alpha[t] = logsumexp(segment, axis=0)
    return alpha


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(1)
    result = {"torch_threads": 1}

    # --- skill-sized: K = 18, 200 steps
    model = _fitted(18, 200, 15, 200 / 18, 3.0, True, 0)
    e = _emission(200, 18, 1)
    D = model.max_duration
    result["skill_K"], result["skill_T"], result["skill_max_duration"] = 18, 200, D
    ours = hsmm.forward_log(model, e)
    ref = numpy_forward(model, e.numpy(), D)
    finite = np.isfinite(ref)
    assert np.array_equal(finite, torch.isfinite(ours).numpy())
    result["skill_forward_ms"] = round(1e3 * _best(lambda: hsmm.forward_log(model, e), args.repeats), 4)
    result["skill_numpy_forward_ms"] = round(1e3 * _best(lambda: numpy_forward(model, e.numpy(), D),
                                                         max(3, args.repeats // 10)), 3)
    result["skill_speedup_vs_numpy"] = round(result["skill_numpy_forward_ms"] / result["skill_forward_ms"], 1)
    result["skill_max_abs_difference_vs_numpy"] = float(np.abs(ours.numpy()[finite] - ref[finite]).max())
    result["skill_viterbi_ms"] = round(1e3 * _best(lambda: hsmm.viterbi(model, e), args.repeats), 4)
    result["skill_state_probabilities_ms"] = round(
        1e3 * _best(lambda: hsmm.log_state_probabilities(model, 200), args.repeats), 4)
    NUMERICS.compiled_kernels = False
    result["skill_forward_torch_path_ms"] = round(1e3 * _best(lambda: hsmm.forward_log(model, e), 3), 2)
    NUMERICS.compiled_kernels = True

    # --- long: K = 10, 1000 steps, against hmmlearn's HMM forward
    means = torch.linspace(10, 40, 10, dtype=torch.float64)
    model = _fitted(10, 1000, 10, means, means / 4, False, 2)
    e = _emission(1000, 10, 3)
    result["long_K"], result["long_T"], result["long_max_duration"] = 10, 1000, model.max_duration
    result["long_forward_ms"] = round(1e3 * _best(lambda: hsmm.forward_log(model, e), args.repeats), 4)
    result["long_viterbi_ms"] = round(1e3 * _best(lambda: hsmm.viterbi(model, e), args.repeats), 4)
    try:
        from hmmlearn import _hmmc
    except ImportError:
        result["hmmlearn"] = "not installed (pip install '.[bench]')"
    else:
        import hmmlearn

        startprob = np.full(10, 0.1)
        transmat = np.exp(model.log_transition.numpy()) + np.eye(10) * 0.9  # an HMM needs self-loops
        transmat /= transmat.sum(1, keepdims=True)
        frames = np.ascontiguousarray(e.numpy())
        result["hmmlearn_version"] = hmmlearn.__version__
        result["long_hmmlearn_forward_ms"] = round(
            1e3 * _best(lambda: _hmmc.forward_log(startprob, transmat, frames), args.repeats), 4)
        result["long_ratio_to_hmmlearn"] = round(result["long_forward_ms"] / result["long_hmmlearn_forward_ms"], 2)
    NUMERICS.compiled_kernels = False
    result["long_forward_torch_path_ms"] = round(1e3 * _best(lambda: hsmm.forward_log(model, e), 1), 1)
    NUMERICS.compiled_kernels = True
    print(json.dumps(result))


if __name__ == "__main__":
    main()
