"""Checks of what tptorch reads, and strict writing of what it produces.

Loaders call these so that a bad file ends in one error naming the file and the field instead
of a traceback or, worse, a silently wrong result:

- :func:`read_yaml`: a config file as YAML → its content; a missing file, a directory, a binary
  file or a YAML syntax error is one line naming the file (and line, column).
- :func:`check_finite_tree`: every number of a parsed config is finite (YAML accepts ``.nan``
  and ``.inf``) → errors name the file and the key path.
- :func:`finite_number`: one config value as a finite float (``abc``, ``true`` or ``.inf`` are
  errors naming the field).
- :func:`check_skill_state`: the tensors of a skill file — all finite (log-probabilities may be
  ``-inf``), covariances symmetric positive definite, log-weights and transition rows
  normalised, quaternions of unit norm, durations positive.
- :func:`check_positions`: demonstration positions inside :data:`POSITION_BOUND_M`.

Writing: :func:`atomic_write` (temporary file in the target's folder, renamed into place,
mode 0644) and :func:`write_json` (the same, with ``allow_nan=False``: a NaN is an error where it
arises, never a ``NaN`` token that strict JSON parsers reject).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Union

import torch
from torch import Tensor

__all__ = [
    "FILE_MODE",
    "LOG_PROB_TOLERANCE",
    "POSITION_BOUND_M",
    "atomic_write",
    "check_finite_tree",
    "check_positions",
    "check_skill_state",
    "file_sha256",
    "finite_number",
    "read_yaml",
    "write_json",
]

#: Largest accepted absolute position coordinate of a demonstration (m). The robot reaches
#: less than 1 m; a few metres leaves room for other set-ups while rejecting absurd values (a
#: sample at 1e150 m breaks EM or moves the predicted robot there).
POSITION_BOUND_M = 5.0
#: Largest accepted |log Σ exp(row)| of a stored log-weight vector or transition row.
LOG_PROB_TOLERANCE = 1e-6
#: Mode of every file tptorch writes (readable by others, as files written with open()).
FILE_MODE = 0o644

PathLike = Union[str, os.PathLike]


# ---------------------------------------------------------------------------------------------
# config files
# ---------------------------------------------------------------------------------------------


def read_text(path: PathLike, what: str = "file", kind: str = "text") -> str:
    """The UTF-8 text of ``path``. Raises :class:`FileNotFoundError` for a missing file and
    :class:`ValueError` (one line, naming the file) for a directory or a file that is not UTF-8
    text; ``kind`` names the expected format in those messages (e.g. ``"YAML"``, ``"JSON"``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory; expected a {kind} {what}")
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8); expected a {kind} {what}") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror})") from None


def read_yaml(path: PathLike, what: str = "file") -> Any:
    """The parsed content of the YAML file ``path``. Raises :class:`FileNotFoundError` for a
    missing file and :class:`ValueError` (one line, naming the file) for a directory, a file that
    is not UTF-8 text, or a YAML syntax error."""
    import yaml

    path = Path(path)
    text = read_text(path, what, "YAML")
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ValueError(f"{path}: not valid YAML ({where}{problem})") from None


