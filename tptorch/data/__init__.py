"""Demonstration schema, validation and file I/O.

A demonstration is one recorded execution of one skill:

- ``robot``: Tensor, shape (T, 8) — end-effector position (m), orientation as a unit quaternion
  ``w, x, y, z``, gripper opening (m), sampled at ``rate_hz``;
- ``objects``: name → Tensor, shape (T, 7) — each object's pose (position, quaternion w-x-y-z);
- ``skill``: the skill's name;
- ``rate_hz``: the sampling rate;
- ``free_parameters``: name → Tensor, shape (7,) — poses of free task parameters that were chosen
  for this demonstration (e.g. translate's destination ``d``);
- ``meta``: a JSON-serialisable dict (seed, outcome of the physical checks, ...).

Files are ``.npz`` archives (no pickles) holding every demonstration of one skill; they are
validated on save and on load, and written atomically (a temporary file renamed into place), so
a crash never leaves half a file behind.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
from torch import Tensor

from ..settings import NUMERICS
from ..validation import check_positions

FORMAT_VERSION = 1
ROBOT_DIM = 8
POSE_DIM = 7
#: Largest accepted deviation of a stored quaternion's norm from 1 (the default of
#: ``tptorch.settings.NUMERICS.quaternion_tolerance``, which the checks read, so that loading and
#: training accept the same quaternions). Accepted quaternions are renormalised on construction.
QUATERNION_NORM_TOLERANCE = NUMERICS.quaternion_tolerance


class DemonstrationFormatError(ValueError):
    """A demonstration file or object violates the schema."""


@dataclass
class Demonstration:
    """One recorded demonstration of a skill (see the module docstring for the fields)."""

    skill: str
    robot: Tensor
    objects: dict[str, Tensor]
    rate_hz: float = 50.0
    free_parameters: dict[str, Tensor] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.robot = torch.as_tensor(self.robot, dtype=torch.float64)
        self.objects = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in self.objects.items()}
        self.free_parameters = {
            k: torch.as_tensor(v, dtype=torch.float64) for k, v in self.free_parameters.items()
        }
        self.rate_hz = float(self.rate_hz)
        validate(self)
        _renormalise_quaternions(self)

    @property
    def length(self) -> int:
        """Number of samples T."""
        return int(self.robot.shape[0])

    @property
    def duration_s(self) -> float:
        return self.length / self.rate_hz


def _check_quaternions(q: Tensor, where: str) -> None:
    norms = q.norm(dim=-1)
    tol = NUMERICS.quaternion_tolerance
    bad = (norms - 1.0).abs() > tol
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0]) if bad.dim() > 0 else 0
        raise DemonstrationFormatError(
            f"{where}: quaternion (columns 3:7, w-x-y-z) must have unit norm within "
            f"{tol}; row {i} has norm {float(norms.reshape(-1)[i]):.6f}. "
            "Normalise the quaternions before saving."
        )


def _nonfinite_row(x: Tensor) -> str:
    bad = ~torch.isfinite(x)
    return f"row {int(bad.nonzero()[0, 0])} " if x.dim() > 1 and bool(bad.any()) else ""


def _check_positions(p: Tensor, where: str, what: str = "position coordinate") -> None:
    try:
        check_positions(p, where, what=what)
    except ValueError as exc:
        raise DemonstrationFormatError(str(exc)) from None


def _unit(q: Tensor) -> Tensor:
    # Rows already unit to rounding are kept bit for bit (saving and loading is then exact).
    n = q.norm(dim=-1, keepdim=True)
    return torch.where((n - 1).abs() > 1e-12, q / n, q)


def _renormalise_quaternions(demo: "Demonstration") -> None:
    """Make every accepted quaternion exactly unit (training then sees what loading accepted)."""
    demo.robot = torch.cat([demo.robot[:, :3], _unit(demo.robot[:, 3:7]), demo.robot[:, 7:]], -1)
    demo.objects = {k: torch.cat([p[:, :3], _unit(p[:, 3:7])], -1) for k, p in demo.objects.items()}
    demo.free_parameters = {k: torch.cat([p[:3], _unit(p[3:7])]) for k, p in demo.free_parameters.items()}


def validate(demo: Demonstration) -> None:
    """Raise :class:`DemonstrationFormatError` naming the field if ``demo`` breaks the schema."""
    if not isinstance(demo.skill, str) or not demo.skill:
        raise DemonstrationFormatError(f"skill: expected a non-empty string, got {demo.skill!r}")
    if not (np.isfinite(demo.rate_hz) and demo.rate_hz > 0):
        raise DemonstrationFormatError(f"rate_hz: expected a positive number, got {demo.rate_hz}")
    r = demo.robot
    if r.dim() != 2 or r.shape[1] != ROBOT_DIM:
        raise DemonstrationFormatError(
            f"robot: expected shape (T, {ROBOT_DIM}) = position, quaternion w-x-y-z, gripper; "
            f"got {tuple(r.shape)}"
        )
    T = r.shape[0]
    if T < 2:
        raise DemonstrationFormatError(f"robot: a demonstration needs at least 2 samples, got {T}")
    if not bool(torch.isfinite(r).all()):
        raise DemonstrationFormatError(f"robot: {_nonfinite_row(r)}contains NaN or inf; re-record the demonstration")
    _check_positions(r[:, :3], "robot")
    _check_positions(r[:, 7:], "robot", "gripper opening (column 7)")
    _check_quaternions(r[:, 3:7], "robot")
    if not isinstance(demo.objects, dict):
        raise DemonstrationFormatError(f"objects: expected a dict name -> (T, 7), got {type(demo.objects)}")
    for name, p in demo.objects.items():
        if p.dim() != 2 or p.shape != (T, POSE_DIM):
            raise DemonstrationFormatError(
                f"objects[{name!r}]: expected shape ({T}, {POSE_DIM}) (same T as robot), got {tuple(p.shape)}"
            )
        if not bool(torch.isfinite(p).all()):
            raise DemonstrationFormatError(f"objects[{name!r}]: {_nonfinite_row(p)}contains NaN or inf")
        _check_positions(p[:, :3], f"objects[{name!r}]")
        _check_quaternions(p[:, 3:7], f"objects[{name!r}]")
    for name, p in demo.free_parameters.items():
        if p.shape != (POSE_DIM,):
            raise DemonstrationFormatError(
                f"free_parameters[{name!r}]: expected shape ({POSE_DIM},), got {tuple(p.shape)}"
            )
        if not bool(torch.isfinite(p).all()):
            raise DemonstrationFormatError(f"free_parameters[{name!r}]: contains NaN or inf")
        _check_positions(p[:3], f"free_parameters[{name!r}]")
        _check_quaternions(p[3:7], f"free_parameters[{name!r}]")
    try:
        json.dumps(demo.meta, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DemonstrationFormatError(f"meta: must be JSON-serialisable without NaN/Infinity ({exc})") from None


def validate_set(demos: Sequence[Demonstration]) -> None:
    """Check that demonstrations of one skill agree on skill name, objects and free parameters."""
    if len(demos) == 0:
        raise DemonstrationFormatError("demonstrations: the set is empty")
    first = demos[0]
    for i, d in enumerate(demos):
        if d.skill != first.skill:
            raise DemonstrationFormatError(
                f"demonstrations[{i}].skill: {d.skill!r} differs from {first.skill!r}; "
                "store one skill per file"
            )
        if set(d.objects) != set(first.objects):
            raise DemonstrationFormatError(
                f"demonstrations[{i}].objects: names {sorted(d.objects)} differ from "
                f"{sorted(first.objects)} of demonstration 0; record the same objects every time"
            )
        if d.rate_hz != first.rate_hz:
            raise DemonstrationFormatError(
                f"demonstrations[{i}].rate_hz: {d.rate_hz} Hz differs from {first.rate_hz} Hz of demonstration 0; "
                "resample to one rate (durations and HSMM state durations assume one rate per skill)"
            )
        if set(d.free_parameters) != set(first.free_parameters):
            raise DemonstrationFormatError(
                f"demonstrations[{i}].free_parameters: names {sorted(d.free_parameters)} differ "
                f"from {sorted(first.free_parameters)} of demonstration 0"
            )


def save(path: str | os.PathLike, demos: Iterable[Demonstration]) -> Path:
    """Write the demonstrations of one skill to ``path`` (``.npz``), atomically."""
    demos = list(demos)
    for d in demos:
        validate(d)
    validate_set(demos)
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    header = {
        "format_version": FORMAT_VERSION,
        "skill": demos[0].skill,
        "count": len(demos),
        "demos": [],
    }
    for i, d in enumerate(demos):
        arrays[f"d{i}_robot"] = d.robot.numpy()
        for name, p in d.objects.items():
            arrays[f"d{i}_obj_{name}"] = p.numpy()
        for name, p in d.free_parameters.items():
            arrays[f"d{i}_free_{name}"] = p.numpy()
        header["demos"].append(
            {
                "rate_hz": d.rate_hz,
                "objects": sorted(d.objects),
                "free_parameters": sorted(d.free_parameters),
                "meta": d.meta,
            }
        )
    arrays["header"] = np.frombuffer(json.dumps(header, allow_nan=False).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; demonstrations are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load(path: str | os.PathLike) -> list[Demonstration]:
    """Read and validate the demonstrations stored in ``path``.

    Raises :class:`FileNotFoundError` for a missing file and :class:`DemonstrationFormatError`
    (naming the file and the field) for a corrupt or invalid one.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"demonstration file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise DemonstrationFormatError(
            f"{path}: not a readable tptorch demonstration file ({exc}); regenerate it with "
            "`python -m tptorch.sim.demonstrate`"
        ) from None
    if "header" not in data:
        raise DemonstrationFormatError(f"{path}: missing 'header'; not a tptorch demonstration file")
    try:
        header = json.loads(bytes(data["header"]).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DemonstrationFormatError(f"{path}: corrupt header ({exc})") from None
    if not isinstance(header, dict) or not isinstance(header.get("demos"), list):
        raise DemonstrationFormatError(f"{path}: corrupt header (expected a mapping with a 'demos' list)")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise DemonstrationFormatError(
            f"{path}: format_version {version!r} is not supported (expected {FORMAT_VERSION})"
        )
    demos = []
    try:
        for i, h in enumerate(header["demos"]):
            demos.append(
                Demonstration(
                    skill=header["skill"],
                    robot=torch.from_numpy(data[f"d{i}_robot"]),
                    objects={n: torch.from_numpy(data[f"d{i}_obj_{n}"]) for n in h["objects"]},
                    rate_hz=h["rate_hz"],
                    free_parameters={
                        n: torch.from_numpy(data[f"d{i}_free_{n}"]) for n in h["free_parameters"]
                    },
                    meta=h.get("meta", {}),
                )
            )
    except KeyError as exc:
        raise DemonstrationFormatError(f"{path}: missing entry {exc}; the file is corrupt") from None
    except DemonstrationFormatError as exc:
        raise DemonstrationFormatError(f"{path}: demonstration {len(demos)}: {exc}") from None
    except (TypeError, ValueError, AttributeError, RuntimeError) as exc:
        msg = " ".join(str(exc).split())
        raise DemonstrationFormatError(f"{path}: demonstration {len(demos)}: corrupt entry ({type(exc).__name__}: {msg})") from None
    if len(demos) != header.get("count"):
        raise DemonstrationFormatError(f"{path}: header says {header.get('count')} demonstrations, found {len(demos)}")
    try:
        validate_set(demos)
    except DemonstrationFormatError as exc:
        raise DemonstrationFormatError(f"{path}: {exc}") from None
    return demos


def load_library(directory: str | os.PathLike) -> dict[str, list[Demonstration]]:
    """Load every ``*.npz`` in ``directory``; returns skill name → demonstrations."""
    directory = Path(directory)
    files = sorted(directory.glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"no demonstration files (*.npz) in {directory}")
    out: dict[str, list[Demonstration]] = {}
    for f in files:
        demos = load(f)
        out.setdefault(demos[0].skill, []).extend(demos)
    return out


from .arrays import from_arrays, resample, slerp  # noqa: E402  (arrays imports the names above)
