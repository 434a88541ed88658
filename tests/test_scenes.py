"""Scenes with any objects: configuration defaults, supports, planning scenes, physical checks,
and a renamed copy of the paper's scene planning exactly like the original."""

import math
from pathlib import Path

import pytest
import torch

from tptorch import data
from tptorch.experiments import scenes as sc
from tptorch.planning import evaluate_sequence
from tptorch.sim.config import DEFAULTS, load_scene_config, main_object, movable_names, static_names
from tptorch.skill import Skill, SkillSpec

ROOT = Path(__file__).resolve().parents[1]
RENAME = {"o": "parcel", "platform": "shelf", "b1": "dock", "b2": "crate"}


def renamed_config() -> dict:
    return load_scene_config({"objects": {RENAME[k]: {kk: vv for kk, vv in v.items()} for k, v in DEFAULTS["objects"].items()}})


def test_scene_with_one_object_gets_every_default():
    cfg = load_scene_config({"objects": {"cup": {"size": [0.05, 0.05, 0.08], "mass": 0.2}}})
    assert list(cfg["objects"]) == ["cup"]
    cup = cfg["objects"]["cup"]
    assert cup["shape"] == "box" and cup["lateral_friction"] == 1.0
    assert cup["pose"] == [0.5, 0.0, 0.04, 0.0]  # resting on the table
    assert cfg["physics"] == DEFAULTS["physics"] and cfg["robot"]["start"] is None
    assert movable_names(cfg) == ("cup",) and static_names(cfg) == () and main_object(cfg) == "cup"
    # no support: everything rests on the table
    assert float(sc.support_height(cfg, 0.35, 0.3)) == 0.0


def test_shape_inference_and_bad_keys():
    cfg = load_scene_config({"objects": {"s": {"lip": 0.01}, "b": {"floor_thickness": 0.004}, "m": {"mass": 0.1}}})
    assert [cfg["objects"][n]["shape"] for n in "sbm"] == ["slot", "bin", "box"]
    assert cfg["objects"]["s"]["inner"] == [0.045, 0.046]
    with pytest.raises(ValueError, match=r"objects\.m\.colour.*expected one of"):
        load_scene_config({"objects": {"m": {"colour": [1, 0, 0, 1]}}})
    with pytest.raises(ValueError, match=r"objects\.x: give shape: slot or shape: bin"):
        load_scene_config({"objects": {"x": {"inner": [0.1, 0.1]}}})
    with pytest.raises(ValueError, match=r"objects\.m\.size must be positive"):
        load_scene_config({"objects": {"m": {"size": [0.1, -0.1, 0.1], "mass": 1.0}}})
    with pytest.raises(ValueError, match=r"objects\.m\.urdf: file"):
        load_scene_config({"objects": {"m": {"urdf": "no_such.urdf"}}})
    with pytest.raises(ValueError, match="'table' and 'robot' are taken"):
        load_scene_config({"objects": {"table": {}}})


def test_main_object_error_names_the_choices():
    cfg = load_scene_config({"objects": {"a": {"mass": 0.1}, "b": {"mass": 0.1, "pose": [0.4, 0.2, 0.01, 0]}}})
    with pytest.raises(ValueError, match=r"--object-pose: .*\['a', 'b'\]"):
        sc.scene_from_arguments(cfg, object_pose="0.5,0,0.01")
    robot, objects = sc.scene_from_arguments(cfg, poses=["b=0.3,0.1,0.01,0.5"])
    assert torch.allclose(objects["b"][0], torch.tensor([0.3, 0.1, 0.01, math.cos(0.25), 0, 0, math.sin(0.25)]))
    assert torch.allclose(objects["a"][0, :3], torch.tensor([0.5, 0.0, 0.01]))
    with pytest.raises(ValueError, match=r"--pose: unknown object 'c'.*\['a', 'b'\]"):
        sc.scene_from_arguments(cfg, poses=["c=0.3,0.1,0.01"])


