"""Demonstrations from plain arrays: explicit quaternion order, resampling, normalisation.

:func:`from_arrays` is the one entry for recordings that are not in tptorch's own files (the
converters in :mod:`tptorch.data.convert` call it). Quaternions are w-x-y-z inside tptorch; a
recording's order must be *named* (``quat_order="wxyz"`` or ``"xyzw"``), never guessed: the two
orders give unit quaternions either way, and a silently swapped one is a different rotation.

Irregular timestamps are resampled to a fixed rate: positions and the gripper linearly,
quaternions by spherical linear interpolation (slerp) along the shorter arc. Quaternions within
:data:`~tptorch.data.QUATERNION_NORM_TOLERANCE` of unit norm are renormalised; others are
rejected naming the row and the columns.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import numpy as np

QUAT_ORDERS = ("wxyz", "xyzw")


class _Columns:
    """How to name a place in the input in error messages (arrays: index ranges; CSV: column names)."""

    def __init__(self, source: str, names: Optional[Mapping[str, Sequence[str]]] = None, row_offset: int = 0):
        self.source = source
        self.names = names or {}
        self.row_offset = row_offset

    def quat(self, what: str, slc: str) -> str:
        cols = self.names.get(what)
        return f"columns {', '.join(cols[3:7])}" if cols else f"{what}[:, {slc}]"

    def row(self, i: int) -> str:
        return f"row {i + self.row_offset}"


def _as_2d(a, cols: int, what: str, source: str) -> np.ndarray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: {what}: expected an array of numbers, got {type(a).__name__}") from None
    if x.ndim != 2 or x.shape[1] != cols:
        raise ValueError(f"{source}: {what}: expected shape (T, {cols}), got {x.shape}")
    bad = ~np.isfinite(x)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f"{source}: {what}: row {i} column {j} is not a finite number ({x[i, j]})")
    return x


def _to_wxyz(q: np.ndarray, order: str) -> np.ndarray:
    return q if order == "wxyz" else q[..., [3, 0, 1, 2]]


def _normalise(q: np.ndarray, what: str, names: _Columns) -> np.ndarray:
    from . import QUATERNION_NORM_TOLERANCE

    n = np.linalg.norm(q, axis=-1)
    bad = np.nonzero(np.abs(n - 1.0) > QUATERNION_NORM_TOLERANCE)[0]
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{names.source}: {names.row(i)}, {names.quat(what, '3:7')}: quaternion norm {n[i]:.6f} is not within "
            f"{QUATERNION_NORM_TOLERANCE} of 1; these columns must hold a unit quaternion"
        )
    return q / n[..., None]


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions ``(..., 4)`` at fractions ``u (...)`` along
    the shorter arc (``q1`` is flipped where ``q0 · q1 < 0``)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    small = s < 1e-9
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / np.where(small, 1.0, s))
    w1 = np.where(small, u, np.sin(u * theta) / np.where(small, 1.0, s))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample(times: np.ndarray, values: np.ndarray, rate_hz: float, quaternion_columns: Sequence[slice] = ()) -> np.ndarray:
    """Values ``(T, D)`` sampled at increasing ``times (T,)`` → ``(T', D)`` at ``t_0 + k / rate_hz``
    up to the last time: linear interpolation, slerp for the given quaternion column slices."""
    t = np.asarray(times, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    n = int(np.floor((t[-1] - t[0]) * rate_hz + 1e-9)) + 1
    target = t[0] + np.arange(n) / rate_hz
    i = np.clip(np.searchsorted(t, target, side="right") - 1, 0, len(t) - 2)
    u = np.clip((target - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
    out = v[i] + u[:, None] * (v[i + 1] - v[i])
    for sl in quaternion_columns:
        out[:, sl] = slerp(v[i][:, sl], v[i + 1][:, sl], u)
    return out


def from_arrays(skill: str, robot, objects: Optional[Mapping[str, Any]] = None, *, quat_order: str,
                times=None, rate_hz: float = 50.0, free_parameters: Optional[Mapping[str, Any]] = None,
                meta: Optional[Mapping] = None, source: str = "from_arrays", _columns: Optional[_Columns] = None):
    """One :class:`~tptorch.data.Demonstration` from arrays (numpy, lists or tensors).

    Parameters
    ----------
    skill : the skill's name.
    robot : ``(T, 8)``: end-effector position (m), orientation quaternion in ``quat_order``,
        gripper opening (m, distance between the fingers).
    objects : name → ``(T, 7)``: position (m) and quaternion in ``quat_order``.
    quat_order : ``"wxyz"`` or ``"xyzw"`` — required, there is no default.
    times : ``(T,)`` seconds, strictly increasing; the samples are then resampled to ``rate_hz``
        (slerp for quaternions). ``None``: the samples already are at ``rate_hz``.
    free_parameters : name → ``(7,)`` pose (quaternion in ``quat_order``), e.g. a destination.
    """
    if quat_order not in QUAT_ORDERS:
        raise ValueError(f"{source}: quat_order must be 'wxyz' or 'xyzw' (the order of the quaternion "
                         f"columns in your data), got {quat_order!r}")
    from . import Demonstration

    names = _columns or _Columns(source)
    objects = dict(objects or {})
    r = _as_2d(robot, 8, "robot", source)
    obj = {k: _as_2d(v, 7, f"objects[{k!r}]", source) for k, v in objects.items()}
    for k, v in obj.items():
        if v.shape[0] != r.shape[0]:
            raise ValueError(f"{source}: objects[{k!r}] has {v.shape[0]} rows, robot has {r.shape[0]}; record them together")
    r = np.concatenate([r[:, :3], _normalise(_to_wxyz(r[:, 3:7], quat_order), "robot", names), r[:, 7:]], 1)
    obj = {k: np.concatenate([v[:, :3], _normalise(_to_wxyz(v[:, 3:], quat_order), k, names)], 1) for k, v in obj.items()}
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise ValueError(f"{source}: rate_hz must be a positive number, got {rate_hz}")
    if times is not None:
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        if t.shape[0] != r.shape[0]:
            raise ValueError(f"{source}: times has {t.shape[0]} entries, robot has {r.shape[0]} rows")
        if not np.isfinite(t).all():
            raise ValueError(f"{source}: times contains NaN or inf")
        dt = np.diff(t)
        if (dt <= 0).any():
            i = int(np.nonzero(dt <= 0)[0][0]) + 1
            raise ValueError(f"{source}: {names.row(i)}: time {t[i]} does not increase (previous {t[i - 1]}); "
                             "timestamps must be strictly increasing")
        names_all = ["robot", *obj]
        stacked = np.concatenate([r, *obj.values()], 1)
        quats = [slice(3, 7)] + [slice(8 + 7 * j + 3, 8 + 7 * j + 7) for j in range(len(obj))]
        out = resample(t, stacked, rate_hz, quats)
        r = out[:, :8]
        obj = {k: out[:, 8 + 7 * j: 15 + 7 * j] for j, k in enumerate(names_all[1:])}
    free = {}
    for k, v in (free_parameters or {}).items():
        p = np.asarray(v, dtype=np.float64).reshape(-1)
        if p.shape != (7,) or not np.isfinite(p).all():
            raise ValueError(f"{source}: free_parameters[{k!r}]: expected 7 finite numbers (position, quaternion), got {v!r}")
        free[k] = np.concatenate([p[:3], _normalise(_to_wxyz(p[3:][None], quat_order), f"free {k}", names)[0]])
    return Demonstration(skill=skill, robot=r, objects=obj, rate_hz=rate_hz, free_parameters=free, meta=dict(meta or {}))
