"""Convert recordings into tptorch demonstration files (and shipped demonstrations into CSV).

::

    python -m tptorch.data.convert csv rec/*.csv --skill pour --out demos [--rate-hz 50]
    python -m tptorch.data.convert hdf5 demo.hdf5 --skill lift --out demos --object 'cube=obs/object[0:7]'
    python -m tptorch.data.convert export-csv assets/demos/grasp_top.npz --out csv/grasp_top

``csv``: one file per demonstration. The header row names the columns; their order does not
matter (names decide, so a quaternion order is never guessed):

- ``time`` — seconds; irregular timestamps are resampled to ``--rate-hz`` (positions and the
  gripper linearly, quaternions by slerp);
- ``robot.x robot.y robot.z`` — end-effector position (m); ``robot.qw robot.qx robot.qy
  robot.qz`` — its orientation; ``robot.gripper`` — opening (m, distance between the fingers);
- ``NAME.x NAME.y NAME.z NAME.qw NAME.qx NAME.qy NAME.qz`` — pose of object NAME (any number);
- ``free.NAME.x ... free.NAME.qz`` — pose of free parameter NAME (e.g. a destination), read from
  the first row.

Quaternions within 1e-3 of unit norm are renormalised; others are rejected naming the file, the
row and the columns. ``hdf5``: robomimic-style files — ``data/demo_N/obs/robot0_eef_pos`` (T, 3),
``robot0_eef_quat`` (T, 4) in x-y-z-w, ``robot0_gripper_qpos`` (T, 2) finger positions
(opening = q0 - q1); ``--object NAME=DATASET[a:b]`` takes a 7-D pose (x, y, z + quaternion
x-y-z-w) from columns a:b of a dataset under ``demo_N``; the recording rate is
``--source-rate-hz`` (robosuite's control rate, 20 Hz, by default). ``export-csv`` writes a
``.npz`` file's demonstrations as ``<skill>_<i>.csv`` in the ``csv`` format above.
"""

from __future__ import annotations

import argparse
import csv
import re
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from . import load, save
from .arrays import _Columns, from_arrays

ROBOT_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz", "gripper")
POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")


