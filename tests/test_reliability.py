"""Bad input never gives a traceback, a half-written file or a silently wrong result.

Property-based (hypothesis): malformed skill, demonstration, task and scene files and malformed
poses go through the command lines' ``main`` functions in-process (no subprocess per example)
and must end with exit status 2, one line ``PROG: error: ...`` naming the file or field, and no
file written. The library is one unit: an interrupted ``train.py library`` leaves the previous
library loadable and intact (fast: at every step of a faked training run; slow: SIGINT to the
real command at random moments).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import math
import os
import signal
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tptorch import data as tdata
from tptorch.library import MANIFEST
from tptorch.skill import Skill, SkillFormatError, SkillSpec, load_library
from tptorch.validation import FILE_MODE, check_skill_state, write_json

ROOT = Path(__file__).resolve().parents[1]
SKILLS = ("grasp_top", "grasp_side", "translate", "insert", "drop")
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TASK = str(ROOT / "configs" / "tasks" / "task2.yaml")
POSE = "0.5,0.0,0.01"


def _script(name):
    spec = importlib.util.spec_from_file_location(f"_{name}_script", ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


PLAN = _script("plan")
TRAIN = _script("train")


def run(main, argv):
    """``main(argv)`` in-process → (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def assert_one_line_error(rc, out, err, prog, *needles):
    assert rc == 2, (rc, err)
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])


def spec_of(name) -> SkillSpec:
    d = yaml.safe_load((ROOT / "configs" / "skills" / f"{name}.yaml").read_text())["data"]
    return SkillSpec(name, tuple(d["objects"]), tuple(d.get("free_parameters") or ()), tuple(d["frames"]))


@pytest.fixture(scope="module")
def untrained_library(tmp_path_factory):
    """The five skills, untrained (valid buffers), saved one by one (no manifest)."""
    d = tmp_path_factory.mktemp("skills")
    for n in SKILLS:
        Skill(spec_of(n), 3).save(d / f"{n}.skill")
    return d


# ----------------------------------------------------------------------------- skill files
def _float_keys(directory):
    sd = torch.load(directory / "drop.skill", weights_only=True)["state_dict"]
    return sorted(k for k, v in sd.items() if v.is_floating_point())


@FAST
@given(data=st.data())
def test_corrupt_skill_tensor_is_refused_by_plan(untrained_library, data):
    keys = _float_keys(untrained_library)
    key = data.draw(st.sampled_from(keys), label="tensor")
    payload = torch.load(untrained_library / "drop.skill", weights_only=True)
    t = payload["state_dict"][key]
    kind = data.draw(st.sampled_from(["nan", "inf", "-inf", "far", "shape"]), label="kind")
    if kind == "-inf" and key.rsplit(".", 1)[-1].startswith("log_"):
        kind = "nan"  # -inf is a zero probability in a log-probability tensor
    if kind == "far" and not (key.endswith("means") and t.shape[-1] in (7, 8)):
        kind = "inf"
    if kind == "shape":
        payload["state_dict"][key] = torch.zeros(*t.shape, 2, dtype=t.dtype)
    else:
        i = data.draw(st.integers(0, t.numel() - 1), label="index")
        if kind == "far":
            i = (i // t.shape[-1]) * t.shape[-1] + data.draw(st.integers(0, 2))
        value = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf,
                 "far": data.draw(st.sampled_from([1e150, -6.0, 1e9]))}[kind]
        t.reshape(-1)[i] = value
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for n in SKILLS:
            (d / f"{n}.skill").write_bytes((untrained_library / f"{n}.skill").read_bytes())
        torch.save(payload, d / "drop.skill")
        out = d / "out"
        rc, o, e = run(PLAN, ["--task", TASK, "--object-pose", POSE, "--skills", d, "--out", out])
        assert_one_line_error(rc, o, e, "plan.py", d / "drop.skill")
        if kind != "shape":
            assert repr(key) in e
        assert not out.exists()


