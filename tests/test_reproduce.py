"""Every skill, reproduced by its learned model on new scenes inside its demonstrated region,
succeeds physically (issue 6). Skills are trained here from the shipped demonstrations with the
library's skill configs; scenes are drawn from the demonstrator's own distributions with a seed
other than the demonstrations' (0)."""

import json
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]
SKILLS = ("grasp_top", "grasp_side", "translate", "insert", "drop")
TRIALS = 3

pytestmark = pytest.mark.slow


def test_every_learned_skill_reproduces_on_new_scenes(library):
    from tptorch.experiments.reproduce import reproduce

    from tptorch import data

    result = reproduce(library, TRIALS, seed=100)
    json.dumps(result)  # JSON-ready
    for name in SKILLS:
        r = result["skills"][name]
        assert r["trials"] == TRIALS
        # README: 10/10 with --trials 10 for every skill, insert included (its slot miss of issue
        # 11 was the controller's posture at a joint limit, fixed), so every one of these succeeds.
        assert r["successes"] == TRIALS, (name, r["failures"])
        # Tracking: the README's ~2 mm (benchmarks/sim.py) is free motion; in contact (a box pushed
        # into a 3 mm-clearance slot, fingers closing on it) the hand stays off the reference, and
        # the scripted demonstrations themselves track at up to ~1.4 cm RMS. Bound: no worse than
        # the worst demonstration of the skill plus 5 mm.
        demos = data.load(ROOT / "assets" / "demos" / f"{name}.npz")
        worst_demo = max(d.meta["tracking_rms_position_m"] for d in demos)
        assert r["tracking_rms_position_m"]["mean"] < worst_demo + 0.005, (name, r["tracking_rms_position_m"], worst_demo)


def test_cli_errors(tmp_path, capsys):
    from tptorch.experiments.reproduce import main

    assert main(["--skills", str(tmp_path / "missing"), "--trials", "1"]) == 2
    assert "--skills" in capsys.readouterr().err
    assert main(["--skills", str(tmp_path), "--trials", "0"]) == 2
    assert "--trials" in capsys.readouterr().err
