"""Task-parameterized hidden semi-Markov model (TP-HSMM): a TP-GMM for space, an HSMM for time.

Spatial part: :class:`~tptorch.models.tp_gmm.TPGMM` (one Gaussian per component and frame, in the
frame's local coordinates). Temporal part: :class:`~tptorch.models.hsmm.HSMMDynamics` with a
left-to-right transition matrix and a Gaussian duration per state, in time steps of the
demonstrations.

Training (:meth:`TPHSMM.fit` / :meth:`TPHSMM.fit_select`), per the usual TP-HSMM practice:

1. every demonstration, seen from every frame, is a sequence ``(T_m, P, A)``; the sequences are
   concatenated after keeping every ``subsample``-th step. The default 1 keeps every sample;
   subsampling is a choice of the caller (the robot skills use :data:`DEFAULT_SUBSAMPLE` = 10 on
   50 Hz demonstrations: consecutive samples are nearly identical, so EM sees the same shape at a
   tenth of the cost). The dynamics are always fitted on the full-rate state sequences;
2. EM of the TP-GMM from a *time-based* start (each demonstration cut into K equal segments) or a
   k-means-like start; candidate K × restarts as one padded batch, chosen by BIC;
3. components are sorted by their mean phase (position in time within the demonstrations), so
   component order = temporal order;
4. the full-rate state sequences: argmax of the posterior made monotone (running maximum) →
   a first left-to-right :class:`HSMMDynamics`; then explicit-duration Viterbi of each
   demonstration under that model and the TP-GMM emissions (monotone by construction) →
   :meth:`HSMMDynamics.fit` again for the final transitions and durations.
"""

from __future__ import annotations

import math
import warnings
from typing import Optional, Sequence

import torch
from torch import Tensor

from ..manifolds import Manifold
from ..settings import NumericalWarning
from . import hsmm
from .hsmm import HSMMDynamics
from .tp_gmm import TPGMM, RidgeLike, component_log_prob, demonstration_phase, e_step

__all__ = ["TPHSMM", "DEFAULT_SUBSAMPLE"]

#: Temporal subsampling of the EM data the robot skills use (:mod:`tptorch.skill`, 50 Hz → 5 Hz).
#: :class:`TPHSMM` itself subsamples only when asked (``subsample=``, default 1).
DEFAULT_SUBSAMPLE = 10


def _check_sequences(sequences, manifold: Manifold, n_frames: Optional[int]) -> list[Tensor]:
    if isinstance(sequences, Tensor) or not isinstance(sequences, (list, tuple)) or not sequences:
        raise ValueError("sequences: expected a non-empty list of tensors (T_m, P, A), one per demonstration, "
                         f"got {type(sequences).__name__}")
    A = manifold.ambient_dim
    conv = []
    for s in sequences:
        if not isinstance(s, Tensor):
            import numpy as np

            try:
                s = torch.from_numpy(np.asarray(s, dtype=np.float64))
            except (TypeError, ValueError):
                pass
        if isinstance(s, Tensor) and s.is_floating_point() and s.dtype != torch.float64:
            s = s.to(torch.float64)  # float32 / numpy input
        conv.append(s)
    s0 = conv[0]
    P = n_frames if n_frames is not None else s0.shape[1] if isinstance(s0, Tensor) and s0.dim() == 3 else None
    out = []
    for m, s in enumerate(conv):
        if not isinstance(s, Tensor) or s.dim() != 3 or s.shape[1] != P or s.shape[2] != A:
            raise ValueError(f"sequences[{m}]: expected shape (T_m, {P}, {A}) (time, frames, ambient), "
                             f"got {tuple(s.shape) if isinstance(s, Tensor) else type(s).__name__}")
        manifold.check_point(s, f"sequences[{m}]")
        out.append(s)
    return out


