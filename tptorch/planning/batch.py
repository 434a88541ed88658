"""Streaming batch planning: many scenes, one JSON-ready result per scene as soon as it is decided.

Scenes are planned in chunks of ``chunk`` scenes. Within a chunk every scene shares one batched
call per candidate sequence (:func:`tptorch.planning.plan_task` is batched over scenes: one
search, one set of Gaussian products and HSMM recursions for the whole chunk), so the cost per
scene is a fraction of a single-scene call while memory stays bounded by the chunk. Results come
out in scene order, each with its index first; a tqdm bar on stderr counts scenes.

Each result also carries ``chunk`` (its batched call) and ``products_not_converged`` (Gaussian
products of that chunk that found no fixed point, from :data:`tptorch.gaussian.PRODUCT_STATS`,
the same for all scenes of a chunk) so that a run never hides them.
"""

from __future__ import annotations

import sys
import time
from typing import Iterator, Mapping, Optional

import torch
from torch import Tensor

__all__ = ["BOUND_TOLERANCE", "DEFAULT_CHUNK", "REFINE", "SHARE_COARSE_SCENES", "SHARE_MAX_CANDIDATES", "SHARE_MIN_SCENES",
           "SHARE_TOLERANCE", "decision_json", "fixed_confidences", "plan_scenes"]

#: Scenes per batched call: large enough to amortise the per-call overhead, small enough that a
#: chunk's tensors stay far below a gigabyte.
DEFAULT_CHUNK = 256
#: With this many scenes or more, the search is shared across scenes (see :func:`plan_scenes`).
SHARE_MIN_SCENES = 200
#: Scenes (spread over the input) that get the full search whose optima every scene starts from.
SHARE_COARSE_SCENES = 36
#: At most this many shared starts (distinct at :data:`SHARE_TOLERANCE`), in the coarse scenes' order.
SHARE_MAX_CANDIDATES = 16
#: Shared starts closer than (metres, radians) on every slot count as one.
SHARE_TOLERANCE = (0.05, 0.3)
#: The short per-scene search after the shared start (the heatmaps' refinement).
REFINE = {"generations": 2, "population": 12, "elites": 3, "spread": 0.5}
#: In the shared search's per-scene refinement, a scene stops searching once its confidence is
#: this close to the bound no free parameter can exceed (the soft minimum of the skills before
#: the first free one; ``bound_tolerance`` of :func:`tptorch.planning.optimize_free_parameters`).
BOUND_TOLERANCE = 1e-6


def plan_scenes(
    task,
    skills: Mapping,
    robot: Tensor,
    objects: Mapping[str, Tensor],
    *,
    chunk: int = DEFAULT_CHUNK,
    label: Optional[str] = None,
    share: Optional[bool] = None,
    progress: bool = True,
    seed: int = 0,
    **plan_options,
) -> Iterator[dict]:
    """Yield one dict per scene, in order: ``{"scene": i, **decision.to_json(b), ...}``.

    Args:
        task: a :class:`tptorch.planning.Task`.
        skills: the skill library (name → skill).
        robot: ``(N, 8)`` robot states, one per scene.
        objects: ``{name: (N, 7)}`` object poses, one per scene (e.g. from
            :func:`tptorch.experiments.scenes.planning_scene` or ``load_scenes``).
        chunk: scenes per batched call (memory grows linearly with it).
        label: an object whose pose each result repeats as ``object_pose`` (e.g. the scene's single
            movable object); None: none.
        share: share the search across scenes (default: with at least :data:`SHARE_MIN_SCENES`
            scenes), as the Fig. 3 heatmaps do: a full search on :data:`SHARE_COARSE_SCENES`
            scenes spread over the input gives a set of distinct optima; every scene then starts
            from the best of its own estimate and those, refined by a short search
            (:data:`REFINE`). Only with ``method="search"`` (with or without the insertion
            search, ``search=False``) and when every candidate sequence has the same number of
            free slots. The per-scene refinement stops, scene by scene, within
            :data:`BOUND_TOLERANCE` of the bound that no free parameter can exceed.
        progress: show a tqdm bar on stderr.
        seed: the search's generator seed; chunk k uses ``seed + k`` (so results do not depend
            on anything but the chunking).
        **plan_options: passed to :func:`tptorch.planning.plan_task` (``method``, ``search``,
            ``project``, …).
    """
    from ..gaussian import PRODUCT_STATS
    from . import plan_task
    from .sequence import shared_skill_evaluations

    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk: expected a positive int (scenes per batched call), got {chunk!r}")
    N = _batch_size(robot, objects)
    if share is None:
        share = N >= SHARE_MIN_SCENES
    if share and plan_options.get("method", "search") == "search":  # with or without the insertion search
        # the coarse search runs in full (its optima are every scene's starts); the per-scene
        # refinement stops at the bound
        candidates = _shared_candidates(task, skills, robot, objects, seed, plan_options)
        if candidates is not None:
            plan_options = dict({"bound_tolerance": BOUND_TOLERANCE}, **plan_options, candidates=candidates, **REFINE)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=N, unit="scene", file=sys.stderr, desc=f"plan {task.name}")
    try:
        for k, i0 in enumerate(range(0, N, chunk)):
            n = min(chunk, N - i0)
            part_objects = {name: pose[i0 : i0 + n] for name, pose in objects.items()}
            before = PRODUCT_STATS.not_converged
            t0 = time.perf_counter()
            with shared_skill_evaluations():  # candidates share prefixes: each skill once per state
                decision = plan_task(task, skills, robot[i0 : i0 + n], part_objects,
                                     generator=torch.Generator().manual_seed(seed + k), **plan_options)
            per_scene = (time.perf_counter() - t0) / n
            not_converged = PRODUCT_STATS.not_converged - before
            labels = None
            if label is not None:
                labels = [[round(x, 5) for x in row] for row in part_objects[label].tolist()]
            for b, js in enumerate(decision_json(decision, first_scene=i0)):
                if labels is not None:
                    js["object_pose"] = labels[b]
                js["time_s"] = per_scene
                js["chunk"] = k
                js["products_not_converged"] = not_converged
                yield js
            if bar is not None:
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()