def test_robot_start_and_robot_argument():
    cfg = load_scene_config({"robot": {"start": [0.45, 0.05, 0.3, 0.0, 0.0, 1.0, 0.0, 0.05]}})
    assert sc.home_state(cfg).tolist() == [0.45, 0.05, 0.3, 0.0, 0.0, 1.0, 0.0, 0.05]
    robot, _ = sc.planning_scene(cfg, sc.box_pose(cfg, 0.5, 0.0)[None])
    assert robot[0].tolist() == [0.45, 0.05, 0.3, 0.0, 0.0, 1.0, 0.0, 0.05]
    # default: centre of the start region, hand down, gripper open
    assert torch.allclose(sc.home_state(load_scene_config()), torch.tensor([0.4, 0.0, 0.325, 0, 1, 0, 0, 0.08]))
    with pytest.raises(ValueError, match=r"robot\.start\[3:7\].*unit norm"):
        load_scene_config({"robot": {"start": [0.4, 0, 0.3, 1, 1, 0, 0, 0.05]}})
    r, _ = sc.scene_from_arguments(load_scene_config(), object_pose="0.5,0,0.01", robot="0.4,0.1,0.3,0,1,0,0,0.02")
    assert r[0].tolist() == [0.4, 0.1, 0.3, 0.0, 1.0, 0.0, 0.0, 0.02]
    with pytest.raises(ValueError, match="--robot: gripper opening"):
        sc.parse_robot_state("0.4,0.1,0.3,0,1,0,0,0.5", load_scene_config())


def test_supports_are_the_static_boxes_highest_top_wins():
    cfg = load_scene_config({"objects": {
        "m": {"mass": 0.1},
        "low": {"size": [0.4, 0.4, 0.02], "pose": [0.5, 0.0, 0.01, 0.0]},
        "high": {"size": [0.1, 0.1, 0.05], "pose": [0.5, 0.0, 0.045, 0.7]},  # stands on 'low'
    }})
    x = torch.tensor([0.5, 0.65, 0.8])
    assert sc.support_height(cfg, x, torch.zeros(3)).tolist() == pytest.approx([0.07, 0.02, 0.0])
    assert sc.scene_violations(cfg, {"m": sc.box_pose(cfg, x, torch.zeros(3))}) == []


def test_renamed_paper_scene_has_the_same_geometry():
    a, b = load_scene_config(), renamed_config()
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(500, generator=g) * 0.6 + 0.1, torch.rand(500, generator=g) * 1.0 - 0.4
    assert torch.equal(sc.support_height(a, x, y), sc.support_height(b, x, y))
    assert torch.equal(sc.rests_on_one_surface(a, x, y, 0.3), sc.rests_on_one_surface(b, x, y, 0.3))
    ra, oa = sc.planning_scene(a, sc.box_pose(a, x, y))
    rb, ob = sc.planning_scene(b, sc.box_pose(b, x, y))
    assert torch.equal(ra, rb) and all(torch.equal(oa[k], ob[RENAME[k]]) for k in oa)


@pytest.mark.parametrize("pose, expect", [
    ("0.5,0,0.01", None),
    ("0.5,0,0.05", "object 'o' floats 40.0 mm above the table"),
    ("0.5,0,0.0", "object 'o' penetrates the table by 10.0 mm"),
    ("0.4,-0.3,0.06", None),  # on the platform (top at 0.05)
    ("0.4,-0.3,0.03", "object 'o' penetrates 'platform' by 30.0 mm"),  # box z in [0.02, 0.04]: 30 mm to push out on top
    ("0.4,-0.3,0.09", "object 'o' floats 30.0 mm above 'platform'"),
    ("0.3,0.4,0.015", None),  # on b2's floor (5 mm thick)
    ("0.3,0.4,0.04", "object 'o' floats 25.0 mm above 'b2'"),
    ("0.5,0,0.0125", None),  # 2.5 mm gap: within the tolerance
])
def test_physically_impossible_scenes_named_with_mm(pose, expect):
    cfg = load_scene_config()
    _, objects = sc.scene_from_arguments(cfg, object_pose=pose)
    problems = sc.scene_violations(cfg, objects)
    if expect is None:
        assert problems == []
        sc.check_scene(cfg, objects)
    else:
        assert len(problems) == 1 and problems[0].startswith(expect), problems
        with pytest.raises(ValueError, match="physically impossible scene"):
            sc.check_scene(cfg, objects)


