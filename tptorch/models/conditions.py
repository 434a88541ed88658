"""Precondition and effect models: task-parameterized Gaussians of object poses (paper §4.2; docs/design.md).

- Precondition γ_1 ("initial-to-initial"): for each target o ∈ O_a ∪ F_a and each frame
  p ∈ TP_a \\ {o}, a Gaussian on R^3 × S^3 of o's initial pose expressed in p's initial frame —
  one sample per demonstration.
- Effect γ_T ("initial-to-final"): for each o ∈ O_a and each p ∈ TP_a, a Gaussian of o's *final*
  pose in p's *initial* frame.

In a new scene each local Gaussian is mapped to the world by its frame and the Gaussians of one
target are multiplied (:func:`tptorch.gaussian.product`; a fixed number of iterations when
``product_iterations`` is given, for autograd).

Regularisation (:data:`CONDITION_REGULARIZATION`). With 6–15 demonstrations the sample covariance
of a 6-D pose is singular (rank ≤ M − 1) or nearly so. The fitted covariance is

    Σ = (1 − λ) S + λ diag(S) + diag(ridge),

S the (maximum-likelihood) sample covariance in the tangent space at the Karcher mean, λ the
*shrinkage* toward its diagonal (default 0.1: keeps the demonstrated correlations, damps spurious
ones from few samples), and a ridge in physical units: position (3.2 mm)² = 1e-5 m², orientation
(1.8°)² = 1e-3 rad² — the order of the pose-estimation error of the paper's markers (~1 cm, a few
degrees) scaled down, so a relation that was exactly repeated is tolerant to measurement noise
rather than infinitely sharp. With λ = 0 and ridge = 0 the Gaussians are the sample statistics.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import torch
from torch import Tensor

from ..frames import Frame, mapped_product
from ..gaussian import Gaussian
from ..manifolds import POSE

__all__ = [
    "CONDITION_REGULARIZATION",
    "ConditionRegularization",
    "EffectModel",
    "MIN_DEMONSTRATIONS",
    "PreconditionModel",
    "TaskParameterizedGaussians",
]

#: Fewest demonstrations from which a condition model is fitted (a covariance needs 2 samples;
#: 3 make the shrunk estimate meaningful).
MIN_DEMONSTRATIONS = 3


@dataclass
class ConditionRegularization:
    """See the module docstring. Units: m² (position), rad² (orientation); shrinkage in [0, 1]."""

    position: float = 1e-5
    orientation: float = 1e-3
    shrinkage: float = 0.1

    def ridge(self, dtype=torch.float64, device=None) -> Tensor:
        return torch.tensor([self.position] * 3 + [self.orientation] * 3, dtype=dtype, device=device)


#: Default regularisation of precondition/effect Gaussians.
CONDITION_REGULARIZATION = ConditionRegularization()


class TaskParameterizedGaussians(torch.nn.Module):
    """One pose Gaussian per (target, frame) pair, in the frame's local coordinates.

    ``pairs``: list of (target name, frame name). Buffers ``means (Q, 7)``, ``covs (Q, 6, 6)``
    with Q = len(pairs), in the order of ``pairs``.
    """

    means: Tensor
    covs: Tensor

    def __init__(self, pairs: Sequence[tuple[str, str]], *, dtype=torch.float64):
        super().__init__()
        self.pairs = [(str(o), str(p)) for o, p in pairs]
        Q = len(self.pairs)
        self.register_buffer("means", POSE.identity((Q,), dtype=dtype).clone())
        self.register_buffer("covs", torch.eye(6, dtype=dtype).expand(Q, 6, 6).clone())

    @property
    def targets(self) -> list[str]:
        seen = []
        for o, _ in self.pairs:
            if o not in seen:
                seen.append(o)
        return seen

    def frames_of(self, target: str) -> list[str]:
        return [p for o, p in self.pairs if o == target]

    def fit(self, targets: Mapping[str, Tensor], frames: Mapping[str, Tensor], *,
            regularization: Optional[ConditionRegularization] = None) -> "TaskParameterizedGaussians":
        """Fit from one sample per demonstration.

        targets: name → Tensor (M, 7), the pose of each target (initial for a precondition, final
        for an effect); frames: name → Tensor (M, 7), each frame's initial pose.
        """
        reg = CONDITION_REGULARIZATION if regularization is None else regularization
        if not 0.0 <= reg.shrinkage <= 1.0:
            raise ValueError(f"regularization.shrinkage: expected a value in [0, 1], got {reg.shrinkage}")
        if not self.pairs:
            return self
        locals_ = []
        M = None
        for o, p in self.pairs:
            for name, table, what in ((o, targets, "targets"), (p, frames, "frames")):
                if name not in table:
                    raise ValueError(f"{what}: missing pose of {name!r} (have {sorted(table)})")
            t, f = targets[o], frames[p]
            if t.dim() != 2 or t.shape != f.shape or t.shape[-1] != 7:
                raise ValueError(f"targets[{o!r}] / frames[{p!r}]: expected equal shapes (M, 7), got "
                                 f"{tuple(t.shape)} and {tuple(f.shape)}")
            M = t.shape[0]
            if M < MIN_DEMONSTRATIONS:
                raise ValueError(f"targets[{o!r}]: {M} demonstrations cannot support a 6-D pose Gaussian; record "
                                 f"at least {MIN_DEMONSTRATIONS}")
            POSE.check_point(t, f"targets[{o!r}]")
            POSE.check_point(f, f"frames[{p!r}]")
            locals_.append(Frame.from_pose(f).apply_inverse(t))
        x = torch.stack(locals_)  # (Q, M, 7)
        g = Gaussian.fit(POSE, x, ridge=0.0, validate=False)
        S = g.cov
        lam = reg.shrinkage
        cov = (1 - lam) * S + lam * torch.diag_embed(torch.diagonal(S, dim1=-2, dim2=-1))
        cov = cov + torch.diag_embed(reg.ridge(cov.dtype, cov.device).expand(cov.shape[:-1]))
        self.means = POSE.canonicalize(g.mean).to(self.means)
        self.covs = cov.to(self.covs)
        return self

    def local(self, target: str) -> list[tuple[str, Gaussian]]:
        """[(frame name, local Gaussian ())] of one target. Remembered until ``means`` or ``covs``
        change (replaced by other tensors, or written in place: their version counters), so that each keeps its
        precision once computed: planning evaluates the same model in scene after scene, and
        the frames then rotate the precision instead of a covariance that every product would
        factorise again."""
        m, c = self.means, self.covs

        def fresh():
            return [(p, Gaussian(POSE, m[i], c[i], validate=False)) for i, (o, p) in enumerate(self.pairs) if o == target]

        if m.requires_grad or c.requires_grad:  # no cache where a graph could be kept
            return fresh()
        state = (m._version, c._version, tuple(self.pairs))
        cache = self.__dict__.setdefault("_local_gaussians", {})
        hit = cache.get(target)
        if hit is None or hit[0] is not m or hit[1] is not c or hit[2] != state:  # the very tensors, unchanged
            parts = fresh()
            for _, g in parts:
                g.precision  # computed once here, not per scene
            hit = cache[target] = (m, c, state, parts)
        return list(hit[3])

    def world(self, target: str, frames: Mapping[str, Frame], *,
              product_iterations: Optional[int] = None) -> Gaussian:
        """The world Gaussian of ``target``: product over its frames (each a :class:`Frame` of
        batch (B,)) of the local Gaussians mapped to the world → Gaussian of batch (B,)."""
        pairs = [(frames[p], g) for p, g in self.local(target)]
        if not pairs:
            raise ValueError(f"target: {target!r} has no frames in this model (pairs {self.pairs})")
        return mapped_product(pairs, iterations=product_iterations)


class PreconditionModel(TaskParameterizedGaussians):
    """γ_1: targets O_a ∪ F_a, each in every frame of TP_a except itself."""

    def __init__(self, targets: Sequence[str], frames: Sequence[str], **kw):
        super().__init__([(o, p) for o in targets for p in frames if p != o], **kw)


class EffectModel(TaskParameterizedGaussians):
    """γ_T: final poses of O_a, each in every frame of TP_a (initial poses)."""

    def __init__(self, objects: Sequence[str], frames: Sequence[str], **kw):
        super().__init__([(o, p) for o in objects for p in frames], **kw)
