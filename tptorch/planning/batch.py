"""Streaming batch planning: many scenes, one JSON-ready result per scene as soon as it is decided.

Scenes are planned in chunks of ``chunk`` scenes. Within a chunk every scene shares one batched
call per candidate sequence (:func:`tptorch.planning.plan_task` is batched over scenes: one
search, one set of Gaussian products and HSMM recursions for the whole chunk), so the cost per
scene is a fraction of a single-scene call while memory stays bounded by the chunk. Results come
out in scene order, each with its index first; a tqdm bar on stderr counts scenes.

Each result also carries ``products_not_converged`` (Gaussian products of the chunk that found no
fixed point, from :data:`tptorch.gaussian.PRODUCT_STATS`, shared by the chunk's scenes) so that a
run never hides them.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, Iterator, Mapping, Optional

import torch
from torch import Tensor

__all__ = ["DEFAULT_CHUNK", "plan_scenes"]

#: Scenes per batched call: large enough to amortise the per-call overhead, small enough that a
#: chunk's tensors stay far below a gigabyte.
DEFAULT_CHUNK = 256


def plan_scenes(
    task,
    skills: Mapping,
    poses: Tensor,
    scene: Callable[[Tensor], tuple],
    *,
    chunk: int = DEFAULT_CHUNK,
    progress: bool = True,
    seed: int = 0,
    **plan_options,
) -> Iterator[dict]:
    """Yield one dict per scene, in order: ``{"scene": i, **decision.to_json(b), ...}``.

    Args:
        task: a :class:`tptorch.planning.Task`.
        skills: the skill library (name → skill).
        poses: ``(N, 7)`` object poses, one per scene.
        scene: maps ``(n, 7)`` poses to ``(robot (n, 8), objects {name: (n, 7)})`` (e.g.
            ``lambda p: planning_scene(config, p)``).
        chunk: scenes per batched call (memory grows linearly with it).
        progress: show a tqdm bar on stderr.
        seed: the search's generator seed; chunk k uses ``seed + k`` (so results do not depend
            on anything but the chunking).
        **plan_options: passed to :func:`tptorch.planning.plan_task` (``method``, ``search``,
            ``project``, …).
    """
    from ..gaussian import PRODUCT_STATS
    from . import plan_task

    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk: expected a positive int (scenes per batched call), got {chunk!r}")
    if not isinstance(poses, Tensor) or poses.dim() != 2 or poses.shape[0] < 1:
        shape = tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__
        raise ValueError(f"poses: expected a tensor of shape (N, 7) with N >= 1, got {shape}")
    N = poses.shape[0]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=N, unit="scene", file=sys.stderr, desc=f"plan {task.name}")
    try:
        for k, i0 in enumerate(range(0, N, chunk)):
            part = poses[i0 : i0 + chunk]
            robot, objects = scene(part)
            before = PRODUCT_STATS.not_converged
            t0 = time.perf_counter()
            decision = plan_task(task, skills, robot, objects,
                                 generator=torch.Generator().manual_seed(seed + k), **plan_options)
            per_scene = (time.perf_counter() - t0) / part.shape[0]
            not_converged = PRODUCT_STATS.not_converged - before
            for b in range(part.shape[0]):
                js = {"scene": i0 + b}
                js.update(decision.to_json(b))
                js["object_pose"] = [round(float(x), 5) for x in part[b]]
                js["time_s"] = per_scene
                js["products_not_converged"] = not_converged
                yield js
            if bar is not None:
                bar.update(part.shape[0])
    finally:
        if bar is not None:
            bar.close()