def _rounded(rows: list, digits: int) -> list:
    return [[round(x, digits) for x in row] for row in rows]


def decision_json(decision, first_scene: Optional[int] = None) -> list:
    """``[decision.to_json(b) for b in range(B)]`` (with ``{"scene": first_scene + b}`` first when
    ``first_scene`` is given), built from one ``tolist()`` per tensor instead of B × (entries)
    tensor indexing: the same dicts, key order and floats (tests compare both)."""
    B = decision.chosen_index.shape[0]
    cal = decision.calibration
    cands = []
    seen: dict = {}  # id → rows: a state passes unchanged objects on as the same tensors

    def rounded(t: Tensor) -> list:
        key = id(t)
        if key not in seen:
            seen[key] = (t, _rounded(t.tolist(), 4))  # keep t alive so that its id stays its own
        return seen[key][1]

    for c in decision.candidates:
        conf = c.confidence.tolist()
        prob = None if cal is None else [round(float(p), 4) for p in cal.predict(c.confidence.numpy())]
        skills = [(name, t.total.tolist(), t.trajectory_term.tolist(),
                   [(k, v.tolist()) for k, v in t.precondition_terms.items()])
                  for name, t in zip(c.sequence, c.evaluation.terms)]
        states = [(rounded(r), [(k, rounded(v)) for k, v in objs.items()]) for r, objs in c.evaluation.states]
        free = None
        if c.slots:
            from .free_parameters import pose_from_vector

            vec = c.free_vectors.tolist()
            pose = pose_from_vector(c.free_vectors).tolist()
            free = (vec, pose)
        cands.append((c, conf, prob, skills, states, free))
    chosen = decision.chosen_index.tolist()
    best = decision.best_alternative_index.tolist()
    ri = decision.relative_improvement.tolist()
    base_conf = cands[0][1]
    rule = decision.rule
    out = []
    for b in range(B):
        candidates = []
        for c, conf, prob, skills, states, free in cands:
            fp = {}
            if free is not None:
                vec, pose = free
                for s, slot in enumerate(c.slots):
                    v = vec[b][s]
                    fp[slot.key] = {"position": [round(x, 4) for x in v[:3]], "yaw": round(v[3], 4),
                                    "pose": [round(x, 5) for x in pose[b][s]]}
            candidates.append({
                "sequence": list(c.sequence),
                "kind": c.kind,
                "insert_at": c.insert_at,
                "confidence": conf[b],
                "free_parameters": fp,
                "per_skill": [{"skill": name, "confidence": total[b], "trajectory_term": traj[b],
                               "precondition_terms": {k: v[b] for k, v in pre}}
                              for name, total, traj, pre in skills],
                "predicted_states": [{"robot": list(r[b]), "objects": {k: list(v[b]) for k, v in objs}}
                                     for r, objs in states],  # copies: rows may be shared
                "optimization_s": c.time_s,
                "success_probability": None if prob is None else prob[b],
            })
        alt = cands[best[b]] if len(cands) > 1 else None
        js = {} if first_scene is None else {"scene": first_scene + b}
        js.update({
            "task": decision.task.name,
            "chosen": list(cands[chosen[b]][0].sequence),
            "candidates": candidates,
            "decision": {
                "requested_confidence": base_conf[b],
                "best_alternative": list(alt[0].sequence) if alt else None,
                "best_alternative_confidence": alt[1][b] if alt else None,
                "relative_improvement": ri[b] if alt else None,
                "rule": rule.description,
                "rule_mode": rule.mode,
                "c_min": rule.c_min,
                "alpha": rule.alpha,
            },
            "time_s": decision.time_s,
        })
        out.append(js)
    return out


