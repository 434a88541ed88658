"""Fast tests of the PyBullet harness: math, configuration, conversions, bad input, committed data."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import pybullet  # noqa: F401,E402  (a required dependency: a broken install fails here, not skips)

from tptorch import data  # noqa: E402
from tptorch.sim import load_scene_config  # noqa: E402
from tptorch.experiments.scenes import home_state  # noqa: E402
from tptorch.sim import rotations as rot  # noqa: E402
from tptorch.sim.assets import scene_urdfs  # noqa: E402
from tptorch.sim.config import DEFAULTS  # noqa: E402
from tptorch.sim.controller import ImpedanceGains, densify, gripper_command, impedance_torques  # noqa: E402
from tptorch.sim.demonstrator import DEFAULT_COUNTS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMOS = ROOT / "assets" / "demos"


def random_quats(n, seed=0):
    return rot.normalize(np.random.default_rng(seed).normal(size=(n, 4)))


# ----------------------------------------------------------------------------- rotations
def test_pybullet_order_roundtrip():
    q = random_quats(5)
    assert np.allclose(rot.from_pybullet(rot.to_pybullet(q)), q)
    assert rot.to_pybullet(np.array([1.0, 0, 0, 0])) == [0.0, 0.0, 0.0, 1.0]


def test_exp_log_roundtrip_and_hemisphere():
    q = random_quats(50)
    assert np.allclose(rot.exp_map(rot.log_map(q)), rot.canonical(q))
    assert np.allclose(rot.log_map(q), rot.log_map(-q))
    assert (np.linalg.norm(rot.log_map(q), axis=1) <= np.pi + 1e-12).all()


def test_relative_rotation_ignores_sign_of_reference():
    # The naive error would drive the hand 180° off for a sign-flipped reference.
    a, b = random_quats(20, 1), random_quats(20, 2)
    assert np.allclose(rot.relative_rotation_vector(a, b), rot.relative_rotation_vector(a, -b))
    assert np.allclose(rot.relative_rotation_vector(a, -a), 0.0, atol=1e-7)
    w = rot.relative_rotation_vector(a, b)
    assert np.allclose(rot.canonical(rot.multiply(rot.exp_map(w), a)), rot.canonical(b))


def test_matches_library_unit_quaternion_log():
    import torch

    from tptorch.manifolds import UnitQuaternion

    a, b = random_quats(30, 3), random_quats(30, 4)
    lib = UnitQuaternion().log(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    assert np.allclose(rot.relative_rotation_vector(a, b), lib, atol=1e-9)


def test_matrix_roundtrip_and_slerp():
    q = random_quats(40, 5)
    assert np.allclose(rot.from_matrix(rot.to_matrix(q)), rot.canonical(q))
    for i in range(5):
        assert np.allclose(rot.from_matrix_single(rot.to_matrix(q[i])), rot.canonical(q[i]))
    a, b = q[:10], q[10:20]
    assert np.allclose(rot.canonical(rot.slerp(a, b, 0.0)), rot.canonical(a))
    assert np.allclose(rot.canonical(rot.slerp(a, b, 1.0)), rot.canonical(b))
    mid = rot.slerp(a, b, 0.5)
    assert np.allclose(rot.angle_between(a, mid), rot.angle_between(mid, b))


# ----------------------------------------------------------------------------- kinematics
def test_kinematics_numpy_matches_pytorch_kinematics_and_pybullet(env):
    q = np.random.default_rng(0).uniform(env.kin.lower, env.kin.upper, (6, 7))
    pn, qn, Jn = env.kin.tcp(q, backend="numpy")
    pt, qt, Jt = env.kin.tcp(q, backend="torch")
    assert pn.shape == (6, 3) and qn.shape == (6, 4) and Jn.shape == (6, 6, 7)
    assert np.allclose(pn, pt, atol=1e-10) and np.allclose(Jn, Jt, atol=1e-10)
    assert np.allclose(rot.angle_between(qn, qt), 0.0, atol=1e-6)
    for i in range(6):
        p1, q1, J1 = env.kin.tcp(q[i])
        assert np.allclose(p1, pn[i], atol=1e-12) and np.allclose(J1, Jn[i], atol=1e-12)
    # Against PyBullet's own forward kinematics and Jacobian (float32 link states).
    c = env._client
    for j, v in enumerate(q[0]):
        c.resetJointState(env.robot_id, j, float(v))
    ls = c.getLinkState(env.robot_id, 11, computeForwardKinematics=True)
    assert np.allclose(ls[4], pn[0], atol=1e-5)
    assert rot.angle_between(rot.from_pybullet(ls[5]), qn[0]) < 1e-4
    lin, ang = c.calculateJacobian(env.robot_id, 11, [0, 0, 0], list(q[0]) + [0.02, 0.02], [0.0] * 9, [0.0] * 9)
    assert np.allclose(np.asarray(lin)[:, :7], Jn[0, :3], atol=1e-5)
    assert np.allclose(np.asarray(ang)[:, :7], Jn[0, 3:], atol=1e-5)


def test_kinematics_rejects_bad_shape(env):
    with pytest.raises(ValueError, match="q: expected shape"):
        env.kin.tcp(np.zeros(6))
    with pytest.raises(ValueError, match="backend"):
        env.kin.tcp(np.zeros(7), backend="jax")


# ----------------------------------------------------------------------------- controller
def _gains():
    return ImpedanceGains.from_config(load_scene_config())


def test_impedance_zero_error_gives_bias_and_flipped_reference_same_torque(env):
    g = _gains()
    q = g.rest_joints[None]
    p, quat, J = env.kin.tcp(q)
    bias = np.arange(7.0)[None] * 0.1
    zero = np.zeros((1, 6))
    tau = impedance_torques(g, q, np.zeros((1, 7)), p, quat, J, p, quat, zero, bias)
    assert np.allclose(tau, bias, atol=1e-9)
    ref_q = rot.multiply(rot.exp_map(np.array([[0.0, 0.0, 0.3]])), quat)
    t1 = impedance_torques(g, q, np.zeros((1, 7)), p, quat, J, p, ref_q, zero, bias)
    t2 = impedance_torques(g, q, np.zeros((1, 7)), p, quat, J, p, -ref_q, zero, bias)
    assert np.allclose(t1, t2)
    # A position error along +x pushes the TCP along +x: Jᵀ F projected back is positive.
    t3 = impedance_torques(g, q, np.zeros((1, 7)), p, quat, J, p + [[0.01, 0, 0]], quat, zero, 0 * bias)
    assert (J[0, :3] @ (t3[0])).dot([1, 0, 0]) > 0


def test_impedance_respects_torque_limits(env):
    g = _gains()
    q = g.rest_joints[None]
    p, quat, J = env.kin.tcp(q)
    tau = impedance_torques(g, q, np.zeros((1, 7)), p, quat, J, p + 10.0, quat, np.zeros((1, 6)), np.zeros((1, 7)))
    assert (np.abs(tau) <= g.torque_limits + 1e-12).all()


def test_batched_law_equals_loop(env):
    g = _gains()
    rng = np.random.default_rng(1)
    q = g.rest_joints + rng.normal(0, 0.2, (4, 7))
    qd = rng.normal(0, 0.1, (4, 7))
    p, quat, J = env.kin.tcp(q)
    rp, rq = p + rng.normal(0, 0.01, (4, 3)), random_quats(4, 9)
    tw, b = rng.normal(0, 0.1, (4, 6)), rng.normal(0, 1, (4, 7))
    batched = impedance_torques(g, q, qd, p, quat, J, rp, rq, tw, b)
    for i in range(4):
        one = impedance_torques(g, q[i : i + 1], qd[i : i + 1], p[i : i + 1], quat[i : i + 1], J[i : i + 1], rp[i : i + 1], rq[i : i + 1], tw[i : i + 1], b[i : i + 1])
        assert np.allclose(one[0], batched[i])


def test_gripper_command_and_densify():
    assert gripper_command(0.08, 0.08, 0.01) == pytest.approx(0.08)
    assert gripper_command(0.0, 0.08, 0.01) == 0.0
    assert gripper_command(0.04, 0.08, 0.01) < 0.04  # holding a 4 cm box squeezes it
    ref = np.zeros((3, 8))
    ref[:, 3] = 1.0
    ref[:, 0] = [0.0, 0.1, 0.1]
    d = densify(ref, 20, 0.001)
    assert d.position.shape == (41, 3)
    assert d.position[10, 0] == pytest.approx(0.05)
    assert d.twist[5, 0] == pytest.approx(0.1 / 0.02)
    assert d.twist[25, 0] == pytest.approx(0.0)


# ----------------------------------------------------------------------------- configuration
def test_scene_yaml_equals_defaults():
    with open(ROOT / "configs" / "scene.yaml") as f:
        assert load_scene_config(yaml.safe_load(f)) == load_scene_config(None) == DEFAULTS


def test_config_rejects_unknown_and_bad_values(tmp_path):
    with pytest.raises(ValueError, match="unknown key controller.'stifness'"):
        load_scene_config({"controller": {"stifness": 1.0}})
    with pytest.raises(ValueError, match="gripper.force must be a finite number"):
        load_scene_config({"gripper": {"force": "strong"}})
    with pytest.raises(ValueError, match="objects.o.mass must be positive"):
        load_scene_config({"objects": {"o": {"mass": -1.0}}})
    with pytest.raises(ValueError, match="reference_rate_hz must divide"):
        load_scene_config({"physics": {"reference_rate_hz": 30}})
    with pytest.raises(FileNotFoundError):
        load_scene_config(tmp_path / "missing.yaml")


def test_committed_urdfs_are_current():
    for name, text in scene_urdfs().items():
        assert (ROOT / "assets" / f"{name}.urdf").read_text() == text, "regenerate: python -m tptorch.sim.assets --out assets"


# ----------------------------------------------------------------------------- bad input
def test_observe_shapes_and_conventions(env):
    robot, objects = env.reset(settle_s=0.0)
    assert robot.shape == (8,) and set(objects) == {"o", "platform", "b1", "b2"}
    assert all(v.shape == (7,) for v in objects.values())
    assert abs(np.linalg.norm(robot[3:7]) - 1) < 1e-9 and robot[3] >= 0
    assert objects["o"][2] == pytest.approx(env.box_size[2] / 2, abs=1e-3)  # table top at z = 0
    assert objects["platform"][2] + env.config["objects"]["platform"]["size"][2] / 2 == pytest.approx(0.05)


def test_unreachable_pose_raises(env):
    far = np.array([1.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 0.08])
    with pytest.raises(ValueError, match="robot_state: TCP position .* out of reach"):
        env.reset(robot_state=far)
    with pytest.raises(ValueError, match="reference: TCP position .* out of reach"):
        env.track(np.stack([far, far]))
    below = far.copy()
    below[:3] = [0.4, 0.0, -0.2]
    with pytest.raises(ValueError, match="below the table"):
        env.reset(robot_state=below)


def test_objects_inside_each_other_raise(env):
    with pytest.raises(ValueError, match="object_pose: box o .* penetrates platform"):
        env.reset(object_pose=[0.40, -0.30, 0.03, 0.0])
    with pytest.raises(ValueError, match="penetrates table"):
        env.reset(object_pose=[0.5, 0.0, -0.005, 0.0])
    with pytest.raises(ValueError, match="penetrates b1"):
        b1 = env.config["objects"]["b1"]["pose"]
        env.reset(object_pose=[b1[0], b1[1], 0.03, 0.0])


def test_bad_arrays_raise(env):
    with pytest.raises(ValueError, match="reference: expected"):
        env.track(np.zeros((5, 7)))
    ref = np.zeros((3, 8))
    ref[:, 3] = 2.0
    with pytest.raises(ValueError, match="unit norm"):
        env.track(ref)
    ref[:, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.track(ref)
    with pytest.raises(ValueError, match="object_pose: expected"):
        env.reset(object_pose=[0.1, 0.2])


def test_unknown_skill_raises(env):
    with pytest.raises(ValueError, match="skill: unknown skill 'grasp_bottom'"):
        env.check_success("grasp_bottom")
    with pytest.raises(ValueError, match="grasp: expected one of"):
        env.reset_in_hand("pinch", [0.4, 0, 0.3, 0, 1, 0, 0])


@pytest.mark.slow  # runs a command in a fresh interpreter
def test_cli_errors_exit_nonzero(tmp_path):
    cmd = [sys.executable, "-m", "tptorch.sim.demonstrate", "--skill", "juggle", "--num", "1", "--out", str(tmp_path)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("python -m tptorch.sim.demonstrate: error: skill: unknown skill 'juggle'")
    cmd = [sys.executable, "-m", "tptorch.sim.demonstrate", "--skill", "grasp_top", "--num", "1", "--out", str(tmp_path), "--object-pose", "0.40,-0.30,0.03"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "penetrates platform" in r.stderr
    assert not list(tmp_path.glob("*.npz"))


# ----------------------------------------------------------------------------- committed data
@pytest.mark.parametrize("skill", list(DEFAULT_COUNTS))
def test_committed_demonstrations_validate(skill):
    demos = data.load(DEMOS / f"{skill}.npz")
    assert len(demos) == DEFAULT_COUNTS[skill]
    for d in demos:
        assert d.skill == skill and d.rate_hz == 50.0
        assert set(d.objects) == {"o", "platform", "b1", "b2"}
        assert d.meta["outcome"]["success"] is True
        assert d.robot.shape[1] == 8 and d.length > 50
        if skill == "translate":
            assert set(d.free_parameters) == {"d"}
        # Chaining: every skill starts top-down (home, or where grasp_top / translate end)
        # except insert, which starts sideways where grasp_side ends.
        z = rot.rotate(d.robot[0, 3:7].numpy(), [0.0, 0.0, 1.0])
        assert (abs(z[2]) < 0.2) if skill == "insert" else (z[2] < -0.99)
        # Recorded quaternions are continuous (no sign flips between samples).
        q = d.robot[:, 3:7]
        assert bool(((q[1:] * q[:-1]).sum(-1) > 0).all())
    total = sum(p.stat().st_size for p in DEMOS.glob("*.npz"))
    assert total < 5e6


def test_single_law_equals_batched_law(env):
    from tptorch.sim.controller import impedance_torques_single

    g = _gains()
    g.joint_lower, g.joint_upper = env.kin.lower, env.kin.upper
    rng = np.random.default_rng(7)
    for i in range(5):
        q = np.clip(g.rest_joints + rng.normal(0, 0.6, 7), env.kin.lower, env.kin.upper)
        qd = rng.normal(0, 0.3, 7)
        p, quat, J = env.kin.tcp(q)
        rp, rq = p + rng.normal(0, 0.02, 3), random_quats(1, 20 + i)[0] * (-1) ** i
        tw, b = rng.normal(0, 0.1, 6), rng.normal(0, 1, 7)
        one = impedance_torques_single(g, q, qd, p, quat, J, rp, rq, tw, b)
        batched = impedance_torques(g, q[None], qd[None], p[None], quat[None], J[None], rp[None], rq[None], tw[None], b[None])[0]
        assert np.allclose(one, batched, atol=1e-10)


def test_snapshot_writes_png(env, tmp_path):
    env.reset(settle_s=0.0)
    path = env.snapshot(tmp_path / "scene.png", width=160, height=120)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demonstrated_starts_are_where_the_previous_skills_end(env):
    """Each skill starts where the skills before it in the paper's sequences end (docs/design.md, "Demonstrations")."""
    from tptorch.sim.demonstrator import Demonstrator

    dm = Demonstrator(env)
    dc = env.config["demonstrator"]
    starts = {"grasp_top": set(), "grasp_side": set()}
    for k in range(12):
        for skill in ("grasp_top", "grasp_side"):
            p = dm.sample_parameters(skill, np.random.default_rng((0, k)))
            starts[skill].add(p["start"])
            s, box = np.asarray(p["start_position"]), np.asarray(p["box"])
            if p["start"] == "translate":  # retreated above the box it just put down
                assert np.linalg.norm(s[:2] - box[:2]) < 0.006 and 0.055 < s[2] - box[2] < 0.11
                assert abs(p["start_yaw"] - box[3]) < 0.06
            else:
                assert all(dc["start_region"][c][0] <= s[i] <= dc["start_region"][c][1] for i, c in enumerate("xyz"))
        for skill in ("translate", "drop"):  # where grasp_top ends: lifted above the grasped box
            p = dm.sample_parameters(skill, np.random.default_rng((1, k)))
            s, box = np.asarray(p["start_position"]), np.asarray(p["grasped_at"])
            h = dc["top_grasp_height"]  # grasp_top holds the TCP this far above the box centre
            assert np.linalg.norm(s[:2] - box[:2]) < 0.006 and 0.075 + h < s[2] - box[2] < 0.125 + h
            if skill == "drop":
                reg = dc["central_start_region"]
                assert reg["x"][0] <= box[0] <= reg["x"][1] and reg["y"][0] <= box[1] <= reg["y"][1]
        p = dm.sample_parameters("insert", np.random.default_rng((2, k)))  # where grasp_side ends
        grasp, _ = dm.side_grasp_pose(p["grasped_at"])
        s = np.asarray(p["start_position"])
        assert np.linalg.norm(s[:2] - grasp[:2]) < 0.006 and 0.055 < s[2] - grasp[2] < 0.105
        assert env.support_height(*p["grasped_at"][:2]) > 0  # on the platform
    assert starts == {"grasp_top": {"home", "translate"}, "grasp_side": {"home", "translate"}}


