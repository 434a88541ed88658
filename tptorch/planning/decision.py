"""Whether, where and how to use a transition skill (paper §6.2; docs/design.md).

The rule: prefer an alternative a' over the requested a when its relative improvement

    RI = (c_a' − max(c_min, c_a)) / α  >  1          (c_min = −10, α = 10 by default).

The paper prints ``min{c_min, c_a}``; a lower bound clamps from below, so it must be ``max``: with
``min``, Table 1's first row (c_a = 38, c_a' = 37) would give RI = 4.7 and pick a'. With ``max``
an alternative must beat the requested sequence by α, and a hopeless requested sequence
(c_a ≪ c_min) is only compared against c_min, so RI stays on a readable scale.

The paper's rule can lose to the fixed alternative where a is hopeless: with c_a ≪ c_min and
c_a' just above c_min (c_a = −3000, c_a' = −5: RI = 0.5) it keeps a, which then fails while a'
succeeds. :class:`DecisionRule`'s default ``mode="floor"`` therefore also takes a' when the
requested sequence is below the floor and the alternative beats it by the same margin α:

    choose a'  ⇔  RI > 1   or   (c_a < c_min  and  (c_a' − c_a) / α > 1).

Above the floor both modes agree; ``mode="paper"`` is the rule as printed (with ``max``).

Beyond the paper's fixed pair (a, a'), :func:`plan_task` also searches *where* to insert each
transition macro of the task into the requested sequence, optimises every candidate's free
parameters, and keeps the best.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Mapping, Optional

import torch
from torch import Tensor

from .free_parameters import FreeSlot, pose_from_vector, vector_from_pose
from .optimize import DEFAULT_SCALE, optimize_free_parameters
from .sequence import SequenceEvaluation, evaluate_sequence
from .task import Task


#: Tolerance (confidence units) of the largest-margin choice of free parameters
#: (:func:`tptorch.planning.optimize.robust_refinement`) when it is turned on.
MARGIN_TOLERANCE = 1.0
#: :func:`plan_task`'s default: off (None). Measured on a 15-pose random sweep (seed 1), task 2's
#: a' succeeded at 13 of 15 poses at the plain optimum and at 9 with the largest-margin
#: destinations: the learned models rate destinations 2-7 mm further onto the platform as safer,
#: where the side grasp then holds the box so that insert misses b1. On the plateau the plain
#: search keeps the rough estimate (the centre of grasp_side's demonstrations), since it only
#: replaces its best on a strict improvement.
ROBUST_TOLERANCE = None

#: Modes of :class:`DecisionRule`.
RULE_MODES = ("floor", "paper")


@dataclass(frozen=True)
class DecisionRule:
    """When to use an alternative a' instead of the requested a (see the module docstring).

    ``mode="paper"``: RI > 1. ``mode="floor"`` (default): RI > 1, or a below ``c_min`` and a'
    above it by more than ``alpha`` — a hopeless request never beats a far better alternative.
    """

    c_min: float = -10.0
    alpha: float = 10.0
    mode: str = "floor"

    def __post_init__(self):
        if self.mode not in RULE_MODES:
            raise ValueError(f"mode: expected one of {RULE_MODES}, got {self.mode!r}")
        if not self.alpha > 0:
            raise ValueError(f"alpha: must be positive, got {self.alpha}")

    def relative_improvement(self, c_alternative: Tensor, c_requested: Tensor) -> Tensor:
        return relative_improvement(c_alternative, c_requested, self.c_min, self.alpha)

    def prefer_alternative(self, c_alternative: Tensor, c_requested: Tensor) -> Tensor:
        """bool, elementwise: whether the rule takes the alternative."""
        if not (isinstance(c_alternative, Tensor) and c_alternative.is_floating_point()):
            c_alternative = torch.as_tensor(c_alternative, dtype=torch.float64)  # not the default dtype
        c_requested = torch.as_tensor(c_requested, dtype=c_alternative.dtype)
        take = self.relative_improvement(c_alternative, c_requested) > 1
        if self.mode == "floor":
            take = take | ((c_requested < self.c_min) & ((c_alternative - c_requested) / self.alpha > 1))
        return take

    @property
    def description(self) -> str:
        paper = "(c_alt - max(c_min, c_requested)) / alpha > 1"
        if self.mode == "paper":
            return paper
        return paper + " or (c_requested < c_min and (c_alt - c_requested) / alpha > 1)"


def relative_improvement(c_alternative, c_requested, c_min: float = -10.0, alpha: float = 10.0):
    """``(c_a' − max(c_min, c_a)) / α`` (elementwise on tensors or floats)."""
    if isinstance(c_requested, Tensor):
        return (c_alternative - torch.clamp(c_requested, min=c_min)) / alpha
    return (c_alternative - max(c_min, c_requested)) / alpha


@dataclass
class PlanCandidate:
    """One candidate sequence evaluated on B scenes (at its optimised free parameters)."""

    sequence: tuple[str, ...]
    kind: str  # "requested", "alternative" or "inserted"
    insert_at: Optional[int]
    slots: list
    confidence: Tensor  # (B,)
    evaluation: SequenceEvaluation
    free_vectors: Optional[Tensor] = None  # (B, S, 4)
    initial_vectors: Optional[Tensor] = None
    time_s: float = 0.0

    def free_parameters_json(self, b: int) -> dict:
        out = {}
        for s, slot in enumerate(self.slots):
            v = self.free_vectors[b, s]
            out[slot.key] = {"position": [round(float(x), 4) for x in v[:3]], "yaw": round(float(v[3]), 4),
                             "pose": [round(float(x), 5) for x in pose_from_vector(v)]}
        return out

    def to_json(self, b: int) -> dict:
        per_skill = []
        for h, (name, t) in enumerate(zip(self.sequence, self.evaluation.terms)):
            per_skill.append({
                "skill": name,
                "confidence": float(t.total[b]),
                "trajectory_term": float(t.trajectory_term[b]),
                "precondition_terms": {k: float(v[b]) for k, v in t.precondition_terms.items()},
            })
        states = []
        for r, objs in self.evaluation.states:
            states.append({"robot": [round(float(x), 4) for x in r[b]],
                           "objects": {k: [round(float(x), 4) for x in v[b]] for k, v in objs.items()}})
        return {
            "sequence": list(self.sequence),
            "kind": self.kind,
            "insert_at": self.insert_at,
            "confidence": float(self.confidence[b]),
            "free_parameters": self.free_parameters_json(b) if self.slots else {},
            "per_skill": per_skill,
            "predicted_states": states,
            "optimization_s": self.time_s,
        }


@dataclass
class Decision:
    """The planner's answer for B scenes: candidates, the chosen one per scene, and why."""

    task: Task
    candidates: list
    chosen_index: Tensor  # (B,) index into candidates
    best_alternative_index: Tensor  # (B,)
    relative_improvement: Tensor  # (B,)
    rule: DecisionRule
    time_s: float = 0.0
    calibration: Optional[object] = None  # tptorch.calibration.SuccessCalibration

    def chosen(self, b: int) -> PlanCandidate:
        return self.candidates[int(self.chosen_index[b])]

    def to_json(self, b: int = 0) -> dict:
        base = self.candidates[0]
        alt = self.candidates[int(self.best_alternative_index[b])] if len(self.candidates) > 1 else None
        candidates = [c.to_json(b) for c in self.candidates]
        for js in candidates:
            # P(success) from the library's calibration (None without one: the confidence alone
            # is not a probability)
            js["success_probability"] = (None if self.calibration is None
                                         else round(float(self.calibration.predict(js["confidence"])), 4))
        return {
            "task": self.task.name,
            "chosen": list(self.chosen(b).sequence),
            "candidates": candidates,
            "decision": {
                "requested_confidence": float(base.confidence[b]),
                "best_alternative": list(alt.sequence) if alt else None,
                "best_alternative_confidence": float(alt.confidence[b]) if alt else None,
                "relative_improvement": float(self.relative_improvement[b]) if alt else None,
                "rule": self.rule.description,
                "rule_mode": self.rule.mode,
                "c_min": self.rule.c_min,
                "alpha": self.rule.alpha,
            },
            "time_s": self.time_s,
        }


def _slots(skills) -> list[FreeSlot]:
    return [FreeSlot(h, name) for h, sk in enumerate(skills) for name in sk.spec.free_parameters]


def rough_estimate(skills, slots, robot, objects) -> tuple[Tensor, Tensor]:
    """The paper's rough estimate of every free slot (§5.2) and a per-coordinate search scale.

    For a transition at step h that moves object o, p ≈ μ̂_1,o: the mean initial pose of o in the
    demonstrations of the next skill that handles o. The scale is the demonstrated spread of the
    free parameter itself (its standard deviation over the transition's demonstrations, per
    x, y, z, yaw). Skills without these statistics fall back to o's current pose and
    :data:`DEFAULT_SCALE`. Returns ``(init (B, S, 4), scale (S, 4))``.
    """
    B = robot.shape[0]
    init = robot.new_zeros(B, len(slots), 4)
    scale = torch.as_tensor(DEFAULT_SCALE, dtype=robot.dtype).repeat(len(slots), 1)
    for s, slot in enumerate(slots):
        sk = skills[slot.step]
        o = sk.spec.objects[0] if sk.spec.objects else None
        start = objects[o] if o is not None and o in objects else robot[:, :7]
        vec = vector_from_pose(start)
        for nxt in range(slot.step + 1, len(skills)):
            nsk = skills[nxt]
            if o in nsk.spec.objects and hasattr(nsk, "demonstrated_initial_pose"):
                mean, _ = nsk.demonstrated_initial_pose(o)
                vec = vector_from_pose(mean).expand(B, 4)
                break
        init[:, s] = vec
        if hasattr(sk, "demonstrated_initial_pose"):
            _, std = sk.demonstrated_initial_pose(slot.name)
            scale[s] = torch.maximum(std, torch.tensor([1e-3, 1e-3, 1e-3, 1e-2], dtype=std.dtype))
    return init, scale


def _candidate_sequences(task: Task, search: bool):
    seen = {task.sequence}
    out = [(task.sequence, "requested", None)]
    for alt in task.alternatives:
        if alt not in seen:
            seen.add(alt)
            out.append((alt, "alternative", None))
    if search:
        for macro in task.transitions:
            for i in range(len(task.sequence) + 1):
                seq = task.sequence[:i] + macro + task.sequence[i:]
                if seq not in seen:
                    seen.add(seq)
                    out.append((seq, "inserted", i))
    return out


def plan_task(
    task: Task,
    skills: Mapping[str, object],
    robot: Tensor,
    objects: Mapping[str, Tensor],
    *,
    method: str = "search",
    search: bool = True,
    rule: Optional[DecisionRule] = None,
    robust_tolerance: Optional[float] = ROBUST_TOLERANCE,
    calibration=None,
    **optimizer_options,
) -> Decision:
    """Evaluate the requested sequence, its alternatives and (``search``) every insertion of each
    transition macro, optimise free parameters (``method``), and decide per scene.

    ``robust_tolerance``: among free parameters within this much confidence of the optimum, take
    the ones with the largest margin (:func:`~tptorch.planning.optimize.robust_refinement`);
    None keeps the plain optimum. ``rule`` defaults to the task's c_min and α in ``"floor"`` mode.
    ``calibration`` (a :class:`tptorch.calibration.SuccessCalibration`, optional) makes the JSON
    report each candidate's ``success_probability``.

    ``robot (B, 8)``, ``objects {name: (B, 7)}``; ``skills`` maps names to trained skills.
    """
    t0 = time.perf_counter()
    task.check_skills(list(skills))
    rule = rule or DecisionRule(task.c_min, task.alpha)
    needed = set()
    for name in task.skill_names():
        needed.update(skills[name].spec.objects)
    missing = sorted(needed - set(objects))
    if missing:
        raise ValueError(f"objects: the scene lacks {missing}, needed by the skills of task {task.name!r}; "
                         f"it has {sorted(objects)}")
    candidates = []
    for seq, kind, at in _candidate_sequences(task, search):
        sks = [skills[n] for n in seq]
        slots = _slots(sks)
        t1 = time.perf_counter()
        if slots:
            init, scale = rough_estimate(sks, slots, robot, objects)
            res = optimize_free_parameters(sks, robot, objects, slots, init, method=method, scale=scale,
                                           robust_tolerance=robust_tolerance, **optimizer_options)
            free = res.free_dicts(len(sks))
            vectors = res.vectors
        else:
            free, vectors, init = None, None, None
        with torch.no_grad():
            ev = evaluate_sequence(sks, robot, objects, free, validate=False)
        candidates.append(PlanCandidate(seq, kind, at, slots, ev.confidence, ev, vectors, init,
                                        time.perf_counter() - t1))
    B = robot.shape[0]
    base = candidates[0].confidence
    if len(candidates) > 1:
        alt_conf = torch.stack([c.confidence for c in candidates[1:]], -1)  # (B, C-1)
        best = alt_conf.argmax(-1)
        best_c = alt_conf.gather(-1, best[:, None]).squeeze(-1)
        ri = rule.relative_improvement(best_c, base)
        chosen = torch.where(rule.prefer_alternative(best_c, base), best + 1, torch.zeros_like(best))
        best_index = best + 1
    else:
        ri = torch.zeros(B, dtype=base.dtype)
        chosen = torch.zeros(B, dtype=torch.long)
        best_index = torch.zeros(B, dtype=torch.long)
    return Decision(task, candidates, chosen, best_index, ri, rule, time.perf_counter() - t0, calibration)