def test_penetration_depth_of_rotated_boxes_matches_closed_form():
    # two boxes side by side along x; the second turned by 90 deg about z is its axis-aligned
    # swap: overlap along x = (a_x + b_y) - distance; along y the sizes are large, so x decides.
    cfg = load_scene_config({"objects": {
        "m": {"size": [0.06, 0.04, 0.02], "mass": 0.1},
        "wall": {"size": [0.3, 0.02, 0.1], "pose": [0.6, 0.0, 0.05, math.pi / 2]},
    }})
    for d_mm in (1.0, 4.0, 9.0):
        x = 0.6 - (0.03 + 0.01) + d_mm / 1000
        problems = sc.scene_violations(cfg, {"m": sc.box_pose(cfg, x, 0.0)[None]})
        if d_mm <= 2.0:
            assert problems == []
        else:
            assert problems[0].startswith(f"object 'm' penetrates 'wall' by {d_mm:.1f} mm")


def test_batched_check_names_the_scene():
    cfg = load_scene_config()
    poses = sc.box_pose(cfg, torch.tensor([0.5, 0.36, 0.5]), torch.tensor([0.0, 0.3, 0.1]))
    poses[2, 2] = 0.1
    problems = sc.scene_violations(cfg, {"o": poses})
    assert problems == ["object 'o' floats 90.0 mm above the table, its highest support (scene 2); lower it to z = 0.0100"]


def test_scenes_file_items():
    cfg = load_scene_config()
    robot, objects = sc.scenes_from_items(cfg, [[0.5, 0.0, 0.01], {"object_pose": [0.4, -0.3, 0.06, 0.2]},
                                                {"poses": {"o": [0.45, 0.05, 0.01]}, "robot": [0.4, 0, 0.3, 0, 1, 0, 0, 0.04]}])
    assert robot.shape == (3, 8) and objects["o"].shape == (3, 7) and objects["b1"].shape == (3, 7)
    assert objects["o"][:, 0].tolist() == [0.5, 0.4, 0.45] and robot[2, 7] == 0.04
    with pytest.raises(ValueError, match=r"--scenes\[0\]\.poses: unknown object 'cup'"):
        sc.scenes_from_items(cfg, [{"poses": {"cup": [0.5, 0, 0.01]}}])
    with pytest.raises(ValueError, match=r"--scenes\[0\]: unknown key 'pose'"):
        sc.scenes_from_items(cfg, [{"pose": [0.5, 0, 0.01]}])


def _rename_demos(demos):
    return [data.Demonstration(skill=d.skill, robot=d.robot, rate_hz=d.rate_hz, free_parameters=d.free_parameters,
                               objects={RENAME.get(k, k): v for k, v in d.objects.items()}, meta=d.meta) for d in demos]


def test_skills_on_renamed_objects_plan_like_the_originals():
    """grasp_top · drop trained on demonstrations whose objects are renamed, planned in the renamed
    scene, give the same confidences as the originals in the paper's scene."""
    a, b = load_scene_config(), renamed_config()
    specs = {"grasp_top": (("o",), ("o", "r")), "drop": (("o", "b2"), ("b2", "r"))}
    orig, ren = [], []
    for name, (objs, frames) in specs.items():
        demos = data.load(ROOT / "assets" / "demos" / f"{name}.npz")[:8]
        s1, _ = Skill.fit(SkillSpec(name, objs, (), frames), demos, 5)
        s2, _ = Skill.fit(SkillSpec(name, tuple(RENAME[o] for o in objs), (), tuple(RENAME.get(f, f) for f in frames)),
                          _rename_demos(demos), 5)
        orig.append(s1)
        ren.append(s2)
    x, y = torch.tensor([0.5, 0.42, 0.36]), torch.tensor([0.0, 0.05, 0.3])
    ca = evaluate_sequence(orig, *sc.planning_scene(a, sc.box_pose(a, x, y))).confidence
    cb = evaluate_sequence(ren, *sc.planning_scene(b, sc.box_pose(b, x, y))).confidence
    assert torch.allclose(ca, cb, rtol=1e-9, atol=1e-9)
    assert float(ca[0]) > float(ca[2])  # drop was shown from central boxes, not from the platform