def read_csv(path, skill: str, rate_hz: float = 50.0):
    """One demonstration from a CSV file in the format of this module's docstring."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: file does not exist")
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{path}: empty file; expected a header row naming the columns (time, robot.x, ...)")
    header = [c.strip() for c in rows[0]]
    index = {}
    for j, name in enumerate(header):
        if name in index:
            raise ValueError(f"{path}: column {name!r} appears twice in the header")
        index[name] = j
    groups: dict[str, dict[str, int]] = {}
    for name, j in index.items():
        if name == "time":
            continue
        head, dot, field = name.rpartition(".")
        if not dot or not head or field not in ROBOT_COLUMNS:
            raise ValueError(f"{path}: column {name!r}: expected time, robot.{{x,y,z,qw,qx,qy,qz,gripper}}, "
                             "NAME.{x,y,z,qw,qx,qy,qz} or free.NAME.{x,...,qz}")
        groups.setdefault(head, {})[field] = j
    if "time" not in index:
        raise ValueError(f"{path}: missing column 'time' (seconds)")
    if "robot" not in groups:
        raise ValueError(f"{path}: missing the robot columns robot.x ... robot.gripper")
    for head, fields in groups.items():
        need = ROBOT_COLUMNS if head == "robot" else POSE_COLUMNS
        missing = [f"{head}.{c}" for c in need if c not in fields]
        extra = [f"{head}.{c}" for c in fields if c not in need]
        if missing or extra:
            raise ValueError(f"{path}: " + (f"missing column(s) {missing}" if missing else f"unexpected column(s) {extra}")
                             + f" for {head!r} (a pose has {', '.join(need)})")
    values = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ValueError(f"{path}: row {i + 1} (line {i + 2}) has {len(row)} cells, the header {len(header)}")
        for j, cell in enumerate(row):
            try:
                values[i, j] = float(cell)
            except ValueError:
                raise ValueError(f"{path}: row {i + 1} (line {i + 2}), column {header[j]!r}: {cell!r} is not a number") from None
            if not np.isfinite(values[i, j]):
                raise ValueError(f"{path}: row {i + 1} (line {i + 2}), column {header[j]!r}: {cell!r} is not finite")
    if values.shape[0] < 2:
        raise ValueError(f"{path}: needs at least 2 data rows, got {values.shape[0]}")

    def cols(head, need):
        return values[:, [groups[head][c] for c in need]]

    objects = {h: cols(h, POSE_COLUMNS) for h in groups if h != "robot" and not h.startswith("free.")}
    free = {h[len("free."):]: cols(h, POSE_COLUMNS)[0] for h in groups if h.startswith("free.")}
    names = {"robot": [f"robot.{c}" for c in ROBOT_COLUMNS], **{h: [f"{h}.{c}" for c in POSE_COLUMNS] for h in objects}}
    names.update({f"free {k}": [f"free.{k}.{c}" for c in POSE_COLUMNS] for k in free})
    return from_arrays(skill, cols("robot", ROBOT_COLUMNS), objects, quat_order="wxyz", times=values[:, index["time"]],
                       rate_hz=rate_hz, free_parameters=free, meta={"source": path.name}, source=str(path),
                       _columns=_Columns(str(path), names, row_offset=1))


def write_csv(path, demo) -> Path:
    """Write one demonstration as CSV (the format :func:`read_csv` reads)."""
    path = Path(path)
    header = ["time"] + [f"robot.{c}" for c in ROBOT_COLUMNS]
    parts = [np.arange(demo.length)[:, None] / demo.rate_hz, demo.robot.numpy()]
    for name in sorted(demo.objects):
        header += [f"{name}.{c}" for c in POSE_COLUMNS]
        parts.append(demo.objects[name].numpy())
    for name in sorted(demo.free_parameters):
        header += [f"free.{name}.{c}" for c in POSE_COLUMNS]
        parts.append(np.broadcast_to(demo.free_parameters[name].numpy(), (demo.length, 7)))
    table = np.concatenate(parts, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in table:
            w.writerow([repr(float(v)) for v in row])
    return path


_OBJECT = re.compile(r"^(?P<name>[^=]+)=(?P<ds>[^\[\]]+)(\[(?P<a>\d*):(?P<b>\d*)\])?$")


def read_hdf5(path, skill: str, rate_hz: float = 50.0, objects: Sequence[str] = (), source_rate_hz: float = 20.0):
    """Demonstrations from a robomimic-style HDF5 file (see the module docstring)."""
    try:
        import h5py
    except ImportError:
        raise ImportError("convert hdf5 needs h5py: pip install 'tptorch[hdf5]'") from None
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: file does not exist")
    specs = []
    for text in objects:
        m = _OBJECT.match(text)
        if not m:
            raise ValueError(f"--object: expected NAME=DATASET or NAME=DATASET[a:b], got {text!r}")
        a = int(m["a"]) if m["a"] else None
        b = int(m["b"]) if m["b"] else None
        specs.append((m["name"], m["ds"], slice(a, b)))
    demos = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: no group 'data'; expected robomimic's data/demo_N/obs/...")
        keys = sorted((k for k in f["data"] if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]) if k.split("_")[1].isdigit() else k)
        if not keys:
            raise ValueError(f"{path}: no data/demo_N groups")
        for k in keys:
            g = f["data"][k]
            where = f"{path}:data/{k}"

            def get(name, cols=None):
                if name not in g:
                    raise ValueError(f"{where}: missing dataset {name!r}")
                return np.asarray(g[name], dtype=np.float64)

            pos, quat, qpos = get("obs/robot0_eef_pos"), get("obs/robot0_eef_quat"), get("obs/robot0_gripper_qpos")
            for name, arr, n in (("obs/robot0_eef_pos", pos, 3), ("obs/robot0_eef_quat", quat, 4)):
                if arr.ndim != 2 or arr.shape[1] != n:
                    raise ValueError(f"{where}: {name}: expected shape (T, {n}), got {arr.shape}")
            opening = qpos[:, 0] - qpos[:, 1] if qpos.ndim == 2 and qpos.shape[1] == 2 else qpos.reshape(len(pos), -1)[:, 0]
            robot = np.concatenate([pos, quat, opening[:, None]], 1)  # quaternion x-y-z-w
            objs = {}
            for name, ds, sl in specs:
                arr = get(ds)
                arr = arr.reshape(arr.shape[0], -1)[:, sl]
                if arr.shape[1] != 7:
                    raise ValueError(f"{where}: --object {name}={ds}: expected 7 columns (x, y, z, qx, qy, qz, qw), "
                                     f"got {arr.shape[1]}; select them with {ds}[a:b]")
                objs[name] = arr
            t = np.arange(len(pos)) / source_rate_hz
            demos.append(from_arrays(skill, robot, objs, quat_order="xyzw", times=t, rate_hz=rate_hz,
                                     meta={"source": f"{path.name}:{k}"}, source=where))
    return demos


def _parser() -> argparse.ArgumentParser:
    doc = __doc__.split("::", 1)[1].strip()
    from ..cli import ArgumentParser

    ap = ArgumentParser(prog="python -m tptorch.data.convert", description="Convert recordings into tptorch "
                                 "demonstration files (DIR/NAME.npz).", epilog=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("csv", help="one CSV file per demonstration -> OUT/SKILL.npz", epilog=doc,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("files", nargs="+", help="CSV files, one per demonstration")
    c.add_argument("--skill", required=True, help="the skill's name (the output file is OUT/SKILL.npz)")
    c.add_argument("--out", required=True, help="output directory")
    c.add_argument("--rate-hz", type=float, default=50.0, help="resampling rate (default: %(default)s)")
    h = sub.add_parser("hdf5", help="robomimic-style HDF5 file -> OUT/SKILL.npz", epilog=doc,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    h.add_argument("file")
    h.add_argument("--skill", required=True)
    h.add_argument("--out", required=True)
    h.add_argument("--rate-hz", type=float, default=50.0)
    h.add_argument("--source-rate-hz", type=float, default=20.0, help="rate of the recording (default: %(default)s)")
    h.add_argument("--object", action="append", default=[], metavar="NAME=DATASET[a:b]",
                   help="object pose (x, y, z, qx, qy, qz, qw) from a dataset under data/demo_N (repeatable)")
    e = sub.add_parser("export-csv", help="write a .npz file's demonstrations as CSV files")
    e.add_argument("file", help="a demonstration file (.npz)")
    e.add_argument("--out", required=True, help="output directory (<skill>_<i>.csv)")
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """User errors end with exit status 2 and one line, Ctrl-C with 130 (:func:`tptorch.cli.command`)."""
    from ..cli import command

    return command("python -m tptorch.data.convert")(_main)(argv)


def _main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "export-csv":
        demos = load(args.file)
        for i, d in enumerate(demos):
            write_csv(Path(args.out) / f"{d.skill}_{i:03d}.csv", d)
        print(f"wrote {len(demos)} CSV files to {args.out}")
        return 0
    if args.command == "csv":
        demos = [read_csv(p, args.skill, args.rate_hz) for p in args.files]
    else:
        try:
            demos = read_hdf5(args.file, args.skill, args.rate_hz, args.object, args.source_rate_hz)
        except ImportError as exc:
            raise ValueError(str(exc)) from None
    out = save(Path(args.out) / f"{args.skill}.npz", demos)
    print(f"wrote {len(demos)} demonstrations of {args.skill!r} to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
