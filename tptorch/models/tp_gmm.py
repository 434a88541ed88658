"""Task-parameterized Gaussian mixture models (TP-GMM) on Riemannian manifolds, fitted by batched EM.

A TP-GMM with K components and P frames keeps, for every component k and frame p, a Gaussian
N(μ_kp, Σ_kp) on the manifold in frame p's *local* coordinates, plus priors π_k. A data point is
seen from every frame: ``x (N, P, A)`` holds, for each sample n, its coordinates in each of the P
frames (``frame_p.apply_inverse(point)``). Its likelihood under component k is the product over
frames of the frame-local densities, so

    log p(x_n) = log Σ_k π_k Π_p N(x_np | μ_kp, Σ_kp),

with the Riemannian Gaussian density of :mod:`tptorch.gaussian` (a normal density of
``log(μ_kp, x_np)`` in the tangent space at the mean).

Batching. A model may carry leading batch dimensions (``batch_shape``): independent mixtures that
share the data, e.g. restarts and candidate numbers of components. Candidates with fewer
components than the largest are *padded*: the ``active (..., K)`` mask switches the padding off
(prior exactly 0, responsibilities exactly 0). One EM iteration is one batched computation over
(batch, N, K, P) — no Python loop over samples, components or frames: Cholesky factors of the
covariances, triangular inverses, one batched matmul for the Mahalanobis terms; the M-step is
weighted statistics batched over (batch, K, P), with a warm-started Karcher mean on curved
manifolds. Where no autograd is needed (float64 CPU tensors), the same computations run in the
compiled kernels of :mod:`tptorch._em_kernels` (``NUMERICS.compiled_kernels = False`` keeps the
torch path; ``tests/test_em_kernels.py`` compares both entry by entry).

Numerics. Responsibilities are ``exp`` of log-responsibilities clamped to
``NUMERICS.log_floor`` (a clamped value contributes at most e^-700 ≈ 1e-304, below anything
representable next to the maximum, so the clamp does not warn). Every fitted covariance gets a
*ridge* on its diagonal: :data:`REGULARIZATION`, in physical units per tangent dimension.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from ..gaussian import Gaussian, initial_mean
from ..manifolds import Euclidean, Manifold, Product, UnitQuaternion, pose_manifold, robot_manifold
from ..settings import NUMERICS, warn

__all__ = [
    "REGULARIZATION",
    "Regularization",
    "TPGMM",
    "TPGMMParameters",
    "bic",
    "demonstration_phase",
    "e_step",
    "m_step",
    "keep_converged",
    "manifold_from_name",
    "manifold_name",
    "n_free_parameters",
]

_EPS = torch.finfo(torch.float64).eps
#: Karcher-mean iterations per M-step on curved manifolds when warm-started from the current means
#: (a generalised EM step: the mean moves toward the weighted Fréchet mean and keeps converging
#: over the EM iterations; one full solve per M-step costs several times more for no better fit).
MEAN_ITERATIONS_PER_M_STEP = 1


@dataclass
class Regularization:
    """Ridge added to every covariance the TP-GMM M-step fits, per tangent dimension.

    Units are those of the tangent space: m² for positions, rad² of rotation for orientations
    (world-frame rotation vectors), m² for the gripper opening. The defaults correspond to a
    standard deviation of 1 mm, 0.57° and 1 mm: far below the spread of a demonstrated motion, so
    they only matter where a component sees (almost) no variation — a gripper held closed, an
    object held still — which would otherwise give a singular covariance. ``euclidean`` is used
    for every dimension of a plain ``Euclidean(n)`` manifold (the scikit-learn-like case;
    scikit-learn's ``reg_covar`` default is 1e-6 too).
    """

    position: float = 1e-6
    orientation: float = 1e-4
    gripper: float = 1e-6
    euclidean: float = 1e-6

    def ridge_for(self, manifold: Manifold, dtype=torch.float64, device=None) -> Tensor:
        """The ridge as a tensor ``(D,)`` for ``manifold`` (R^3 factors: position; S^3:
        orientation; other R^n factors of a product: gripper)."""
        if isinstance(manifold, Euclidean):
            values = [self.euclidean] * manifold.dim
        elif isinstance(manifold, UnitQuaternion):
            values = [self.orientation] * 3
        elif isinstance(manifold, Product):
            values, seen_position = [], False
            for f in manifold.factors:
                if isinstance(f, UnitQuaternion):
                    values += [self.orientation] * 3
                elif isinstance(f, Euclidean) and f.dim == 3 and not seen_position:
                    values += [self.position] * 3
                    seen_position = True
                elif isinstance(f, Euclidean):
                    values += [self.gripper] * f.dim
                else:
                    raise ValueError(f"manifold: no default ridge for factor {f} of {manifold}")
        else:
            raise ValueError(f"manifold: no default ridge for {manifold}; pass ridge= explicitly")
        return torch.tensor(values, dtype=dtype, device=device)


#: The default TP-GMM regularisation (change for a session: ``REGULARIZATION.position = ...``).
REGULARIZATION = Regularization()

RidgeLike = Union[float, Tensor, None]


def manifold_name(manifold: Manifold) -> str:
    """A short name from which :func:`manifold_from_name` rebuilds the manifold (for files)."""
    if isinstance(manifold, Euclidean):
        return f"euclidean({manifold.dim})"
    if isinstance(manifold, UnitQuaternion):
        return "quaternion"
    if repr(manifold) == repr(robot_manifold()):
        return "robot"
    if repr(manifold) == repr(pose_manifold()):
        return "pose"
    raise ValueError(f"manifold: {manifold} has no file name (supported: Euclidean(n), S^3, POSE, ROBOT)")


def manifold_from_name(name: str) -> Manifold:
    if name == "robot":
        return robot_manifold()
    if name == "pose":
        return pose_manifold()
    if name == "quaternion":
        return UnitQuaternion()
    if name.startswith("euclidean(") and name.endswith(")"):
        return Euclidean(int(name[len("euclidean("):-1]))
    raise ValueError(f"manifold: unknown manifold name {name!r} (expected robot, pose, quaternion, euclidean(n))")


def _resolve_ridge(ridge: RidgeLike, manifold: Manifold, like: Tensor) -> Tensor:
    if ridge is None:
        return REGULARIZATION.ridge_for(manifold, like.dtype, like.device)
    r = torch.as_tensor(ridge, dtype=like.dtype, device=like.device)
    if r.dim() > 1 or (r.dim() == 1 and r.shape[0] != manifold.dim):
        raise ValueError(f"ridge: expected a float or a tensor ({manifold.dim},), got shape {tuple(r.shape)}")
    if bool((r < 0).any()):
        raise ValueError(f"ridge: expected non-negative values, got {r.tolist()}")
    return r.expand(manifold.dim)


class TPGMMParameters(NamedTuple):
    """Parameters of a (batch of) TP-GMM(s).

    log_weights: (..., K) log π_k (−inf for padded components); means: (..., K, P, A) frame-local
    means; covs: (..., K, P, D, D) frame-local covariances (tangent space at the mean).
    """

    log_weights: Tensor
    means: Tensor
    covs: Tensor


class TPGMM(torch.nn.Module):
    """A (batch of) task-parameterized GMM(s) on ``manifold``.

    Parameters
    ----------
    manifold : Manifold — where each frame-local observation lives (A ambient, D tangent).
    n_components : int — K (the largest, for a padded batch).
    n_frames : int — P.
    batch_shape : tuple — leading batch dimensions (restarts, candidate K); default ``()``.
    active : Tensor of bool, shape (*batch_shape, K), optional — which components exist in each
        batch entry (default: all).

    Buffers: ``log_weights (*b, K)``, ``means (*b, K, P, A)``, ``covs (*b, K, P, D, D)``,
    ``active (*b, K)``. Until fitted (or :meth:`set_parameters`), means are the manifold's origin,
    covariances the identity and weights uniform.
    """

    log_weights: Tensor
    means: Tensor
    covs: Tensor
    active: Tensor

    def __init__(self, manifold: Manifold, n_components: int, n_frames: int, *, batch_shape=(),
                 active: Optional[Tensor] = None, dtype=torch.float64):
        super().__init__()
        if not isinstance(manifold, Manifold):
            raise TypeError(f"manifold: expected a tptorch Manifold, got {type(manifold).__name__}")
        for name, v in (("n_components", n_components), ("n_frames", n_frames)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        self.manifold = manifold
        b = tuple(batch_shape)
        K, P, D = n_components, n_frames, manifold.dim
        if active is None:
            active = torch.ones(*b, K, dtype=torch.bool)
        elif tuple(active.shape) != (*b, K):
            raise ValueError(f"active: expected shape {(*b, K)}, got {tuple(active.shape)}")
        active = active.to(torch.bool)
        if bool((~active.any(-1)).any()):
            raise ValueError("active: every batch entry needs at least one active component")
        n_active = active.sum(-1, keepdim=True).to(dtype)
        log_w = torch.where(active, -n_active.log(), torch.full_like(n_active, -math.inf))
        self.register_buffer("log_weights", log_w)
        self.register_buffer("means", manifold.identity((*b, K, P), dtype=dtype).clone())
        self.register_buffer("covs", torch.eye(D, dtype=dtype).expand(*b, K, P, D, D).clone())
        self.register_buffer("active", active)
        #: Mean log-likelihood per sample after each E-step of the last :meth:`fit`: (iters, *b).
        self.history: Optional[Tensor] = None

    # -- properties ---------------------------------------------------------------------------
    @property
    def n_components(self) -> int:
        return int(self.log_weights.shape[-1])

    @property
    def n_frames(self) -> int:
        return int(self.means.shape[-2])

    @property
    def batch_shape(self) -> torch.Size:
        return self.log_weights.shape[:-1]

    @property
    def parameters_(self) -> TPGMMParameters:
        return TPGMMParameters(self.log_weights, self.means, self.covs)

    def extra_repr(self) -> str:
        return (f"manifold={self.manifold}, n_components={self.n_components}, n_frames={self.n_frames}, "
                f"batch_shape={tuple(self.batch_shape)}")

    def set_parameters(self, params: TPGMMParameters, *, validate: bool = True) -> "TPGMM":
        """Replace the statistics (e.g. from :func:`m_step` or from another implementation)."""
        lw, mu, cov = params
        if validate:
            b, K, P = tuple(self.batch_shape), self.n_components, self.n_frames
            A, D = self.manifold.ambient_dim, self.manifold.dim
            for name, t, shape in (("log_weights", lw, (*b, K)), ("means", mu, (*b, K, P, A)),
                                   ("covs", cov, (*b, K, P, D, D))):
                if tuple(t.shape) != shape:
                    raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
            self.manifold.check_point(mu, "means")
            Gaussian(self.manifold, mu, cov)  # validates symmetry / positive definiteness
        # The registered buffers replaced directly (what Module.__setattr__ does for a buffer
        # name, without its per-call checks: this runs once per EM iteration).
        buffers = self._buffers
        for name, t in (("log_weights", lw), ("means", mu), ("covs", cov)):
            old = buffers[name]
            buffers[name] = t if (t.dtype == old.dtype and t.device == old.device) else t.to(old)
        return self

    def component_gaussians(self) -> Gaussian:
        """The frame-local Gaussians as one batch ``(*b, K, P)``."""
        return Gaussian(self.manifold, self.means, self.covs, validate=False)

    # -- densities ----------------------------------------------------------------------------
    def _check_x(self, x: Tensor, name: str = "x") -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor (N, P, A), got {type(x).__name__}")
        P, A = self.n_frames, self.manifold.ambient_dim
        if x.dim() != 3 or x.shape[1:] != (P, A):
            raise ValueError(f"{name}: expected shape (N, {P}, {A}) (samples seen from each of the {P} frames), "
                             f"got {tuple(x.shape)}")
        self.manifold.check_point(x, name)

    def log_prob(self, x: Tensor) -> Tensor:
        """Per-sample log-likelihoods: ``x (N, P, A) -> (*batch_shape, N)``."""
        x = self._as_data(x)
        self._check_x(x)
        return e_step(self, x)[1]

    def select(self, index) -> "TPGMM":
        """One batch entry as an unbatched model with only its active components (in order)."""
        flat_active = self.active.reshape(-1, self.n_components)
        idx = int(torch.arange(flat_active.shape[0]).reshape(self.batch_shape)[index])
        keep = flat_active[idx]
        R = flat_active.shape[0]
        lw = self.log_weights.reshape(R, -1)[idx][keep]
        mu = self.means.reshape(R, *self.means.shape[len(self.batch_shape):])[idx][keep]
        cov = self.covs.reshape(R, *self.covs.shape[len(self.batch_shape):])[idx][keep]
        out = TPGMM(self.manifold, int(keep.sum()), self.n_frames, dtype=self.means.dtype)
        out.set_parameters(TPGMMParameters(lw - torch.logsumexp(lw, -1), mu, cov), validate=False)
        if self.history is not None:
            out.history = self.history.reshape(self.history.shape[0], R)[:, idx]
        return out

    def permute_components(self, order: Tensor) -> "TPGMM":
        """Reorder the components (unbatched models): ``order (K,)`` lists old indices."""
        if len(self.batch_shape):
            raise ValueError("permute_components: only for unbatched models (batch_shape ())")
        self.log_weights = self.log_weights[order]
        self.means = self.means[order]
        self.covs = self.covs[order]
        self.active = self.active[order]
        return self

    # -- estimation ---------------------------------------------------------------------------
    def initialize(self, x: Tensor, *, init: str = "time", phase: Optional[Tensor] = None,
                   generator: Optional[torch.Generator] = None, ridge: RidgeLike = None) -> "TPGMM":
        """Initial parameters from a hard assignment of the samples.

        ``init="time"``: sample n goes to component ``floor(phase_n · K_b)`` of each batch entry
        b (K_b its active count); ``phase (N,)`` in [0, 1) is the sample's position in time
        within its demonstration (default: its index / N). ``init="kmeans"``: k-means++ seeding
        and 10 Lloyd iterations on the standardised ambient coordinates of all frames
        (quaternions on the w ≥ 0 hemisphere), independently per batch entry, random draws from
        ``generator``. Then one M-step from the hard responsibilities.
        """
        x = self._as_data(x)
        self._check_x(x)
        N = x.shape[0]
        R, K = int(math.prod(self.batch_shape)), self.n_components
        active = self.active.reshape(R, K)
        n_active = active.sum(-1)
        if init == "time":
            if phase is None:
                phase = torch.arange(N, dtype=x.dtype, device=x.device) / N
            if tuple(phase.shape) != (N,) or bool(((phase < 0) | (phase >= 1)).any()):
                got = f"values in [{float(phase.min()):.3g}, {float(phase.max()):.3g}]" if phase.numel() else "no values"
                raise ValueError(f"phase: expected shape ({N},) with values in [0, 1), got shape {tuple(phase.shape)} "
                                 f"with {got}")
            labels = (phase[None, :] * n_active[:, None]).floor().long().clamp(max=(n_active - 1)[:, None])
            # Active components may be any subset: map rank -> component index.
            rank_to_index = torch.sort(torch.where(active, torch.arange(K), K + torch.arange(K)), -1).indices
            labels = torch.gather(rank_to_index, 1, labels)
        elif init == "kmeans":
            labels = _kmeans_labels(self.manifold, x, active, generator)
        else:
            raise ValueError(f"init: expected 'time' or 'kmeans', got {init!r}")
        resp = torch.nn.functional.one_hot(labels, K).to(x.dtype)  # (R, N, K)
        # A component that received no sample keeps a tiny share of every sample (a broad start).
        empty = (resp.sum(1, keepdim=True) == 0) & active[:, None, :]
        resp = torch.where(empty, torch.full_like(resp, 1e-3), resp) * active[:, None, :]
        resp = resp.reshape(*self.batch_shape, N, K)
        params = m_step(self, x, resp, ridge=ridge, warm_start=False)
        return self.set_parameters(params, validate=False)

    def fit(self, x: Tensor, *, init: Optional[str] = "time", phase: Optional[Tensor] = None,
            max_iter: int = 100, tol: float = 1e-6, ridge: RidgeLike = None,
            generator: Optional[torch.Generator] = None, lengths: Optional[Sequence[int]] = None,
            n_init: int = 1) -> "TPGMM":
        """EM on ``x (N, P, A)``, all batch entries at once.

        Starts from :meth:`initialize` (``init`` = "time" or "kmeans"; None keeps the current
        parameters), then alternates :func:`e_step` and :func:`m_step` until the mean per-sample
        log-likelihood of every batch entry changes by less than ``tol`` (nats per sample) or
        ``max_iter`` iterations. An entry that has converged keeps its parameters while the others
        go on (:func:`keep_converged`), so each entry's result is what fitting it alone gives,
        whatever else is in the batch (e.g. the candidate K of :meth:`fit_select`). ``self.history (iters, *batch_shape)`` records the mean per-sample
        log-likelihood at each E-step (of the parameters before that iteration's M-step).
        Non-convergence warns. Returns ``self``.

        ``x`` may also be a numpy array, float32, ``(N, A)`` when P = 1, or a list of
        demonstrations (each ``(T_m, P, A)``; then ``lengths`` follows). With ``lengths`` (samples
        per demonstration, in order) the time start uses each sample's phase within its own
        demonstration. ``n_init > 1`` (unbatched models, ``init="kmeans"``): that many restarts
        fitted as one batch, the best final log-likelihood kept (scikit-learn's ``n_init``).
        """
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
            raise ValueError(f"max_iter: expected a non-negative int (EM iterations; 0 keeps the start), "
                             f"got {max_iter!r}")
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol >= 0:
            raise ValueError(f"tol: expected a non-negative float (nats per sample), got {tol!r}")
        x, phase = self._prepare(x, phase, lengths, init)
        if n_init != 1:
            return self._fit_restarts(x, n_init, init=init, max_iter=max_iter, tol=tol, ridge=ridge,
                                      generator=generator)
        self._check_x(x)
        N = x.shape[0]
        K_act = self.active.reshape(-1, self.n_components).sum(-1)
        if N < 2 * int(K_act.max()):
            raise ValueError(f"x: {N} samples cannot support {int(K_act.max())} components (need at least "
                             f"2 per component); use fewer components or more data")
        if init is not None:
            self.initialize(x, init=init, phase=phase, generator=generator, ridge=ridge)
        history = []
        prev = None
        converged = False
        done = torch.zeros(self.batch_shape, dtype=torch.bool)
        for _ in range(max_iter):
            resp, loglik = e_step(self, x)
            mean_ll = loglik.mean(-1)
            history.append(mean_ll)
            if prev is not None:
                done |= (mean_ll - prev).abs() < tol
                if bool(done.all()):
                    converged = True
                    break
            prev = mean_ll
            self.set_parameters(keep_converged(self, m_step(self, x, resp, ridge=ridge), done), validate=False)
        if not converged:
            resp, loglik = e_step(self, x)
            history.append(loglik.mean(-1))
            if len(history) > 1 and float((history[-1] - history[-2]).abs().max()) >= tol:
                warn(f"TPGMM.fit: EM not converged after {max_iter} iterations (last change "
                     f"{float((history[-1] - history[-2]).abs().max()):.2e} >= tol {tol:.0e} nats per sample)")
        self.history = torch.stack(history)
        return self

    # -- input conversion and scikit-learn-style methods ------------------------------------------
    def _as_data(self, x, name: str = "x") -> Tensor:
        """``x`` as a tensor of the model's dtype: numpy arrays, float32 and, for P = 1, ``(N, A)``
        are accepted."""
        if not isinstance(x, Tensor):
            import numpy as np

            try:
                arr = np.asarray(x, dtype=np.float64)
            except (TypeError, ValueError):
                raise TypeError(f"{name}: expected a tensor or array (N, {self.n_frames}, {self.manifold.ambient_dim}), "
                                f"got {type(x).__name__}") from None
            x = torch.from_numpy(arr)
        if not (x.is_floating_point()):
            x = x.to(torch.float64)
        x = x.to(dtype=self.means.dtype, device=self.means.device)
        if x.dim() == 2 and self.n_frames == 1:
            x = x.unsqueeze(1)
        return x

    def _prepare(self, x, phase, lengths, init):
        """(x (N, P, A), phase) from the accepted inputs of :meth:`fit` (see there)."""
        if isinstance(x, (list, tuple)):
            if not x:
                raise ValueError("x: expected a non-empty list of demonstrations (T_m, P, A)")
            demos = [self._as_data(d, f"x[{m}]") for m, d in enumerate(x)]
            for m, d in enumerate(demos):
                if d.dim() != 3:
                    raise ValueError(f"x[{m}]: expected shape (T_m, {self.n_frames}, {self.manifold.ambient_dim}), "
                                     f"got {tuple(d.shape)}")
            if lengths is not None and [int(v) for v in lengths] != [d.shape[0] for d in demos]:
                raise ValueError("lengths: given together with a list of demonstrations, it must match their lengths")
            lengths = [d.shape[0] for d in demos]
            x = torch.cat(demos)
        else:
            x = self._as_data(x)
        if lengths is not None:
            lengths = [int(v) for v in lengths]
            if any(v < 1 for v in lengths) or sum(lengths) != x.shape[0]:
                raise ValueError(f"lengths: expected positive demonstration lengths summing to the {x.shape[0]} "
                                 f"samples of x, got {lengths} (sum {sum(lengths)})")
            if phase is not None:
                raise ValueError("phase: give either phase or lengths (lengths computes each demonstration's phase)")
            phase = demonstration_phase(lengths, dtype=x.dtype, device=x.device)
        elif phase is None and init == "time":
            import warnings

            warnings.warn("TPGMM.fit: init='time' without phase= or lengths= treats x as ONE demonstration "
                          "(phase = sample index / N); if x concatenates several, pass lengths=[T_1, ...] "
                          "or a list of demonstrations", UserWarning, stacklevel=3)
        elif phase is not None:
            phase = torch.as_tensor(phase, dtype=x.dtype, device=x.device)
        return x, phase

    def _fit_restarts(self, x: Tensor, n_init: int, *, init, max_iter, tol, ridge, generator) -> "TPGMM":
        if isinstance(n_init, bool) or not isinstance(n_init, int) or n_init < 1:
            raise ValueError(f"n_init: expected a positive int (number of restarts), got {n_init!r}")
        if len(self.batch_shape):
            raise ValueError("n_init: restarts are for unbatched models; a batched model already holds its restarts")
        if init != "kmeans":
            raise ValueError(f"n_init: restarts need a random start (init='kmeans'); init={init!r} is deterministic "
                             f"or keeps the current parameters")
        batch = TPGMM(self.manifold, self.n_components, self.n_frames, batch_shape=(n_init,), dtype=self.means.dtype)
        batch.fit(x, init=init, max_iter=max_iter, tol=tol, ridge=ridge, generator=generator)
        final = batch.history[-1]
        best = int(torch.where(torch.isfinite(final), final, torch.full_like(final, -math.inf)).argmax())
        chosen = batch.select(best)
        self.set_parameters(chosen.parameters_, validate=False)
        self.history = chosen.history
        #: mean log-likelihood per sample of every restart at the end of :meth:`fit` (n_init,)
        self.restart_scores = final
        return self

    def predict_proba(self, x) -> Tensor:
        """Posterior component probabilities ``(*batch_shape, N, K)`` of samples ``x (N, P, A)``."""
        x = self._as_data(x)
        self._check_x(x)
        return e_step(self, x)[0]

    def predict(self, x) -> Tensor:
        """Most probable component of each sample, ``(*batch_shape, N)`` int64."""
        return self.predict_proba(x).argmax(-1)

    def score_samples(self, x) -> Tensor:
        """Per-sample log-likelihoods ``(*batch_shape, N)`` (same as :meth:`log_prob`)."""
        return self.log_prob(x)

    def score(self, x) -> Tensor:
        """Mean log-likelihood per sample, ``(*batch_shape)``."""
        return self.log_prob(x).mean(-1)

    def n_parameters(self) -> Tensor:
        """Free parameters of each batch entry, ``(*batch_shape)`` int64 (see :func:`n_free_parameters`)."""
        return n_free_parameters(self.active.sum(-1), self.n_frames, self.manifold)

    def bic(self, x) -> Tensor:
        """Bayesian information criterion on ``x`` (lower is better), ``(*batch_shape)``."""
        ll = self.log_prob(x)
        return -2.0 * ll.sum(-1) + self.n_parameters().to(ll) * math.log(ll.shape[-1])

    def aic(self, x) -> Tensor:
        """Akaike information criterion on ``x`` (lower is better), ``(*batch_shape)``."""
        ll = self.log_prob(x)
        return -2.0 * ll.sum(-1) + 2.0 * self.n_parameters().to(ll)

    def world(self, frames=None):
        """The mixture in the world for the given frames: ``(log_weights (K,), Gaussian (*B, K))``.

        ``frames``: P frames (pose :class:`~tptorch.frames.Frame` or
        :class:`~tptorch.frames.LinearFrame`), each of batch shape ``()`` or a common ``(*B)``;
        each component's frame-local Gaussians are mapped to the world and multiplied over frames
        (:func:`tptorch.gaussian.product`). ``None`` with P = 1: the model itself (a plain GMM)."""
        from ..frames import mapped_product

        if len(self.batch_shape):
            raise ValueError("world: only for unbatched models (use select(...) first)")
        local = self.component_gaussians()  # (K, P)
        if frames is None:
            if self.n_frames != 1:
                raise ValueError(f"frames: a TP-GMM with {self.n_frames} frames needs {self.n_frames} frames "
                                 f"to be placed in the world")
            return self.log_weights, local[:, 0]
        frames = list(frames)
        if len(frames) != self.n_frames:
            raise ValueError(f"frames: expected {self.n_frames} frames (one per task parameter), got {len(frames)}")
        return self.log_weights, mapped_product([(f.unsqueeze(-1), local[:, p]) for p, f in enumerate(frames)])

    def sample(self, n: int, frames=None, generator: Optional[torch.Generator] = None):
        """``n`` samples of the world mixture for ``frames`` (see :meth:`world`): ``(samples
        (n, *B, A), components (n, *B))``."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n: expected a positive int (number of samples), got {n!r}")
        log_w, g = self.world(frames)
        B = g.batch_shape[:-1]
        nb = int(math.prod(B))
        k = torch.multinomial(log_w.exp().expand(nb, -1), n, replacement=True, generator=generator)  # (nb, n)
        k = k.T.reshape(n, *B)
        z = torch.randn(n, *B, self.manifold.dim, dtype=self.means.dtype, generator=generator)
        L = g.scale_tril  # (*B, K, D, D)
        Lk = torch.gather(L.expand(n, *L.shape), -3, k[..., None, None, None].expand(n, *B, 1, *L.shape[-2:])).squeeze(-3)
        mean = g.mean.expand(*B, *g.mean.shape[-2:])
        mk = torch.gather(mean.expand(n, *mean.shape), -2, k[..., None, None].expand(n, *B, 1, mean.shape[-1])).squeeze(-2)
        return self.manifold.exp(mk, (Lk @ z.unsqueeze(-1)).squeeze(-1)), k

    @classmethod
    def fit_select(cls, manifold: Manifold, x: Tensor, n_frames: int, candidates: Sequence[int], *,
                   restarts: int = 1, init: str = "time", phase: Optional[Tensor] = None,
                   criterion: str = "bic", max_iter: int = 100, tol: float = 1e-6, ridge: RidgeLike = None,
                   generator: Optional[torch.Generator] = None):
        """Fit every candidate number of components × ``restarts`` as ONE padded batch, keep the
        best by BIC (``criterion="bic"``, lowest wins; the only criterion offered here — held-out
        likelihood needs demonstrations, see :mod:`tptorch.skill`).

        Returns ``(model, report)``: the chosen unbatched model and a dict with ``candidates``,
        ``bic (C, restarts)``, ``loglik (C, restarts)`` (total), ``chosen_k``, ``history``.
        """
        if criterion != "bic":
            raise ValueError(f"criterion: TPGMM.fit_select supports 'bic', got {criterion!r}")
        cands = [int(k) for k in candidates]
        if not cands or min(cands) < 1:
            raise ValueError(f"candidates: expected positive ints, got {list(candidates)}")
        if init == "time" and restarts > 1:
            # Time-based starts are deterministic: restarts would be identical copies.
            restarts = 1
        C, Kmax = len(cands), max(cands)
        active = torch.arange(Kmax)[None, :] < torch.tensor(cands)[:, None]
        active = active[:, None, :].expand(C, restarts, Kmax).clone()
        model = cls(manifold, Kmax, n_frames, batch_shape=(C, restarts), active=active, dtype=x.dtype)
        model.fit(x, init=init, phase=phase, max_iter=max_iter, tol=tol, ridge=ridge, generator=generator)
        ll = model.log_prob(x).sum(-1)  # (C, R)
        scores = bic(ll, torch.tensor(cands)[:, None].expand(C, restarts), n_frames, manifold, x.shape[0])
        scores = torch.where(torch.isfinite(scores), scores, torch.full_like(scores, math.inf))
        best = int(scores.reshape(-1).argmin())
        c, r = divmod(best, restarts)
        chosen = model.select((c, r))
        report = {"candidates": cands, "bic": scores, "loglik": ll, "chosen_k": cands[c],
                  "chosen_restart": r, "history": model.history}
        return chosen, report


# ---------------------------------------------------------------------------------------------
# pure E/M steps (the Lightning wrapper calls these too)
# ---------------------------------------------------------------------------------------------


def _flat(model: TPGMM):
    R = int(math.prod(model.batch_shape))
    K, P = model.n_components, model.n_frames
    A, D = model.manifold.ambient_dim, model.manifold.dim
    return (R, K, P, A, D, model.log_weights.reshape(R, K), model.means.reshape(R, K, P, A),
            model.covs.reshape(R, K, P, D, D), model.active.reshape(R, K))


def component_log_prob(model: TPGMM, x: Tensor) -> Tensor:
    """log Π_p N(x_np | μ_kp, Σ_kp) for every component: ``x (N, P, A) -> (*b, N, K)``.

    Padded components get −inf. Curved manifolds: tangent vectors ``log(μ_kp, x_np)`` for all
    (batch, K, P, N) at once, whitened by the triangular inverse of the Cholesky factor.
    Flat manifolds: the quadratic form expanded, −½(x−μ)ᵀΛ(x−μ) = −½ xᵀΛx + xᵀΛμ − ½ μᵀΛμ, summed
    over frames in ONE matrix product of per-sample features [x xᵀ (upper triangle), x] of the
    data centred at its mean (the centring keeps the expansion's cancellation at the level of the
    data spread over the component width: harmless in float64).
    """
    R, K, P, A, D, _, mu, cov, active = _flat(model)
    fast = _compiled_logits(model, x, with_weights=False)
    if fast is not None:
        return fast.transpose(0, 1).reshape(*model.batch_shape, x.shape[0], K).contiguous()
    L = torch.linalg.cholesky(cov)  # (R, K, P, D, D)
    half_logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)  # (R, K, P)
    N = x.shape[0]
    if model.manifold.is_flat:
        centre, xc, quad, feats = _flat_features(x)  # (P, D), (N, P, D), (N, P, D(D+1)/2), (N, P F)
        mc = mu - centre  # (R, K, P, D)
        prec = torch.cholesky_inverse(L)
        prec_mu = (prec @ mc.unsqueeze(-1)).squeeze(-1)  # (R, K, P, D)
        iu = torch.triu_indices(D, D, device=x.device)
        # Off-diagonal entries appear twice in xᵀΛx.
        scale = torch.where(iu[0] == iu[1], -0.5, -1.0).to(x.dtype)
        w_quad = prec[..., iu[0], iu[1]] * scale  # (R, K, P, D(D+1)/2)
        weights = torch.cat([w_quad, prec_mu], -1)  # (R, K, P, F)
        weights = weights.permute(2, 3, 0, 1).reshape(-1, R * K)  # (P F, R K)
        const = (-0.5 * (prec_mu * mc).sum(-1) - half_logdet).sum(-1)  # (R, K)
        logp = (feats @ weights).reshape(N, R, K).transpose(0, 1) + const.unsqueeze(1)
        logp = logp - 0.5 * P * D * math.log(2 * math.pi)
    else:
        maha = _tangent_mahalanobis(model.manifold, x, mu, L, active)  # (R, K, P, N)
        logp = (-0.5 * maha - half_logdet.unsqueeze(-1)).sum(2) - 0.5 * P * D * math.log(2 * math.pi)
        logp = logp.transpose(1, 2)  # (R, N, K)
    logp = logp.masked_fill(~active[:, None, :], -math.inf)
    return logp.reshape(*model.batch_shape, N, K)


def _tangent_mahalanobis(manifold: Manifold, x: Tensor, mu: Tensor, L: Tensor, active: Tensor) -> Tensor:
    """|L⁻¹ log(μ, x)|² for x (N, P, A), μ (R, K, P, A), L (R, K, P, D, D) → (R, K, P, N)."""
    D = L.shape[-1]
    eye = torch.eye(D, dtype=L.dtype, device=L.device)
    L_inv = torch.linalg.solve_triangular(L, eye.expand_as(L), upper=False)
    v = _data_logs(manifold, mu, x, active)  # (R, K, P, N, D)
    z = v @ L_inv.transpose(-1, -2)  # rows: L⁻¹ v
    return (z * z).sum(-1)


_log_cache: dict = {}


def _data_logs(manifold: Manifold, mu: Tensor, x: Tensor, active: Tensor) -> Tensor:
    """``log(μ_rkp, x_np)`` for μ (R, K, P, A) and x (N, P, A) → (R, K, P, N, D), computed for
    the active components only (zeros for padded ones). The last result is kept: an E-step and
    the M-step after it need the same tangent vectors at the same means (read-only)."""
    R, K, P, A = mu.shape
    tracked = torch.is_grad_enabled() and (mu.requires_grad or x.requires_grad)
    key, owners = _log_key(manifold, mu, x, active)
    hit = _log_cache.get("entry")
    if not tracked and hit is not None and hit[0] == key and all(r() is o for r, o in zip(hit[2], owners)):
        return hit[1]
    xt = x.transpose(0, 1)  # (P, N, A)
    flat_active = active.reshape(R * K)
    from .. import _em_kernels

    if manifold.kernel_layout is not None and not tracked and _em_kernels.usable(mu, x):
        qa, qt, flat_a, flat_t, D = manifold.kernel_layout
        vt = torch.empty(R, K, P, D, x.shape[0], dtype=x.dtype)  # sample index last (the kernels' sums)
        _em_kernels.tangent_logs(x.permute(1, 2, 0).contiguous().numpy(), mu.reshape(R * K, P, A).contiguous().numpy(),
                                 flat_active.contiguous().numpy(), qa, qt, flat_a, flat_t, vt.view(R * K, P, D, -1).numpy())
        v = vt.transpose(-1, -2)
    elif bool(flat_active.all()):
        v = manifold.log(mu.unsqueeze(-2), xt)
    else:
        idx = flat_active.nonzero().squeeze(-1)
        v_active = manifold.log(mu.reshape(R * K, P, A)[idx].unsqueeze(-2), xt)  # (n_active, P, N, D)
        v = v_active.new_zeros(R * K, *v_active.shape[1:]).index_copy(0, idx, v_active).view(R, K, P, *v_active.shape[2:])
    if not tracked:
        _store_logs(manifold, mu, x, active, v)
    return v


def _log_key(manifold: Manifold, mu: Tensor, x: Tensor, active: Tensor):
    key = (repr(manifold), mu.data_ptr(), mu._version, tuple(mu.shape), x.data_ptr(), x._version, tuple(x.shape),
           active.data_ptr(), active._version)
    owners = tuple(t if t._base is None else t._base for t in (mu, x))  # views die, their bases persist
    return key, owners


def _store_logs(manifold: Manifold, mu: Tensor, x: Tensor, active: Tensor, v: Tensor) -> None:
    """Keep ``v = log(μ, x)`` as :func:`_data_logs`' last result for these exact tensors."""
    import weakref

    key, owners = _log_key(manifold, mu, x, active)
    _log_cache["entry"] = (key, v, tuple(weakref.ref(o) for o in owners))


_feature_cache: dict = {}


def _flat_features(x: Tensor):
    """Centre (P, D), centred data (N, P, D) and upper-triangular outer products (N, P, D(D+1)/2)
    of flat data ``x (N, P, D)``, and both concatenated per sample (N, P F); cached for the last tensor seen (EM reuses it every step)."""
    key = (id(x), x._version, x.data_ptr(), tuple(x.shape), x.dtype)
    hit = _feature_cache.get("entry")
    if hit is not None and hit[0] == key and hit[1]() is x:
        return hit[2]
    import weakref

    D = x.shape[-1]
    centre = x.mean(0)
    xc = x - centre
    iu = torch.triu_indices(D, D, device=x.device)
    quad = xc[..., iu[0]] * xc[..., iu[1]]
    out = (centre, xc, quad, torch.cat([quad, xc], -1).reshape(x.shape[0], -1))
    _feature_cache["entry"] = (key, weakref.ref(x), out)
    return out


def _flat_features_t(x: Tensor):
    """The compiled kernels' features of flat data ``x (N, P, D)``: the centre (P, D) and FT
    (G, N), per frame the upper triangle of x̃x̃ᵀ then x̃ (x̃ = x − centre), a row of ones, zero
    rows up to G, the next multiple of 4 (:func:`tptorch._em_kernels.flat_features`), as numpy
    arrays; cached for the last tensor seen (EM reuses it every step)."""
    key = (id(x), x._version, x.data_ptr(), tuple(x.shape), x.dtype)
    hit = _feature_t_cache.get("entry")
    if hit is not None and hit[0] == key and hit[1]() is x:
        return hit[2]
    import weakref

    from .. import _em_kernels

    N, P, D = x.shape
    xn = x.detach().contiguous().numpy()
    centre = xn.mean(0)
    G = P * (D * (D + 1) // 2 + D) + 1
    FT = np.empty((G + (-G) % 4, N))
    _em_kernels.flat_features(xn, centre, FT)
    out = (centre, FT)
    _feature_t_cache["entry"] = (key, weakref.ref(x), out)
    return out


_feature_t_cache: dict = {}


def _flat_numpy(model: TPGMM):
    """(R, K, P, D, log_w (R·K,), mu (R·K, P, D), cov (R·K, P, D, D), active (R·K,)) of a model on
    a flat manifold as C-contiguous numpy arrays (views where the buffers are contiguous), for the kernels."""
    b = model._buffers  # the buffers directly: this runs twice per EM iteration
    lw, mu, cov, act = b["log_weights"], b["means"], b["covs"], b["active"]
    K, P, D = lw.shape[-1], mu.shape[-2], cov.shape[-1]
    C = lw.numel()
    lw, mu, cov = (t.detach() if t.requires_grad else t for t in (lw, mu, cov))
    # C-contiguous copies where a buffer is not (a transposed or broadcast covariance): the kernels
    # are then compiled for one memory layout, not for each (every one takes seconds)
    return (C // K, K, P, D, lw.numpy().reshape(C), np.ascontiguousarray(mu.numpy().reshape(C, P, D)),
            np.ascontiguousarray(cov.numpy().reshape(C, P, D, D)), act.numpy().reshape(C))


def _flat_weights(model: TPGMM, x: Tensor, *, with_weights: bool):
    """(W (R·K, G), FT (G, N)) of :func:`tptorch._em_kernels.flat_e_weights` and
    :func:`_flat_features_t` for the compiled flat paths, or None where the kernels cannot stand in (autograd, dtype, disabled) or
    a covariance is not positive definite (the torch path then raises)."""
    from .. import _em_kernels

    b = model._buffers
    if not _em_kernels.usable(x, b["means"], b["covs"], b["log_weights"]):
        return None
    R, K, P, D, log_w, mu, cov, active = _flat_numpy(model)
    centre, FT = _flat_features_t(x)
    W = np.empty((R * K, FT.shape[0]))
    bad = _em_kernels.flat_e_weights(mu, cov, centre, log_w, active, with_weights, W)
    return None if bad >= 0 else (W, FT)


def _flat_logits(model: TPGMM, x: Tensor, *, with_weights: bool) -> Optional[Tensor]:
    """The flat manifolds' log-densities (plus log-weights when ``with_weights``) as
    ``(N, R, K)`` from the compiled weights of the quadratic form (:func:`tptorch._em_kernels.flat_e_weights`)
    and ONE product over the samples' features (:func:`tptorch._em_kernels.flat_logits`); None
    where the compiled kernels cannot stand in (see :func:`_flat_weights`)."""
    from .. import _em_kernels

    w = _flat_weights(model, x, with_weights=with_weights)
    if w is None:
        return None
    W, FT = w
    L = np.empty((W.shape[0], x.shape[0]))
    _em_kernels.flat_logits(W, FT, L)
    R, K = W.shape[0] // model.n_components, model.n_components
    return torch.from_numpy(L).T.view(x.shape[0], R, K)


#: (weakref to the last compiled flat E-step's responsibilities, their version, their
#: component-major buffer (R·K, N)): the M-step's operand when it gets that tensor unchanged.
_resp_cache: dict = {}


def _flat_e_step(model: TPGMM, x: Tensor):
    """:func:`e_step` on flat manifolds in one compiled call (the quadratic form's weights, the
    product over the features, the log-sum-exp and the responsibilities:
    :func:`tptorch._em_kernels.flat_e_step`), or None where the kernels cannot stand in, a
    covariance is not positive definite or a sample is impossible under every component (the
    torch path then raises or handles it).

    The responsibilities are computed component-major (``(R·K, N)``, the sample index last: the
    layout of the products over samples) and returned as a transposed view of that buffer,
    ``(*b, N, K)`` with strides ``(…, 1, N)``: the M-step reads them without a copy."""
    import weakref

    from .. import _em_kernels

    bufs = model._buffers
    lw = bufs["log_weights"]
    if not _em_kernels.usable(x, bufs["means"], bufs["covs"], lw):
        return None
    R, K, P, D, log_w, mu, cov, active = _flat_numpy(model)
    centre, FT = _flat_features_t(x)
    N = x.shape[0]
    b = tuple(lw.shape[:-1])
    L = np.empty((*b, K, N))  # allocated in the returned shapes: no torch view ops
    loglik = np.empty((*b, N))
    LC = L.reshape(R * K, N)
    bad_cov, bad_sample = _em_kernels.flat_e_step(mu, cov, centre, log_w, active, FT, K,
                                                  math.exp(NUMERICS.log_zero), LC, loglik.reshape(R, N))
    if bad_cov >= 0 or bad_sample >= 0:
        return None
    resp = torch.from_numpy(L).transpose(-1, -2)
    _resp_cache["entry"] = (weakref.ref(resp), resp._version, LC)
    return resp, torch.from_numpy(loglik)


def _curved_logits(model: TPGMM, x: Tensor, *, with_weights: bool) -> Optional[Tensor]:
    """Curved manifolds with a compiled layout (one S^3 factor): log-densities (plus log-weights
    when ``with_weights``) ``(N, R, K)`` from the tangent vectors of :func:`_data_logs` whitened in
    :func:`tptorch._em_kernels.tangent_log_density`; None where the kernels cannot stand in."""
    from .. import _em_kernels

    M = model.manifold
    if M.kernel_layout is None or not _em_kernels.usable(x, model.means, model.covs, model.log_weights):
        return None
    R, K, P, A, D, log_w, mu, cov, active = _flat(model)
    v = _data_logs(M, mu, x, active)  # (R, K, P, N, D)
    N = x.shape[0]
    logp = torch.empty(N, R * K, dtype=x.dtype)
    bad = _em_kernels.tangent_log_density(v.transpose(-1, -2).reshape(R * K, P, D, N).contiguous().numpy(), cov.reshape(R * K, P, D, D).contiguous().numpy(),
                                          log_w.reshape(-1).contiguous().numpy(), active.reshape(-1).contiguous().numpy(),
                                          with_weights, logp.numpy())
    if bad >= 0:
        return None
    return logp.view(N, R, K)


def _compiled_logits(model: TPGMM, x: Tensor, *, with_weights: bool) -> Optional[Tensor]:
    if model.manifold.is_flat:
        return _flat_logits(model, x, with_weights=with_weights)
    return _curved_logits(model, x, with_weights=with_weights)


def _compiled_e_step(model: TPGMM, x: Tensor):
    """:func:`e_step` with the compiled kernels: the same responsibilities in probability space
    (one exponential per entry; the floors give the same zeros), or None."""
    if model.manifold.is_flat:
        return _flat_e_step(model, x)
    logits = _compiled_logits(model, x, with_weights=True)
    if logits is None:
        return None
    top = logits.amax(-1, keepdim=True)  # (N, R, 1)
    if not math.isfinite(float(top.sum())):  # a sample impossible under every component: torch path
        return None
    p = logits.sub_(top).exp_()
    total = p.sum(-1, keepdim=True)
    loglik = (top + total.log()).squeeze(-1)
    resp = torch.threshold_(p.div_(total), math.exp(NUMERICS.log_zero), 0.0)
    b, N, K = model.batch_shape, x.shape[0], model.n_components
    if len(b):
        return resp.transpose(0, 1).reshape(*b, N, K), loglik.transpose(0, 1).reshape(*b, N)
    return resp.view(N, K), loglik.view(N)


def e_step(model: TPGMM, x: Tensor):
    """Responsibilities and per-sample log-likelihoods.

    Returns ``(resp (*b, N, K), loglik (*b, N))``: resp rows sum to 1 over the active components
    (padded ones exactly 0); log-responsibilities are clamped at ``NUMERICS.log_floor`` before
    ``exp``, and those below ``NUMERICS.log_zero`` give exactly 0.
    """
    fast = _compiled_e_step(model, x)
    if fast is not None:
        return fast
    logp = component_log_prob(model, x) + model.log_weights.unsqueeze(-2)
    loglik = torch.logsumexp(logp, -1)
    log_resp = (logp - loglik.unsqueeze(-1)).clamp(min=NUMERICS.log_floor)
    # Negligible responsibilities become exactly 0 (see NUMERICS.log_zero: no subnormals downstream).
    resp = torch.where(log_resp < NUMERICS.log_zero, 0.0, torch.exp(log_resp)) * model.active.unsqueeze(-2)
    return resp, loglik


def keep_converged(model: TPGMM, params: TPGMMParameters, done: Tensor) -> TPGMMParameters:
    """``params`` (e.g. from :func:`m_step`) except where ``done (*batch_shape)`` is True: those
    batch entries keep ``model``'s current parameters (they have converged)."""
    if not bool(done.any()):
        return params
    lw, mu, cov = params
    d = done.reshape(*done.shape, 1)
    return TPGMMParameters(torch.where(d, model.log_weights, lw),
                           torch.where(d[..., None, None], model.means, mu),
                           torch.where(d[..., None, None, None], model.covs, cov))


def m_step(model: TPGMM, x: Tensor, resp: Tensor, *, ridge: RidgeLike = None, warm_start: bool = True,
           mean_iterations: Optional[int] = None, tol: Optional[float] = None) -> TPGMMParameters:
    """Weighted maximum-likelihood parameters from responsibilities ``resp (*b, N, K)``.

    π_k = N_k / N with N_k = Σ_n r_nk (+10 ε, as scikit-learn, so an empty component does not
    divide by zero); μ_kp = the r_·k-weighted Fréchet mean of x_·p (on flat manifolds the weighted
    average; on curved ones Karcher iterations started from the current means when
    ``warm_start``, else from a closed-form start, until the step is below ``tol``, at most
    ``mean_iterations`` — default :data:`MEAN_ITERATIONS_PER_M_STEP` warm, NUMERICS.max_iterations cold); Σ_kp = Σ_n w_nk log(μ_kp, x_np) log(...)ᵀ + ridge
    (default :data:`REGULARIZATION`). Padded components keep their parameters.

    On R^n this is the exact M-step (EM never decreases the likelihood, up to the ridge, as in
    scikit-learn). On curved manifolds the weighted Karcher mean and the covariance in its
    tangent space are the standard tangent-space approximation of the maximiser, so with
    ``warm_start`` each (component, frame) Gaussian is replaced only where that does not lower
    its term of the EM objective (a generalised EM step): the log-likelihood never decreases,
    ridge included. Returns :class:`TPGMMParameters`; ``model`` is not modified.
    """
    from .. import _em_kernels

    M = model.manifold
    if M.is_flat:
        fast = _flat_m_step(model, x, resp, ridge)
        if fast is not None:
            return fast
    R, K, P, A, D, _, mu_old, cov_old, active = _flat(model)
    N = x.shape[0]
    resp = resp.reshape(R, N, K)
    Nk = resp.sum(1) + 10 * _EPS  # (R, K)
    w = (resp / Nk[:, None, :]).transpose(1, 2).contiguous()  # (R, K, N), rows sum to 1
    xt = x.transpose(0, 1)  # (P, N, A)
    if M.is_flat:
        # Weighted first and second moments as two matrix products on centred data.
        centre, xc, quad, _ = _flat_features(x)
        wf = w.reshape(R * K, N)
        m1 = (wf @ xc.reshape(N, P * D)).reshape(R, K, P, D)
        m2 = (wf @ quad.reshape(N, -1)).reshape(R, K, P, -1)
        wsum = (resp.sum(1) / Nk)[..., None, None]  # (R, K, 1, 1), 1 up to the 10 ε
        mc = m1 / wsum
        iu = torch.triu_indices(D, D, device=x.device)
        cov = torch.zeros(R, K, P, D, D, dtype=x.dtype, device=x.device)
        cov[..., iu[0], iu[1]] = m2
        cov[..., iu[1], iu[0]] = m2
        cov = cov - wsum.unsqueeze(-1) * mc.unsqueeze(-1) * mc.unsqueeze(-2)
        mu = mc + centre
    else:
        wp = w.unsqueeze(2).expand(R, K, P, N)
        if warm_start:
            mu = mu_old
        else:
            mu = initial_mean(M, xt.expand(R, K, P, N, A), wp)
        if mean_iterations is not None:
            max_iter = mean_iterations
        else:
            max_iter = MEAN_ITERATIONS_PER_M_STEP if warm_start else NUMERICS.max_iterations
        tol = NUMERICS.iteration_tolerance if tol is None else tol
        v_start = _data_logs(M, mu, x, active)  # (R, K, P, N, D); the E-step's when warm
        v = v_start
        moments = _compiled_moments if _em_kernels.usable(w, v_start) else _torch_moments
        step, scatter_start = moments(w, v_start)
        for it in range(max_iter):
            if it:
                step = moments(w, v)[0]
            mu = M.exp(mu, step)
            v = _data_logs(M, mu, x, active)
            if float(step.abs().amax()) < tol:
                break
        scatter = moments(w, v)[1] if max_iter else scatter_start
        cov = scatter
    r = _resolve_ridge(ridge, M, cov)
    cov = cov + torch.diag_embed(r.expand(*cov.shape[:-1]))
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    if not M.is_flat and warm_start:
        # Generalised EM: the Karcher step and a ridge make this M-step approximate, so keep a
        # (component, frame)'s new Gaussian only where it does not lower its term of the EM
        # objective Q; elsewhere keep the old one. Then Q never decreases, hence neither does
        # the log-likelihood. Per unit responsibility the term is -log det Σ - tr(Σ⁻¹ S) (+ const),
        # S the weighted scatter of the data in the tangent space at the mean.
        scatter_old = scatter_start
        better = _gaussian_term(cov, scatter) >= _gaussian_term(cov_old, scatter_old)
        mu = torch.where(better[..., None], mu, mu_old)
        cov = torch.where(better[..., None, None], cov, cov_old)
    log_w = torch.log(Nk / N)
    act = active
    log_w = torch.where(act, log_w, torch.full_like(log_w, -math.inf))
    mu = torch.where(act[:, :, None, None], mu, mu_old)
    cov = torch.where(act[:, :, None, None, None], cov, cov_old)
    b = model.batch_shape
    mu_out = M.canonicalize(mu).reshape(*b, K, P, A)
    if not M.is_flat and M.kernel_layout is not None and _em_kernels.usable(mu_out, x):
        # The next E-step's tangent vectors, log(new means, x), are at hand: v where a
        # (component, frame) took its new Gaussian, v_start where it kept the old one (padded
        # components: zeros in both). The compiled log is exactly invariant to the sign the
        # canonicalisation picks for a quaternion (it folds onto w ≥ 0 itself).
        if warm_start and not bool(better.all()):
            vt = v.transpose(-1, -2).contiguous()  # the kernel's buffer (sample index last): no copy
            if vt.data_ptr() == v_start.data_ptr():  # no Karcher step taken: do not overwrite v_start
                vt = vt.clone()
            _em_kernels.keep_blocks((~better).reshape(R * K, P).contiguous().numpy(),
                                    v_start.transpose(-1, -2).reshape(R * K, P, D, N).contiguous().numpy(),
                                    vt.view(R * K, P, D, N).numpy())
            v = vt.transpose(-1, -2)
        _store_logs(M, mu_out.reshape(R, K, P, A), x, active, v)
    return TPGMMParameters(log_w.reshape(*b, K), mu_out, cov.reshape(*b, K, P, D, D))


def _flat_m_step(model: TPGMM, x: Tensor, resp: Tensor, ridge: RidgeLike) -> Optional[TPGMMParameters]:
    """:func:`m_step` on flat manifolds with the compiled kernels: the weighted sums of the
    features in ONE product over the samples, then the moments, ridge and weights
    (:func:`tptorch._em_kernels.flat_m_step`); None where the kernels cannot stand in."""
    from .. import _em_kernels

    bufs = model._buffers
    if not _em_kernels.usable(x, resp, bufs["means"], bufs["covs"]):
        return None
    R, K, P, D, _, mu_old, cov_old, active = _flat_numpy(model)
    N = x.shape[0]
    centre, FT = _flat_features_t(x)
    hit = _resp_cache.get("entry")
    if hit is not None and hit[0]() is resp and hit[1] == resp._version:
        RT = hit[2]  # the compiled E-step's own buffer
    else:  # component-major (R·K, N): a view for the E-step's layout, else a copy
        RT = resp.detach().reshape(R, N, K).transpose(1, 2).contiguous().numpy().reshape(R * K, N)
    if isinstance(ridge, float) and ridge >= 0.0:  # the common case without torch's checks
        ridge_n = np.full(D, ridge)
    else:
        ridge_n = _resolve_ridge(ridge, model.manifold, x).contiguous().numpy()
    b = tuple(bufs["log_weights"].shape[:-1])
    log_w = np.empty((*b, K))  # allocated in the returned shapes: no torch view ops
    mu = np.empty((*b, K, P, D))
    cov = np.empty((*b, K, P, D, D))
    _em_kernels.flat_m_step(RT, FT, centre, ridge_n, float(N), mu_old, cov_old, active, log_w.reshape(R * K),
                            mu.reshape(R * K, P, D), cov.reshape(R * K, P, D, D))
    return TPGMMParameters(torch.from_numpy(log_w), torch.from_numpy(mu), torch.from_numpy(cov))


def _torch_moments(w: Tensor, v: Tensor):
    """(Σ_n w_n v_n, Σ_n w_n v_n v_nᵀ) for w (R, K, N), v (R, K, P, N, D) → (R, K, P, D), (R, K, P, D, D)."""
    wp = w.unsqueeze(2).expand(*v.shape[:-1])
    return (wp.unsqueeze(-2) @ v).squeeze(-2), (wp.unsqueeze(-1) * v).transpose(-1, -2) @ v


def _compiled_moments(w: Tensor, v: Tensor):
    """:func:`_torch_moments` in :func:`tptorch._em_kernels.weighted_moments` (one pass over v)."""
    from .. import _em_kernels

    R, K, P, N, D = v.shape
    first = torch.empty(R, K, P, D, dtype=v.dtype)
    second = torch.empty(R, K, P, D, D, dtype=v.dtype)
    _em_kernels.weighted_moments(w.reshape(R * K, N).contiguous().numpy(),
                                 v.transpose(-1, -2).reshape(R * K, P, D, N).contiguous().numpy(),
                                 first.view(R * K, P, D).numpy(), second.view(R * K, P, D, D).numpy())
    return first, second


def _gaussian_term(cov: Tensor, scatter: Tensor) -> Tensor:
    """-log det Σ - tr(Σ⁻¹ S) for batches of covariances and scatter matrices ``(..., D, D)``
    (the expected Gaussian log-density per unit weight, up to constants)."""
    L, info = torch.linalg.cholesky_ex(cov)
    logdet = 2.0 * torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
    tr = torch.diagonal(torch.cholesky_solve(scatter, L), dim1=-2, dim2=-1).sum(-1)
    return torch.where(info == 0, -logdet - tr, torch.full_like(logdet, -math.inf))


def n_free_parameters(n_components: Tensor, n_frames: int, manifold: Manifold) -> Tensor:
    """Free parameters of a TP-GMM: (K − 1) priors + K·P·(D + D(D+1)/2)."""
    D = manifold.dim
    return (n_components - 1) + n_components * n_frames * (D + D * (D + 1) // 2)


def bic(total_loglik: Tensor, n_components: Tensor, n_frames: int, manifold: Manifold, n_samples: int) -> Tensor:
    """Bayesian information criterion −2 log L + n_params log N (lower is better)."""
    return -2.0 * total_loglik + n_free_parameters(n_components, n_frames, manifold).to(total_loglik) * math.log(n_samples)


def _kmeans_labels(manifold: Manifold, x: Tensor, active: Tensor, generator: Optional[torch.Generator],
                   n_iter: int = 10) -> Tensor:
    """k-means++ then Lloyd, batched over R entries with their own active counts → labels (R, N)."""
    R, K = active.shape
    N = x.shape[0]
    feats = manifold.canonicalize(x).reshape(N, -1)
    std = feats.std(0, unbiased=False)
    feats = (feats - feats.mean(0)) / torch.where(std > 1e-12, std, torch.ones_like(std))
    F = feats.expand(R, N, feats.shape[-1])
    centres = torch.empty(R, K, feats.shape[-1], dtype=x.dtype, device=x.device)
    first = torch.randint(N, (R,), generator=generator, device=x.device)
    centres[:, 0] = feats[first]
    d2 = ((F - centres[:, :1]) ** 2).sum(-1)  # (R, N)
    for k in range(1, K):  # seeding: one draw per component, batched over restarts
        probs = d2 / d2.sum(-1, keepdim=True).clamp_min(1e-300)
        probs = torch.where(probs.sum(-1, keepdim=True) > 0, probs, torch.full_like(probs, 1.0 / N))
        pick = torch.multinomial(probs, 1, generator=generator).squeeze(1)
        centres[:, k] = feats[pick]
        d2 = torch.minimum(d2, ((F - centres[:, k:k + 1]) ** 2).sum(-1))
    big = torch.tensor(math.inf, dtype=x.dtype)
    for _ in range(n_iter):
        dist = torch.cdist(F, centres) ** 2  # (R, N, K)
        dist = torch.where(active[:, None, :], dist, big)
        labels = dist.argmin(-1)
        onehot = torch.nn.functional.one_hot(labels, K).to(x.dtype)
        counts = onehot.sum(1)  # (R, K)
        new = onehot.transpose(1, 2) @ F / counts.clamp_min(1)[..., None]
        centres = torch.where(counts[..., None] > 0, new, centres)
    return labels


def timed_fit(model: TPGMM, x: Tensor, **kw):
    """Fit and return (model, seconds) — a convenience for benchmarks."""
    t0 = time.perf_counter()
    model.fit(x, **kw)
    return model, time.perf_counter() - t0


def demonstration_phase(lengths: Sequence[int], dtype=torch.float64, device=None) -> Tensor:
    """Each sample's position in time within its own demonstration, in [0, 1): for demonstrations
    of ``lengths`` T_1, …, T_M concatenated, ``t / T_m`` for t = 0..T_m−1 → ``(Σ T_m,)``."""
    return torch.cat([torch.arange(int(T), dtype=dtype, device=device) / int(T) for T in lengths])
