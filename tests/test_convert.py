"""Recordings in: tptorch.data.from_arrays (explicit quaternion order), slerp resampling, the CSV
and robomimic-HDF5 converters and export-csv (python -m tptorch.data.convert)."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tptorch import data
from tptorch.data import convert

ROOT = Path(__file__).resolve().parents[1]


def _yaw_quat(a):
    """w-x-y-z quaternions of rotations by ``a`` about z."""
    a = np.asarray(a, dtype=np.float64)
    return np.stack([np.cos(a / 2), 0 * a, 0 * a, np.sin(a / 2)], -1)


def _closed_form(t):
    """A recording with a closed form: position linear in t, constant-rate rotation about z
    (for which slerp is exact), gripper linear; object at rest turned by 0.3 rad."""
    robot = np.concatenate([np.stack([0.3 + 0.2 * t, -0.1 * t, 0.2 + 0 * t], -1), _yaw_quat(0.8 * t), (0.08 - 0.01 * t)[:, None]], 1)
    obj = np.concatenate([np.tile([0.5, 0.1, 0.02], (len(t), 1)), np.tile(_yaw_quat(0.3), (len(t), 1))], 1)
    return robot, obj


def _write(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([repr(float(v)) for v in r])


def test_from_arrays_needs_an_explicit_quaternion_order():
    t = np.linspace(0, 1, 11)
    robot, obj = _closed_form(t)
    with pytest.raises(TypeError, match="quat_order"):
        data.from_arrays("s", robot, {"cup": obj})
    with pytest.raises(ValueError, match="quat_order must be 'wxyz' or 'xyzw'"):
        data.from_arrays("s", robot, {"cup": obj}, quat_order="guess")
    a = data.from_arrays("s", robot, {"cup": obj}, quat_order="wxyz", rate_hz=10.0)
    xyzw = robot.copy()
    xyzw[:, 3:7] = robot[:, [4, 5, 6, 3]]
    oxyzw = obj.copy()
    oxyzw[:, 3:] = obj[:, [4, 5, 6, 3]]
    b = data.from_arrays("s", xyzw, {"cup": oxyzw}, quat_order="xyzw", rate_hz=10.0)
    assert torch.allclose(a.robot, b.robot, atol=1e-15) and torch.allclose(a.objects["cup"], b.objects["cup"], atol=1e-15)
    assert torch.allclose(a.robot, torch.from_numpy(robot), atol=1e-15)
    # the same numbers read in the wrong order are another rotation: the order matters
    c = data.from_arrays("s", robot, {"cup": obj}, quat_order="xyzw", rate_hz=10.0)
    assert float((c.robot[:, 3:7] - a.robot[:, 3:7]).abs().max()) > 0.5


def test_irregular_timestamps_are_resampled_with_slerp_exactly():
    g = np.random.default_rng(0)
    t = np.sort(np.concatenate([[0.0, 2.0], g.uniform(0, 2.0, 37)]))
    robot, obj = _closed_form(t)
    d = data.from_arrays("s", robot, {"cup": obj}, quat_order="wxyz", times=t, rate_hz=50.0)
    assert d.length == 101 and d.rate_hz == 50.0
    want_r, want_o = _closed_form(np.arange(101) / 50.0)
    assert np.allclose(d.robot.numpy(), want_r, atol=1e-12)
    assert np.allclose(d.objects["cup"].numpy(), want_o, atol=1e-12)


def test_slerp_takes_the_shorter_arc_and_matches_the_angle():
    q0, q1 = _yaw_quat(0.0), -_yaw_quat(1.0)  # same rotation as yaw 1.0, opposite sign
    mid = data.slerp(q0, q1, 0.5)
    assert np.allclose(mid, _yaw_quat(0.5), atol=1e-15)


def test_quaternion_norm_within_tolerance_is_renormalised_else_rejected(tmp_path):
    t = np.linspace(0, 0.2, 11)
    robot, obj = _closed_form(t)
    robot[3, 3:7] *= 1.0005
    d = data.from_arrays("s", robot, {}, quat_order="wxyz", rate_hz=50.0)
    assert float((d.robot[:, 3:7].norm(dim=-1) - 1).abs().max()) < 1e-15
    header = ["time"] + [f"robot.{c}" for c in convert.ROBOT_COLUMNS]
    robot[5, 3:7] *= 1.01
    _write(tmp_path / "bad.csv", header, np.concatenate([t[:, None], robot], 1))
    with pytest.raises(ValueError, match=r"bad\.csv: row 6, columns robot\.qw, robot\.qx, robot\.qy, robot\.qz: quaternion norm 1\.01"):
        convert.read_csv(tmp_path / "bad.csv", "s")


def test_csv_columns_in_any_order_names_decide(tmp_path):
    t = np.linspace(0, 1.0, 51)
    robot, obj = _closed_form(t)
    cols = ["time"] + [f"robot.{c}" for c in convert.ROBOT_COLUMNS] + [f"cup.{c}" for c in convert.POSE_COLUMNS]
    table = np.concatenate([t[:, None], robot, obj], 1)
    perm = np.random.default_rng(1).permutation(len(cols))
    _write(tmp_path / "a.csv", cols, table)
    _write(tmp_path / "b.csv", [cols[i] for i in perm], table[:, perm])
    a, b = convert.read_csv(tmp_path / "a.csv", "s"), convert.read_csv(tmp_path / "b.csv", "s")
    assert torch.equal(a.robot, b.robot) and torch.equal(a.objects["cup"], b.objects["cup"])
    assert np.allclose(a.robot.numpy(), robot, atol=1e-12)


@pytest.mark.parametrize("header_change, message", [
    (("robot.qw", "robot.w"), "column 'robot.w'"),
    (("cup.qz", None), r"missing column\(s\) \['cup.qz'\]"),
    (("time", None), "missing column 'time'"),
])
def test_csv_header_errors_name_the_column(tmp_path, header_change, message):
    t = np.linspace(0, 0.2, 11)
    robot, obj = _closed_form(t)
    cols = ["time"] + [f"robot.{c}" for c in convert.ROBOT_COLUMNS] + [f"cup.{c}" for c in convert.POSE_COLUMNS]
    table = np.concatenate([t[:, None], robot, obj], 1)
    old, new = header_change
    j = cols.index(old)
    if new is None:
        cols.pop(j)
        table = np.delete(table, j, 1)
    else:
        cols[j] = new
    _write(tmp_path / "x.csv", cols, table)
    with pytest.raises(ValueError, match=message):
        convert.read_csv(tmp_path / "x.csv", "s")


def test_export_csv_then_convert_reproduces_the_shipped_demos(tmp_path):
    src = ROOT / "assets" / "demos" / "translate.npz"
    assert convert.main(["export-csv", str(src), "--out", str(tmp_path / "csv")]) == 0
    files = sorted((tmp_path / "csv").glob("*.csv"))
    orig = data.load(src)
    assert len(files) == len(orig)
    assert convert.main(["csv", *map(str, files), "--skill", "translate", "--out", str(tmp_path / "demos")]) == 0
    back = data.load(tmp_path / "demos" / "translate.npz")
    for a, b in zip(orig, back):
        assert a.length == b.length and set(a.objects) == set(b.objects)
        assert torch.allclose(a.robot, b.robot, atol=1e-12)
        assert all(torch.allclose(a.objects[k], b.objects[k], atol=1e-12) for k in a.objects)
        assert torch.allclose(a.free_parameters["d"], b.free_parameters["d"], atol=1e-12)


def test_hdf5_robomimic_layout(tmp_path):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "demo.hdf5"
    with h5py.File(path, "w") as f:
        for k, T in ((0, 21), (1, 31)):
            t = np.arange(T) / 20.0
            robot, obj = _closed_form(t)
            g = f.create_group(f"data/demo_{k}/obs")
            g["robot0_eef_pos"] = robot[:, :3]
            g["robot0_eef_quat"] = robot[:, [4, 5, 6, 3]]  # x-y-z-w
            g["robot0_gripper_qpos"] = np.stack([robot[:, 7] / 2, -robot[:, 7] / 2], 1)
            g["object"] = np.concatenate([obj[:, :3], obj[:, [4, 5, 6, 3]], np.ones((T, 3))], 1)  # 10-D, pose first
    r = subprocess.run([sys.executable, "-m", "tptorch.data.convert", "hdf5", str(path), "--skill", "lift",
                        "--out", str(tmp_path / "out"), "--object", "cube=obs/object[0:7]"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    demos = data.load(tmp_path / "out" / "lift.npz")
    assert [d.length for d in demos] == [51, 76]  # 1.0 s and 1.5 s at 50 Hz
    want_r, want_o = _closed_form(np.arange(76) / 50.0)
    assert np.allclose(demos[1].robot.numpy(), want_r, atol=1e-12)
    assert np.allclose(demos[1].objects["cube"].numpy(), want_o, atol=1e-12)
    bad = convert.main(["hdf5", str(path), "--skill", "lift", "--out", str(tmp_path / "o2"), "--object", "cube=obs/object"])
    assert bad == 2 and not (tmp_path / "o2" / "lift.npz").exists()


def test_convert_user_errors_are_one_line(tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    assert convert.main(["csv", str(missing), "--skill", "s", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m tptorch.data.convert: error: ") and "nope.csv" in err[0]
    assert not (tmp_path / "o").exists()
    assert convert.main(["csv"]) == 2  # argparse's own error: one line too
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0]
