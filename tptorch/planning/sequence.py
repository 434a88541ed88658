"""Confidence of a skill sequence (paper eq. 7–8).

For a sequence a = a_1 … a_H, the state before each skill is predicted from the previous one
(ŝ_1 = s_0, ŝ_{h+1} = Ω_{a_h}(ŝ_h, p_F)) and the sequence confidence is the soft minimum

    c_a = -log Σ_h exp(-c_{a_h}(ŝ_h, p_F)),

which is never raised by appending a skill and equals c_{a_1} for a single skill.
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Iterator, Mapping, Optional, Sequence

import torch
from torch import Tensor


#: The active memo of :func:`shared_skill_evaluations` (None: off).
_MEMO: ContextVar[Optional[dict]] = ContextVar("tptorch_skill_evaluations", default=None)


@contextmanager
def shared_skill_evaluations() -> Iterator[None]:
    """Within the block, :func:`evaluate_sequence` (with ``predict_last=True``; inputs that need
    no gradient) evaluates a skill once per distinct input: a skill met again with state tensors
    of the same shapes and values (a 128-bit digest of their bytes) returns the stored terms and
    prediction. Candidate sequences that share a prefix (the requested sequence and its
    insertions, the optimiser's fixed prefix, the optimiser's start and the final evaluation at
    it) then compute it once. The memo is dropped when the block ends."""
    token = _MEMO.set({})
    try:
        yield
    finally:
        _MEMO.reset(token)


def _tensor_key(t: Tensor) -> tuple:
    data = t.detach().contiguous().cpu().numpy().tobytes()
    return (tuple(t.shape), t.dtype, hashlib.blake2b(data, digest_size=16).digest())


def soft_minimum(confidences: Tensor, dim: int = -1) -> Tensor:
    """``-logsumexp(-c)`` along ``dim`` (≤ min, and ≤ any sub-sequence's value)."""
    return -torch.logsumexp(-confidences, dim=dim)


@dataclass
class SequenceEvaluation:
    """Result of :func:`evaluate_sequence` for B scenes.

    ``confidence (B,)``; ``per_skill (B, H)``; ``terms`` the per-skill ConfidenceTerms;
    ``states`` the predicted states before each skill and after the last: H + 1 pairs
    ``(robot (B, 8), objects {name: (B, 7)})``.
    """

    confidence: Tensor
    per_skill: Tensor
    terms: list = field(default_factory=list)
    states: list = field(default_factory=list)


def evaluate_sequence(
    skills: Sequence,
    robot: Tensor,
    objects: Mapping[str, Tensor],
    free: Optional[Sequence[Mapping[str, Tensor]]] = None,
    *,
    product_iterations: Optional[int] = None,
    validate: bool = True,
    predict_last: bool = True,
) -> SequenceEvaluation:
    """Eq. (7)–(8) for B scenes at once.

    Parameters
    ----------
    skills : the skills a_1 … a_H (objects with ``confidence(...)`` and ``predict(...)`` as
        :class:`tptorch.skill.Skill`).
    robot : Tensor, shape (B, 8) — the robot state at the start.
    objects : name → Tensor (B, 7) — every object's pose at the start.
    free : per skill, its free parameters name → Tensor (B, 7) (``{}`` for skills without).
    product_iterations : None iterates Gaussian products to convergence; an int fixes the count
        (differentiable with a fixed graph, as the gradient optimiser uses).
    predict_last : False skips the last skill's prediction (eq. 6), which no confidence needs:
        ``states`` then ends with the state before the last skill (H pairs). Searches that only
        rank confidences use it.
    """
    if len(skills) == 0:
        raise ValueError("skills: a sequence needs at least one skill")
    free = [{} for _ in skills] if free is None else list(free)
    if len(free) != len(skills):
        raise ValueError(f"free: expected one dict per skill ({len(skills)}), got {len(free)}")
    states = [(robot, dict(objects))]
    terms, per_skill = [], []
    memo = _MEMO.get() if predict_last else None
    for h, skill in enumerate(skills):
        r, objs = states[-1]
        key = None
        inputs = (r, *objs.values(), *free[h].values())
        if (memo is not None and all(isinstance(v, Tensor) for v in inputs)
                and not (torch.is_grad_enabled() and any(v.requires_grad for v in inputs))):
            key = (id(skill), product_iterations, _tensor_key(r),
                   tuple(sorted((k, _tensor_key(v)) for k, v in objs.items())),
                   tuple(sorted((k, _tensor_key(v)) for k, v in free[h].items())))
            if key in memo:
                _, t, r_next, o_next = memo[key]
                terms.append(t)
                per_skill.append(t.total)
                states.append((r_next, dict(o_next)))
                continue
        evaluate = getattr(skill, "evaluate", None)
        if not predict_last and h == len(skills) - 1:
            if evaluate is not None:
                t, _ = evaluate(r, objs, free[h], product_iterations=product_iterations, validate=validate,
                                predict=False)
            else:
                t = skill.confidence(r, objs, free[h], product_iterations=product_iterations, return_terms=True,
                                     validate=validate)
            terms.append(t)
            per_skill.append(t.total)
            break
        if evaluate is not None:
            t, (r_next, o_next) = evaluate(r, objs, free[h], product_iterations=product_iterations, validate=validate)
        else:
            t = skill.confidence(r, objs, free[h], product_iterations=product_iterations, return_terms=True, validate=validate)
            r_next, o_next = skill.predict(r, objs, free[h], product_iterations=product_iterations, validate=validate)
        terms.append(t)
        per_skill.append(t.total)
        states.append((r_next, dict(o_next)))
        if key is not None:
            memo[key] = (skill, t, r_next, dict(o_next))
    per_skill = torch.stack(per_skill, -1)
    return SequenceEvaluation(soft_minimum(per_skill), per_skill, terms, states)