def test_widened_posture_keeps_the_pose_and_moves_off_the_joint_limits(env):
    # The posture insert's end pose got before the fix (joint 5 0.07 rad from its limit, inside
    # the controller's 0.15 rad avoidance band): the same TCP pose, every margin larger.
    q0 = np.array([-0.082, 0.631, 0.358, -2.564, 2.894, 1.65, -2.56])
    p, quat, _ = env.kin.tcp(q0)
    qw = env.widen_limit_margins(q0, p, quat)
    p2, quat2, _ = env.kin.tcp(qw)
    assert np.linalg.norm(p2 - p) < 2e-4 and rot.angle_between(quat2, quat) < 2e-3
    lo, hi = env.kin.lower, env.kin.upper
    margin = lambda q: np.minimum(q - lo, hi - q)  # noqa: E731
    band = env.gains.limit_margin
    assert margin(q0).min() < band < margin(qw).min()
    # elbow and wrist still above the table and the wrist above the TCP
    z = env.kin.joint_origins(qw)[:, 2]
    assert z[3:6].min() > 0.06 and z[4:6].min() > p[2]
    # a posture already clear of its limits is returned as it is
    rest = np.asarray(env.config["robot"]["rest_joints"], dtype=np.float64)
    pr, qr, _ = env.kin.tcp(rest)
    assert np.array_equal(env.widen_limit_margins(rest, pr, qr), rest)


