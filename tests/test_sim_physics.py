"""Physics outcomes of the PyBullet harness (slow: each runs a few simulated seconds)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import pybullet  # noqa: F401,E402  (a required dependency: a broken install fails here, not skips)

from tptorch import data  # noqa: E402
from tptorch.sim import SimEnv, track_batch  # noqa: E402
from tptorch.sim import rotations as rot  # noqa: E402
from tptorch.sim.demonstrator import Demonstrator, replay  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMOS = ROOT / "assets" / "demos"
pytestmark = pytest.mark.slow


def test_top_grasp_lifts_the_box(env):
    demo, outcome, result = Demonstrator(env).attempt("grasp_top", seed=5, index=0, object_pose=[0.5, 0.0, 0.01, 0.3])
    assert outcome.success, outcome.reason
    assert outcome.details["lift"] > 0.05
    assert env.fingers_touch("o")
    assert result.rms_position_error < 0.005  # tracking ~2 mm RMS


SIDE_BOX = [0.40, -0.30, 0.06, 0.0]  # the centre of the platform post, heading 0 (approached along +x)


def _post_corners(env, yaw):
    """Box positions at the extremes of the platform post's top where a box at ``yaw`` still rests
    on it (its footprint 5 mm inside the rim, as the sweeps draw them)."""
    import torch

    from tptorch.experiments.scenes import rests_on_one_surface

    p = env.config["objects"]["platform"]
    (px, py), (sx, sy) = p["pose"][:2], p["size"][:2]
    X, Y = np.meshgrid(np.linspace(px - sx / 2, px + sx / 2, 171), np.linspace(py - sy / 2, py + sy / 2, 171), indexing="ij")
    X, Y = X.ravel(), Y.ravel()
    ok = rests_on_one_surface(env.config, torch.tensor(X), torch.tensor(Y), yaw).numpy()
    X, Y = X[ok], Y[ok]
    return [(X.min(), Y.min()), (X.max(), Y.max())] if yaw >= 0 else [(X.max(), Y.min()), (X.min(), Y.max())]


@pytest.mark.parametrize("yaw", [0.0, 0.2, -0.2])
def test_side_grasp_succeeds_safely_anywhere_on_the_platform(env, yaw):
    # Two opposite extremes of the post's top per heading (the demonstrated range's ends and 0):
    # the hand body stays off the post, nothing but the fingers touches anything.
    dm = Demonstrator(env)
    top = env.support_height(*SIDE_BOX[:2])
    for x, y in _post_corners(env, yaw):
        box = [float(x), float(y), top + env.box_size[2] / 2, yaw]
        _, ok, res = dm.attempt("grasp_side", seed=0, index=1, object_pose=box)
        assert ok.success and not ok.collision, (box, ok.reason)
        assert not res.environment_contacts(), (box, res.environment_contacts())


def test_side_grasp_on_platform_succeeds_and_on_table_fails_by_contact(env):
    dm = Demonstrator(env)
    _, ok, res_ok = dm.attempt("grasp_side", seed=0, index=1, object_pose=SIDE_BOX)
    assert ok.success, ok.reason
    assert not [c for c in res_ok.environment_contacts() if c.other == "table"]
    # Same grasp, box on the table: the arm hits the table before the hand reaches the box.
    _, bad, res_bad = dm.attempt("grasp_side", seed=0, index=1, object_pose=[0.45, 0.0, 0.01, 0.0])
    assert not bad.success
    arm_hits = [c for c in bad.contacts if c.other == "table" and "finger" not in c.robot_link]
    assert arm_hits, bad.reason
    assert max(c.max_force for c in arm_hits) > 10.0
    assert "table" in bad.reason


def _hand_z(q):
    return rot.rotate(q, [0.0, 0.0, 1.0])


@pytest.mark.parametrize("index, start", [(1, "home"), (0, "translate")])
def test_side_grasp_starts_top_down_from_home_and_from_translates_end(env, index, start):
    # The planner chains grasp_side after the home state (a_2) and after translate (a'_2): both
    # start top-down, and the wrist turns the hand sideways on the way (a plain 90° pitch).
    dm = Demonstrator(env)
    demo, ok, _ = dm.attempt("grasp_side", seed=0, index=index, object_pose=SIDE_BOX)
    assert ok.success, ok.reason
    assert demo.meta["parameters"]["start"] == start
    r = demo.robot.numpy()
    assert _hand_z(r[0, 3:7])[2] < -0.99  # starts pointing down
    assert abs(_hand_z(r[-1, 3:7])[2]) < 0.2  # ends sideways
    if start == "translate":  # just above the box, as translate leaves it
        assert np.linalg.norm(r[0, :2] - np.asarray(SIDE_BOX[:2])) < 0.01
    else:
        reg = env.config["demonstrator"]["start_region"]
        assert all(reg[k][0] <= r[0, i] <= reg[k][1] for i, k in enumerate("xyz"))


@pytest.mark.parametrize("skill", ["insert", "drop", "translate"])
def test_in_hand_skills_end_with_the_box_in_place(env, skill):
    # The attempt that gave the first shipped demonstration (physics is deterministic, so it must
    # succeed again; other attempts may fail, as a teacher's do, and are not retried here).
    attempt = data.load(DEMOS / f"{skill}.npz")[0].meta["attempt"]
    demo, outcome, _ = Demonstrator(env).attempt(skill, seed=0, index=attempt)
    assert demo is not None, outcome.reason
    box = env.object_pose("o")
    if skill == "insert":
        assert outcome.details["inside"] and "inside b1" in outcome.reason
    elif skill == "drop":
        assert outcome.details["inside"] and "inside b2" in outcome.reason
    else:
        d = demo.free_parameters["d"].numpy()
        assert np.linalg.norm(box[:3] - d[:3]) < 0.02
    assert not env.robot_touches("o")


@pytest.mark.parametrize("skill", ["grasp_top", "grasp_side", "translate", "insert", "drop"])
def test_replaying_recorded_reference_reproduces_outcome(env, skill):
    # The shipped demonstrations were recorded with the numpy controller; the default compiled
    # one does the same arithmetic with other rounding (1e-16 a step, see test_sim.py), which the
    # fingers' contact with the box amplifies: up to 2e-5 of finger opening and 1e-6 m of TCP
    # position on these recordings (insert), against millimetres for a real change.
    demo = data.load(DEMOS / f"{skill}.npz")[0]
    result, outcome = replay(env, demo)
    assert outcome.success, outcome.reason
    assert np.allclose(result.achieved[:, :7], demo.robot.numpy()[:, :7], rtol=0, atol=1e-5)
    assert np.allclose(result.achieved[:, 7], demo.robot.numpy()[:, 7], rtol=0, atol=1e-4)
    assert np.allclose(result.objects["o"][-1, :3], demo.objects["o"][-1, :3].numpy(), atol=1e-4)


def test_replaying_with_the_recording_controller_reproduces_the_recording():
    # The controller the demonstrations were recorded with: equal to 1e-6 through the insertion's
    # contacts (the physics is deterministic).
    demo = data.load(DEMOS / "insert.npz")[0]
    with SimEnv(kinematics="numpy") as e:
        result, outcome = replay(e, demo)
    assert outcome.success, outcome.reason
    assert np.allclose(result.achieved, demo.robot.numpy(), rtol=0, atol=1e-6)
    assert np.allclose(result.objects["o"][-1, :3], demo.objects["o"][-1, :3].numpy(), atol=1e-4)


def test_seed_reproduces_demonstration():
    committed = data.load(DEMOS / "grasp_top.npz")[1]
    k = committed.meta["attempt"]
    runs = []
    for history in (False, True):
        with SimEnv() as e:
            dm = Demonstrator(e)
            if history:
                dm.attempt("drop", seed=3, index=0)  # a different history must not matter
            again, _, _ = dm.attempt("grasp_top", seed=committed.meta["seed"], index=k)
        assert again is not None
        runs.append(again)
    # on one machine, bit for bit whatever ran before
    assert np.array_equal(runs[0].robot.numpy(), runs[1].robot.numpy())
    for n in committed.objects:
        assert np.array_equal(runs[0].objects[n].numpy(), runs[1].objects[n].numpy())
    # against the recording (made on another machine): equal to floating-point rounding. The
    # shipped grasp_top demonstration differs from a re-run here by 4e-13 from step 46 on (the
    # arithmetic of the kinematics and BLAS calls is not bitwise the same across CPUs); a seed
    # or history effect would differ by millimetres.
    np.testing.assert_allclose(runs[0].robot.numpy(), committed.robot.numpy(), rtol=0, atol=1e-9)
    for n in committed.objects:
        np.testing.assert_allclose(runs[0].objects[n].numpy(), committed.objects[n].numpy(), rtol=0, atol=1e-9)


def test_batched_tracking_matches_single(env):
    envs = [SimEnv() for _ in range(3)]
    try:
        refs = []
        for b, e in enumerate(envs):
            s, _ = e.reset(object_pose=[0.5, 0.1 * b - 0.1, 0.01, 0.0])
            ref = np.repeat(s[None], 26, axis=0)
            ref[:, 2] -= np.linspace(0.0, 0.05, 26)
            refs.append(ref)
        batch = track_batch(envs, refs)
        env.reset(object_pose=[0.5, -0.1, 0.01, 0.0])
        single = env.track(refs[0])
        assert np.allclose(batch[0].achieved, single.achieved, atol=1e-6)
        assert all(r.rms_position_error < 0.005 for r in batch)
    finally:
        for e in envs:
            e.close()


def test_cli_fails_cleanly_when_every_attempt_fails(tmp_path):
    import subprocess
    import sys

    # A side grasp of a box on the table fails physically every time (the arm hits the table).
    cmd = [sys.executable, "-m", "tptorch.sim.demonstrate", "--skill", "grasp_side", "--num", "1", "--seed", "0",
           "--out", str(tmp_path), "--object-pose", "0.45,0.0,0.01", "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr  # one line: no traceback, no PyBullet banner
    assert lines[0].startswith("python -m tptorch.sim.demonstrate: error: grasp_side: only 0 of 1 demonstrations "
                               "succeeded in 4 attempts")
    assert not list(tmp_path.glob("*.npz"))


def test_poses_left_out_of_the_sweep_do_not_rest_in_physics(env):
    """rests_on_one_surface (which the validation sweep uses) against PyBullet: boxes it accepts
    stay put; a box centred on the platform's rim, or on the table overlapping the platform, moves."""
    from tptorch.experiments.scenes import load_config, rests_on_one_surface

    config = load_config(ROOT / "configs" / "scene.yaml")
    for x, y, expect in [(0.40, -0.30, True), (0.55, 0.0, True), (0.4425, -0.30, False), (0.4525, -0.30, False)]:
        assert bool(rests_on_one_surface(config, x, y)) == expect, (x, y)
        start = env.box_pose_on_support(x, y)
        env.reset(object_pose=[x, y, 0.0], settle_s=1.5, check_overlap=False)
        moved = float(np.linalg.norm(env.object_pose("o")[:3] - start[:3]))
        assert (moved < 0.002) if expect else (moved > 0.01), (x, y, moved)


