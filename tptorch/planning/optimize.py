"""Optimisation of free task parameters (paper eq. 9): p_F* = argmax c_a(s_0, p_F).

Two methods behind :func:`optimize_free_parameters`:

- ``"nelder-mead"`` — the paper's baseline: scipy's Nelder–Mead with the adaptive,
  dimension-dependent coefficients of Gao & Han (2012) (reflection 1, expansion 1 + 2/n,
  contraction 0.75 − 1/(2n), shrink 1 − 1/n for n searched coordinates), one scene at a time, free
  parameters optimised one after another, and within a free parameter first along the coordinate
  with the largest *scaled* demonstrated variance (variance relative to the square of the
  coordinate's search range, so that metres and radians compare), then the two largest, and so
  on (each stage warm-started from the last), over the searched coordinates only (a coordinate
  fixed by the bounds or overwritten by ``project``, like a resting z, is not a stage), every
  evaluation iterating the Gaussian products to convergence.
- ``"gradient"`` — ours: all scenes × several starts in one batch, Adam on the free parameters
  with gradients through a fixed number of Newton iterations of every Gaussian product (the
  paper calls these gradients intractable; autograd makes them routine), best-so-far kept per
  start, and the winner of each scene re-evaluated with converged products.

Free parameters are vectors ``(x, y, z, yaw)`` (see :mod:`.free_parameters`), scaled by the
demonstrated standard deviation of each coordinate (``scale``) and kept inside ``bounds``: x, y, z
clamped, yaw wrapped (a heading is periodic; clamping it would put a wall at ±π that the
optimisers cannot cross, :func:`constrain`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .free_parameters import FreeSlot, pose_from_vector
from .sequence import evaluate_sequence, soft_minimum

#: Default (x, y, z, yaw) scale when no demonstrations say otherwise: 5 cm, 5 cm, 1 cm, 0.3 rad.
DEFAULT_SCALE = (0.05, 0.05, 0.01, 0.3)
#: Default box bounds of (x, y, z, yaw): the reachable table area, yaw in [-π, π].
DEFAULT_BOUNDS = ((0.15, -0.6, 0.0, -math.pi), (0.8, 0.6, 0.2, math.pi))


#: Index of yaw in a free-parameter vector.
YAW = 3


def wrap_angle(a: Tensor, centre=0.0) -> Tensor:
    """``a`` wrapped into ``[centre − π, centre + π)`` (differentiable, gradient 1 a.e.)."""
    return centre + torch.remainder(a - centre + math.pi, 2 * math.pi) - math.pi


def constrain(v: Tensor, low: Tensor, high: Tensor) -> Tensor:
    """Vectors ``(..., 4)`` inside the bounds ``low, high (4,)``: x, y, z clamped; yaw wrapped into
    the turn centred on the middle of its bounds, then clamped (a no-op when the bounds span a full
    turn, as the default [−π, π] does)."""
    centre = 0.5 * (low[YAW] + high[YAW])
    yaw = wrap_angle(v[..., YAW : YAW + 1], centre)
    v = torch.cat([v[..., :YAW], yaw, v[..., YAW + 1 :]], -1)
    return torch.maximum(torch.minimum(v, high), low)


def searched_coordinates(low: Tensor, high: Tensor, n_slots: int, project=None) -> Tensor:
    """Which coordinates of each free slot are searched: bool ``(S, 4)``.

    A coordinate is not searched when its bounds pin it (``low == high``) or when ``project``
    overwrites it (its output does not move when its input does, like the resting z of
    :func:`tptorch.experiments.scenes.resting_projection`), probed at a few points inside the bounds.
    """
    mask = (high > low).expand(n_slots, 4).clone()
    if project is None:
        return mask
    span = torch.where(high > low, high - low, torch.ones_like(high))
    moves = torch.zeros(n_slots, 4, dtype=torch.bool)
    with torch.no_grad():
        for frac in (0.31, 0.5, 0.77):  # a few interior points (a projection may be piecewise)
            base = (low + frac * span).expand(1, n_slots, 4).clone()
            out = project(base)
            for k in range(4):
                step = base.clone()
                step[..., k] = step[..., k] + 1e-3 * span[k]
                moves[:, k] |= (project(step)[0, :, k] - out[0, :, k]).abs() > 1e-9 * span[k]
    return mask & moves


@dataclass
class OptimizationResult:
    """``vectors (B, S, 4)`` and ``poses (B, S, 7)`` of the S free slots, ``confidence (B,)`` at
    them (converged products), the initial confidence ``initial_confidence (B,)``, the number of
    sequence evaluations (scene-evaluations, counting every batch entry), wall time and method."""

    slots: list
    vectors: Tensor
    poses: Tensor
    confidence: Tensor
    initial_confidence: Tensor
    evaluations: int
    time_s: float
    method: str

    def free_dicts(self, n_skills: int, index: Optional[int] = None) -> list[dict]:
        """Per skill, its free parameters {name: (B, 7)} (or (7,) for one scene ``index``)."""
        out = [{} for _ in range(n_skills)]
        for s, slot in enumerate(self.slots):
            p = self.poses[:, s] if index is None else self.poses[index, s]
            out[slot.step][slot.name] = p
        return out


def sequence_objective(skills, robot, objects, slots, vectors, *, product_iterations=None, validate=False):
    """c_a for B scenes at free-parameter vectors ``(B, S, 4)`` → ``(B,)``."""
    free = [{} for _ in skills]
    poses = pose_from_vector(vectors)
    for s, slot in enumerate(slots):
        free[slot.step][slot.name] = poses[:, s]
    return evaluate_sequence(skills, robot, objects, free, product_iterations=product_iterations,
                             validate=validate).confidence


class _Objective:
    """c_a as a function of the free-parameter vectors, with the prefix of the sequence before the
    first free parameter (which does not depend on them) evaluated once."""

    def __init__(self, skills, robot, objects, slots, prefix_iterations=None, project=None):
        self.project = project
        self.first = min(s.step for s in slots)
        self.skills = list(skills)
        self.slots = slots
        with torch.no_grad():
            if self.first > 0:
                ev = evaluate_sequence(self.skills[: self.first], robot, objects,
                                       product_iterations=prefix_iterations, validate=False)
                self.prefix = ev.per_skill  # (B, first)
                self.robot, self.objects = ev.states[-1]
            else:
                self.prefix = robot.new_zeros(robot.shape[0], 0)
                self.robot, self.objects = robot, dict(objects)

    def ceiling(self) -> Tensor:
        """``(B,)``: the soft minimum of the skills before the first free one, an upper bound of c_a
        whatever the free parameters (a soft minimum never rises when terms are added); +inf
        without such skills."""
        if self.prefix.shape[-1] == 0:
            return self.prefix.new_full(self.prefix.shape[:1], math.inf)
        return soft_minimum(self.prefix)

    def select(self, index: Tensor) -> "_Objective":
        out = object.__new__(_Objective)
        out.first, out.skills, out.slots, out.project = self.first, self.skills, self.slots, self.project
        out.prefix = self.prefix[index]
        out.robot = self.robot[index]
        out.objects = {k: v[index] for k, v in self.objects.items()}
        return out

    def terms(self, vectors: Tensor, product_iterations=None, predict_last: bool = False) -> tuple[Tensor, Tensor]:
        """``(c_a (B,), per-skill confidences from the first free step on (B, H − first))``;
        ``predict_last`` also predicts after the last skill (for a memo of
        :func:`~tptorch.planning.sequence.shared_skill_evaluations` that a full evaluation at the
        same free parameters then finds)."""
        if self.project is not None:
            vectors = self.project(vectors)
        free = [{} for _ in self.skills]
        poses = pose_from_vector(vectors)
        for s, slot in enumerate(self.slots):
            free[slot.step][slot.name] = poses[:, s]
        ev = evaluate_sequence(self.skills[self.first :], self.robot, self.objects, free[self.first :],
                               product_iterations=product_iterations, validate=False, predict_last=predict_last)
        return soft_minimum(torch.cat([self.prefix, ev.per_skill], -1)), ev.per_skill

    def __call__(self, vectors: Tensor, product_iterations=None) -> Tensor:
        return self.terms(vectors, product_iterations)[0]


def _check(skills, robot, objects, slots, init):
    if not slots:
        raise ValueError("slots: the sequence has no free parameters to optimise")
    for s in slots:
        if not (0 <= s.step < len(skills)):
            raise ValueError(f"slots: {s} refers to step {s.step}, the sequence has {len(skills)} skills")
        if s.name not in skills[s.step].spec.free_parameters:
            raise ValueError(f"slots: skill {skills[s.step].name!r} at step {s.step} has no free parameter {s.name!r}")
    from .batch import _batch_size

    B = _batch_size(robot, objects)  # robot (B, 8), objects {name: (B, 7)}
    if not isinstance(init, Tensor) or init.shape != (B, len(slots), 4):
        got = tuple(init.shape) if isinstance(init, Tensor) else type(init).__name__
        raise ValueError(f"init: expected shape ({B}, {len(slots)}, 4) = (scenes, free slots, x-y-z-yaw), got {got}")
    if not bool(torch.isfinite(init).all()):
        raise ValueError("init: contains NaN or inf")


def optimize_free_parameters(
    skills: Sequence,
    robot: Tensor,
    objects: Mapping[str, Tensor],
    slots: Sequence[FreeSlot],
    init: Tensor,
    *,
    method: str = "search",
    scale: Optional[Tensor] = None,
    bounds=DEFAULT_BOUNDS,
    n_starts: int = 8,
    steps: int = 40,
    learning_rate: float = 0.15,
    product_iterations: Optional[int] = 3,
    chunk_size: int = 4096,
    generator: Optional[torch.Generator] = None,
    nm_max_evaluations: int = 400,
    nm_tolerance: float = 1e-3,
    population: int = 32,
    generations: int = 6,
    elites: int = 6,
    candidates: Optional[Tensor] = None,
    spread: float = 2.0,
    project=None,
    robust_tolerance: Optional[float] = None,
    bound_tolerance: Optional[float] = None,
) -> OptimizationResult:
    """Maximise the sequence confidence over the free parameters, for B scenes.

    Parameters
    ----------
    skills : the sequence a_1 … a_H.
    robot : (B, 8); objects : name → (B, 7) — the initial scenes.
    slots : the free parameters to optimise, as (step, name).
    init : (B, S, 4) — starting vectors, e.g. the rough estimate p_d = μ̂_1,o of the skill after
        the transition.
    method : "search" (ours, default: batched cross-entropy direct search), "gradient" (ours:
        batched multi-start Adam through autograd) or "nelder-mead" (the paper's baseline).
    scale : (S, 4) or (4,) — demonstrated standard deviation of each coordinate; steps, starts and
        the baseline's coordinate order use it. Default :data:`DEFAULT_SCALE`.
    bounds : ((4,), (4,)) — lower and upper limits of (x, y, z, yaw).
    candidates : (C, S, 4), optional — shared candidate vectors (e.g. optima of neighbouring scenes);
        with ``method="search"`` the best of them and ``init`` starts each scene's search.
    spread : initial search spread of ``"search"``, in units of ``scale``.
    nm_max_evaluations : the baseline's budget of objective evaluations per scene and free
        parameter, split evenly over its stages; ``nm_tolerance`` its xatol and fatol.
    project : optional map of vectors ``(..., S, 4) → (..., S, 4)`` applied to every candidate,
        e.g. setting z to the height of the surface at (x, y) so that a destination is always a
        place where the object can rest (see :func:`tptorch.experiments.scenes.resting_projection`).
    robust_tolerance : optional; when given, a second search (:func:`robust_refinement`) moves
        each optimum to the destination with the largest *margin* — the lowest per-skill
        confidence from the first free skill on — among those whose c_a is within this tolerance
        of the optimum's. Once the later skills are confident c_a is flat in the free parameters
        (it equals the fixed first skill's confidence), so the optimum alone does not say which
        destination to use; the margin picks the one furthest from every later skill's edge.
    bound_tolerance : optional, ``method="search"`` only; c_a never exceeds the soft minimum of
        the skills before the first free one (their confidences do not depend on the free
        parameters, and adding terms never raises a soft minimum). A scene whose start (``init``,
        then the best shared candidate) or best-so-far comes within this tolerance of that bound
        stops searching and keeps it: no free parameters can gain more than the tolerance there.
        None (default): every scene runs the whole search.
    """
    slots = list(slots)
    _check(skills, robot, objects, slots, init)
    robot = robot.detach()
    objects = {k: v.detach() for k, v in objects.items()}
    dtype = robot.dtype
    S = len(slots)
    scale_t = torch.as_tensor(DEFAULT_SCALE if scale is None else scale, dtype=dtype)
    scale_t = scale_t.expand(S, 4).clone()
    if not bool((scale_t > 0).all()):
        raise ValueError(f"scale: every coordinate's scale must be positive, got {scale_t.tolist()}")
    low = torch.as_tensor(bounds[0], dtype=dtype)
    high = torch.as_tensor(bounds[1], dtype=dtype)
    init = constrain(init.to(dtype), low, high)
    if method not in ("search", "gradient", "nelder-mead", "nelder_mead", "baseline"):
        raise ValueError(f"method: expected 'search', 'gradient' or 'nelder-mead', got {method!r}")
    t0 = time.perf_counter()
    objective = _Objective(skills, robot, objects, slots, project=project)
    with torch.no_grad():
        # with bound_tolerance most scenes keep their start: evaluate it in full, so that the
        # caller's final evaluation there finds it in a shared_skill_evaluations memo
        c0 = objective.terms(init, predict_last=bound_tolerance is not None and method == "search")[0]
    if method == "search":
        # Products that find no fixed point are reported (and counted in
        # tptorch.gaussian.PRODUCT_STATS) during the search too, never hidden.
        ceiling = settled = None
        if bound_tolerance is not None:
            if not bound_tolerance >= 0:
                raise ValueError(f"bound_tolerance: expected a confidence difference >= 0 (or None), got {bound_tolerance}")
            ceiling = objective.ceiling() - float(bound_tolerance)
            settled = c0 >= ceiling
            known_c = c0.clone()  # the confidence of every settled scene's start
        if candidates is not None:
            if settled is None:
                init = _best_candidate(objective, init, candidates, low, high, chunk_size)
            else:
                todo = (~settled).nonzero().flatten()
                if todo.numel():
                    best, best_c = _best_candidate(objective.select(todo), init[todo], candidates, low, high,
                                                   chunk_size, return_confidence=True)
                    init = init.clone()
                    init[todo] = best
                    settled = settled.clone()
                    settled[todo] = best_c >= ceiling[todo]
                    known_c[todo] = best_c
        best_v, evals = _batched_search(objective, init, scale_t, low, high, population, generations, elites,
                                        None, chunk_size, generator, spread, ceiling=ceiling, settled=settled)
    elif method == "gradient":
        settled = None
        best_v, evals = _gradient(objective, init, scale_t, low, high, n_starts, steps,
                                  learning_rate, product_iterations, chunk_size, generator)
    else:
        settled = None
        searched = searched_coordinates(low, high, S, project)
        best_v, evals = _nelder_mead(objective, init, scale_t, low, high, nm_max_evaluations, nm_tolerance, searched)
        method = "nelder-mead"
    if project is not None:
        best_v = project(best_v)
        init = project(init)
    with torch.no_grad():
        if settled is None or not bool(settled.any()):
            c = objective(best_v)
        else:
            # settled scenes kept their start, whose confidence is known (objective projects)
            c = known_c.clone()
            rest = (~settled).nonzero().flatten()
            if rest.numel():
                c[rest] = objective.select(rest)(best_v[rest])
        # Never return worse than the start (the gradient phase used approximate products).
        worse = c < c0
        best_v = torch.where(worse[:, None, None], init, best_v)
        c = torch.where(worse, c0, c)
    if robust_tolerance is not None:
        if not robust_tolerance >= 0:
            raise ValueError(f"robust_tolerance: expected a confidence difference >= 0 (or None), got {robust_tolerance}")
        # Products without a fixed point are reported here too (never hidden), as in the search.
        best_v, more = robust_refinement(objective, best_v, c, float(robust_tolerance), scale_t, low, high,
                                         population=population, generations=generations, elites=elites,
                                         chunk_size=chunk_size, generator=generator)
        evals += more
        if project is not None:
            best_v = project(best_v)
        with torch.no_grad():
            c = objective(best_v)
    return OptimizationResult(slots, best_v, pose_from_vector(best_v), c, c0, evals,
                              time.perf_counter() - t0, method)


def robust_refinement(objective, vectors: Tensor, confidence: Tensor, tolerance: float, scale: Tensor, low: Tensor,
                      high: Tensor, *, population: int = 32, generations: int = 6, elites: int = 6,
                      spread: float = 1.0, chunk_size: int = 4096, generator=None) -> tuple[Tensor, int]:
    """Largest-margin free parameters among the near-optimal ones, for B scenes.

    Maximises the margin m(v) = min_h c_{a_h}(v) over the skills from the first free step on,
    subject to c_a(v) ≥ c_a(v*) − ``tolerance`` (``vectors (B, S, 4)`` = v*, ``confidence (B,)`` =
    c_a(v*)), by the same batched cross-entropy search as ``method="search"`` started at v* with
    ``spread`` demonstrated standard deviations. Candidates that break the constraint rank below
    every one that keeps it (among themselves by c_a); v* keeps it, so the result never has a
    smaller margin than v*, nor a c_a below the tolerance. Returns ``(vectors (B, S, 4),
    evaluations)``.
    """
    c_floor = confidence - tolerance

    class _Margin:
        def __init__(self, obj, floor):
            self.obj, self.floor = obj, floor

        def select(self, index):
            return _Margin(self.obj.select(index), self.floor[index])

        def __call__(self, v, product_iterations=None):
            c, per_skill = self.obj.terms(v, product_iterations)
            margin = per_skill.min(-1).values
            ok = torch.isfinite(c) & (c >= self.floor) & torch.isfinite(margin)
            below = -1e12 + torch.clamp(torch.nan_to_num(c, nan=-1e11, neginf=-1e11), min=-1e11, max=0.0)
            return torch.where(ok, margin, below)

    margin_objective = _Margin(objective, c_floor)
    return _batched_search(margin_objective, vectors, scale, low, high, population, generations, elites, None,
                           chunk_size, generator, spread)


def _best_candidate(objective, init, candidates, low, high, chunk_size, return_confidence=False):
    """The best of the start and shared ``candidates (C, S, 4)`` per scene, evaluated in batches
    (and its confidence with ``return_confidence``)."""
    B, S, _ = init.shape
    cand = torch.cat([init.unsqueeze(1), candidates.to(init).expand(B, -1, S, 4)], 1)
    cand = constrain(cand, low, high)
    C = cand.shape[1]
    c = torch.empty(B, C, dtype=init.dtype)
    per_chunk = max(1, chunk_size // C)
    with torch.no_grad():
        for b0 in range(0, B, per_chunk):
            b1 = min(B, b0 + per_chunk)
            sub = objective.select(torch.arange(b0, b1).repeat_interleave(C))
            c[b0:b1] = sub(cand[b0:b1].reshape(-1, S, 4)).view(b1 - b0, C)
    c = torch.where(torch.isfinite(c), c, torch.full_like(c, -math.inf))
    best = c.argmax(1)
    if return_confidence:
        return cand[torch.arange(B), best], c[torch.arange(B), best]
    return cand[torch.arange(B), best]


def _batched_search(objective, init, scale, low, high, population, generations, elites, product_iterations,
                    chunk_size, generator, spread=2.0, ceiling=None, settled=None):
    """Cross-entropy method, all scenes and all candidates of a generation in one batched call.

    Each scene keeps a Gaussian search distribution over its free-parameter vectors, started at
    the estimate with twice the demonstrated spread; each generation samples ``population``
    candidates (the current mean among them), evaluates them without gradients and refits the
    distribution to the ``elites`` best. The best vector ever seen is returned. Products are
    iterated to convergence (converged entries drop out, so this costs little more than a fixed
    count, and a fixed small count can be far off when frames disagree).

    With ``ceiling (B,)`` (an upper bound of the objective less a tolerance), a scene stops once
    its best reaches it; ``settled (B,)`` marks scenes that start there (they keep ``init``).
    Generations then sample only the scenes still searching.
    """
    B, S, _ = init.shape
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    mean = init.clone()
    std = (spread * scale).expand(B, S, 4).clone()
    best_v = init.clone()
    best_c = torch.full((B,), -math.inf, dtype=init.dtype)
    # Without a ceiling every scene searches every generation (the same draws as with a ceiling
    # that none reaches).
    searching = torch.ones(B, dtype=torch.bool) if settled is None else ~settled
    per_chunk = max(1, chunk_size // population)
    evals = 0
    with torch.no_grad():
        for _ in range(generations):
            idx = searching.nonzero().flatten()
            n = idx.numel()
            if n == 0:
                break
            m, sd = mean[idx], std[idx]
            z = torch.randn(n, population, S, 4, generator=generator, dtype=init.dtype)
            z[:, 0] = 0.0  # the current mean is always a candidate
            cand = constrain(m.unsqueeze(1) + z * sd.unsqueeze(1), low, high)
            c = torch.empty(n, population, dtype=init.dtype)
            for b0 in range(0, n, per_chunk):
                b1 = min(n, b0 + per_chunk)
                sub = objective.select(idx[b0:b1].repeat_interleave(population))
                c[b0:b1] = sub(cand[b0:b1].reshape(-1, S, 4), product_iterations=product_iterations).view(b1 - b0, population)
            evals += n * population
            c = torch.where(torch.isfinite(c), c, torch.full_like(c, -math.inf))
            top = c.topk(elites, dim=1)
            elite = cand.gather(1, top.indices[..., None, None].expand(n, elites, S, 4))
            improved = top.values[:, 0] > best_c[idx]
            best_c[idx] = torch.where(improved, top.values[:, 0], best_c[idx])
            best_v[idx] = torch.where(improved[:, None, None], elite[:, 0], best_v[idx])
            # Candidates are wrapped into a turn (constrain): bring the elites' headings next to
            # the current mean before averaging, so that +3.1 and -3.1 rad average to ±π, not 0.
            yaw = wrap_angle(elite[..., YAW], m[:, None, :, YAW])
            elite = torch.cat([elite[..., :YAW], yaw[..., None], elite[..., YAW + 1 :]], -1)
            mean[idx] = elite.mean(1)
            # Smoothed update: the spread shrinks at most by half per generation (premature
            # collapse is the usual failure of the cross-entropy method).
            std[idx] = torch.maximum(0.5 * sd + 0.5 * elite.std(1), 0.02 * scale)
            if ceiling is not None:
                searching[idx] = best_c[idx] < ceiling[idx]
    return best_v, evals


def _gradient(objective, init, scale, low, high, n_starts, steps, lr, product_iterations, chunk_size, generator):
    B, S, _ = init.shape
    n_starts = max(1, int(n_starts))
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    # Starts: the given estimate, then draws around it with the demonstrated spread.
    noise = torch.randn(B, n_starts - 1, S, 4, generator=generator, dtype=init.dtype)
    starts = torch.cat([init.unsqueeze(1), init.unsqueeze(1) + noise * scale], 1)  # (B, n, S, 4)
    starts = constrain(starts, low, high)
    per_chunk = max(1, chunk_size // n_starts)
    out = []
    evals = 0
    for b0 in range(0, B, per_chunk):
        b1 = min(B, b0 + per_chunk)
        sub = objective.select(torch.arange(b0, b1).repeat_interleave(n_starts))
        v0 = starts[b0:b1].reshape(-1, S, 4)
        z = torch.zeros_like(v0, requires_grad=True)
        opt = torch.optim.Adam([z], lr=lr)
        best_c = torch.full((v0.shape[0],), -math.inf, dtype=v0.dtype)
        best_v = v0.clone()
        for _ in range(steps):
            v = constrain(v0 + z * scale, low, high)
            c = sub(v, product_iterations=product_iterations)
            evals += v.shape[0]
            with torch.no_grad():
                better = torch.isfinite(c) & (c > best_c)
                best_c = torch.where(better, c, best_c)
                best_v = torch.where(better[:, None, None], v.detach(), best_v)
            opt.zero_grad(set_to_none=True)
            (-c[torch.isfinite(c)].sum()).backward()
            opt.step()
        n = b1 - b0
        best_c = best_c.view(n, n_starts)
        winner = best_c.argmax(1)
        out.append(best_v.view(n, n_starts, S, 4)[torch.arange(n), winner])
    return torch.cat(out, 0), evals


def nelder_mead_stages(scale: Tensor, low: Tensor, high: Tensor, searched: Tensor) -> list[list[list[int]]]:
    """The baseline's stages per free slot: ``[[c1], [c1, c2], …]`` over the searched coordinates of
    ``scale (S, 4)``, ordered by scaled variance ``(scale / (high − low))²`` (largest first; the
    demonstrated spread as a fraction of the search range, comparable across metres and radians)."""
    span = torch.where(high > low, high - low, torch.ones_like(high))
    stages = []
    for s in range(scale.shape[0]):
        score = (scale[s] / span) ** 2
        order = [k for k in torch.argsort(score, descending=True).tolist() if bool(searched[s, k])]
        stages.append([order[:k] for k in range(1, len(order) + 1)])
    return stages


def _nelder_mead(objective, init, scale, low, high, max_evals, tol, searched):
    from scipy.optimize import minimize

    B, S, _ = init.shape
    result = init.clone()
    evals = 0
    stages = nelder_mead_stages(scale, low, high, searched)
    full_turn = float(high[YAW] - low[YAW]) >= 2 * math.pi - 1e-9
    for b in range(B):
        one = objective.select(torch.tensor([b]))
        v = init[b].clone()
        for s in range(S):  # free parameters one after another
            for dims in stages[s]:  # first the most-varied coordinate, then the top two, ...
                k = len(dims)
                x0 = ((v[s, dims] - init[b, s, dims]) / scale[s, dims]).numpy()

                def point(x, s=s, dims=dims):
                    w = v.clone()
                    w[s, dims] = init[b, s, dims] + torch.from_numpy(np.asarray(x)).to(w.dtype) * scale[s, dims]
                    return constrain(w, low, high)

                def f(x):
                    with torch.no_grad():
                        c = float(one(point(x).unsqueeze(0))[0])
                    return -c if math.isfinite(c) else 1e300

                lo = ((low[dims] - init[b, s, dims]) / scale[s, dims]).numpy()
                hi = ((high[dims] - init[b, s, dims]) / scale[s, dims]).numpy()
                # A heading is periodic: no bounds on yaw (``point`` wraps it), the others clipped.
                box = [(None, None) if (d == YAW and full_turn) else (float(a), float(c))
                       for d, a, c in zip(dims, lo, hi)]
                lo_c = np.array([-np.inf if a is None else a for a, _ in box])
                hi_c = np.array([np.inf if c is None else c for _, c in box])
                # Initial simplex: one demonstrated standard deviation along each coordinate (down
                # where the start is on its upper bound: a vertex clipped back onto the start would
                # leave the simplex flat along that coordinate, which Nelder–Mead never leaves).
                step = np.where(np.minimum(x0 + 1.0, hi_c) > x0, 1.0, -1.0)
                simplex = np.vstack([x0] + [x0 + step[i] * np.eye(k)[i] for i in range(k)])
                simplex = np.clip(simplex, lo_c, hi_c)
                res = minimize(f, x0, method="Nelder-Mead", bounds=box,
                               options={"maxfev": max(1, max_evals // max(1, len(stages[s]))), "xatol": tol, "fatol": tol,
                                        "initial_simplex": simplex, "adaptive": True})
                evals += int(res.nfev)
                v = point(res.x)
        result[b] = v
    return result, evals
