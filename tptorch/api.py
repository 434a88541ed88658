"""User-facing functions of ``import tptorch as tp`` that take inputs as people have them.

:func:`plan` and :func:`evaluate_sequence` accept numpy arrays, lists, float32 and unbatched
states (see :mod:`tptorch._boundary`), like :meth:`tptorch.Skill.confidence`; :func:`scene`
builds the planning state of a scene file with poses by object name.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import torch

from ._boundary import restore, scene_inputs


def evaluate_sequence(skills: Sequence, robot, objects: Mapping[str, Any], free: Optional[Sequence[Mapping[str, Any]]] = None,
                      **options):
    """Eq. (7)-(8) for a skill sequence (:func:`tptorch.planning.evaluate_sequence`) on any
    array-like, broadcastable inputs; results in the caller's batch shape."""
    from .planning import evaluate_sequence as _evaluate

    merged = {}
    for h, f in enumerate(free or []):
        for k, v in (f or {}).items():
            merged[f"{h}:{k}"] = v
    r, objs, fr, batch = scene_inputs(robot, objects, merged or None)
    per = None
    if free is not None:
        per = [{k: fr[f"{h}:{k}"] for k in (f or {})} for h, f in enumerate(free)]
    return restore(_evaluate(list(skills), r, objs, per, **options), batch)


def plan(task, skills: Mapping[str, Any], robot, objects: Mapping[str, Any], **options):
    """:func:`tptorch.planning.plan_task` on any array-like, broadcastable inputs. ``task``: a
    :class:`~tptorch.planning.Task`, a task file's path, or a mapping of a task file's keys.
    Returns the :class:`~tptorch.planning.Decision` for the flattened batch (``decision.to_json(b)``
    per scene; scene ``b`` is element ``b`` of the broadcast batch in row-major order)."""
    from .planning import Task, load_task, plan_task

    if isinstance(task, Mapping):
        task = Task.from_dict(task)
    elif not isinstance(task, Task):
        task = load_task(task)
    r, objs, _, _ = scene_inputs(robot, objects)
    return plan_task(task, skills, r, objs, **options)


def scene(path=None, poses: Optional[Mapping[str, Any]] = None, robot=None):
    """``(config, robot (1, 8), objects {name: (1, 7)})`` of a scene file (``None``: the paper's
    scene), objects at their configured poses unless given in ``poses`` (name → ``[x, y, z(, yaw)]``
    or a pose ``(7,)``), the robot at ``robot.start`` unless ``robot`` (8,) is given."""
    from .experiments.scenes import load_config, scenes_from_items

    config = load_config(path)
    item: dict = {"poses": {k: [float(x) for x in torch.as_tensor(v).reshape(-1)] for k, v in (poses or {}).items()}}
    if robot is not None:
        item["robot"] = [float(x) for x in torch.as_tensor(robot).reshape(-1)]
    r, objs = scenes_from_items(config, [item], "scene")
    return config, r, objs