def test_auto_posture_widens_only_for_a_sideways_hand(env):
    # A top-down hand close to the base: the IK solution's elbow lies inside the avoidance band,
    # and the auto posture keeps it (widening it would swing joints by ~1 rad); a sideways hand
    # (insert's end) gets the widened posture.
    lo, hi = env.kin.lower, env.kin.upper
    margin = lambda q: np.minimum(q - lo, hi - q)  # noqa: E731
    band = env.gains.limit_margin
    env.reset(object_pose=[0.45, 0.0, 0.0], robot_state=home_state(env.config).numpy())
    top = np.tile(np.array([0.3, 0.05, 0.12, 0.0, 1.0, 0.0, 0.0, 0.04]), (3, 1))
    q_top = env._posture_gains(top, "auto").rest_joints
    p, quat, _ = env.kin.tcp(q_top)
    assert np.linalg.norm(p - top[-1, :3]) < 1e-3 and rot.angle_between(quat, top[-1, 3:7]) < 1e-2
    assert margin(q_top).min() < band  # not moved off the band
    with pytest.raises(ValueError, match="posture"):
        env._posture_gains(top, "widened")
    q0 = np.array([-0.082, 0.631, 0.358, -2.564, 2.894, 1.65, -2.56])
    ps, qs, _ = env.kin.tcp(q0)
    side = np.tile(np.concatenate([ps, qs, [0.0]]), (3, 1))
    assert abs(rot.rotate(qs, [0.0, 0.0, 1.0])[2]) < 0.5  # the hand is sideways
    q_side = env._posture_gains(side, "auto").rest_joints
    assert margin(q_side).min() > band