PAYLOAD_EDITS = {
    "spec name not a string": lambda p: p["spec"].__setitem__("name", 3),
    "unknown frame": lambda p: p["spec"].__setitem__("frames", ["b2", "zz"]),
    "no spec": lambda p: p.pop("spec"),
    "n_components a word": lambda p: p.__setitem__("n_components", "four"),
    "n_components differs": lambda p: p.__setitem__("n_components", 5),
    "extra tensor": lambda p: p["state_dict"].__setitem__("bogus", torch.zeros(2)),
    "missing tensor": lambda p: p["state_dict"].pop("effect.covs"),
    "tensor a string": lambda p: p["state_dict"].__setitem__("effect.covs", "x"),
    "int tensor": lambda p: p["state_dict"].__setitem__("effect.covs", torch.zeros(4, 6, 6, dtype=torch.int64)),
    "version": lambda p: p.__setitem__("format_version", 99),
    "not a dict": lambda p: p.clear(),
}


@FAST
@given(edit=st.sampled_from(sorted(PAYLOAD_EDITS)))
def test_malformed_skill_payload_is_refused(untrained_library, edit):
    payload = torch.load(untrained_library / "drop.skill", weights_only=True)
    PAYLOAD_EDITS[edit](payload)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "drop.skill"
        torch.save(payload, p)
        with pytest.raises(SkillFormatError, match=str(p)) as info:
            Skill.load(p)
        assert "\n" not in str(info.value)


@FAST
@given(cut=st.floats(0.0, 0.99))
def test_truncated_skill_file_is_refused(untrained_library, cut):
    raw = (untrained_library / "drop.skill").read_bytes()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "drop.skill"
        p.write_bytes(raw[: int(cut * len(raw))])
        with pytest.raises(SkillFormatError, match=str(p)):
            Skill.load(p)


@pytest.mark.parametrize("edit, message", [
    (lambda sd: sd["trajectory.gmm.means"].view(-1).__setitem__(0, math.nan), "contains NaN"),
    (lambda sd: sd["trajectory.gmm.covs"][0, 0].mul_(-1), "not positive definite"),
    (lambda sd: sd["precondition.covs"][0].__setitem__((0, 1), 0.5), "not symmetric"),
    (lambda sd: sd["trajectory.gmm.log_weights"].add_(0.1), "do not sum to 1"),
    (lambda sd: sd["trajectory.dynamics.log_transition"].__setitem__((0, 1), -0.5), "does not sum to 1"),
    (lambda sd: sd["effect.means"][0].__setitem__(3, 1.5), "quaternion"),
    (lambda sd: sd["trajectory.dynamics.duration_std"].__setitem__(0, 0.0), "positive"),
])
def test_skill_numbers_are_checked(tmp_path, edit, message):
    skill = Skill(spec_of("drop"), 3)
    sd = {k: v.clone() for k, v in skill.state_dict().items()}
    check_skill_state(sd)  # the untouched state passes
    edit(sd)
    with pytest.raises(ValueError, match=message):
        check_skill_state(sd)


def test_nan_skill_used_to_give_nan_json(untrained_library, tmp_path):
    # On main a NaN mean gave exit 0 and NaN confidences in the JSON.
    for n in SKILLS:
        (tmp_path / f"{n}.skill").write_bytes((untrained_library / f"{n}.skill").read_bytes())
    payload = torch.load(tmp_path / "insert.skill", weights_only=True)
    payload["state_dict"]["trajectory.gmm.means"][0, 0, 0] = math.nan
    torch.save(payload, tmp_path / "insert.skill")
    rc, o, e = run(PLAN, ["--task", TASK, "--object-pose", POSE, "--skills", tmp_path])
    assert_one_line_error(rc, o, e, "plan.py", "insert.skill", "trajectory.gmm.means", "NaN")


# ----------------------------------------------------------------------------- libraries
def test_library_without_manifest_refuses_two_files_of_one_skill(untrained_library, tmp_path):
    for n in ("drop", "insert"):
        (tmp_path / f"{n}.skill").write_bytes((untrained_library / f"{n}.skill").read_bytes())
    (tmp_path / "drop_old.skill").write_bytes((untrained_library / "drop.skill").read_bytes())
    with pytest.raises(SkillFormatError, match=r"drop\.skill and drop_old\.skill both hold skill 'drop'"):
        load_library(tmp_path)


