"""A Gaussian mixture model with the scikit-learn interface, on R^n or any tptorch manifold.

:class:`GMM` is a TP-GMM with one frame (the identity): the same batched EM
(:mod:`tptorch.models.tp_gmm`), so it fits on ``Euclidean(n)`` exactly as scikit-learn's
``GaussianMixture(covariance_type="full")`` does, and on curved manifolds (S^3, poses) with
Riemannian Gaussians. ``fit`` returns ``self``; ``n_init`` restarts run as ONE batched EM;
inputs may be numpy arrays or tensors of any float dtype, shaped ``(N, A)``. Results are float64
tensors (``.numpy()`` for arrays).

Differences from scikit-learn worth knowing: the k-means start is k-means++ seeding and 10 Lloyd
iterations on standardised coordinates (batched over restarts); ``init="time"`` (components
cut along the time order of the samples, per demonstration with ``lengths=``) is offered too.
``weights_init``, ``means_init`` and ``precisions_init`` start EM from given parameters, as in
scikit-learn, and may carry one start per restart (a leading ``n_init`` dimension): from the same
start the EM iterates are scikit-learn's (the tests check this). Stopping follows scikit-learn
too: after the E-step whose log-likelihood changed by less than ``tol``, one more M-step.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import Tensor

from ..manifolds import Euclidean, Manifold
from .tp_gmm import TPGMM

__all__ = ["GMM"]


class GMM:
    """Gaussian mixture with full covariances.

    Parameters
    ----------
    n_components : int — K.
    manifold : Manifold, optional — where the samples live (default ``Euclidean(A)`` from the
        data of the first :meth:`fit`).
    n_init : int — restarts (fitted as one batch; the best final log-likelihood wins).
    init : "kmeans" (default) or "time".
    max_iter, tol — EM stops when the mean log-likelihood per sample changes by less than ``tol``
        (scikit-learn's default 1e-3) or after ``max_iter`` iterations.
    reg_covar : float — ridge on every covariance's diagonal (tangent units squared; scikit-learn's
        default 1e-6).
    random_state : int or torch.Generator, optional — seeds the k-means starts.
    weights_init, means_init, precisions_init : array-like, optional — start EM from these
        (all three together), shaped ``(K,)``, ``(K, A)``, ``(K, D, D)`` (scikit-learn's), or with a
        leading ``n_init`` dimension for one start per restart.

    Attributes after :meth:`fit`: ``weights_ (K,)``, ``means_ (K, A)``, ``covariances_ (K, D, D)``,
    ``converged_``, ``n_iter_``, ``lower_bound_`` (final mean log-likelihood per sample),
    ``model_`` (the underlying one-frame :class:`~tptorch.models.tp_gmm.TPGMM`).
    """

    def __init__(self, n_components: int = 1, *, manifold: Optional[Manifold] = None, n_init: int = 1,
                 init: str = "kmeans", max_iter: int = 100, tol: float = 1e-3, reg_covar: float = 1e-6,
                 random_state=None, weights_init=None, means_init=None, precisions_init=None):
        if isinstance(n_components, bool) or not isinstance(n_components, int) or n_components < 1:
            raise ValueError(f"n_components: expected a positive int, got {n_components!r}")
        if isinstance(n_init, bool) or not isinstance(n_init, int) or n_init < 1:
            raise ValueError(f"n_init: expected a positive int (number of restarts), got {n_init!r}")
        if init not in ("kmeans", "time"):
            raise ValueError(f"init: expected 'kmeans' or 'time', got {init!r}")
        if init == "time" and n_init > 1:
            raise ValueError("n_init: init='time' is deterministic, restarts would be identical; use n_init=1 "
                             "or init='kmeans'")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
            raise ValueError(f"max_iter: expected a non-negative int (EM iterations; 0 keeps the start), "
                             f"got {max_iter!r}")
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol >= 0:
            raise ValueError(f"tol: expected a non-negative float, got {tol!r}")
        if not (isinstance(reg_covar, (int, float)) and reg_covar >= 0):
            raise ValueError(f"reg_covar: expected a non-negative float, got {reg_covar!r}")
        if manifold is not None and not isinstance(manifold, Manifold):
            raise TypeError(f"manifold: expected a tptorch Manifold, got {type(manifold).__name__}")
        self.n_components = n_components
        self.manifold = manifold
        self.n_init = n_init
        self.init = init
        self.max_iter = max_iter
        self.tol = tol
        self.reg_covar = reg_covar
        self.random_state = random_state
        given = [v is not None for v in (weights_init, means_init, precisions_init)]
        if any(given) and not all(given):
            raise ValueError("weights_init, means_init, precisions_init: give all three (a complete start) or none")
        self.weights_init, self.means_init, self.precisions_init = weights_init, means_init, precisions_init
        self.model_: Optional[TPGMM] = None

    def __repr__(self) -> str:
        return (f"GMM(n_components={self.n_components}, manifold={self.manifold}, n_init={self.n_init}, "
                f"init={self.init!r})")

    # -- fitting ------------------------------------------------------------------------------
    def _generator(self) -> Optional[torch.Generator]:
        r = self.random_state
        if r is None or isinstance(r, torch.Generator):
            return r
        if isinstance(r, bool) or not isinstance(r, int):
            raise ValueError(f"random_state: expected None, an int seed or a torch.Generator, got {r!r}")
        return torch.Generator().manual_seed(r)

    def fit(self, X, lengths: Optional[Sequence[int]] = None) -> "GMM":
        """EM on samples ``X (N, A)`` (numpy or torch). ``lengths``: samples per demonstration,
        for ``init="time"`` on concatenated demonstrations. Returns ``self``."""
        x = _as_samples(X)
        if self.manifold is None:
            self.manifold = Euclidean(int(x.shape[-1]))
        if self.means_init is not None:
            return self._fit_from_start(x)
        model = TPGMM(self.manifold, self.n_components, 1)
        if self.init == "time" and lengths is None:
            lengths = [x.shape[0]]  # one demonstration: say so, TPGMM warns otherwise
        model.fit(x, init=self.init, lengths=lengths if self.init == "time" else None, max_iter=self.max_iter,
                  tol=self.tol, ridge=float(self.reg_covar), generator=self._generator(), n_init=self.n_init)
        return self._finish(model, x)

    def _start(self):
        """The given start as (log_weights (R, K), means (R, K, 1, A), covs (R, K, 1, D, D)), R restarts."""
        K, M = self.n_components, self.manifold
        A, D = M.ambient_dim, M.dim
        w = torch.as_tensor(self.weights_init, dtype=torch.float64)
        mu = torch.as_tensor(self.means_init, dtype=torch.float64)
        prec = torch.as_tensor(self.precisions_init, dtype=torch.float64)
        batched = w.dim() == 2
        R = int(w.shape[0]) if batched else 1
        shapes = (((R, K), (R, K, A), (R, K, D, D)) if batched else ((K,), (K, A), (K, D, D)))
        for name, t, shape in (("weights_init", w, shapes[0]), ("means_init", mu, shapes[1]),
                               ("precisions_init", prec, shapes[2])):
            if tuple(t.shape) != shape:
                raise ValueError(f"{name}: expected shape {shape} (K = {K}, {M}"
                                 f"{', one start per restart' if batched else ''}), got {tuple(t.shape)}")
        if batched and R != self.n_init:
            raise ValueError(f"weights_init: {R} starts given for n_init={self.n_init}; give n_init starts "
                             f"(a leading dimension) or one start with n_init=1")
        if not batched and self.n_init != 1:
            raise ValueError(f"n_init: one given start would make {self.n_init} identical restarts; give "
                             f"weights_init (n_init, K), means_init (n_init, K, A), precisions_init "
                             f"(n_init, K, D, D) or n_init=1")
        if bool((w < 0).any()) or not torch.allclose(w.sum(-1), torch.ones((), dtype=w.dtype), atol=1e-6):
            raise ValueError("weights_init: expected non-negative weights summing to 1 (per start)")
        L, info = torch.linalg.cholesky_ex(prec)
        if bool((info != 0).any()):
            raise ValueError("precisions_init: expected symmetric positive definite matrices")
        cov = torch.cholesky_inverse(L)
        cov = 0.5 * (cov + cov.transpose(-1, -2))
        M.check_point(mu, "means_init")
        return w.log().reshape(R, K), mu.reshape(R, K, 1, A), cov.reshape(R, K, 1, D, D), R

    def _fit_from_start(self, x: Tensor) -> "GMM":
        from .tp_gmm import TPGMMParameters

        lw, mu, cov, R = self._start()
        batch = TPGMM(self.manifold, self.n_components, 1, batch_shape=(R,))
        batch.set_parameters(TPGMMParameters(lw, mu, cov))
        batch.fit(x.unsqueeze(1), init=None, max_iter=self.max_iter, tol=self.tol, ridge=float(self.reg_covar))
        final = batch.history[-1]
        best = int(torch.where(torch.isfinite(final), final, torch.full_like(final, -math.inf)).argmax())
        model = batch.select(best)
        model.history = batch.history[:, best]
        model.restart_scores = final
        return self._finish(model, x)

    def _finish(self, model: TPGMM, x: Tensor) -> "GMM":
        from .tp_gmm import e_step, m_step

        self.model_ = model
        h = model.history
        # the first E-step whose change met tol (a restart that converged early keeps recording
        # its final value while the others of the batch go on)
        met = ((h[1:] - h[:-1]).abs() < self.tol).nonzero()
        self.converged_ = bool(met.numel())
        self.n_iter_ = int(met[0, 0]) + 1 if self.converged_ else int(h.shape[0]) - 1
        self.lower_bound_ = float(h[self.n_iter_])
        if self.converged_:
            # scikit-learn's loop M-steps once more after the E-step that met tol (same iterates)
            resp, _ = e_step(model, x.unsqueeze(1))
            model.set_parameters(m_step(model, x.unsqueeze(1), resp, ridge=float(self.reg_covar)), validate=False)
            self.n_iter_ += 1  # M-steps, as scikit-learn counts
        return self

    @classmethod
    def from_parameters(cls, weights, means, covariances, *, manifold: Optional[Manifold] = None) -> "GMM":
        """A fitted GMM from given parameters ``weights (K,)``, ``means (K, A)``, ``covariances
        (K, D, D)`` (numpy or torch; e.g. another library's fit)."""
        from .tp_gmm import TPGMMParameters

        w = torch.as_tensor(weights, dtype=torch.float64)
        mu = torch.as_tensor(means, dtype=torch.float64)
        cov = torch.as_tensor(covariances, dtype=torch.float64)
        if w.dim() != 1 or bool((w < 0).any()) or abs(float(w.sum()) - 1.0) > 1e-6:
            raise ValueError(f"weights: expected K non-negative values summing to 1, got shape {tuple(w.shape)}")
        if mu.dim() != 2 or mu.shape[0] != w.shape[0]:
            raise ValueError(f"means: expected shape ({w.shape[0]}, A), got {tuple(mu.shape)}")
        out = cls(int(w.shape[0]), manifold=manifold or Euclidean(int(mu.shape[1])))
        model = TPGMM(out.manifold, out.n_components, 1)
        model.set_parameters(TPGMMParameters(w.log(), mu[:, None], cov[:, None]))
        out.model_ = model
        out.n_iter_, out.lower_bound_, out.converged_ = 0, float("nan"), True
        return out

    def fit_predict(self, X) -> Tensor:
        return self.fit(X).predict(X)

    # -- fitted parameters --------------------------------------------------------------------
    def _fitted(self) -> TPGMM:
        if self.model_ is None:
            raise RuntimeError("GMM: not fitted yet; call fit(X) first")
        return self.model_

    @property
    def weights_(self) -> Tensor:
        return self._fitted().log_weights.exp()

    @property
    def means_(self) -> Tensor:
        return self._fitted().means[:, 0]

    @property
    def covariances_(self) -> Tensor:
        return self._fitted().covs[:, 0]

    def gaussians(self):
        """The components as one :class:`~tptorch.gaussian.Gaussian` batch ``(K,)``."""
        return self._fitted().component_gaussians()[:, 0]

    # -- inference ----------------------------------------------------------------------------
    def _x(self, X) -> Tensor:
        return _as_samples(X).unsqueeze(1)

    def predict_proba(self, X) -> Tensor:
        """Posterior component probabilities ``(N, K)``."""
        return self._fitted().predict_proba(self._x(X))

    def predict(self, X) -> Tensor:
        """Most probable component of each sample ``(N,)``."""
        return self.predict_proba(X).argmax(-1)

    def score_samples(self, X) -> Tensor:
        """log p(x_n) of each sample ``(N,)``."""
        return self._fitted().log_prob(self._x(X))

    def score(self, X) -> float:
        """Mean log-likelihood per sample."""
        return float(self.score_samples(X).mean())

    def n_parameters(self) -> int:
        return int(self._fitted().n_parameters())

    def bic(self, X) -> float:
        """−2 log L + n_params log N (lower is better)."""
        return float(self._fitted().bic(self._x(X)))

    def aic(self, X) -> float:
        """−2 log L + 2 n_params (lower is better)."""
        return float(self._fitted().aic(self._x(X)))

    def sample(self, n_samples: int = 1, generator: Optional[torch.Generator] = None):
        """``(X (n, A), components (n,))`` drawn from the fitted mixture."""
        return self._fitted().sample(n_samples, generator=generator)


def _as_samples(X) -> Tensor:
    if isinstance(X, Tensor):
        x = X
    else:
        import numpy as np

        try:
            x = torch.from_numpy(np.asarray(X, dtype=np.float64))
        except (TypeError, ValueError):
            raise TypeError(f"X: expected an array or tensor (N, A), got {type(X).__name__}") from None
    x = x.to(torch.float64)
    if x.dim() == 1:
        raise ValueError(f"X: expected shape (N, A) (samples × coordinates), got {tuple(x.shape)}; "
                         "reshape a single feature with X.reshape(-1, 1)")
    if x.dim() != 2:
        raise ValueError(f"X: expected shape (N, A) (samples × coordinates), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError("X: contains NaN or inf")
    return x