def _distinct(vectors: Tensor, position_tol: float = 0.01, yaw_tol: float = 0.1) -> Tensor:
    """Greedy de-duplication of free-parameter vectors ``(n, S, 4)``: drop those within
    ``position_tol`` m and ``yaw_tol`` rad (every slot, headings compared modulo a turn) of one
    kept before."""
    from .optimize import wrap_angle

    kept: list = []
    for v in vectors:
        if not kept:
            kept.append(v)
            continue
        k = torch.stack(kept)
        close = (((v[:, :3] - k[:, :, :3]).norm(dim=-1) < position_tol)
                 & (wrap_angle(v[:, 3] - k[:, :, 3]).abs() < yaw_tol)).all(-1)
        if not bool(close.any()):
            kept.append(v)
    return torch.stack(kept)


def _batch_size(robot, objects) -> int:
    """N of a batch of scenes ``robot (N, 8)``, ``objects {name: (N, 7)}``; ValueError otherwise."""
    if not isinstance(robot, Tensor) or robot.dim() != 2 or robot.shape[-1] != 8 or robot.shape[0] < 1:
        shape = tuple(robot.shape) if isinstance(robot, Tensor) else type(robot).__name__
        raise ValueError(f"robot: expected a tensor of shape (N, 8) with N >= 1, got {shape}")
    N = robot.shape[0]
    for name, pose in objects.items():
        if not isinstance(pose, Tensor) or tuple(pose.shape) != (N, 7):
            shape = tuple(pose.shape) if isinstance(pose, Tensor) else type(pose).__name__
            raise ValueError(f"objects[{name!r}]: expected a tensor of shape ({N}, 7) (one pose per scene), got {shape}")
    return N


def _shared_candidates(task, skills, robot, objects, seed, plan_options) -> Optional[Tensor]:
    """Distinct optima ``(C, S, 4)`` of every candidate sequence's free parameters on a spread
    subset of the scenes (full search), or None when the sequences' slot counts differ."""
    from . import plan_task
    from .sequence import shared_skill_evaluations

    N = robot.shape[0]
    n = min(N, SHARE_COARSE_SCENES)
    index = torch.linspace(0, N - 1, n).round().long().unique()
    with shared_skill_evaluations():
        decision = plan_task(task, skills, robot[index], {k: v[index] for k, v in objects.items()},
                             generator=torch.Generator().manual_seed(seed), **plan_options)
    found = [c.free_vectors for c in decision.candidates if c.free_vectors is not None]
    if not found or len({v.shape[1] for v in found}) != 1:
        return None
    return _distinct(torch.cat(found), *SHARE_TOLERANCE)[:SHARE_MAX_CANDIDATES]


def fixed_confidences(task, skills: Mapping, robot: Tensor, objects: Mapping[str, Tensor], *,
                      chunk: int = 4096) -> tuple[list, Tensor]:
    """Confidence of the task's requested sequence and of each fixed alternative, free
    parameters at the paper's rough estimate (no optimisation, no insertion search), for every
    scene, in batched chunks.

    Returns:
        (sequences, confidence ``(N, 1 + number of alternatives)``) — column 0 is the requested
        sequence.
    """
    from .decision import _slots, rough_estimate
    from .free_parameters import pose_from_vector
    from .sequence import evaluate_sequence

    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk: expected a positive int (scenes per batched call), got {chunk!r}")
    sequences = [tuple(task.sequence)] + [tuple(a) for a in task.alternatives]
    N = _batch_size(robot, objects)
    all_robot, all_objects = robot, objects
    out = torch.empty(N, len(sequences), dtype=torch.float64)
    with torch.no_grad():
        for i0 in range(0, N, chunk):
            robot = all_robot[i0 : i0 + chunk]
            objects = {name: pose[i0 : i0 + chunk] for name, pose in all_objects.items()}
            for k, seq in enumerate(sequences):
                sks = [skills[n] for n in seq]
                slots = _slots(sks)
                free = None
                if slots:
                    init, _ = rough_estimate(sks, slots, robot, objects)
                    poses = pose_from_vector(init)
                    free = [{} for _ in sks]
                    for s, slot in enumerate(slots):
                        free[slot.step][slot.name] = poses[:, s]
                # no prediction after the last skill: no confidence depends on it
                c = evaluate_sequence(sks, robot, objects, free, validate=False, predict_last=False).confidence
                out[i0 : i0 + chunk, k] = c
    return sequences, out
