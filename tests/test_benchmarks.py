"""The benchmark scripts run, on tiny sizes, and what they print agrees with their baselines.

The README's speed table comes from ``benchmarks/*.py``; nothing else ran them, so a script could
break unnoticed (``benchmarks/plan.py``'s streaming part exited with status 2 for a while: its
random scenes put boxes inside b2, which ``plan.py`` refuses). Each test runs one script as a user
would, parses its one JSON line and checks the numbers that do not depend on the machine's speed:
agreement with the baseline each script measures in the same run (an independent numpy
recursion, a numpy Newton loop, the scene-by-scene evaluation, Nelder–Mead) and convergence
counts. No timing is asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(script: str, *args: str, timeout: float = 600) -> dict:
    """``python benchmarks/<script> <args>`` from the repository root → its last stdout line as
    JSON (the scripts print exactly one)."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], cwd=ROOT, text=True,
                          capture_output=True, timeout=timeout,
                          env=dict(os.environ, PYTHONPATH=str(ROOT), TPTORCH_PARALLEL_PRODUCTS=""))
    assert proc.returncode == 0, f"{script} exited with {proc.returncode}:\n{proc.stderr[-3000:]}"
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert lines, f"{script} printed nothing"
    return json.loads(lines[-1])


def test_gaussians_benchmark_agrees_with_its_numpy_loop():
    out = _run("gaussians.py", "--n", "400", "--baseline-n", "40", "--repeats", "1")
    for key in ("", "random_frames_"):
        assert out[f"{key}not_converged"] == 0
        # The numpy loop is an independent implementation of the same Newton iteration, without
        # the fallbacks: where Newton stalls (about 1 % of the entries; 0.6 % and 1.8 % of the
        # default 500) the two differ.
        assert out[f"{key}agree_with_baseline_fraction"] >= 0.95
        assert out[f"{key}median_mean_difference_vs_baseline"] < 1e-9
        assert out[f"{key}products_per_cpu_s"] > 0 and out[f"{key}baseline_products_per_s"] > 0


def test_hsmm_benchmark_agrees_with_numpy_and_times_hmmlearn():
    out = _run("hsmm.py", "--repeats", "2")
    assert out["skill_max_abs_difference_vs_numpy"] < 1e-9
    assert out["skill_K"] == 18 and out["skill_T"] == 200 and out["long_T"] == 1000
    # hmmlearn is a benchmark dependency (the [bench] extra), not a test one: without it the
    # script says so instead of failing.
    if "hmmlearn_version" in out:
        assert out["long_ratio_to_hmmlearn"] > 0
    else:
        assert out["hmmlearn"].startswith("not installed")


def test_train_benchmark_em_and_tphsmm_rows():
    out = _run("train.py", "--parts", "em,tphsmm", "--repeats", "3")
    # Both libraries iterate EM from the same start: the same mean log-likelihood afterwards.
    assert out["em_loglik_abs_diff_after_iterations"] < 1e-8
    assert out["tphsmm_fit_samples"] == 15 * 200


def test_plan_benchmark_all_parts_on_tiny_sizes():
    """Optimisers on 2 scenes per task (Nelder–Mead on 1), confidence only on 40 scenes against
    the scene-by-scene evaluation, ``plan.py --scenes FILE --jsonl`` on 24 scenes."""
    out = _run("plan.py", "--scenes", "2", "--baseline-scenes", "1", "--grid", "0", "--stream-scenes", "24",
               "--confidence-scenes", "40", "--confidence-baseline-scenes", "3")
    # Our search ends no worse than Nelder–Mead from the same start, on the same scene.
    assert out["ours_not_worse_fraction"] == 1.0
    assert out["confidence_only_max_abs_diff"] < 1e-9
    assert out["stream_lines"] == 24 and out["stream_products_not_converged"] == 0
    assert out["scenes_10k_s_extrapolated"] is True and 0 < out["peak_rss_mb"] < 1536


def test_sim_benchmark_tracks_its_reference():
    """One second of the 1 kHz impedance loop on one robot (compiled, numpy and torch kinematics)
    and on a batch of two: the README's tracking error (about 2 mm RMS), the same motion from all
    three back-ends and the same posture from compiled and numpy inverse kinematics."""
    out = _run("sim.py", "--seconds", "1", "--envs", "2", "--processes", "1")
    assert out["tracking_rms_position_m"] < 0.005
    assert out["tracking_rms_orientation_rad"] < 0.05
    assert out["single_torch_vs_compiled_max_state_diff"] < 1e-6
    assert out["single_numpy_vs_compiled_max_state_diff"] < 1e-9
    assert out["posture_ik_max_diff"] < 1e-9
    assert out["single_speedup_vs_numpy"] > 0 and out["posture_ik_ms_compiled"] > 0
    assert out["tracking_rms_position_m_batch_one_process"] < 0.005
    assert out["tracking_rms_position_m_batch_one_process_numpy"] < 0.005