def _fake_library_run(monkeypatch, interrupt_at=None, tag=0.0):
    """train_library with train_skill replaced by a fast fake (an untrained skill whose
    final_gripper is ``tag``), raising KeyboardInterrupt at call ``interrupt_at``."""
    import tptorch.training as training

    calls = []

    def fake_train_skill(cfg, *, out_dir, figures_dir=None, **kw):
        name = cfg["data"]["skill"]
        if interrupt_at is not None and len(calls) == interrupt_at:
            raise KeyboardInterrupt
        calls.append(name)
        s = Skill(spec_of(name), 3)
        s.final_gripper.fill_(tag)
        s.save(Path(out_dir) / f"{name}.skill")
        write_json(Path(out_dir) / f"{name}.json", {"skill": name})
        if figures_dir is not None:
            Path(figures_dir).mkdir(parents=True, exist_ok=True)
            (Path(figures_dir) / f"skill_{name}.png").write_bytes(b"png")
        return {"skill": name, "M_a": 6, "K_a": 3, "TP_a": list(s.spec.frames), "O_a": [], "F_a": [],
                "train_s": 0.0, "n_samples": 1, "iterations": 1, "candidates": [3]}

    monkeypatch.setattr(training, "train_skill", fake_train_skill)
    return calls


def _configs():
    return [ROOT / "configs" / "skills" / f"{n}.yaml" for n in SKILLS]


def _tags(directory):
    return {n: float(s.final_gripper) for n, s in load_library(directory).items()}


