"""Inputs as people have them: numpy arrays, lists, float32, unbatched states.

The public entry points (:meth:`tptorch.Skill.confidence` / ``predict`` / ``evaluate``,
:func:`tptorch.evaluate_sequence`, :func:`tptorch.plan`) call :func:`scene_inputs`: every state is
turned into a float64 tensor, the batch shapes of the robot state ``(..., 8)``, the object poses
``(..., 7)`` and the free parameters ``(..., 7)`` are broadcast (one robot state with B object
poses, or the other way round) and flattened to the ``(B, D)`` the models work on; :func:`restore`
gives results back in the caller's batch shape (``()`` for unbatched inputs).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional

import numpy as np
import torch
from torch import Tensor, broadcast_shapes


def _tensor(x: Any, what: str, dim: int) -> Tensor:
    if not isinstance(x, Tensor):
        try:
            x = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{what}: expected an array of numbers, got {type(x).__name__}") from None
    if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
        raise ValueError(f"{what}: expected numbers, got dtype {x.dtype}")
    if x.dtype != torch.float64:
        x = x.to(torch.float64)
    if x.dim() == 0 or x.shape[-1] != dim:
        raise ValueError(f"{what}: expected shape (..., {dim}), got {tuple(x.shape)}")
    return x


def scene_inputs(robot, objects: Mapping[str, Any], free: Optional[Mapping[str, Any]] = None):
    """→ ``(robot (B, 8), objects {name: (B, 7)}, free {name: (B, 7)} or None, batch_shape)``."""
    # fast path: already what the models take (planning calls this thousands of times)
    def ready(v, width: int) -> bool:
        return (isinstance(v, Tensor) and v.dtype == torch.float64 and v.dim() == 2 and v.shape[1] == width
                and v.shape[0] == robot.shape[0])

    if (ready(robot, 8) and all(ready(v, 7) for v in objects.values())
            and (free is None or all(ready(v, 7) for v in free.values()))):
        return robot, objects, free, None
    r = _tensor(robot, "robot", 8)
    objs = {k: _tensor(v, f"objects[{k!r}]", 7) for k, v in objects.items()}
    fr = None if free is None else {k: _tensor(v, f"free[{k!r}]", 7) for k, v in free.items()}
    shapes = [tuple(r.shape[:-1])] + [tuple(v.shape[:-1]) for v in objs.values()]
    shapes += [tuple(v.shape[:-1]) for v in (fr or {}).values()]
    try:
        batch = tuple(broadcast_shapes(*shapes))
    except (RuntimeError, ValueError):
        raise ValueError(f"robot, objects, free: batch shapes {shapes} do not broadcast") from None
    B = math.prod(batch)

    def flat(x: Tensor) -> Tensor:
        return x.expand(*batch, x.shape[-1]).reshape(B, x.shape[-1])

    return (flat(r), {k: flat(v) for k, v in objs.items()},
            None if fr is None else {k: flat(v) for k, v in fr.items()}, batch)


def restore(result: Any, batch) -> Any:
    """Reshape every ``(B, ...)`` tensor in ``result`` (tensors, dicts, tuples, lists, dataclasses)
    to ``(*batch, ...)``; ``batch=None`` (the fast path) returns ``result`` as is."""
    if batch is None:
        return result
    if isinstance(result, Tensor):
        return result.reshape(tuple(batch) + tuple(result.shape[1:])) if result.dim() >= 1 else result
    if isinstance(result, dict):
        return {k: restore(v, batch) for k, v in result.items()}
    if isinstance(result, tuple):
        return tuple(restore(v, batch) for v in result)
    if isinstance(result, list):
        return [restore(v, batch) for v in result]
    if dataclasses.is_dataclass(result) and not isinstance(result, type):
        return dataclasses.replace(result, **{f.name: restore(getattr(result, f.name), batch)
                                              for f in dataclasses.fields(result) if f.init})
    return result
