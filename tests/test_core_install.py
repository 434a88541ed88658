"""The core (models, planning, data, scenes, plan.py without --execute) works with PyBullet,
Lightning, TensorBoard, jsonargparse and h5py unavailable, as after `pip install tptorch`.
(matplotlib is not blocked: pytorch-kinematics, a core dependency, requires and imports it.)"""

import importlib
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKED = ("pybullet", "pybullet_data", "pybullet_utils", "lightning", "pytorch_lightning", "lightning_fabric",
           "tensorboard", "h5py", "jsonargparse")


@pytest.mark.slow
def test_core_imports_and_plans_without_the_extras(tmp_path):
    (tmp_path / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import sys
        BLOCKED = {BLOCKED!r}
        class _Blocker:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{{name}} is not installed (blocked by the test)")
                return None
        sys.meta_path.insert(0, _Blocker())
    """))
    script = textwrap.dedent("""
        import json, runpy, sys
        try:
            import pybullet
        except ImportError:
            pass
        else:
            raise SystemExit("the blocker does not work")
        import tptorch as tp
        for name in tp.__all__:
            getattr(tp, name)
        out = OUT
        import pathlib
        pathlib.Path(out).mkdir()
        for name, objs, frames in (("grasp_top", ("o",), ("o", "r")), ("drop", ("o", "b2"), ("b2", "r"))):
            demos = tp.load_demonstrations("assets/demos/" + name + ".npz")[:8]
            skill, _ = tp.Skill.fit(tp.SkillSpec(name, objs, (), frames), demos, 4)
            skill.save(out + "/" + name + ".skill")
        pathlib.Path(out + "/task.yaml").write_text("name: t\\nsequence: [grasp_top, drop]\\n")
        sys.argv = ["plan.py", "--task", out + "/task.yaml", "--object-pose", "0.5,0,0.01", "--skills", out]
        try:
            runpy.run_path("plan.py", run_name="__main__")
        except SystemExit as e:
            assert e.code in (0, None), e.code
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        print(json.dumps({"loaded": loaded}))
    """).replace("OUT", repr(str(tmp_path / "skills"))).replace("BLOCKED", repr(BLOCKED))
    env = {"PYTHONPATH": f"{tmp_path}:{ROOT}", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [l for l in r.stdout.splitlines() if l.strip()]
    import json

    plan = json.loads(lines[0])
    assert plan["chosen"] == ["grasp_top", "drop"] and plan["candidates"][0]["confidence"] > -1e9
    assert json.loads(lines[-1]) == {"loaded": []}


def test_extras_and_console_scripts(monkeypatch, capsys):
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = " ".join(meta["dependencies"])
    for extra in ("pybullet", "lightning", "tensorboard", "h5py", "jsonargparse"):
        assert extra not in core
    extras = meta["optional-dependencies"]
    assert {"sim", "train", "viz", "hdf5", "all", "test"} <= set(extras)
    assert any(d.startswith("torch>=") and "<2.14" in d for d in meta["dependencies"])
    scripts = meta["scripts"]
    assert set(scripts) == {"tptorch-train", "tptorch-plan", "tptorch-validate", "tptorch-convert"}
    for name, target in scripts.items():
        module, func = target.split(":")
        entry = getattr(importlib.import_module(module), func)
        monkeypatch.setattr(sys, "argv", [name, "--help"])
        try:
            code = entry()
        except SystemExit as exc:  # argparse's --help
            code = exc.code
        assert code in (0, None)
        assert "usage" in capsys.readouterr().out.lower()