@pytest.mark.parametrize("moment", list(range(len(SKILLS))) + ["table", "manifest", "swap"])
def test_interrupted_library_run_leaves_the_previous_library(tmp_path, monkeypatch, moment):
    import tptorch.library as library
    import tptorch.training as training

    out, figs = tmp_path / "skills", tmp_path / "figures"
    _fake_library_run(monkeypatch, tag=0.01)
    training.train_library(_configs(), out_dir=out, figures_dir=figs, progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert _tags(out) == {n: 0.01 for n in SKILLS}
    assert (out / MANIFEST).exists() and sorted(p.name for p in figs.iterdir()) == sorted(f"skill_{n}.png" for n in SKILLS)

    _fake_library_run(monkeypatch, interrupt_at=moment if isinstance(moment, int) else None, tag=0.02)

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    if moment == "table":
        monkeypatch.setattr("tptorch.figures.write_fig2_table", interrupt)
    elif moment == "manifest":
        monkeypatch.setattr(library, "write_manifest", interrupt)
    elif moment == "swap":  # between moving the old library aside and moving the new one in
        real, n = os.replace, []

        def second_replace_fails(a, b):
            n.append(1)
            if len(n) == 2:
                raise KeyboardInterrupt
            return real(a, b)

        monkeypatch.setattr(library.os, "replace", second_replace_fails)
    with pytest.raises(KeyboardInterrupt):
        training.train_library(_configs(), out_dir=out, figures_dir=figs, progress=False)
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _tags(out) == {n: 0.01 for n in SKILLS}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figures", "skills"]  # no staging left


def test_library_refuses_mixed_runs_and_stray_files(tmp_path, monkeypatch):
    import tptorch.training as training

    a, b = tmp_path / "a", tmp_path / "b"
    _fake_library_run(monkeypatch, tag=0.01)
    training.train_library(_configs(), out_dir=a, figures_dir=None, progress=False)
    _fake_library_run(monkeypatch, tag=0.02)
    training.train_library(_configs(), out_dir=b, figures_dir=None, progress=False)
    assert _tags(b) == {n: 0.02 for n in SKILLS}
    manifest = json.loads((a / MANIFEST).read_text())
    assert sorted(manifest["skills"]) == sorted(SKILLS) and "configs" in manifest["training"]
    # A skill of another run copied in: its hash differs from the manifest's.
    (a / "drop.skill").write_bytes((b / "drop.skill").read_bytes())
    with pytest.raises(SkillFormatError, match=r"drop\.skill: content does not match"):
        load_library(a)
    rc, o, e = run(PLAN, ["--task", TASK, "--object-pose", POSE, "--skills", a])
    assert_one_line_error(rc, o, e, "plan.py", "drop.skill", "manifest.json")
    # A stray skill file next to a library.
    (b / "drop2.skill").write_bytes((b / "drop.skill").read_bytes())
    with pytest.raises(SkillFormatError, match=r"drop2\.skill not listed in manifest\.json"):
        load_library(b)


def test_refitting_one_skill_into_a_library_updates_its_manifest(tmp_path, monkeypatch):
    import tptorch.training as training
    from tptorch.library import record_replacement

    _fake_library_run(monkeypatch, tag=0.01)
    training.train_library(_configs(), out_dir=tmp_path, figures_dir=None, progress=False)
    s = Skill(spec_of("drop"), 4)
    s.final_gripper.fill_(0.03)
    s.save(tmp_path / "drop.skill")  # as train.py fit --config configs/skills/drop.yaml does
    with pytest.raises(SkillFormatError, match="content does not match"):
        load_library(tmp_path)
    assert record_replacement(tmp_path / "drop.skill", {"by": "test"})
    assert _tags(tmp_path) == {**{n: 0.01 for n in SKILLS}, "drop": 0.03}
    assert not record_replacement(Skill(spec_of("drop"), 3).save(tmp_path / "single" / "drop.skill"), {})


def test_library_out_with_foreign_files_is_refused(tmp_path, monkeypatch):
    import tptorch.training as training

    _fake_library_run(monkeypatch)
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"--out: .* holds 'notes.txt'"):
        training.train_library(_configs(), out_dir=tmp_path, figures_dir=None, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_written_files_are_0644(tmp_path):
    p = Skill(spec_of("drop"), 3).save(tmp_path / "x.skill")
    j = write_json(tmp_path / "x.json", {"a": 1})
    for f in (p, j):
        assert f.stat().st_mode & 0o777 == FILE_MODE
    with pytest.raises(ValueError, match=r"non-finite number in a\[1\]"):
        write_json(tmp_path / "y.json", {"a": [0.0, math.nan]})
    assert not (tmp_path / "y.json").exists()


# ----------------------------------------------------------------------------- demonstrations
def _raw(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(bytes(arrays["header"]).decode())


def _write_raw(path, arrays, header):
    arrays = dict(arrays)
    if header is not None:
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


DROP = ROOT / "assets" / "demos" / "drop.npz"
BAD_VALUES = st.sampled_from([math.nan, math.inf, -math.inf, 1e150, -1e150, 6.0, -7.5])


@st.composite
def corrupt_demos(draw):
    """(arrays, header, kind): the shipped drop demonstrations with one defect."""
    arrays, header = _raw(DROP)
    kind = draw(st.sampled_from(["value", "shape", "dtype", "rate", "truncate", "header", "missing"]))
    keys = sorted(k for k in arrays if k != "header")
    if kind == "value":
        k = draw(st.sampled_from([k for k in keys if arrays[k].ndim == 2]))
        a = arrays[k].copy()
        row = draw(st.integers(0, a.shape[0] - 1))
        col = draw(st.integers(0, a.shape[1] - 1))
        a[row, col] = draw(BAD_VALUES)
        arrays[k] = a
    elif kind == "shape":
        k = draw(st.sampled_from(keys))
        a = arrays[k]
        arrays[k] = draw(st.sampled_from([a[..., :-1], a[:1], a.reshape(-1), np.concatenate([a, a[:1]])]))
        if arrays[k].shape == a.shape:
            arrays[k] = a[..., :-1]
    elif kind == "dtype":
        arrays[draw(st.sampled_from(keys))] = np.array(["x"] * 3)
    elif kind == "rate":
        i = draw(st.integers(0, len(header["demos"]) - 1))
        header["demos"][i]["rate_hz"] = draw(st.sampled_from([25.0, 100.0, -1.0, 0.0, "abc", None, math.nan]))
    elif kind == "header":
        header = draw(st.sampled_from([None, {"format_version": 1}, {**header, "demos": "x"},
                                       {**header, "count": 99}, {**header, "demos": [1, 2]}]))
        if header is None:
            arrays["header"] = np.frombuffer(b"\xff\xfe not json", dtype=np.uint8)
    elif kind == "missing":
        del arrays[draw(st.sampled_from(keys))]
    return arrays, header, kind, draw(st.floats(0.05, 0.95))


@FAST
@given(case=corrupt_demos())
def test_corrupt_demonstrations_are_refused_by_train(case):
    arrays, header, kind, cut = case
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        demos = d / "demos"
        demos.mkdir()
        f = demos / "drop.npz"
        _write_raw(f, arrays, header if header is not None or kind != "header" else None)
        if kind == "truncate":
            raw = f.read_bytes()
            f.write_bytes(raw[: int(cut * len(raw))])
        out = d / "lib" / "skills"
        rc, o, e = run(TRAIN, ["library", "--skills", ROOT / "configs" / "skills" / "drop.yaml", "--demos", demos,
                               "--out", out, "--no-figures", "--no-progress"])
        assert_one_line_error(rc, o, e, "train.py", f)
        assert not (d / "lib").exists() or list((d / "lib").iterdir()) == []


def test_demonstration_checks_name_demo_and_row(tmp_path):
    arrays, header = _raw(DROP)
    arrays["d2_robot"] = arrays["d2_robot"].copy()
    arrays["d2_robot"][-1, 1] = 1e150  # the last sample: on main this trained and predicted 1.7e149 m
    _write_raw(tmp_path / "drop.npz", arrays, header)
    n = arrays["d2_robot"].shape[0] - 1
    with pytest.raises(tdata.DemonstrationFormatError, match=rf"drop\.npz: demonstration 2: robot: row {n}: .*1e\+150"):
        tdata.load(tmp_path / "drop.npz")
    arrays, header = _raw(DROP)
    header["demos"][3]["rate_hz"] = 25.0
    _write_raw(tmp_path / "drop.npz", arrays, header)
    with pytest.raises(tdata.DemonstrationFormatError, match=r"drop\.npz: demonstrations\[3\]\.rate_hz: 25\.0 Hz differs"):
        tdata.load(tmp_path / "drop.npz")


def test_quaternions_within_tolerance_are_renormalised():
    demo = tdata.load(DROP)[0]
    robot = demo.robot.clone()
    robot[:, 3:7] *= 1.0009  # inside the tolerance: accepted, and made unit for training
    d = tdata.Demonstration("drop", robot, demo.objects, demo.rate_hz)
    assert torch.allclose(d.robot[:, 3:7].norm(dim=-1), torch.ones(d.length), atol=1e-14, rtol=0)
    assert torch.allclose(d.robot[:, 3:7], demo.robot[:, 3:7], atol=1e-15)
    robot[:, 3:7] *= 1.01
    with pytest.raises(tdata.DemonstrationFormatError, match="unit norm within 0.001; row 0"):
        tdata.Demonstration("drop", robot, demo.objects, demo.rate_hz)


# ----------------------------------------------------------------------------- task and scene files
NOT_A_NUMBER = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, True, None, [1.0], {"a": 1}, "1e999"]),
    st.text(min_size=1, max_size=8).filter(lambda s: not _is_number(s)),
)