def test_posture_inside_the_joint_limit_band_costs_tracking_and_the_widened_one_does_not(env):
    # Issue 11's insert miss: held at insert's end pose with the null-space posture that had
    # joint 5 inside the limit-avoidance band, the TCP settles about 2 mm and 1 degree off the
    # reference (the unprojected limit spring pushes against the Cartesian law: as much as b1's
    # 3 mm clearance); with the widened posture (SimEnv.widen_limit_margins) it settles on it.
    q0 = np.array([-0.082, 0.631, 0.358, -2.564, 2.894, 1.65, -2.56])
    p, quat, _ = env.kin.tcp(q0)
    state = np.concatenate([p, quat, [0.08]])
    errors = []
    for posture in (q0, env.widen_limit_margins(q0, p, quat)):
        env.reset(object_pose=[0.30, 0.05, 0.01, 0.0], robot_state=state, ik_seed=q0)
        res = env.track(np.repeat(state[None], 201, axis=0), posture=posture)  # 4 s
        errors.append((float(res.position_error[-1]), float(res.orientation_error[-1])))
    (p_band, o_band), (p_wide, o_wide) = errors
    assert p_band > 1.5e-3 and o_band > math.radians(0.7), errors
    assert p_wide < 2e-4 and o_wide < math.radians(0.05), errors