# ----------------------------------------------------------------------------- compiled controller
def test_compiled_kinematics_matches_numpy_and_pytorch_kinematics(env):
    from tptorch.sim import _control_kernel as ck

    chain = env.kin.compiled_chain()
    assert chain is not None  # the Panda's joints all turn about their own z axis
    q = np.random.default_rng(3).uniform(env.kin.lower, env.kin.upper, (8, 7))
    pt, qt, Jt = env.kin.tcp(q, backend="torch")
    pose, J = np.empty(7), np.empty((6, 7))
    for i in range(8):
        ck.tcp_pose(chain[0], chain[1], np.concatenate([q[i], [0.02, 0.02]]), pose, J)  # finger joints ignored
        pn, qn, Jn = env.kin.tcp(q[i])
        assert np.allclose(pose[:3], pn, atol=1e-13) and np.allclose(J, Jn, atol=1e-13)
        assert np.allclose(pose[3:], qn, atol=1e-13) and pose[3] >= 0.0
        assert np.allclose(pose[:3], pt[i], atol=1e-10) and np.allclose(J, Jt[i], atol=1e-10)
        assert rot.angle_between(pose[3:], qt[i]) < 1e-6


def test_compiled_impedance_step_equals_the_numpy_law(env):
    from tptorch.sim import _control_kernel as ck
    from tptorch.sim.controller import impedance_torques_single

    g = _gains()
    g.joint_lower, g.joint_upper = env.kin.lower, env.kin.upper
    chain = env.kin.compiled_chain()
    rng = np.random.default_rng(11)
    clipped = in_band = 0
    for i in range(12):
        # near the limits (inside the avoidance band) for some, large errors (torque limits) for others
        q = np.clip(g.rest_joints + rng.normal(0, 1.0, 7), env.kin.lower + 0.01, env.kin.upper - 0.01)
        qd = rng.normal(0, 0.5, 7)
        p, quat, J = env.kin.tcp(q)
        scale = 0.5 if i % 3 == 0 else 0.02
        ref_p = (p + rng.normal(0, scale, 3))[None]
        ref_q = (random_quats(1, 40 + i) * (-1) ** i)
        tw, bias = rng.normal(0, 0.1, (1, 6)), rng.normal(0, 1, 7)
        want = impedance_torques_single(g, q, qd, p, quat, J, ref_p[0], ref_q[0], tw[0], bias)
        scalars, joints = ck.pack_gains(g)
        pose, Jc, tau = np.empty(7), np.empty((6, 7)), np.empty(7)
        ck.impedance_step(chain[0], chain[1], scalars, joints, q, qd, bias, ref_p, ref_q, tw, 0, pose, Jc, tau)
        assert np.allclose(tau, want, rtol=0, atol=1e-9), (i, tau - want)
        clipped += bool(np.any(np.abs(want) >= g.torque_limits - 1e-12))
        in_band += bool(np.any(np.minimum(q - g.joint_lower, g.joint_upper - q) < g.limit_margin))
    assert clipped and in_band  # both branches were exercised
    # without joint limits the avoidance spring is absent, as in the numpy law
    g.joint_lower = g.joint_upper = None
    scalars, joints = ck.pack_gains(g)
    ck.impedance_step(chain[0], chain[1], scalars, joints, q, qd, bias, ref_p, ref_q, tw, 0, pose, Jc, tau)
    assert np.allclose(tau, impedance_torques_single(g, q, qd, p, quat, J, ref_p[0], ref_q[0], tw[0], bias), atol=1e-9)