def _is_number(s):
    try:
        float(s)
        return True
    except ValueError:
        return False


@FAST
@given(key=st.sampled_from(["c_min", "alpha"]), value=NOT_A_NUMBER)
def test_bad_task_numbers_are_refused(key, value):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "task.yaml"
        p.write_text(yaml.safe_dump({"name": "t", "sequence": ["grasp_side", "insert"], "decision": {key: value}}))
        rc, o, e = run(PLAN, ["--task", p, "--object-pose", POSE, "--skills", Path(d) / "none"])
        assert_one_line_error(rc, o, e, "plan.py", p, f"decision.{key}")


@FAST
@given(raw=st.binary(max_size=200))
def test_binary_or_garbage_task_file_is_refused(raw):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "task.yaml"
        p.write_bytes(raw)
        rc, o, e = run(PLAN, ["--task", p, "--object-pose", POSE, "--skills", Path(d) / "none"])
        assert_one_line_error(rc, o, e, "plan.py", p)


def test_task_file_that_is_a_directory_or_bad_yaml(tmp_path):
    rc, o, e = run(PLAN, ["--task", tmp_path, "--object-pose", POSE])
    assert_one_line_error(rc, o, e, "plan.py", tmp_path, "is a directory")
    p = tmp_path / "t.yaml"
    p.write_text("name: t\nsequence: [a, b\n")
    rc, o, e = run(PLAN, ["--task", p, "--object-pose", POSE])
    assert_one_line_error(rc, o, e, "plan.py", p, "not valid YAML", "line 3")


