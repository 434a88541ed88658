"""The five skills fitted once per test process to the shipped demonstrations, with the configs'
spec and condition regularisation and K fixed at 4 (BIC over 3–12, as train.py does, costs time;
the tests that use these check computations on top of a learned model, not model selection)."""

from __future__ import annotations

import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("grasp_top", "grasp_side", "translate", "insert", "drop")


@functools.lru_cache(maxsize=None)
def quick_library() -> dict:
    import yaml

    from tptorch import data
    from tptorch.models.conditions import ConditionRegularization
    from tptorch.skill import Skill, SkillSpec

    out = {}
    for name in NAMES:
        cfg = ROOT / "configs" / "skills" / f"{name}.yaml"
        reg = ConditionRegularization(**yaml.safe_load(cfg.read_text())["model"]["condition_regularization"])
        out[name], _ = Skill.fit(SkillSpec.from_config(cfg), data.load(ROOT / "assets" / "demos" / f"{name}.npz"),
                                 n_components=4, max_iter=30, condition_regularization=reg)
    return out