class TPHSMM(torch.nn.Module):
    """TP-HSMM: ``gmm`` (:class:`TPGMM`, K components, P frames) + ``dynamics`` (:class:`HSMMDynamics`).

    Until fitted the dynamics are a left-to-right chain with unit durations.
    """

    def __init__(self, manifold: Manifold, n_components: int, n_frames: int, *, dtype=torch.float64):
        super().__init__()
        self.manifold = manifold
        self.gmm = TPGMM(manifold, n_components, n_frames, dtype=dtype)
        self.dynamics = HSMMDynamics.left_to_right(n_components, 1.0, 1.0)

    @property
    def n_components(self) -> int:
        return self.gmm.n_components

    @property
    def n_frames(self) -> int:
        return self.gmm.n_frames

    # -- densities and recursions --------------------------------------------------------------
    def log_prob(self, x: Tensor) -> Tensor:
        """Per-sample mixture log-likelihood (the TP-GMM's), ``x (N, P, A) -> (N,)``."""
        return self.gmm.log_prob(x)

    def log_emission(self, x: Tensor) -> Tensor:
        """log Π_p N(x_tp | μ_kp, Σ_kp) of each state: ``x (T, P, A) -> (T, K)``."""
        self.gmm._check_x(x)
        return component_log_prob(self.gmm, x)

    def forward_log(self, x: Tensor, **kw) -> Tensor:
        """HSMM forward variable log α ``(T, K)`` of an observed sequence ``x (T, P, A)``."""
        return hsmm.forward_log(self.dynamics, self.log_emission(x), **kw)

    def log_likelihood(self, x: Tensor) -> Tensor:
        """log p(x_1..x_T) under the HSMM (segmentations ending exactly at T): ``x (T, P, A) -> ()``."""
        return hsmm.log_likelihood(self.dynamics, self.log_emission(x))

    def state_sequence(self, x: Tensor) -> Tensor:
        """Most likely (Viterbi) states of an observed sequence ``x (T, P, A) -> (T,)`` int64."""
        return hsmm.viterbi(self.dynamics, self.log_emission(x)).states

    def most_likely_states(self, horizon: int, **kw) -> Tensor:
        """Observation-free most likely state sequence of length ``horizon`` (50 Hz steps) → ``(horizon,)``."""
        return hsmm.most_likely_states(self.dynamics, horizon, **kw)

    # -- scikit-learn-style views of the spatial model (see TPGMM) ------------------------------
    def predict_proba(self, x) -> Tensor:
        """Posterior component probabilities of samples ``x (N, P, A)`` (time ignored) → ``(N, K)``."""
        return self.gmm.predict_proba(x)

    def score_samples(self, x) -> Tensor:
        return self.gmm.score_samples(x)

    def score(self, x) -> Tensor:
        return self.gmm.score(x)

    def bic(self, x) -> Tensor:
        return self.gmm.bic(x)

    def sample(self, n: int, frames=None, generator: Optional[torch.Generator] = None):
        """Samples of the spatial mixture in the world for ``frames`` (see :meth:`TPGMM.sample`)."""
        return self.gmm.sample(n, frames, generator)

    # -- training ------------------------------------------------------------------------------
    def fit(self, sequences: Sequence[Tensor], *, subsample: int = 1, init: str = "time",
            max_iter: int = 100, tol: float = 1e-6, ridge: RidgeLike = None,
            generator: Optional[torch.Generator] = None, n_init: int = 1, topology: str = "left_to_right") -> "TPHSMM":
        """Fit with the number of components fixed at construction (see the module docstring).
        ``n_init > 1`` (with ``init="kmeans"``): restarts in one batch, the best by BIC kept.
        ``topology``: see :meth:`fit_dynamics`. Returns ``self``."""
        if isinstance(n_init, bool) or not isinstance(n_init, int) or n_init < 1:
            raise ValueError(f"n_init: expected a positive int (number of restarts), got {n_init!r}")
        if n_init > 1 and init != "kmeans":
            raise ValueError(f"n_init: restarts need a random start (init='kmeans'); init={init!r} is deterministic")
        model, _ = TPHSMM.fit_select(self.manifold, sequences, [self.n_components], subsample=subsample,
                                     init=init, restarts=n_init, max_iter=max_iter, tol=tol, ridge=ridge,
                                     generator=generator, topology=topology)
        self.gmm = model.gmm
        self.dynamics = model.dynamics
        return self

    @classmethod
    def fit_select(cls, manifold: Manifold, sequences: Sequence[Tensor], candidates: Sequence[int], *,
                   subsample: int = 1, init: str = "time", restarts: int = 1,
                   max_iter: int = 100, tol: float = 1e-6, ridge: RidgeLike = None,
                   generator: Optional[torch.Generator] = None, topology: str = "left_to_right"):
        """Fit every candidate K (× restarts) in one padded EM batch, choose by BIC, then fit the
        dynamics (``topology``: see :meth:`fit_dynamics`). ``sequences``: list of M tensors ``(T_m, P, A)``.

        Returns ``(model, report)``; report has ``candidates``, ``bic``, ``loglik``, ``chosen_k``,
        ``history`` (EM mean log-likelihood per sample, per iteration and candidate),
        ``n_samples`` (EM samples after subsampling) and ``subsample``.
        """
        seqs = _check_sequences(sequences, manifold, None)
        P = seqs[0].shape[1]
        if isinstance(subsample, bool) or not isinstance(subsample, int) or subsample < 1:
            raise ValueError(f"subsample: expected a positive int (keep every n-th time step), got {subsample!r}")
        Kmax = max(int(k) for k in candidates)
        sub = [s[::subsample] for s in seqs]
        short = [m for m, s in enumerate(sub) if s.shape[0] < Kmax]
        if short:
            raise ValueError(
                f"sequences: demonstrations {short} have fewer than K = {Kmax} samples after subsampling by "
                f"{subsample}; use a smaller subsample factor or fewer components"
            )
        x = torch.cat(sub)
        phase = demonstration_phase([s.shape[0] for s in sub], dtype=x.dtype)
        gmm, report = TPGMM.fit_select(manifold, x, P, candidates, restarts=restarts, init=init, phase=phase,
                                       max_iter=max_iter, tol=tol, ridge=ridge, generator=generator)
        model = cls.from_mixture(gmm, x, phase, seqs, topology=topology)
        report.update(n_samples=int(x.shape[0]), subsample=subsample)
        return model, report

    @classmethod
    def from_mixture(cls, gmm: TPGMM, x: Tensor, phase: Tensor, seqs: list[Tensor], *,
                     topology: str = "left_to_right") -> "TPHSMM":
        """A TP-HSMM from a fitted TP-GMM (unbatched): components put in temporal order (mean phase
        of ``x (N, P, A)`` under the posterior, ``phase (N,)`` in [0, 1)), then transitions and
        durations fitted to the demonstrations ``seqs`` (each ``(T_m, P, A)``) by
        :meth:`fit_dynamics`. ``gmm`` is reordered in place."""
        resp, _ = e_step(gmm, x)
        mean_phase = (resp * phase[:, None]).sum(0) / resp.sum(0).clamp_min(1e-300)
        gmm.permute_components(torch.argsort(mean_phase))
        model = cls(gmm.manifold, gmm.n_components, gmm.n_frames, dtype=x.dtype)
        model.gmm = gmm
        model.dynamics = model.fit_dynamics(seqs, topology=topology)
        return model

    def fit_dynamics(self, seqs: list[Tensor], *, topology: str = "left_to_right") -> HSMMDynamics:
        """Transitions and Gaussian durations from the demonstrations ``seqs`` (each ``(T_m, P, A)``).

        ``topology="left_to_right"`` (default): a monotone arg-max segmentation gives rough
        dynamics, Viterbi under them the final state sequences; a demonstration may skip states.
        ``topology="chain"``: every demonstration visits every state in order (0 → 1 → … → K−1):
        explicit-duration Viterbi under a chain with broad durations (mean and std T/K), then
        once more under the chain fitted to that segmentation. Each state's duration is then seen
        in every demonstration, so the mean durations add up to a demonstration's length, and an
        observation-free state sequence is not squeezed unevenly (drawn trajectories, LASA).
        """
        if topology == "chain":
            return self._fit_chain(seqs)
        if topology != "left_to_right":
            raise ValueError(f"topology: expected 'left_to_right' or 'chain', got {topology!r}")
        K = self.n_components
        emissions = [component_log_prob(self.gmm, s) for s in seqs]  # (T_m, K) each, full rate
        log_w = self.gmm.log_weights
        first = []
        for e in emissions:
            states = (e + log_w).argmax(-1)
            first.append(torch.cummax(states, 0).values)
        rough = HSMMDynamics.fit(first, K, left_to_right=True)
        # Viterbi needs durations that can cover the longest demonstration.
        longest = max(s.shape[0] for s in seqs)
        D = max(rough.max_duration, int(math.ceil(longest / K)) + 1)
        refined = [hsmm.viterbi(rough, e, max_duration=min(D, longest)).states for e in emissions]
        if any(bool((r < 0).any()) for r in refined):
            refined = first  # no admissible segmentation under the rough model: keep the monotone argmax
        return HSMMDynamics.fit(refined, K, left_to_right=True)

    def _fit_chain(self, seqs: list[Tensor]) -> HSMMDynamics:
        K = self.n_components
        short = [m for m, q in enumerate(seqs) if q.shape[0] < K]
        if short:
            raise ValueError(f"sequences: demonstrations {short} have fewer than K = {K} steps; a chain visits every state")
        emissions = [component_log_prob(self.gmm, q) for q in seqs]
        longest = max(q.shape[0] for q in seqs)
        dyn = HSMMDynamics.left_to_right(K, longest / K, longest / K)
        for _ in range(2):
            segs = [hsmm.viterbi(dyn, e, max_duration=longest).states for e in emissions]
            if any(bool((q < 0).any()) for q in segs):
                raise ValueError("sequences: no segmentation of a demonstration visits every state in order")
            durs = torch.stack([torch.bincount(q, minlength=K).to(torch.float64) for q in segs])  # (M, K)
            std = durs.std(0, unbiased=False) if durs.shape[0] > 1 else torch.ones(K, dtype=torch.float64)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NumericalWarning)  # stds below the floor are raised, as documented
                dyn = HSMMDynamics.left_to_right(K, durs.mean(0).clamp_min(1.0), std.clamp_min(hsmm.MIN_DURATION_STD))
        return dyn
