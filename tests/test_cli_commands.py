"""Every command line's success path and at least one error, and the figures they write (size and
content, not only the PNG signature):

- ``plan.py`` --scenes, --method, --no-search, --heatmap (tiny grid), --table1 and
  --execute/--gif (slow: PyBullet, Nelder–Mead);
- ``python -m tptorch.experiments.validate`` (its ``roc_auc`` against scikit-learn);
- ``python -m tptorch.pipeline`` (an error stops the job at its step; the quick run is slow). The
  quick run's Table 1 (ours against Nelder–Mead) and 1 × 1 validation sweep are checked there,
  not run a second time on their own.

Fast tests call each command's ``main(argv)`` in this process (a subprocess costs seconds of
imports); tests/test_plan_cli.py runs plan.py as a subprocess, the pipeline tests
here run theirs so.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import re
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from quick_skills import quick_library

ROOT = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=None)
def _plan_module():
    spec = importlib.util.spec_from_file_location("plan_cli", ROOT / "plan.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def skills_dir(tmp_path_factory):
    """The quick library (tests/quick_skills.py) saved as train.py saves skills."""
    out = tmp_path_factory.mktemp("skills")
    for skill in quick_library().values():
        skill.save(out / f"{skill.name}.skill")
    return out


def _plan(capsys, *argv):
    """plan.py's main in this process → (exit status, stdout JSON lines, stderr)."""
    try:
        rc = _plan_module().main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    out = capsys.readouterr()
    lines = [json.loads(line) for line in out.out.splitlines() if line.startswith("{")]
    return rc, lines, out.err


def _image_stats(path):
    """(height, width, std of the grey levels) of a PNG."""
    import matplotlib.image as mpimg

    img = mpimg.imread(str(path))
    grey = img[..., :3].mean(-1) if img.ndim == 3 else img
    return img.shape[0], img.shape[1], float(grey.std())


# ---------------------------------------------------------------------------------------------
# plan.py
# ---------------------------------------------------------------------------------------------


def test_plan_scenes_file_gives_one_line_per_scene(skills_dir, tmp_path, capsys):
    scenes = tmp_path / "scenes.json"
    scenes.write_text(json.dumps([[0.45, 0.0, 0.01], {"object_pose": [0.4, -0.3, 0.06, 0.4]}]))
    rc, lines, err = _plan(capsys, "--task", "configs/tasks/task1.yaml", "--scenes", scenes, "--skills", skills_dir)
    assert rc == 0, err
    assert len(lines) == 2
    # each line is its own scene: the box pose and the state the confidences were computed from
    assert lines[0]["object_pose"][:2] == pytest.approx([0.45, 0.0])
    assert lines[1]["object_pose"][:2] == pytest.approx([0.4, -0.3])
    assert lines[1]["object_pose"][3:7] == pytest.approx([math.cos(0.2), 0, 0, math.sin(0.2)], abs=1e-5)
    for line, x in zip(lines, (0.45, 0.4)):
        start = line["candidates"][0]["predicted_states"][0]["objects"]["o"]
        assert start[0] == pytest.approx(x, abs=1e-4)
        assert line["chosen"] in ([c["sequence"] for c in line["candidates"]])
        assert line["method"] == "search"


@pytest.mark.parametrize("content, message", [
    (None, "does not exist"),
    ("[[0.45, 0.0", "not valid JSON"),
    ("[]", "non-empty JSON list"),
    ('[{"pose": [0.4, 0, 0.01]}]', r"--scenes\[0\]"),
    ("[[2.0, 0.0, 0.01]]", "workspace"),
])
def test_plan_scenes_errors_name_the_option(skills_dir, tmp_path, capsys, content, message):
    scenes = tmp_path / "scenes.json"
    if content is not None:
        scenes.write_text(content)
    rc, lines, err = _plan(capsys, "--task", "configs/tasks/task1.yaml", "--scenes", scenes, "--skills", skills_dir)
    assert rc == 2 and not lines
    assert re.search(message, err), err


@pytest.mark.parametrize("method", ["search", pytest.param("gradient", marks=pytest.mark.slow),
                                    pytest.param("nelder-mead", marks=pytest.mark.slow)])