def check_finite_tree(obj: Any, source: str, _where: str = "") -> None:
    """Raise :class:`ValueError` naming ``source`` and the key path if any float in the nested
    dicts/lists ``obj`` is NaN or infinite."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"{source}: {_where or 'value'} = {obj} is not a finite number")
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            check_finite_tree(v, source, f"{_where}.{k}" if _where else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_finite_tree(v, source, f"{_where}[{i}]")


def finite_number(value: Any, field: str, *, positive: bool = False) -> float:
    """``value`` as a finite float (numbers, or strings such as ``"1e-3"`` that YAML leaves
    unparsed) → float; :class:`ValueError` naming ``field`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ValueError(f"{field}: expected a finite number, got {value!r}")
    try:
        x = float(value)
    except ValueError:
        raise ValueError(f"{field}: expected a finite number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{field}: expected a finite number, got {value!r}")
    if positive and not x > 0:
        raise ValueError(f"{field}: must be positive, got {x}")
    return x


# ---------------------------------------------------------------------------------------------
# skill files
# ---------------------------------------------------------------------------------------------

#: Suffixes of state-dict keys holding log-probability vectors (last dim) that must normalise.
_LOG_WEIGHTS = ("log_weights", "log_initial")


def _first_bad(mask: Tensor) -> str:
    idx = tuple(int(i) for i in mask.nonzero()[0])
    return f"at index {list(idx)}" if idx else ""


def check_skill_state(state: Mapping[str, Tensor], *, active_key: str = "trajectory.gmm.active") -> None:
    """Check the numbers of a skill's state dict; :class:`ValueError` naming the tensor.

    - every floating tensor is free of NaN and +inf; ``-inf`` only in log-probabilities
      (``log_*``: a zero probability);
    - ``*covs``: symmetric positive definite matrices (Cholesky succeeds);
    - ``*log_weights`` / ``*log_initial``: log Σ exp = 0 (within :data:`LOG_PROB_TOLERANCE`), over
      the active components;
    - ``*log_transition``: every row normalises or is all ``-inf`` (a final state);
    - ``*means`` of poses / robot states: positions within :data:`POSITION_BOUND_M`, quaternion
      part (columns 3:7) of unit norm;
    - ``*duration_mean`` > 0, ``*duration_std`` > 0, ``initial_std_*`` ≥ 0.
    """
    from .settings import NUMERICS

    active = state.get(active_key)
    for key, t in state.items():
        if not isinstance(t, Tensor):
            raise ValueError(f"tensor {key!r}: expected a tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            continue
        leaf = key.rsplit(".", 1)[-1]
        is_log = leaf.startswith("log_")
        if bool(torch.isnan(t).any()):
            raise ValueError(f"tensor {key!r}: contains NaN {_first_bad(torch.isnan(t))}")
        bad_inf = torch.isinf(t) & (t > 0) if is_log else torch.isinf(t)
        if bool(bad_inf.any()):
            raise ValueError(f"tensor {key!r}: contains an infinite value {_first_bad(bad_inf)}")
        if leaf == "covs":
            if t.shape[-1] != t.shape[-2]:
                raise ValueError(f"tensor {key!r}: expected square matrices, got shape {tuple(t.shape)}")
            asym = (t - t.transpose(-1, -2)).abs().amax((-1, -2)) > 1e-8 * t.abs().amax((-1, -2)).clamp_min(1e-300)
            if bool(asym.any()):
                raise ValueError(f"tensor {key!r}: matrix {_first_bad(asym)} is not symmetric")
            _, info = torch.linalg.cholesky_ex(t)
            if bool((info != 0).any()):
                raise ValueError(f"tensor {key!r}: matrix {_first_bad(info != 0)} is not positive definite")
        elif leaf in _LOG_WEIGHTS:
            w = t
            if active is not None and active.shape == t.shape and leaf == "log_weights":
                w = t.masked_fill(~active.bool(), -math.inf)
            total = torch.logsumexp(w, -1)
            bad = ~(total.abs() <= LOG_PROB_TOLERANCE)
            if bool(bad.any()):
                raise ValueError(f"tensor {key!r}: weights do not sum to 1 (log-sum {float(total.reshape(-1)[0]):.6g}); "
                                 "the file was edited or is corrupt")
        elif leaf == "log_transition":
            total = torch.logsumexp(t, -1)
            final = torch.isinf(t).all(-1)
            bad = ~final & ~(total.abs() <= LOG_PROB_TOLERANCE)
            if bool(bad.any()):
                raise ValueError(f"tensor {key!r}: transition row {_first_bad(bad)} does not sum to 1")
        elif leaf == "means" and t.shape[-1] in (7, 8):
            far = t[..., :3].abs() > POSITION_BOUND_M
            if bool(far.any()):
                raise ValueError(f"tensor {key!r}: position {_first_bad(far)} is beyond ±{POSITION_BOUND_M} m")
            norms = t[..., 3:7].norm(dim=-1)
            bad = (norms - 1).abs() > NUMERICS.quaternion_tolerance
            if bool(bad.any()):
                raise ValueError(f"tensor {key!r}: quaternion (columns 3:7) {_first_bad(bad)} has norm "
                                 f"{float(norms[bad][0]):.6g}, expected 1")
        elif leaf in ("duration_mean", "duration_std"):
            bad = ~(t > 0)
            if bool(bad.any()):
                raise ValueError(f"tensor {key!r}: must be positive, {_first_bad(bad)} is {float(t[bad][0])}")
        elif leaf.startswith("initial_std_"):
            bad = t < 0
            if bool(bad.any()):
                raise ValueError(f"tensor {key!r}: a standard deviation must be >= 0")


# ---------------------------------------------------------------------------------------------
# demonstrations
# ---------------------------------------------------------------------------------------------


def check_positions(positions: Tensor, where: str, bound: Optional[float] = None,
                    what: str = "position coordinate") -> None:
    """:class:`ValueError` naming ``where`` and the row if a position ``(..., 3)`` (or another
    length in metres, ``what``) has a coordinate beyond ``bound`` (default
    :data:`POSITION_BOUND_M`) metres."""
    bound = POSITION_BOUND_M if bound is None else bound
    bad = positions.abs() > bound
    if bool(bad.any()):
        idx = bad.nonzero()[0]
        row = f"row {int(idx[0])}: " if positions.dim() > 1 else ""
        v = float(positions[tuple(idx)])
        raise ValueError(f"{where}: {row}{what} {v:.6g} m is beyond the workspace bound "
                         f"±{bound} m (tptorch.validation.POSITION_BOUND_M); positions are in metres")


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------


def atomic_write(path: PathLike, write: Callable[[str], Any]) -> Path:
    """Call ``write(tmp)`` on a temporary path next to ``path``, then rename it into place with
    mode :data:`FILE_MODE`; on any error (or Ctrl-C) the temporary file is removed and ``path``
    is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temporary name keeps the suffix: writers that infer the format from it (savefig) work.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def json_text(obj: Any, *, indent: Optional[int] = None) -> str:
    """Strict JSON (``allow_nan=False``): ValueError if ``obj`` holds a NaN or infinity."""
    try:
        return json.dumps(obj, indent=indent, allow_nan=False)
    except ValueError:
        raise ValueError(f"output: a non-finite number in {_nonfinite_path(obj) or 'the result'}; "
                         "refusing to write NaN/Infinity into JSON") from None


def _nonfinite_path(obj, where: str = "") -> Optional[str]:
    if isinstance(obj, float) and not math.isfinite(obj):
        return where or "value"
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            p = _nonfinite_path(v, f"{where}.{k}" if where else str(k))
            if p:
                return p
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            p = _nonfinite_path(v, f"{where}[{i}]")
            if p:
                return p
    return None


def write_json(path: PathLike, obj: Any, *, indent: Optional[int] = 2) -> Path:
    """Write ``obj`` as strict JSON to ``path``, atomically, mode 0644."""
    text = json_text(obj, indent=indent) + "\n"
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def file_sha256(path: PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