def _number_leaves(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _number_leaves(v, (*prefix, k))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            yield (*prefix, k)
        elif isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
            yield (*prefix, k, len(v))  # a list of numbers: one element is corrupted


@FAST
@given(data=st.data())
def test_bad_scene_numbers_are_refused(data):
    from tptorch.sim.config import DEFAULTS

    leaf = data.draw(st.sampled_from(sorted(_number_leaves(DEFAULTS))), label="key")
    bad = [math.nan, math.inf, -math.inf, "abc", None, [1.0, 2.0]]
    if leaf[-1] == "mass":
        bad.remove(None)  # `mass: null` is valid: it makes the object static (no movable object left)
    value = data.draw(st.sampled_from(bad), label="value")
    cfg = node = {}
    if isinstance(leaf[-1], int):  # (..., key, length): corrupt element j of that list
        *leaf, n = leaf
        j = data.draw(st.integers(0, n - 1), label="element")
        default = DEFAULTS
        for k in leaf:
            default = default[k]
        value = [value if i == j else x for i, x in enumerate(default)]
    for k in leaf[:-1]:
        node = node.setdefault(k, {})
    node[leaf[-1]] = value
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scene.yaml"
        p.write_text(yaml.safe_dump(cfg))
        rc, o, e = run(PLAN, ["--task", TASK, "--object-pose", POSE, "--scene", p, "--skills", Path(d) / "none"])
        assert_one_line_error(rc, o, e, "plan.py", p, ".".join(leaf))


# ----------------------------------------------------------------------------- poses
BAD_ITEM = st.one_of(
    st.lists(st.floats(0.2, 0.7), min_size=0, max_size=2),
    st.lists(st.floats(0.2, 0.7), min_size=5, max_size=6),
    st.lists(st.one_of(st.text(max_size=4), st.none(), st.booleans()), min_size=3, max_size=4),
    st.tuples(st.sampled_from([math.nan, math.inf, 5.0, -3.0]), st.just(0.0), st.just(0.01)).map(list),
    st.sampled_from([["0.5,0", "0.01"], "0.5,0,0.01", {"object_pose": "x"}, 3]),
)


@FAST
@given(good=st.integers(0, 3), bad=BAD_ITEM)
def test_bad_scenes_items_name_their_index(untrained_library, good, bad):
    items = [[0.5, 0.0, 0.01]] * good + [bad]
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scenes.json"
        p.write_text(json.dumps(items))
        rc, o, e = run(PLAN, ["--task", TASK, "--scenes", p, "--skills", untrained_library])
        assert_one_line_error(rc, o, e, "plan.py", f"--scenes[{good}]", p)
        assert "--object-pose" not in e


@FAST
@given(text=st.one_of(st.text(max_size=12), st.sampled_from(["nan,0,0.01", "0.5,0", "1e400,0,0", "0.5,0,0.01,0,1", "9,0,0"])))
def test_bad_object_pose_is_refused(untrained_library, text):
    try:
        vals = [float(v) for v in text.split(",")]
        valid = len(vals) in (3, 4) and all(math.isfinite(v) for v in vals) and 0.15 <= vals[0] <= 0.8 \
            and -0.6 <= vals[1] <= 0.6 and 0 <= vals[2] <= 0.4
    except ValueError:
        valid = False
    if valid or text.startswith("-"):  # "-..." is an option to argparse
        return
    rc, o, e = run(PLAN, ["--task", TASK, "--object-pose", text, "--skills", untrained_library])
    assert_one_line_error(rc, o, e, "plan.py", "--object-pose")


# ----------------------------------------------------------------------------- small items
@pytest.mark.parametrize("grid", ["0", "1", "-3"])
def test_heatmap_grid_is_checked(untrained_library, tmp_path, grid):
    rc, o, e = run(PLAN, ["--heatmap", "--grid", grid, "--skills", untrained_library, "--out", tmp_path / "o"])
    assert_one_line_error(rc, o, e, "plan.py", "--grid", grid)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["abc", "0", "-2", "1.5"])