def test_plan_method_against_no_search(skills_dir, capsys, method):
    """Every optimiser: the alternative's optimised confidence is at least that at the rough
    estimate which --no-search keeps (the optimisers start from it). Gradient and Nelder–Mead
    take 10–60 s for one scene on the loaded 2-core machine, so they run with the slow tests."""
    args = ("--task", "configs/tasks/task2.yaml", "--object-pose", "0.5,0.0,0.01", "--skills", skills_dir)
    rc, fixed, err = _plan(capsys, *args, "--no-search")
    assert rc == 0, err
    fixed = fixed[0]
    alt_fixed = fixed["candidates"][1]
    assert alt_fixed["sequence"] == ["grasp_top", "translate", "grasp_side", "insert"]
    rc, lines, err = _plan(capsys, *args, "--method", method)
    assert rc == 0, (method, err)
    js = lines[0]
    assert js["method"] == method
    alt = js["candidates"][1]
    assert alt["sequence"] == alt_fixed["sequence"]
    assert alt["confidence"] >= alt_fixed["confidence"] - 1e-9
    # the requested sequence has no free parameter: identical with and without search
    assert js["candidates"][0]["confidence"] == pytest.approx(fixed["candidates"][0]["confidence"], rel=1e-12)


def test_plan_unknown_method_is_refused(capsys):
    rc, _, err = _plan(capsys, "--task", "configs/tasks/task2.yaml", "--object-pose", "0.5,0.0,0.01",
                       "--method", "simplex")
    assert rc == 2 and "--method" in err and "nelder-mead" in err


def test_plan_heatmap_on_a_tiny_grid(skills_dir, tmp_path, capsys):
    rc, lines, err = _plan(capsys, "--heatmap", "--grid", 3, "--skills", skills_dir, "--out", tmp_path)
    assert rc == 0, err
    hm = lines[0]["heatmap"]
    assert hm["grid"] == 3 and hm["cells"] == 9
    data = np.load(tmp_path / "figures" / "fig3_heatmaps.npz")
    for key in ("task1", "task2"):
        ri, c_a, c_alt = data[f"{key}_ri"], data[f"{key}_c_a"], data[f"{key}_c_alt"]
        assert ri.shape == (3, 3) and np.isfinite(ri).all()
        # RI = (c_a' − max(c_min, c_a)) / α with the task's c_min = −10 and α = 10
        np.testing.assert_allclose(ri, (c_alt - np.maximum(-10.0, c_a)) / 10.0, rtol=1e-10, atol=1e-10)
        assert hm[f"{key}_fraction_alternative_chosen"] == pytest.approx(float((ri > 1).mean()))
    h, w, std = _image_stats(tmp_path / "figures" / "fig3_heatmaps.png")
    assert h > 400 and w > 1000  # two maps side by side at 110 dpi (12 × 5.2 in)
    assert std > 0.05  # not a blank canvas


def test_plan_heatmap_and_table1_without_skills_say_how_to_train(tmp_path, capsys):
    for flag in ("--heatmap", "--table1"):
        rc, lines, err = _plan(capsys, flag, "--skills", tmp_path / "none", "--out", tmp_path)
        assert rc == 2 and not lines
        assert "train.py library" in err, err


@pytest.mark.slow
def test_plan_execute_with_gif(skills_dir, tmp_path, capsys):
    gif = tmp_path / "run.png"
    rc, lines, err = _plan(capsys, "--task", "configs/tasks/task1.yaml", "--object-pose", "0.45,0.0,0.01",
                           "--skills", skills_dir, "--no-search", "--execute", "--gif", gif)
    assert rc == 0, err
    js = lines[0]
    assert isinstance(js["success"], bool) and js["outcomes"], js
    assert [o["skill"] for o in js["outcomes"]] == js["chosen"][: len(js["outcomes"])]
    h, w, std = _image_stats(js["figure"])
    assert h >= 100 and w >= 100 and std > 0.02
    # an unreadable scene file is an error that names it
    rc, lines, err = _plan(capsys, "--task", "configs/tasks/task1.yaml", "--object-pose", "0.45,0.0,0.01",
                           "--skills", skills_dir, "--execute", "--scene", tmp_path / "missing.yaml")
    assert rc == 2 and "missing.yaml" in err


# ---------------------------------------------------------------------------------------------
# tptorch.experiments.validate
# ---------------------------------------------------------------------------------------------


