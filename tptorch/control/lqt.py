"""Finite-horizon linear-quadratic tracking (LQT) by a backward Riccati recursion.

Minimises  Σ_{t=0}^{T-1} (z_t − z̄_t)ᵀ Q_t (z_t − z̄_t) + Σ_{t=0}^{T-2} u_tᵀ R u_t
subject to z_{t+1} = A z_t + B u_t from a given z_0. With the value function
V_t(z) = zᵀ P_t z − 2 zᵀ p_t + const:

    K_t = (R + Bᵀ P_{t+1} B)⁻¹ Bᵀ P_{t+1} A
    P_t = Q_t + Aᵀ P_{t+1} (A − B K_t),        p_t = Q_t z̄_t + (A − B K_t)ᵀ p_{t+1}
    u_t = −K_t z_t + (R + Bᵀ P_{t+1} B)⁻¹ Bᵀ p_{t+1}.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch
from torch import Tensor


def double_integrator(dim: int, dt: float, dtype=torch.float64) -> tuple[Tensor, Tensor]:
    """``A (2d, 2d)``, ``B (2d, d)`` of a discrete double integrator: state (x, ẋ), input ẍ."""
    I = torch.eye(dim, dtype=dtype)
    Z = torch.zeros(dim, dim, dtype=dtype)
    A = torch.cat([torch.cat([I, dt * I], 1), torch.cat([Z, I], 1)], 0)
    B = torch.cat([0.5 * dt * dt * I, dt * I], 0)
    return A, B


def lqt(A: Tensor, B: Tensor, Q: Tensor, targets: Tensor, R: Tensor, z0: Tensor) -> tuple[Tensor, Tensor]:
    """Optimal states ``(T, n)`` and inputs ``(T-1, m)`` of the LQT problem above.

    ``Q (T, n, n)`` positive semi-definite, ``targets (T, n)``, ``R (m, m)`` positive definite,
    ``z0 (n,)``.
    """
    T, n = targets.shape
    if Q.shape != (T, n, n):
        raise ValueError(f"Q: expected shape ({T}, {n}, {n}), got {tuple(Q.shape)}")
    P = Q[-1]
    p = Q[-1] @ targets[-1]
    gains, offsets = [None] * (T - 1), [None] * (T - 1)
    for t in range(T - 2, -1, -1):
        S = R + B.T @ P @ B
        K = torch.linalg.solve(S, B.T @ P @ A)
        k = torch.linalg.solve(S, B.T @ p)
        gains[t], offsets[t] = K, k
        Acl = A - B @ K
        P = Q[t] + A.T @ P @ Acl
        P = 0.5 * (P + P.T)
        p = Q[t] @ targets[t] + Acl.T @ p
    z = [z0]
    u = []
    for t in range(T - 1):
        ut = -gains[t] @ z[-1] + offsets[t]
        u.append(ut)
        z.append(A @ z[-1] + B @ ut)
    return torch.stack(z), torch.stack(u) if u else z0.new_zeros(0, B.shape[1])


# ---------------------------------------------------------------------------------------------
# tracking a sequence of Gaussians on a manifold, and reproduction for any TP-HSMM
# ---------------------------------------------------------------------------------------------

#: ``timing="auto"`` of :func:`reproduce` tracks the state marginals when the median coefficient of
#: variation (std / mean) of the states' durations exceeds this, else the Viterbi sequence.
TIMING_CV_THRESHOLD = 0.14

#: Default smoothing time of :func:`track_gaussians`, as a fraction of the mean time spent in a
#: state along the tracked sequence (see :func:`default_control_cost`).
CONTROL_TIME_FRACTION = 0.2


#: Default smoothing time of :func:`track_state_gaussians` (models of position AND velocity), as a
#: fraction of the mean time spent in a state (see :func:`default_velocity_control_cost`).
VELOCITY_CONTROL_TIME_FRACTION = 0.02


class Tracking(NamedTuple):
    """``states (T, A)`` on the manifold, ``velocities (T, D)`` (tangent at the chart's base,
    units per second), the HSMM ``state_sequence (T,)`` tracked, and the control cost used."""

    states: Tensor
    velocities: Tensor
    state_sequence: Tensor
    control_cost: float


def default_control_cost(precisions: Tensor, state_sequence: Tensor, dt: float,
                         time_fraction: Optional[float] = None) -> float:
    """The control cost r of :func:`track_gaussians` (R = r I) by a scale-free rule.

    For a double integrator tracking a target with precision q at control cost r, the closed loop
    has natural frequency (q / r)^¼, i.e. it smooths over a time τ = (r / q)^¼. The rule sets τ
    to ``time_fraction`` of the mean time spent in a state along ``state_sequence`` (in seconds:
    steps × ``dt``) and q to the mean diagonal of the tracked precisions, so r = q̄ τ⁴. It depends
    neither on the units of the data nor on the sampling rate, only on how long the model stays
    in each state: the reference settles on each Gaussian within a fifth of its stay and blends
    into the next one instead of jumping (0.2 was chosen on LASA shapes; 0.15-0.25 give RMSEs
    within a few per cent of each other there, 0.05 or 0.5 are clearly worse).
    """
    if time_fraction is None:
        time_fraction = CONTROL_TIME_FRACTION
    seq = state_sequence
    changes = int((seq[1:] != seq[:-1]).sum()) + 1
    mean_stay = seq.shape[0] / changes * dt
    q = float(precisions[seq].diagonal(dim1=-2, dim2=-1).mean())
    tau = time_fraction * mean_stay
    return q * tau ** 4


def default_velocity_control_cost(precisions: Tensor, state_sequence: Tensor, dt: float,
                                  time_fraction: Optional[float] = None) -> float:
    """The control cost r of :func:`track_state_gaussians` (R = r I) by a scale-free rule.

    There the targets are Gaussians on (position, velocity), tracked with their full precision.
    A double integrator tracking a velocity with precision q_v at acceleration cost r follows it
    with the time constant τ = (r / q_v)^½. The rule sets τ to ``time_fraction`` of the mean time
    spent in a state along ``state_sequence`` (steps × ``dt``) and q_v to the mean of the
    velocity diagonal of the tracked precisions: r = q̄_v τ². Like :func:`default_control_cost`
    it depends neither on the data's units nor on the sampling rate. The velocity targets already
    carry the demonstrated smoothness, so the loop can be tight: 0.02 (chosen on LASA, where
    0.003-0.02 give the same RMSE within 0.2 % and 0.1 is clearly worse).
    """
    if time_fraction is None:
        time_fraction = VELOCITY_CONTROL_TIME_FRACTION
    seq = state_sequence
    changes = int((seq[1:] != seq[:-1]).sum()) + 1
    mean_stay = seq.shape[0] / changes * dt
    d = precisions.shape[-1] // 2
    q = float(precisions[seq][:, d:, d:].diagonal(dim1=-2, dim2=-1).mean())
    tau = time_fraction * mean_stay
    return q * tau ** 2


def state_marginals(dynamics, horizon: int, final_state: Optional[int] = None,
                    max_duration: Optional[int] = None) -> Tensor:
    """Observation-free state marginals of an HSMM given the length of the whole sequence:
    ``γ (horizon, K)``, γ_t(i) = p(s_t = i | the sequence starts in the model's initial
    distribution, its last segment ends exactly at ``horizon`` [in ``final_state``]).

    The forward probability of entering state i at step s (E_s(i)), the backward probability of
    finishing the sequence after a segment of i ending at e (β_e(i)) and the duration probability
    p_i(e − s + 1) give every segment's posterior; γ_t(i) sums those covering t. Unlike the
    Viterbi sequence (the single most likely segmentation, each state held for about its mean
    duration) γ spreads each state over the steps where, given the durations' spread, it may be
    active; it is the HSMM's counterpart of GMR's time-conditioned responsibilities.
    """
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon: expected a positive int (time steps), got {horizon!r}")
    T = horizon
    K = dynamics.n_states
    if final_state is not None and (isinstance(final_state, bool) or not isinstance(final_state, int)
                                    or not 0 <= final_state < K):
        raise ValueError(f"final_state: expected an int in 0..{K - 1} or None, got {final_state!r}")
    D_full = int(max_duration) if max_duration is not None else dynamics.max_duration
    D = min(D_full, T)
    logp = dynamics.log_duration_probabilities(D_full)[:, :D]  # (K, D), renormalised as in Viterbi
    log_a = dynamics.log_transition
    log_pi = dynamics.log_initial
    neg = torch.tensor(-math.inf, dtype=torch.float64)
    # forward: enter[s, i] (segment of i starts at s), end[e, i] (segment of i ends at e)
    enter = torch.full((T + 1, K), -math.inf, dtype=torch.float64)
    end = torch.full((T, K), -math.inf, dtype=torch.float64)
    enter[0] = log_pi
    for e in range(T):
        d = torch.arange(1, min(D, e + 1) + 1)
        end[e] = torch.logsumexp(enter[e + 1 - d] + logp[:, d - 1].T, 0)
        enter[e + 1] = torch.logsumexp(end[e][:, None] + log_a, 0)
    # backward: beta[e, i] = p(rest fills e+1..T-1 | a segment of i ended at e)
    beta = torch.full((T, K), -math.inf, dtype=torch.float64)
    if final_state is None:
        beta[T - 1] = 0.0
    else:
        beta[T - 1, final_state] = 0.0
    start_b = torch.full((T + 1, K), -math.inf, dtype=torch.float64)  # p(rest | a segment of j starts at s)
    for s in range(T - 1, -1, -1):
        d = torch.arange(1, min(D, T - s) + 1)
        start_b[s] = torch.logsumexp(logp[:, d - 1].T + beta[s + d - 1], 0)
        if s > 0:
            beta[s - 1] = torch.logsumexp(log_a + start_b[s][None, :], 1)
    log_z = torch.logsumexp(log_pi + start_b[0], 0)
    if not bool(torch.isfinite(log_z)):
        raise ValueError(f"horizon: no state sequence of {T} steps ends in state {final_state} under the model")
    # segment posteriors w[s, e, i] and their coverage of each step
    s_idx = torch.arange(T)[:, None]
    e_idx = torch.arange(T)[None, :]
    dur = e_idx - s_idx + 1  # (T, T)
    ok = (dur >= 1) & (dur <= D)
    lp = torch.where(ok[..., None], logp.T[(dur.clamp(1, D) - 1)], neg)  # (T, T, K)
    w = torch.exp(enter[:T, None, :] + lp + beta[None, :, :] - log_z)  # (s, e, K)
    # γ_t = Σ_{s ≤ t} Σ_{e ≥ t} w[s, e]
    cum = w.cumsum(0).flip(1).cumsum(1).flip(1)  # cum[a, b] = Σ_{s ≤ a} Σ_{e ≥ b} w[s, e]
    t = torch.arange(T)
    gamma = cum[t, t]
    return gamma / gamma.sum(-1, keepdim=True).clamp_min(1e-300)


def track_gaussians(manifold, means: Tensor, precisions: Tensor, state_sequence: Tensor, x0: Tensor, *,
                    dt: float = 1.0, control_cost: Optional[float] = None, velocity_cost: float = 1.0,
                    v0: Optional[Tensor] = None, weights: Optional[Tensor] = None) -> Tracking:
    """Linear-quadratic tracking of a sequence of Gaussians on ``manifold`` from ``x0``.

    ``means (K, A)`` and ``precisions (K, D, D)`` (tangent space at each mean) of K Gaussians,
    ``state_sequence (T,)`` which one to track at each step. A double integrator in the tangent
    space at ``x0`` (one chart: accurate while the motion stays well inside it, which on R^n is
    always true): targets ``log(x0, μ_k)``, precisions moved to ``x0`` by parallel transport,
    control cost ``R = r I`` with ``r = control_cost`` or, by default,
    :func:`default_control_cost`; ``velocity_cost`` (× the mean precision) brings the last step to
    rest. The start state ``x0`` (velocity ``v0``, default 0) is pinned. Returns :class:`Tracking`.

    ``weights (T, K)`` (rows summing to 1, e.g. :func:`state_marginals`): track at each step the
    moment-matched Gaussian of the mixture Σ_k w_tk N(log(x0, μ_k), Σ_k) in the chart instead of
    one Gaussian per step; ``state_sequence`` then only sets the default control cost.
    """
    means = torch.as_tensor(means, dtype=torch.float64)
    precisions = torch.as_tensor(precisions, dtype=torch.float64)
    x0 = torch.as_tensor(x0, dtype=torch.float64)
    seq = torch.as_tensor(state_sequence, dtype=torch.int64)
    K, D = means.shape[0], manifold.dim
    if means.shape != (K, manifold.ambient_dim) or precisions.shape != (K, D, D):
        raise ValueError(f"means / precisions: expected ({K}, {manifold.ambient_dim}) and ({K}, {D}, {D}) "
                         f"for {manifold}, got {tuple(means.shape)} and {tuple(precisions.shape)}")
    if seq.dim() != 1 or seq.numel() < 2 or bool((seq < 0).any()) or bool((seq >= K).any()):
        raise ValueError(f"state_sequence: expected (T,) with T >= 2 and values in 0..{K - 1}")
    manifold.check_point(x0, "x0")
    if not (dt > 0):
        raise ValueError(f"dt: expected a positive time step (s), got {dt!r}")
    targets = manifold.log(x0.expand(K, -1), means)  # (K, D)
    prec = manifold.transport_bilinear(means, x0.expand(K, -1), precisions)
    prec = 0.5 * (prec + prec.transpose(-1, -2))
    if control_cost is None:
        control_cost = default_control_cost(prec, seq, dt)
    if not (control_cost > 0):
        raise ValueError(f"control_cost: expected a positive float, got {control_cost!r}")
    T = seq.shape[0]
    A, B = double_integrator(D, dt)
    Q = torch.zeros(T, 2 * D, 2 * D, dtype=torch.float64)
    z_target = torch.zeros(T, 2 * D, dtype=torch.float64)
    if weights is None:
        Q[:, :D, :D] = prec[seq]
        z_target[:, :D] = targets[seq]
    else:
        w = torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (T, K) or bool((w < 0).any()) or not torch.allclose(w.sum(-1), torch.ones(T, dtype=w.dtype)):
            raise ValueError(f"weights: expected ({T}, {K}) non-negative rows summing to 1, got {tuple(w.shape)}")
        m, c = _moment_match(w, targets, torch.linalg.inv(prec))
        Q[:, :D, :D] = torch.linalg.inv(c)
        z_target[:, :D] = m
    q_mean = float(prec.diagonal(dim1=-2, dim2=-1).mean())
    Q[-1, D:, D:] = velocity_cost * q_mean * torch.eye(D, dtype=torch.float64)
    z0 = torch.zeros(2 * D, dtype=torch.float64)
    if v0 is not None:
        z0[D:] = torch.as_tensor(v0, dtype=torch.float64)
    z, _ = lqt(A, B, Q, z_target, control_cost * torch.eye(D, dtype=torch.float64), z0)
    states = manifold.canonicalize(manifold.exp(x0.expand(T, -1), z[:, :D]))
    return Tracking(states, z[:, D:], seq, float(control_cost))


def _moment_match(weights: Tensor, means: Tensor, covs: Tensor) -> tuple[Tensor, Tensor]:
    """Mean ``(T, D)`` and covariance ``(T, D, D)`` of the mixtures Σ_k w_tk N(μ_k, Σ_k)."""
    m = weights @ means
    second = torch.einsum("tk,kij->tij", weights, covs + means[:, :, None] * means[:, None, :])
    c = second - m[:, :, None] * m[:, None, :]
    return m, 0.5 * (c + c.transpose(-1, -2))


def track_state_gaussians(means: Tensor, precisions: Tensor, state_sequence: Tensor, x0: Tensor, *,
                          dt: float = 1.0, control_cost: Optional[float] = None, v0: Optional[Tensor] = None,
                          weights: Optional[Tensor] = None) -> Tracking:
    """LQT of a sequence of Gaussians on (position, velocity) of R^d from position ``x0 (d,)``.

    ``means (K, 2d)`` = (position, velocity) (velocity in units per second), ``precisions (K, 2d,
    2d)`` their full precisions, ``state_sequence (T,)`` which one to track at each step. A double
    integrator with state z = (x, ẋ) tracks z̄_t = μ_{s_t} with Q_t = Λ_{s_t} (position, velocity
    and their correlations), acceleration cost R = r I with ``r = control_cost`` or
    :func:`default_velocity_control_cost`. The start (``x0``, velocity ``v0``, default 0) is
    pinned. ``weights (T, K)`` (e.g. :func:`state_marginals`): track at each step the
    moment-matched Gaussian of the mixture, with its covariance's inverse as Q_t. Returns
    :class:`Tracking` (``states (T, d)`` positions, ``velocities (T, d)``).
    """
    means = torch.as_tensor(means, dtype=torch.float64)
    precisions = torch.as_tensor(precisions, dtype=torch.float64)
    x0 = torch.as_tensor(x0, dtype=torch.float64)
    seq = torch.as_tensor(state_sequence, dtype=torch.int64)
    if means.dim() != 2 or means.shape[1] % 2:
        raise ValueError(f"means: expected (K, 2d) (position, velocity), got {tuple(means.shape)}")
    K, n = means.shape
    d = n // 2
    if precisions.shape != (K, n, n):
        raise ValueError(f"precisions: expected ({K}, {n}, {n}), got {tuple(precisions.shape)}")
    if x0.shape != (d,):
        raise ValueError(f"x0: expected the start position ({d},), got {tuple(x0.shape)}")
    if seq.dim() != 1 or seq.numel() < 2 or bool((seq < 0).any()) or bool((seq >= K).any()):
        raise ValueError(f"state_sequence: expected (T,) with T >= 2 and values in 0..{K - 1}")
    if not (dt > 0):
        raise ValueError(f"dt: expected a positive time step (s), got {dt!r}")
    prec = 0.5 * (precisions + precisions.transpose(-1, -2))
    if control_cost is None:
        control_cost = default_velocity_control_cost(prec, seq, dt)
    if not (control_cost > 0):
        raise ValueError(f"control_cost: expected a positive float, got {control_cost!r}")
    T = seq.shape[0]
    if weights is None:
        Q, targets = prec[seq], means[seq]
    else:
        w = torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (T, K) or bool((w < 0).any()) or not torch.allclose(w.sum(-1), torch.ones(T, dtype=w.dtype)):
            raise ValueError(f"weights: expected ({T}, {K}) non-negative rows summing to 1, got {tuple(w.shape)}")
        targets, c = _moment_match(w, means, torch.linalg.inv(prec))
        Q = torch.linalg.inv(c)
    A, B = double_integrator(d, dt)
    z0 = torch.cat([x0, torch.zeros(d, dtype=torch.float64) if v0 is None else torch.as_tensor(v0, dtype=torch.float64)])
    z, _ = lqt(A, B, Q, targets, control_cost * torch.eye(d, dtype=torch.float64), z0)
    return Tracking(z[:, :d], z[:, d:], seq, float(control_cost))


def reproduce(model, frames, x0: Tensor, *, horizon: Optional[int] = None, dt: float = 1.0,
              control_cost: Optional[float] = None, velocity_cost: float = 1.0, timing: str = "viterbi",
              velocity: bool = False, v0: Optional[Tensor] = None) -> Tracking:
    """A TP-HSMM's reproduction in new frames: world Gaussians → state sequence → LQT.

    ``model``: a fitted :class:`~tptorch.models.tp_hsmm.TPHSMM` on any manifold (R^n with
    :class:`~tptorch.frames.LinearFrame`, poses or robot states with pose frames); ``frames``: its
    P frames (batch ``()``); ``x0 (A,)`` the start. Each component's frame-local Gaussians are mapped
    to the world and multiplied (:meth:`~tptorch.models.tp_gmm.TPGMM.world`); the observation-free
    most likely state sequence of ``horizon`` steps (default: the sum of the states' mean
    durations, in the model's time steps of ``dt`` seconds) ends in the last state; then
    :func:`track_gaussians`.

    ``timing``: ``"viterbi"`` (default) tracks that single sequence, each state held for about
    its mean duration; ``"marginal"`` tracks, at each step, the moment-matched mixture of the
    states under their observation-free marginals given the horizon and the last state
    (:func:`state_marginals`): where the demonstrations' timing varied, the target blends the
    states that may be active and its covariance widens, so the LQT follows it loosely instead of
    committing to the mean timing. ``"auto"`` (the LASA pipeline's choice): ``"marginal"`` when
    the demonstrations disagreed on timing, i.e. the median over states of duration std / mean
    exceeds :data:`TIMING_CV_THRESHOLD` (0.14), else ``"viterbi"``. Chosen on LASA: where every
    state's duration varies by ~10 % (25 of 30 shapes) the mean timing is the better plan; the
    ``Multi_Models_*`` shapes (0.15-1.3) vary a lot and the marginals win there.

    ``velocity=True``: the model is on ``Euclidean(2d)`` observing (position, velocity) (its
    frames, e.g. :func:`tptorch.datasets.lasa.with_velocity`, act on both); ``x0 (d,)`` is the
    start position (``v0`` its velocity, default 0), and :func:`track_state_gaussians` tracks
    position and velocity with the states' full precisions (``velocity_cost`` is not used).
    """
    if timing not in ("viterbi", "marginal", "auto"):
        raise ValueError(f"timing: expected 'viterbi', 'marginal' or 'auto', got {timing!r}")
    if timing == "auto":
        dyn = model.dynamics
        cv = float((dyn.duration_std / dyn.duration_mean).median())
        timing = "marginal" if cv > TIMING_CV_THRESHOLD else "viterbi"
    _, world = model.gmm.world(frames)
    if len(world.batch_shape) != 1:
        raise ValueError(f"frames: expected unbatched frames (one scene), got a world batch {tuple(world.batch_shape)}")
    K = model.n_components
    if horizon is None:
        horizon = int(round(float(model.dynamics.duration_mean.clamp_min(1.0).sum())))
    horizon = max(int(horizon), K)
    seq = model.most_likely_states(horizon, final_state=K - 1)
    if bool((seq < 0).any()):
        raise ValueError(f"horizon: no state sequence of {horizon} steps reaches the last state")
    weights = state_marginals(model.dynamics, horizon, final_state=K - 1) if timing == "marginal" else None
    if velocity:
        from ..manifolds import Euclidean

        if not isinstance(model.manifold, Euclidean) or model.manifold.dim % 2:
            raise ValueError(f"velocity: a (position, velocity) model lives on Euclidean(2d), got {model.manifold}")
        return track_state_gaussians(world.mean, world.precision, seq, x0, dt=dt, control_cost=control_cost,
                                     v0=v0, weights=weights)
    return track_gaussians(model.manifold, world.mean, world.precision, seq, x0, dt=dt, control_cost=control_cost,
                           velocity_cost=velocity_cost, weights=weights)