def test_compiled_ik_and_tracking_equal_the_numpy_path(env):
    from tptorch.sim import SimEnv, side_hand_orientation, top_hand_orientation

    slow = SimEnv(kinematics="numpy")
    try:
        for p, q in ((np.array([0.5, 0.1, 0.1]), top_hand_orientation(0.3)),
                     (np.array([0.55, 0.2, 0.05]), side_hand_orientation(0.4, 0.2))):
            for near in (None, env.gains.rest_joints):
                a = env.inverse_kinematics(p, q, near=near)
                b = slow.inverse_kinematics(p, q, near=near)
                assert np.allclose(a, b, atol=1e-9)
                pa, qa, _ = env.kin.tcp(a)
                assert np.linalg.norm(pa - p) < 5e-4 and rot.angle_between(qa, q) < 5e-3
        # the sideways posture for b1's slot, moved off the joint limits by the self-motion
        from tptorch.sim.env import SIDE_POSTURE

        p, q = np.array([0.55, 0.25, 0.12]), side_hand_orientation(0.5, 0.0)
        near = np.array(SIDE_POSTURE)
        near[0] += np.arctan2(p[1], p[0])
        q_end = env.inverse_kinematics(p, q, seed=near, near=near)
        wide = env.widen_limit_margins(q_end, p, q)
        assert np.allclose(wide, slow.widen_limit_margins(q_end, p, q), atol=1e-9)
        margin = lambda x: np.minimum(x - env.kin.lower, env.kin.upper - x).min()  # noqa: E731
        assert margin(wide) > margin(q_end) + 0.1
        start = home_state(env.config).numpy()
        goal = start.copy()
        goal[:3] += [0.05, -0.05, -0.08]
        goal[3:7] = rot.multiply(rot.from_yaw(0.4), start[3:7])
        ref = np.concatenate([start + (goal - start) * s for s in np.linspace(0, 1, 26)[:, None]]).reshape(26, 8)
        ref[:, 3:7] = rot.normalize(ref[:, 3:7])
        results = []
        for e in (env, slow):
            e.reset(robot_state=start)
            results.append(e.track(ref))
        assert np.allclose(results[0].achieved, results[1].achieved, atol=1e-9)
        assert np.allclose(results[0].joints, results[1].joints, atol=1e-9)
        assert results[0].position_error[-1] < 0.01  # it tracked
    finally:
        slow.close()


def test_compiled_controller_switched_off_runs_the_numpy_path(env, monkeypatch):
    from tptorch.settings import NUMERICS
    from tptorch.sim import SimEnv, controller

    with pytest.raises(ValueError, match="kinematics: expected 'compiled', 'numpy' or 'torch', got 'jax'"):
        SimEnv(kinematics="jax")
    calls = []
    law = controller.impedance_torques_single
    monkeypatch.setattr("tptorch.sim.env.impedance_torques_single", lambda *a: calls.append(1) or law(*a))
    env.reset()
    env.hold(0.04)
    assert not calls  # the compiled law
    monkeypatch.setattr(NUMERICS, "compiled_kernels", False)
    assert env.kin.compiled_chain() is None
    env.reset()
    before = len(calls)
    env.hold(0.04)
    assert len(calls) - before == 40  # the numpy law, every control period