def test_bad_thread_count(monkeypatch, value):
    monkeypatch.setenv("TPTORCH_NUM_THREADS", value)
    threads = torch.get_num_threads()
    rc, o, e = run(PLAN, ["--task", TASK, "--object-pose", POSE])
    torch.set_num_threads(threads)
    assert_one_line_error(rc, o, e, "plan.py", "TPTORCH_NUM_THREADS", value)


def test_argparse_errors_are_one_line():
    rc, o, e = run(PLAN, ["--grid", "x"])
    assert_one_line_error(rc, o, e, "plan.py", "--grid")


def test_ctrl_c_is_one_line_and_130(monkeypatch):
    import tptorch.planning as planning

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(planning, "load_task", interrupted)
    rc, o, e = run(PLAN, ["--task", TASK, "--object-pose", POSE])
    assert rc == 130 and o == "" and e.strip() == "plan.py: interrupted"


def test_demonstrate_num(monkeypatch, tmp_path):
    from tptorch.sim import demonstrate

    rc, o, e = run(demonstrate.main, ["--skill", "drop", "--num", "0", "--out", tmp_path])
    assert_one_line_error(rc, o, e, "python -m tptorch.sim.demonstrate", "--num", "0")
    jobs = []

    class FakeEnv:
        config = {"success": {"max_contact_force": 25.0}}

        def __init__(self, *a, **k):
            pass

        def close(self):
            pass

    monkeypatch.setattr(demonstrate, "SimEnv", FakeEnv)
    monkeypatch.setattr(demonstrate, "generate", lambda skill, num, *a, **k: jobs.append((skill, num)) or [])
    monkeypatch.setattr(demonstrate, "save", lambda path, demos: path)
    rc, o, e = run(demonstrate.main, ["--all", "--num", "2", "--out", tmp_path, "--quiet"])
    assert rc == 0 and sorted(jobs) == sorted((k, 2) for k in demonstrate.DEFAULT_COUNTS)


def test_validate_and_reproduce_errors(tmp_path):
    from tptorch.experiments import reproduce, validate

    rc, o, e = run(validate.main, ["--grid", "0x3", "--out", tmp_path / "o"])
    assert_one_line_error(rc, o, e, "python -m tptorch.experiments.validate", "--grid")
    rc, o, e = run(reproduce.main, ["--skills", tmp_path / "missing", "--trials", "1"])
    assert_one_line_error(rc, o, e, "python -m tptorch.experiments.reproduce", "--skills")
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- slow: real runs
@pytest.mark.slow
def test_fit_without_logger_writes_nothing_in_the_working_directory(tmp_path):
    cfg = yaml.safe_load((ROOT / "configs" / "skills" / "drop.yaml").read_text())
    cfg["data"]["demos"] = str(DROP)
    cfg["model"].update(out=str(tmp_path / "out" / "drop.skill"), figure=None, candidates=[3])
    cfg["trainer"] = {"max_epochs": 5}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    work = tmp_path / "work"
    work.mkdir()
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "fit", "--config", str(tmp_path / "cfg.yaml"),
                        "--trainer.logger", "false", "--trainer.enable_progress_bar", "false"],
                       cwd=work, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-2000:]
    assert list(work.iterdir()) == []
    assert (tmp_path / "out" / "drop.skill").stat().st_mode & 0o777 == FILE_MODE


_SIGINT_LIBRARY = ("library", "--skills", "drop", "insert", "translate", "--no-figures", "--no-progress")


