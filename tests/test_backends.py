"""Validation sweeps on the process pool and on Ray: same jobs, same outcomes (physics is
deterministic). Slow: it runs simulation episodes on both backends."""

import json

import pytest

from tptorch.experiments import backends

pytestmark = pytest.mark.slow


def test_unknown_backend_and_stray_address_are_rejected():
    with pytest.raises(ValueError, match="backend"):
        backends.run_episodes([], "skills", None, backend="dask")
    with pytest.raises(ValueError, match="address"):
        backends.run_episodes([], "skills", None, backend="pool", address="auto")


def test_pool_and_ray_give_the_same_outcomes(library, tmp_path):
    pytest.importorskip("ray")
    from tptorch.experiments.validate import run_sweep

    skills_dir = tmp_path / "skills"
    skills_dir.mkdir()
    for name, skill in library.items():
        skill.save(skills_dir / f"{name}.skill")
    out = {}
    for backend in ("pool", "ray"):
        summary = run_sweep(skills_dir, poses="random", n=1, workers=2, out_dir=tmp_path / backend, progress=False,
                            backend=backend)
        episodes = json.loads((tmp_path / backend / "validation.json").read_text())["episodes"]
        out[backend] = (summary, episodes)
    # one held-out pose, 2 tasks, a and a' (the episodes of one pose run on both workers)
    assert out["pool"][0]["episodes"] == out["ray"][0]["episodes"] == 4
    for a, b in zip(out["pool"][1], out["ray"][1]):
        assert (a["task"], a["pose_index"], a["candidate"]) == (b["task"], b["pose_index"], b["candidate"])
        assert a["success"] == b["success"] and a.get("failed_skill") == b.get("failed_skill")
        assert a["outcomes"] == b["outcomes"]
    for key in ("task1_success_a", "task1_success_alt", "task2_success_a", "task2_success_alt"):
        assert out["pool"][0][key] == out["ray"][0][key]