def test_execution_refuses_impossible_scenes_with_the_same_check():
    from tptorch.experiments.execute import execute_plan
    from tptorch.planning import Task, plan_task

    cfg = load_scene_config()
    demos = data.load(ROOT / "assets" / "demos" / "grasp_top.npz")[:8]
    skill, _ = Skill.fit(SkillSpec("grasp_top", ("o",), (), ("o", "r")), demos, 4)
    robot, objects = sc.planning_scene(cfg, sc.box_pose(cfg, 0.4, -0.3, z=0.03)[None])
    decision = plan_task(Task("t", ("grasp_top",)), {"grasp_top": skill}, robot, objects)  # planning itself does not check
    with pytest.raises(ValueError, match="physically impossible scene: object 'o' penetrates 'platform' by 30.0 mm"):
        execute_plan(decision, 0, {"grasp_top": skill}, cfg)


@pytest.mark.slow
def test_simulator_builds_a_renamed_scene_and_checks_by_shape():
    from tptorch.experiments.scenes import stdout_to_stderr

    with stdout_to_stderr():
        from tptorch.sim import SimEnv

        env = SimEnv(renamed_config())
    try:
        robot, objects = env.reset(object_pose=[0.4, -0.3, 0.0])  # x, y, yaw: lying on its support
        assert set(objects) == set(RENAME.values()) and env.main_object == "parcel"
        assert objects["parcel"][2] == pytest.approx(0.06, abs=2e-3)  # on the shelf (top at 0.05)
        with pytest.raises(ValueError, match="box parcel .* penetrates shelf"):
            env.reset(object_pose=[0.4, -0.3, 0.03, 0.0])
        from tptorch.sim.success import inside_slot, inside_bin

        dock = env.object_pose("dock")
        assert inside_slot(env, dock[:3] + [0, 0, 0.01])[0] and not inside_bin(env, dock[:3])[0]
    finally:
        env.close()


def test_urdf_object_path_is_relative_to_the_scene_file(tmp_path):
    from tptorch.sim.assets import scene_urdfs

    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "mug.urdf").write_text(scene_urdfs()["o"])
    scene = tmp_path / "scene.yaml"
    scene.write_text("objects:\n  mug: {urdf: meshes/mug.urdf, size: [0.06, 0.04, 0.02], mass: 0.05}\n"
                     "  shelf: {size: [0.2, 0.2, 0.05], pose: [0.5, 0.2, 0.025, 0.0]}\n")
    cfg = load_scene_config(scene)
    assert cfg["objects"]["mug"]["shape"] == "urdf"
    assert cfg["objects"]["mug"]["urdf"] == str((tmp_path / "meshes" / "mug.urdf").resolve())
    # with a size it takes part in the checks like a box
    _, objects = sc.scene_from_arguments(cfg, object_pose="0.5,0.2,0.04")
    assert sc.scene_violations(cfg, objects) == ["object 'mug' penetrates 'shelf' by 20.0 mm; objects must not be placed inside each other"]
    assert "mug" not in scene_urdfs(cfg)  # loaded from its own file, not generated


@pytest.mark.slow
def test_simulator_loads_a_urdf_object(tmp_path):
    from tptorch.experiments.scenes import stdout_to_stderr
    from tptorch.sim.assets import scene_urdfs

    (tmp_path / "mug.urdf").write_text(scene_urdfs()["o"])
    scene = tmp_path / "scene.yaml"
    scene.write_text("objects:\n  mug: {urdf: mug.urdf, size: [0.06, 0.04, 0.02], mass: 0.05}\n"
                     "  shelf: {size: [0.2, 0.2, 0.05], pose: [0.5, 0.2, 0.025, 0.0]}\n")
    with stdout_to_stderr():
        from tptorch.sim import SimEnv

        env = SimEnv(scene)
    try:
        _, objects = env.reset(object_pose=[0.5, 0.2, 0.07, 0.0])  # dropped from 1 cm above the shelf
        assert set(objects) == {"mug", "shelf"}
        assert objects["mug"][2] == pytest.approx(0.06, abs=2e-3)  # came to rest on the shelf's top
    finally:
        env.close()