@pytest.fixture(scope="module")
def first_library(tmp_path_factory):
    """The library of a completed ``train.py library`` run (the same for every delay below)."""
    out = tmp_path_factory.mktemp("first") / "skills"
    first = subprocess.run([sys.executable, str(ROOT / "train.py"), *_SIGINT_LIBRARY, "--out", str(out)], cwd=ROOT,
                           capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert first.returncode == 0, first.stderr[-2000:]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.5, 3.0, 6.0, 9.0, 14.0])
def test_sigint_during_library_training_keeps_the_previous_library(first_library, tmp_path, delay):
    out = tmp_path / "skills"
    shutil.copytree(first_library, out)
    cmd = [sys.executable, str(ROOT / "train.py"), *_SIGINT_LIBRARY, "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # Interrupted, the second run must leave the first run's files byte for byte.
    proc = subprocess.Popen([*cmd, "--seed", "1"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=600)
    if delay < 1.0:  # still importing torch: certainly interrupted
        assert proc.returncode == 130, stderr[-2000:]
    lib = load_library(out)  # always one consistent library, never a mix
    assert sorted(lib) == ["drop", "insert", "translate"]
    if proc.returncode == 130:
        assert stderr.strip().splitlines()[-1] == "train.py: interrupted", stderr
        assert stdout == ""
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    else:
        # Finished before the signal (0), or the signal came after main() had returned, while the
        # interpreter shut down: then Python dies by SIGINT (-2), but the library was complete.
        assert proc.returncode in (0, -signal.SIGINT), stderr[-2000:]
        assert "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["skills"]


def test_error_raised_by_an_interrupted_import_exits_130():
    # Ctrl-C inside numpy's C-extension import surfaces as ImportError, not KeyboardInterrupt.
    import os as _os
    import signal as _signal

    from tptorch.cli import command

    @command("demo")
    def interrupted(argv=None):
        try:
            _os.kill(_os.getpid(), _signal.SIGINT)
            time.sleep(1.0)
        except KeyboardInterrupt:
            raise ImportError("cannot load module more than once per process") from None
        return 0

    @command("demo")
    def broken(argv=None):
        raise ImportError("no module named nothing")

    assert interrupted([]) == 130
    with pytest.raises(ImportError):
        broken([])


def test_optimiser_refuses_object_poses_of_the_wrong_shape():
    """optimize_free_parameters checks the scene's object poses (one (B, 7) pose per scene) and
    names the object; before, a malformed pose reached the skills unchecked."""
    import torch

    from test_nelder_mead import Place, _scene
    from tptorch.planning import FreeSlot, optimize_free_parameters

    robot, objects = _scene(2, torch.Generator().manual_seed(0))
    init = torch.tensor([0.5, 0.0, 0.05, 0.0]).expand(2, 1, 4).clone()
    for bad, got in ((objects["o"][:, :3], r"got \(2, 3\)"), (objects["o"][:1], r"got \(1, 7\)"),
                     (objects["o"].tolist(), "got list")):
        with pytest.raises(ValueError, match=rf"objects\['o'\]: expected a tensor of shape \(2, 7\).*{got}"):
            optimize_free_parameters([Place([0.40, 0.20], 0.3)], robot, {"o": bad}, [FreeSlot(0, "d")], init)
    with pytest.raises(ValueError, match=r"robot: expected a tensor of shape \(N, 8\).*got list"):
        optimize_free_parameters([Place([0.40, 0.20], 0.3)], robot.tolist(), objects, [FreeSlot(0, "d")], init)


def test_decision_rule_takes_plain_numbers_as_float64():
    """prefer_alternative on plain numbers, 1e-10 above its threshold (a' better by α + 1e-10):
    taken under either default dtype; rounded to float32 (the default of a user's process, and
    what torch.as_tensor of a list gives there) the margin would vanish."""
    import torch

    from tptorch.planning.decision import DecisionRule

    rule = DecisionRule()
    old = torch.get_default_dtype()
    try:
        for dtype in (torch.float64, torch.float32):
            torch.set_default_dtype(dtype)
            assert rule.prefer_alternative([5.0, -2.0], [-5.0000000001, -3.1234567891]).tolist() == [True, False]
    finally:
        torch.set_default_dtype(old)
