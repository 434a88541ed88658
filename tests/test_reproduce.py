"""Every skill, reproduced by its learned model on new scenes inside its demonstrated region,
succeeds physically (issue 6). Skills are trained here from the shipped demonstrations with the
library's skill configs; scenes are drawn from the demonstrator's own distributions with a seed
other than the demonstrations' (0)."""

import json
from pathlib import Path

import pytest
import torch

from tptorch import data
from tptorch.manifolds import ROBOT
from tptorch.models.conditions import ConditionRegularization
from tptorch.models.tp_gmm import Regularization
from tptorch.skill import Skill, SkillSpec
from tptorch.training import read_skill_config

ROOT = Path(__file__).resolve().parents[1]
SKILLS = ("grasp_top", "grasp_side", "translate", "insert", "drop")
TRIALS = 3

pytestmark = pytest.mark.slow


def _train(name: str) -> Skill:
    cfg = read_skill_config(ROOT / "configs" / "skills" / f"{name}.yaml")
    d, m = cfg["data"], cfg["model"]
    spec = SkillSpec(name, tuple(d["objects"]), tuple(d.get("free_parameters") or ()), tuple(d["frames"]))
    kw = {}
    if m.get("ridge"):
        kw["ridge"] = Regularization(**m["ridge"]).ridge_for(ROBOT)
    if m.get("condition_regularization"):
        kw["condition_regularization"] = ConditionRegularization(**m["condition_regularization"])
    if m.get("candidates"):
        kw["candidates"] = tuple(m["candidates"])
    skill, _ = Skill.fit(spec, data.load(ROOT / "assets" / "demos" / f"{name}.npz"),
                         subsample=int(d.get("subsample", 10)), tol=float(m.get("tol", 1e-3)),
                         max_iter=int(cfg["trainer"].get("max_epochs", 100)), **kw)
    return skill


@pytest.fixture(scope="module")
def library():
    return {n: _train(n) for n in SKILLS}


def test_every_learned_skill_reproduces_on_new_scenes(library):
    from tptorch.experiments.reproduce import reproduce

    result = reproduce(library, TRIALS, seed=100)
    json.dumps(result)  # JSON-ready
    for name in SKILLS:
        r = result["skills"][name]
        assert r["trials"] == TRIALS
        assert r["successes"] >= 2, (name, r["failures"])
        assert r["tracking_rms_position_m"]["mean"] < 0.03, (name, r["tracking_rms_position_m"])


def test_cli_errors(tmp_path, capsys):
    from tptorch.experiments.reproduce import main

    assert main(["--skills", str(tmp_path / "missing"), "--trials", "1"]) == 1
    assert "--skills" in capsys.readouterr().err
    assert main(["--skills", str(tmp_path), "--trials", "0"]) == 1
    assert "--trials" in capsys.readouterr().err