def test_roc_auc_matches_scikit_learn_with_ties():
    from tptorch.experiments.validate import roc_auc

    rng = np.random.default_rng(0)
    for n in (2, 5, 40, 200):
        scores = rng.integers(0, 4, size=n).astype(float)  # many ties
        labels = rng.random(n) < 0.5
        labels[0], labels[-1] = True, False
        assert roc_auc(scores, labels) == pytest.approx(roc_auc_score(labels, scores), abs=1e-12)
    assert roc_auc([1.0, 2.0, 3.0], [True, False, True]) == pytest.approx(0.5)
    assert roc_auc([1.0, 1.0], [True, False]) == pytest.approx(0.5)  # a tie is half a win
    assert roc_auc([0.0, 1.0], [False, True]) == 1.0
    assert roc_auc([1.0, 2.0], [True, True]) is None  # one class: undefined


def test_validate_errors_name_the_option(tmp_path, capsys):
    from tptorch.experiments.validate import main

    for grid in ("5", "0x3", "ax2"):
        assert main(["--grid", grid, "--skills", str(tmp_path)]) == 2
        assert "--grid" in capsys.readouterr().err
    assert main(["--grid", "1x1", "--skills", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "train.py library" in capsys.readouterr().err
    assert not (tmp_path / "validation.json").exists()


# ---------------------------------------------------------------------------------------------
# tptorch.pipeline
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow  # spawns train.py (lightning imports: 10-20 s on the loaded machine)
def test_pipeline_stops_at_the_failing_step(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tptorch.pipeline", "--demos", str(tmp_path / "no_demos"),
                        "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    assert "step 'train the skill library' failed" in r.stderr
    assert "no_demos" in r.stderr  # train.py's own message names the missing directory
    assert not (tmp_path / "out" / "summary.json").exists()


@pytest.mark.slow
def test_pipeline_quick_run_end_to_end(tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "tptorch.pipeline", "--quick", "--workers", "1", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert [s["exit"] for s in summary["steps"]] == [0] * 5
    assert summary["heatmap"]["grid"] == 8
    assert summary["validation"]["episodes"] == 2 * 2 * summary["validation"]["poses"]
    auc = summary["validation"]["roc_auc_all"]  # printed rounded, or why there is none
    assert f"over all episodes: {'n/a' if auc is None else f'{auc:.2f}'}" in r.stdout, r.stdout[-2000:]
    for f in ("table1.md", "figures/fig3_heatmaps.png", "validation.json", "skills/insert.skill"):
        assert (out / f).exists(), f
    for png in ("figures/fig3_heatmaps.png", "figures/validation_success_map.png"):
        h, w, std = _image_stats(out / png)
        assert h > 300 and w > 300 and std > 0.02, png
    _check_table1(out, summary["table1"])
    _check_one_point_sweep(out, summary["validation"])


def _check_table1(out, table_summary):
    """README: our batched search and the paper's Nelder–Mead reach the same optima (to ~1e-6),
    here on the skills train.py fitted from the shipped demonstrations (the pipeline's Table 1
    step: ``plan.py --table1``)."""
    rows = json.loads((out / "table1.json").read_text())
    assert len(rows) == 5 and table_summary
    md = (out / "table1.md").read_text().splitlines()
    assert len([line for line in md if line.startswith("| (")]) == 5
    # Measured on this build: ours is at most 1.1e-6 below Nelder–Mead (task 1, box at (0.4, 0.3)),
    # elsewhere equal or above; both stop on a tolerance, so agreement is to ~1e-6, asserted 1e-5.
    shortfall = {(r["p_box"][0], r["p_box"][1], key): r[f"{key}_c_alt_nm"] - r[f"{key}_c_alt_ours"]
                 for r in rows for key in ("task1", "task2")}
    assert max(shortfall.values()) < 1e-5, shortfall


def _check_one_point_sweep(out, summary):
    """The pipeline's validation step (``python -m tptorch.experiments.validate --grid 1x1``): its
    report agrees with its printed summary."""
    from tptorch.experiments.validate import roc_auc

    # the grid point and the post's centre (a grid always has the supports' centres) × 2 tasks × (a, a')
    assert summary["poses"] == 2 and summary["episodes"] == 8
    episodes = json.loads((out / "validation.json").read_text())["episodes"]
    assert len(episodes) == 8
    for key in ("task1", "task2"):
        rows = [e for e in episodes if e["task"] == key]
        assert sorted(e["candidate"] for e in rows) == [0, 0, 1, 1]
        a = [e["success"] for e in rows if e["candidate"] == 0]
        assert summary[f"{key}_success_a"] == pytest.approx(sum(a) / len(a))
    assert summary["roc_auc_all"] == roc_auc([e["confidence"] for e in episodes], [e["success"] for e in episodes])
    h, w, std = _image_stats(out / "figures" / "validation_success_map.png")
    assert h > 500 and w > 1000 and std > 0.02
