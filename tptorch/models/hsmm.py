"""Temporal machinery of a hidden semi-Markov model (HSMM), independent of the emission model.

An HSMM with K states moves through *segments*: it enters state i (the first one drawn from the
initial distribution π, later ones from the transition row of the previous state), stays for an
explicit duration d ∈ {1, …, D} drawn from p_i(d), emits one observation per time step, then moves
on. Self-transitions are zero because the time spent in a state is carried by the duration
distribution. This follows S. Calinon, "A tutorial on task-parameterized movement learning and
retrieval" (Intelligent Service Robotics, 2016), §5, and is the temporal half of the TP-HSMM of
Schwenkel et al. (CoRL 2019).

Conventions used throughout:

- Time steps are indexed t = 1..T in formulas and ``0..T-1`` in tensors; durations are integers
  counted in time steps.
- Durations are Gaussian (mean, std in time steps) evaluated on the integers 1..D and renormalised
  there, so ``p_i`` is a proper distribution on {1, …, D} for the D in use (``max_duration``).
- A *terminal* state is one whose transition row is all zero: once its segment ends, the sequence
  ends. A left-to-right model's last state is terminal.
- A sequence of T observations is explained by segmentations whose **last segment ends exactly at
  T** (no right-censoring); :func:`log_likelihood` and :func:`viterbi` use this convention.
- Every probability is handled in log space, float64. ``log_emission`` has shape ``(..., T, K)``:
  leading dimensions are batch, ``log_emission[..., t, k] = log p(x_t | state k)``; it may hold
  ``-inf`` (impossible), never NaN or ``+inf``.

Numerics: inside the recursions, log 0 is represented by the finite stand-in :data:`LOG_ZERO`
(so that ``-inf - (-inf)`` and softmax-of-all-``-inf`` never produce NaN, in values or gradients);
results at or below ``LOG_ZERO / 2`` are returned as ``-inf``. Exponentials are taken of values
clamped to ``tptorch.settings.NUMERICS.log_floor`` (float64 ``exp`` below about -708 produces slow
denormals). Floors that change a result warn with :class:`tptorch.settings.NumericalWarning`.

Speed: where no autograd is needed (float64 CPU, no input requiring a gradient) the recursions
run compiled, one sequence at a time, with no Python loop over time steps
(:func:`tptorch._kernels.hsmm_forward`, :func:`tptorch._kernels.hsmm_viterbi`); they keep the
same floors and give the same values to rounding (``tests/test_hsmm_kernels.py`` compares them
with the torch recursion :func:`_explicit_duration_recursion`, which stays the reference and
the path for gradients and ``NUMERICS.compiled_kernels = False``).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple, Sequence

import torch
from torch import Tensor

from ..settings import NUMERICS, NumericalWarning

__all__ = [
    "DURATION_SUPPORT_STDS",
    "HSMMDynamics",
    "INITIAL_PSEUDOCOUNT",
    "LOG_ZERO",
    "MIN_DURATION_STD",
    "STOCHASTIC_TOLERANCE",
    "TRANSITION_PSEUDOCOUNT",
    "ViterbiResult",
    "forward_log",
    "log_likelihood",
    "log_state_probabilities",
    "most_likely_states",
    "sample_states",
    "viterbi",
]

#: Smallest duration standard deviation (time steps). A state seen in one demonstration only, or
#: always for the same number of steps, would otherwise get std 0: a model that accepts exactly
#: one duration and nothing else. Stds below this are raised to it, with a warning.
MIN_DURATION_STD: float = 1.0
#: Default ``max_duration`` D = ceil(max_k(mean_k + DURATION_SUPPORT_STDS * std_k)); the Gaussian
#: mass beyond 4 std (3e-5) is negligible, and D bounds the cost of the recursions (O(T·D·K)).
DURATION_SUPPORT_STDS: float = 4.0
#: Pseudocount added by :meth:`HSMMDynamics.fit` to every allowed transition (j ≠ i; j > i for a
#: left-to-right model), so that a transition unseen in a handful of demonstrations is unlikely,
#: not impossible.
TRANSITION_PSEUDOCOUNT: float = 1e-2
#: Pseudocount added by :meth:`HSMMDynamics.fit` to the initial-state counts of every state (a
#: left-to-right model always starts in state 0 and does not use it).
INITIAL_PSEUDOCOUNT: float = 1e-2
#: Accepted deviation of a probability vector's sum from 1 at the public boundary.
STOCHASTIC_TOLERANCE: float = 1e-6
#: Finite stand-in for log 0 inside the recursions (see the module docstring).
LOG_ZERO: float = -1e300

_ZERO_THRESHOLD = LOG_ZERO / 2


# --------------------------------------------------------------------------------------------
# log-space helpers
# --------------------------------------------------------------------------------------------


def _floor(x: Tensor) -> Tensor:
    """Replace -inf (and anything below it) by the finite LOG_ZERO."""
    return x.clamp(min=LOG_ZERO)


def _unfloor(x: Tensor) -> Tensor:
    """Map values that only a LOG_ZERO factor can produce back to -inf (exact zero probability)."""
    return torch.where(x <= _ZERO_THRESHOLD, torch.full_like(x, -math.inf), x)


def _exp(x: Tensor) -> Tensor:
    """exp with the argument clamped to the log floor; results below exp(floor) become exactly 0."""
    floor = NUMERICS.log_floor
    return torch.where(x < floor, torch.zeros_like(x), torch.exp(x.clamp(min=floor)))


def _logsumexp(x: Tensor, dim: int) -> Tensor:
    """logsumexp of finite inputs, with the shifted exponent clamped at the log floor.

    The clamp changes nothing representable (the maximum contributes exp(0) = 1 to the sum and each
    clamped term at most exp(-700) ≈ 1e-304), so it does not warn; it keeps ``exp`` away from
    denormals. The shift is detached so the gradient is exactly the softmax.
    """
    shift = x.amax(dim=dim, keepdim=True).detach()
    total = torch.exp((x - shift).clamp(min=NUMERICS.log_floor)).sum(dim=dim, keepdim=True)
    return (shift + total.log()).squeeze(dim)


def _log_normalise(x: Tensor, dim: int) -> Tensor:
    return x - _logsumexp(x, dim).unsqueeze(dim)


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------


def _as_float_tensor(value, name: str, dtype: torch.dtype = torch.float64) -> Tensor:
    if isinstance(value, Tensor):
        if not (value.is_floating_point() or value.dtype in (torch.int32, torch.int64)):
            raise TypeError(f"{name}: expected a real tensor, got dtype {value.dtype}")
        return value.to(dtype)
    try:
        return torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as error:
        raise TypeError(
            f"{name}: expected a tensor or array-like of numbers"
            f", got {type(value).__name__}"
        ) from error


def _check_positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} ({value!r})")
    if value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value}")
    return value


def _check_stochastic(prob: Tensor, name: str, allow_zero_rows: bool) -> None:
    """prob: (..., K) probabilities; each row must sum to 1 (or be all zero where allowed)."""
    sums = prob.sum(dim=-1)
    ok = (sums - 1.0).abs() <= STOCHASTIC_TOLERANCE
    if allow_zero_rows:
        ok = ok | (sums == 0)
    if not bool(ok.all()):
        bad = (~ok).nonzero()[0].tolist()
        where = f" row {bad[0]}" if bad else ""
        extra = " (or 0 for a terminal state)" if allow_zero_rows else ""
        raise ValueError(
            f"{name}:{where} exp() must sum to 1{extra} within {STOCHASTIC_TOLERANCE:g}, "
            f"got {float(sums.reshape(-1)[(~ok).reshape(-1)][0]):.9g}"
        )


def _check_log_emission(dynamics: "HSMMDynamics", log_emission) -> Tensor:
    """Validate log_emission (..., T, K) against the dynamics; returns it in the dynamics' dtype."""
    if not isinstance(log_emission, Tensor):
        raise TypeError(
            f"log_emission: expected a torch.Tensor of shape (..., T, K)"
            f", got {type(log_emission).__name__}"
        )
    if not log_emission.is_floating_point():
        raise TypeError(f"log_emission: expected a floating tensor, got dtype {log_emission.dtype}")
    K = dynamics.n_states
    if log_emission.dim() < 2 or log_emission.shape[-1] != K or log_emission.shape[-2] < 1:
        raise ValueError(
            f"log_emission: expected shape (..., T, K) with T >= 1 and K = {K} (the dynamics' number "
            f"of states), got {tuple(log_emission.shape)}"
        )
    if bool(torch.isfinite(log_emission).all()):  # the usual case: one pass
        return log_emission.to(dtype=dynamics.log_transition.dtype, device=dynamics.log_transition.device)
    if bool(torch.isnan(log_emission).any()):
        n = int(torch.isnan(log_emission).sum())
        raise ValueError(
            f"log_emission: expected no NaN (use -inf for an impossible state)"
            f", got {n} NaN entries"
        )
    if bool((log_emission == math.inf).any()):
        raise ValueError("log_emission: expected log-densities < +inf, got +inf entries")
    return log_emission.to(dtype=dynamics.log_transition.dtype, device=dynamics.log_transition.device)


def _resolve_max_duration(dynamics: "HSMMDynamics", max_duration) -> int:
    if max_duration is None:
        # dynamics.max_duration, kept while the duration buffers are the same tensors, unchanged
        params = (dynamics.duration_mean, dynamics.duration_std)
        key = tuple(p._version for p in params)
        cached = dynamics.__dict__.get("_max_duration_cache")
        if cached is not None and cached[0] == key and all(a is b for a, b in zip(cached[1], params)):
            return cached[2]
        D = dynamics.max_duration
        dynamics.__dict__["_max_duration_cache"] = (key, params, D)
        return D
    return _check_positive_int(max_duration, "max_duration")


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------


class HSMMDynamics(torch.nn.Module):
    """Initial distribution, transitions and Gaussian durations of a K-state HSMM.

    Buffers (so ``.to()`` and ``state_dict()`` carry them):

    - ``log_initial``: Tensor, shape (K,) — log π_i; ``exp`` sums to 1.
    - ``log_transition``: Tensor, shape (K, K) — log a_ij (row i = from); each ``exp`` row sums to
      1, or is all zero for a terminal state; the diagonal is zero (−inf in log).
    - ``duration_mean``: Tensor, shape (K,) — mean duration of each state, time steps, > 0.
    - ``duration_std``: Tensor, shape (K,) — its standard deviation, time steps, ≥
      ``min_duration_std`` (raised to it, with a warning).

    Args:
        log_initial, log_transition, duration_mean, duration_std: as above (array-likes accepted;
            stored as float64).
        min_duration_std: the floor applied to ``duration_std`` (default :data:`MIN_DURATION_STD`).
    """

    log_initial: Tensor
    log_transition: Tensor
    duration_mean: Tensor
    duration_std: Tensor

    def __init__(self, log_initial, log_transition, duration_mean, duration_std, *,
                 min_duration_std: float = MIN_DURATION_STD) -> None:
        super().__init__()
        log_initial = _as_float_tensor(log_initial, "log_initial")
        log_transition = _as_float_tensor(log_transition, "log_transition")
        duration_mean = _as_float_tensor(duration_mean, "duration_mean")
        duration_std = _as_float_tensor(duration_std, "duration_std")

        if log_initial.dim() != 1 or log_initial.shape[0] < 1:
            raise ValueError(f"log_initial: expected shape (K,) with K >= 1, got {tuple(log_initial.shape)}")
        K = log_initial.shape[0]
        for name, value, shape in (("log_transition", log_transition, (K, K)),
                                   ("duration_mean", duration_mean, (K,)),
                                   ("duration_std", duration_std, (K,))):
            if tuple(value.shape) != shape:
                raise ValueError(
                    f"{name}: expected shape {shape} (K = {K} from log_initial), got {tuple(value.shape)}"
                )
        for name, value in (("log_initial", log_initial), ("log_transition", log_transition)):
            if bool(torch.isnan(value).any()) or bool((value > STOCHASTIC_TOLERANCE).any()):
                raise ValueError(f"{name}: expected log-probabilities (<= 0, no NaN), got {value.tolist()}")
        _check_stochastic(_exp(log_initial), "log_initial", allow_zero_rows=False)
        _check_stochastic(_exp(log_transition), "log_transition", allow_zero_rows=True)
        diagonal = _exp(log_transition.diagonal())
        if bool((diagonal > STOCHASTIC_TOLERANCE).any()):
            raise ValueError(
                "log_transition: expected zero self-transitions (diagonal = -inf; the time spent in a "
                f"state is its duration), got diagonal probabilities {diagonal.tolist()}"
            )
        if not bool(torch.isfinite(duration_mean).all()) or bool((duration_mean <= 0).any()):
            raise ValueError(
                f"duration_mean: expected finite values > 0 (time steps)"
                f", got {duration_mean.tolist()}"
            )
        if not bool(torch.isfinite(duration_std).all()) or bool((duration_std < 0).any()):
            raise ValueError(
                f"duration_std: expected finite values >= 0 (time steps)"
                f", got {duration_std.tolist()}"
            )
        if not min_duration_std > 0:
            raise ValueError(f"min_duration_std: expected > 0, got {min_duration_std}")
        low = duration_std < min_duration_std
        if bool(low.any()):
            warnings.warn(
                f"duration_std: {int(low.sum())} of {K} values below min_duration_std = "
                f"{min_duration_std:g} time steps (states {low.nonzero().flatten().tolist()}) were "
                "raised to it",
                NumericalWarning, stacklevel=2,
            )
            duration_std = duration_std.clamp(min=min_duration_std)

        # A dead diagonal entry of e.g. 1e-300 is stored as exactly zero probability.
        log_transition = log_transition.clone()
        log_transition.diagonal().fill_(-math.inf)
        self.register_buffer("log_initial", log_initial)
        self.register_buffer("log_transition", log_transition)
        self.register_buffer("duration_mean", duration_mean)
        self.register_buffer("duration_std", duration_std)

    # ---- constructors -------------------------------------------------------------------------

    @classmethod
    def from_probabilities(cls, initial, transition, duration_mean, duration_std, *,
                           min_duration_std: float = MIN_DURATION_STD) -> "HSMMDynamics":
        """Build from probabilities: initial (K,), transition (K, K), duration mean/std (K,)."""
        initial = _as_float_tensor(initial, "initial")
        transition = _as_float_tensor(transition, "transition")
        if bool((initial < 0).any()) or bool((transition < 0).any()):
            raise ValueError("initial/transition: expected probabilities >= 0, got negative entries")
        return cls(initial.log(), transition.log(), duration_mean, duration_std,
                   min_duration_std=min_duration_std)

    @classmethod
    def left_to_right(cls, n_states: int, duration_mean, duration_std, *,
                      min_duration_std: float = MIN_DURATION_STD) -> "HSMMDynamics":
        """A left-to-right chain 0 → 1 → … → K-1: starts in state 0, state i moves to i+1 with
        probability 1, the last state is terminal.

        Args:
            n_states: K.
            duration_mean, duration_std: float or Tensor of shape (K,), time steps.
        """
        K = _check_positive_int(n_states, "n_states")
        mean = _as_float_tensor(duration_mean, "duration_mean")
        mean = mean.expand(K).clone() if mean.dim() == 0 else mean
        std = _as_float_tensor(duration_std, "duration_std")
        std = std.expand(K).clone() if std.dim() == 0 else std
        initial = torch.zeros(K, dtype=torch.float64)
        initial[0] = 1.0
        transition = torch.diag(torch.ones(K - 1, dtype=torch.float64), diagonal=1)
        return cls.from_probabilities(initial, transition, mean, std, min_duration_std=min_duration_std)

    @classmethod
    def fit(cls, state_sequences: Sequence, n_states: int, *, left_to_right: bool = False,
            transition_pseudocount: float = TRANSITION_PSEUDOCOUNT,
            initial_pseudocount: float = INITIAL_PSEUDOCOUNT,
            min_duration_std: float = MIN_DURATION_STD) -> "HSMMDynamics":
        """Estimate the dynamics from state sequences, one per demonstration.

        Each sequence is cut into segments (maximal runs of one state). Then:

        - initial distribution: counts of each demonstration's first state + ``initial_pseudocount``
          on every state, normalised; a ``left_to_right`` model starts in state 0 (π = e_0);
        - transitions: counts of state changes i → j between consecutive segments of a
          demonstration + ``transition_pseudocount`` on every allowed j ≠ i (only j > i when
          ``left_to_right``; observed backward changes are then dropped, with a warning), rows
          normalised; a row with no counts at all is terminal (all zero);
        - durations: maximum-likelihood mean and std (ddof = 0) of the segment lengths of each
          state, std floored at ``min_duration_std``; a state never visited gets the pooled mean
          and std of all segments, with a warning.

        The first and last segment of a demonstration count as complete (a demonstration starts
        and ends with its skill).

        Args:
            state_sequences: list of M integer tensors (or sequences), shape (T_m,), values in
                0..K-1.
            n_states: K.
        """
        K = _check_positive_int(n_states, "n_states")
        if isinstance(state_sequences, Tensor) or not isinstance(state_sequences, (list, tuple)) \
                or len(state_sequences) == 0:
            raise ValueError(
                "state_sequences: expected a non-empty list of integer tensors of shape (T_m,), got "
                f"{type(state_sequences).__name__}"
                + (f" of length {len(state_sequences)}" if isinstance(state_sequences, (list, tuple)) else "")
            )
        sequences = []
        for m, sequence in enumerate(state_sequences):
            sequence = torch.as_tensor(sequence)
            if sequence.is_floating_point() or sequence.dtype == torch.bool or sequence.is_complex():
                raise TypeError(
                    f"state_sequences[{m}]: expected an integer tensor"
                    f", got dtype {sequence.dtype}"
                )
            if sequence.dim() != 1 or sequence.shape[0] < 1:
                raise ValueError(
                    f"state_sequences[{m}]: expected shape (T_m,) with T_m >= 1"
                    f", got {tuple(sequence.shape)}"
                )
            if bool((sequence < 0).any()) or bool((sequence >= K).any()):
                raise ValueError(
                    f"state_sequences[{m}]: expected states in 0..{K - 1} (n_states = {K}), got values in "
                    f"{int(sequence.min())}..{int(sequence.max())}"
                )
            sequences.append(sequence.to(torch.int64).cpu())
        for name, value in (("transition_pseudocount", transition_pseudocount),
                            ("initial_pseudocount", initial_pseudocount)):
            if not value >= 0:
                raise ValueError(f"{name}: expected >= 0, got {value}")

        lengths = torch.tensor([s.shape[0] for s in sequences])
        states = torch.cat(sequences)
        demo_start = torch.zeros(states.shape[0], dtype=torch.bool)
        demo_start[torch.cumsum(lengths, 0) - lengths] = True
        # A segment starts at every demonstration start and at every change of state.
        segment_start = demo_start.clone()
        segment_start[1:] |= states[1:] != states[:-1]
        segment_id = torch.cumsum(segment_start.to(torch.int64), 0) - 1
        segment_state = states[segment_start]
        segment_length = torch.bincount(segment_id).to(torch.float64)
        segment_first_in_demo = demo_start[segment_start]

        # --- initial distribution
        initial_counts = torch.bincount(segment_state[segment_first_in_demo], minlength=K).to(torch.float64)
        if left_to_right:
            # A left-to-right chain starts in its first state: a demonstration whose first
            # samples fall in a later state (a short or missed first segment) does not license
            # skipping state 0, and Viterbi under this model re-segments it from state 0.
            initial_counts = torch.zeros(K, dtype=torch.float64)
            initial_counts[0] = 1.0
        else:
            initial_counts += initial_pseudocount
        initial = initial_counts / initial_counts.sum()

        # --- transitions: consecutive segments within one demonstration (never i → i by construction)
        within = ~segment_first_in_demo[1:]
        source, target = segment_state[:-1][within], segment_state[1:][within]
        counts = torch.bincount(source * K + target, minlength=K * K).to(torch.float64).reshape(K, K)
        if left_to_right:
            allowed = torch.ones(K, K, dtype=torch.bool).triu(diagonal=1)
            backward = counts[~allowed].sum()
            if float(backward) > 0:
                warnings.warn(
                    f"state_sequences: {int(backward)} backward state changes (j <= i) ignored by the "
                    "left-to-right fit", RuntimeWarning, stacklevel=2,
                )
            counts = counts * allowed
        else:
            allowed = ~torch.eye(K, dtype=torch.bool)
        counts = counts + transition_pseudocount * allowed
        row_sums = counts.sum(dim=1, keepdim=True)
        transition = torch.where(row_sums > 0, counts / row_sums.clamp(min=1e-300), torch.zeros_like(counts))

        # --- durations: per-state mean and ML std of segment lengths
        n_segments = torch.bincount(segment_state, minlength=K).to(torch.float64)
        length_sum = torch.bincount(segment_state, weights=segment_length, minlength=K)
        mean = length_sum / n_segments.clamp(min=1)
        squared_deviation = (segment_length - mean[segment_state]) ** 2
        std = (torch.bincount(segment_state, weights=squared_deviation, minlength=K)
               / n_segments.clamp(min=1)).sqrt()
        unvisited = n_segments == 0
        if bool(unvisited.any()):
            warnings.warn(
                f"state_sequences: states {unvisited.nonzero().flatten().tolist()} never occur; their "
                "durations are set to the pooled mean and std of all segments",
                RuntimeWarning, stacklevel=2,
            )
            mean = torch.where(unvisited, segment_length.mean(), mean)
            std = torch.where(unvisited, segment_length.std(unbiased=False), std)
        return cls.from_probabilities(initial, transition, mean, std, min_duration_std=min_duration_std)

    @classmethod
    def fit_from_responsibilities(cls, responsibilities: Sequence[Tensor], **fit_options) -> "HSMMDynamics":
        """Estimate the dynamics from posterior state responsibilities of each demonstration.

        Takes the most responsible state at each time step (``argmax`` over K) and calls
        :meth:`fit` on those hard sequences with ``n_states = K``. This is the usual TP-HSMM
        practice (EM on the spatial model, then transitions and durations from its state
        sequences); a noisy argmax that flickers between states produces extra short segments,
        which pull the fitted durations down.

        Args:
            responsibilities: list of M tensors, shape (T_m, K), rows of probabilities (or any
                scores whose argmax is the state).
            **fit_options: keyword arguments of :meth:`fit`.
        """
        if isinstance(responsibilities, Tensor) or not isinstance(responsibilities, (list, tuple)) \
                or len(responsibilities) == 0:
            raise ValueError(
                "responsibilities: expected a non-empty list of tensors of shape (T_m, K), got "
                f"{type(responsibilities).__name__}"
            )
        K = None
        sequences = []
        for m, gamma in enumerate(responsibilities):
            gamma = _as_float_tensor(gamma, f"responsibilities[{m}]")
            if gamma.dim() != 2 or gamma.shape[0] < 1 or gamma.shape[1] < 1:
                raise ValueError(f"responsibilities[{m}]: expected shape (T_m, K), got {tuple(gamma.shape)}")
            if K is None:
                K = gamma.shape[1]
            elif gamma.shape[1] != K:
                raise ValueError(
                    f"responsibilities[{m}]: expected K = {K} columns (as responsibilities[0]), "
                    f"got {gamma.shape[1]}"
                )
            if bool(torch.isnan(gamma).any()):
                raise ValueError(
                    f"responsibilities[{m}]: expected no NaN"
                    f", got {int(torch.isnan(gamma).sum())}"
                )
            sequences.append(gamma.argmax(dim=1))
        return cls.fit(sequences, K, **fit_options)

    # ---- properties -----------------------------------------------------------------------------

    @property
    def n_states(self) -> int:
        """K."""
        return int(self.log_initial.shape[0])

    @property
    def max_duration(self) -> int:
        """Default D = ceil(max_k(mean_k + DURATION_SUPPORT_STDS · std_k)), at least 1."""
        bound = (self.duration_mean + DURATION_SUPPORT_STDS * self.duration_std).max()
        return max(1, int(math.ceil(float(bound))))

    @property
    def is_left_to_right(self) -> bool:
        """True when every allowed transition goes from i to some j > i."""
        lower = torch.ones_like(self.log_transition, dtype=torch.bool).tril()
        return bool((self.log_transition[lower] == -math.inf).all())

    @property
    def terminal_states(self) -> Tensor:
        """Tensor of bool, shape (K,): states whose transition row is all zero."""
        return (self.log_transition == -math.inf).all(dim=1)

    def log_duration_probabilities(self, max_duration: int | None = None) -> Tensor:
        """log p_i(d) for d = 1..D: the Gaussian on the integers, renormalised there.

        Returns:
            Tensor, shape (K, D); ``exp`` of each row sums to 1.
        """
        D = _resolve_max_duration(self, max_duration)
        d = torch.arange(1, D + 1, dtype=self.duration_mean.dtype, device=self.duration_mean.device)
        z = (d - self.duration_mean[:, None]) / self.duration_std[:, None]
        # The Gaussian's constant and its 1/σ cancel in the renormalisation over d.
        return _log_normalise(-0.5 * z**2, dim=-1)

    def extra_repr(self) -> str:
        return f"n_states={self.n_states}, left_to_right={self.is_left_to_right}"


# --------------------------------------------------------------------------------------------
# recursions
# --------------------------------------------------------------------------------------------


def _explicit_duration_recursion(dynamics: HSMMDynamics, log_emission: Tensor, max_duration: int,
                                 maximise: bool):
    """The explicit-duration forward recursion, summing (``maximise=False``) or maximising.

    log_emission: (B, T, K), already validated. Returns α (B, T, K) with LOG_ZERO floors (not yet
    mapped to -inf) and, when maximising, the back-pointers ``best_duration`` (B, T, K; the
    duration of the best segment of state i ending at t) and ``best_previous`` (B, T, K; the best
    state before a segment of state i that starts at t; unused at t = 0).

    The segment log-likelihood Σ_{s=t-d+1}^{t} log N_i(x_s) is a cumulative sum over the last d
    steps, carried as a sliding window ``window[:, d-1, i]`` and updated by one shift-and-add per
    step. Differences of one global cumulative sum (C_t − C_{t−d}) would do the same with less
    work but cancel catastrophically once a state had a very negative (or floored −inf)
    log-emission earlier in the sequence, so this is the exact variant at the same O(T·D·K) cost.
    """
    B, T, K = log_emission.shape
    D = min(max_duration, T)  # durations longer than the sequence never fit
    # Renormalise over 1..max_duration first, then drop durations that cannot fit.
    log_duration = _floor(dynamics.log_duration_probabilities(max_duration)[:, :D].T)  # (D, K)
    log_initial = _floor(dynamics.log_initial)
    log_transition = _floor(dynamics.log_transition)
    emission = _floor(log_emission)
    dtype, device = emission.dtype, emission.device

    # window[:, d-1, i] = log(enter state i at t-d+1) + Σ_{s=t-d+1}^{t} log N_i(x_s)
    window = torch.full((B, D, K), LOG_ZERO, dtype=dtype, device=device)
    alphas = []
    best_duration = torch.empty((B, T, K), dtype=torch.int64, device=device) if maximise else None
    best_previous = torch.zeros((B, T, K), dtype=torch.int64, device=device) if maximise else None
    for t in range(T):
        if t == 0:
            enter = log_initial.expand(B, K)
        else:
            # enter[b, i] = reduce_j α_{t-1}(j) + log a_ji — a segment of i starts at t
            scores = alphas[-1].unsqueeze(-1) + log_transition  # (B, K_from, K_to)
            if maximise:
                enter, best_previous[:, t] = scores.max(dim=1)
            else:
                enter = _logsumexp(scores, dim=1)
        e_t = emission[:, t].unsqueeze(1)  # (B, 1, K)
        window = torch.cat([enter.unsqueeze(1), window[:, :-1]], dim=1) + e_t
        segment = window + log_duration  # (B, D, K)
        if maximise:
            alpha, index = segment.max(dim=1)
            best_duration[:, t] = index + 1
        else:
            alpha = _logsumexp(segment, dim=1)
        # Keep impossible values at the floor so repeated LOG_ZERO factors cannot overflow.
        alphas.append(alpha.clamp(min=LOG_ZERO))
    return torch.stack(alphas, dim=1), best_duration, best_previous


def _compiled_inputs(dynamics: HSMMDynamics, log_emission: Tensor, max_duration: int):
    """The floored arrays of the recursion for :mod:`tptorch._kernels`, or None when the compiled
    kernels cannot stand in for torch here (autograd needed, not float64 CPU, disabled).

    The model's arrays are cached on the dynamics (the last (max_duration, D) used), checked
    against the buffers' identity and version counters, so replacing or changing a buffer in place
    (``load_state_dict``) invalidates them.
    """
    from .. import _kernels

    params = (dynamics.log_initial, dynamics.log_transition, dynamics.duration_mean, dynamics.duration_std)
    if not _kernels.usable(log_emission, *params):
        return None
    D = min(max_duration, log_emission.shape[-2])
    floor = NUMERICS.log_floor
    key = (max_duration, D, floor) + tuple(p._version for p in params)
    cached = dynamics.__dict__.get("_compiled_cache")  # (key, the buffers themselves, arrays)
    if cached is not None and cached[0] == key and all(a is b for a, b in zip(cached[1], params)):
        model = cached[2]
    else:
        log_duration = _floor(dynamics.log_duration_probabilities(max_duration)[:, :D]).contiguous()  # (K, D)
        log_transition = _floor(dynamics.log_transition).contiguous()

        def probabilities(x):
            return torch.where(x > floor, torch.exp(x.clamp(min=floor)), torch.zeros_like(x)).numpy()

        model = (log_duration.numpy(), probabilities(log_duration), _floor(dynamics.log_initial).contiguous().numpy(),
                 log_transition.numpy(), probabilities(log_transition))
        dynamics.__dict__["_compiled_cache"] = (key, params, model)
    return (_floor(log_emission).contiguous().numpy(),) + model


def _forward_recursion(dynamics: HSMMDynamics, log_emission: Tensor, max_duration: int, *,
                       unfloor: bool = False) -> Tensor:
    """α (B, T, K) with LOG_ZERO floors (``unfloor``: mapped back to −inf as :func:`_unfloor`):
    compiled where possible (same values to rounding; the tests compare both), else
    :func:`_explicit_duration_recursion` in torch."""
    inputs = _compiled_inputs(dynamics, log_emission, max_duration)
    if inputs is None:
        alpha = _explicit_duration_recursion(dynamics, log_emission, max_duration, maximise=False)[0]
        return _unfloor(alpha) if unfloor else alpha
    from .. import _kernels

    emission, log_duration, duration, log_initial, log_transition, transition = inputs
    alpha = torch.empty(log_emission.shape, dtype=torch.float64)
    _kernels.hsmm_forward(emission, log_duration, duration, log_initial, log_transition, transition,
                          LOG_ZERO, NUMERICS.log_floor, alpha.numpy())
    if unfloor:
        _kernels.unfloor_inplace(alpha.numpy(), _ZERO_THRESHOLD)
    return alpha


def forward_log(dynamics: HSMMDynamics, log_emission: Tensor, max_duration: int | None = None, *,
                normalise: bool = False) -> Tensor:
    """The HSMM forward variable in log space.

    α_t(i) = p(x_1..x_t, a segment of state i ends at t)
           = Σ_{d=1}^{min(D, t-1)} Σ_j α_{t-d}(j) a_ji p_i(d) Π_{s=t-d+1}^{t} N_i(x_s)
             + [t ≤ D] π_i p_i(t) Π_{s=1}^{t} N_i(x_s).

    With ``log_emission = 0`` this is Calinon's observation-free forward variable; its
    normalisation over states (``normalise=True``, or :func:`log_state_probabilities`) is the
    "which state at time t" weighting used for trajectory retrieval.

    Args:
        dynamics: the HSMM's temporal parameters (K states).
        log_emission: Tensor, shape (..., T, K) — log p(x_t | state k); −inf allowed, no NaN.
        max_duration: D (default ``dynamics.max_duration``); durations are renormalised on 1..D.
        normalise: return log α_t(i) − log Σ_k α_t(k) instead (rows where every α is zero stay −inf).

    Returns:
        Tensor, shape (..., T, K): log α (or its per-step normalisation); −inf where impossible.
    """
    log_emission = _check_log_emission(dynamics, log_emission)
    D = _resolve_max_duration(dynamics, max_duration)
    batch_shape, (T, K) = log_emission.shape[:-2], log_emission.shape[-2:]
    if not normalise:
        return _forward_recursion(dynamics, log_emission.reshape(-1, T, K), D, unfloor=True).reshape(*batch_shape, T, K)
    alpha = _forward_recursion(dynamics, log_emission.reshape(-1, T, K), D)
    impossible = alpha <= _ZERO_THRESHOLD
    alpha = torch.where(impossible, torch.full_like(alpha, LOG_ZERO), _log_normalise(alpha, dim=-1))
    return _unfloor(alpha).reshape(*batch_shape, T, K)


def log_state_probabilities(dynamics: HSMMDynamics, horizon: int, max_duration: int | None = None) -> Tensor:
    """Calinon's observation-free state weighting h_t(i) = α_t(i) / Σ_k α_t(k), in log space.

    Returns:
        Tensor, shape (horizon, K): log h; ``exp`` of each row sums to 1 (rows where no segment can
        end at t, e.g. past the end of a left-to-right chain, are all −inf).
    """
    T = _check_positive_int(horizon, "horizon")
    zeros = torch.zeros(T, dynamics.n_states, dtype=dynamics.log_transition.dtype,
                        device=dynamics.log_transition.device)
    return forward_log(dynamics, zeros, max_duration, normalise=True)


def log_likelihood(dynamics: HSMMDynamics, log_emission: Tensor, max_duration: int | None = None) -> Tensor:
    """log p(x_1..x_T) = log Σ_k α_T(k): the sum over all segmentations whose last segment ends
    exactly at T (no right-censoring), of any final state.

    Args:
        log_emission: Tensor, shape (..., T, K).

    Returns:
        Tensor, shape (...,): −inf when no segmentation is possible.
    """
    log_emission = _check_log_emission(dynamics, log_emission)
    D = _resolve_max_duration(dynamics, max_duration)
    batch_shape, (T, K) = log_emission.shape[:-2], log_emission.shape[-2:]
    alpha = _forward_recursion(dynamics, log_emission.reshape(-1, T, K), D)
    return _unfloor(_logsumexp(alpha[:, -1], dim=-1)).reshape(batch_shape)


class ViterbiResult(NamedTuple):
    """Most likely segmentation.

    Attributes:
        states: Tensor of int64, shape (..., T) — the state at every time step (−1 throughout for
            a batch item with no possible segmentation).
        log_joint: Tensor, shape (...,) — log p(x_1..x_T, segmentation) of that segmentation
            (−inf when impossible).
    """

    states: Tensor
    log_joint: Tensor


def viterbi(dynamics: HSMMDynamics, log_emission: Tensor, max_duration: int | None = None, *,
            final_state: int | None = None) -> ViterbiResult:
    """Explicit-duration Viterbi: the segmentation (states and durations) maximising the joint
    π_{s_1} Π_n p_{s_n}(d_n) Π_n a_{s_n s_{n+1}} Π_t N_{s(t)}(x_t), with durations summing to T
    (the last segment ends exactly at T).

    Only transitions of nonzero probability are used, so the result of a left-to-right model is
    monotone. For a model without observations pass ``log_emission = zeros(T, K)`` (or use
    :func:`most_likely_states`).

    Args:
        log_emission: Tensor, shape (..., T, K).
        max_duration: D (default ``dynamics.max_duration``).
        final_state: when given, only segmentations ending in this state count (e.g. the last
            state of a left-to-right skill model, so retrieval runs the whole skill).

    Returns:
        :class:`ViterbiResult` with ``states`` (..., T) and ``log_joint`` (...,).
    """
    log_emission = _check_log_emission(dynamics, log_emission)
    D = _resolve_max_duration(dynamics, max_duration)
    K = dynamics.n_states
    if final_state is not None:
        if isinstance(final_state, bool) or not isinstance(final_state, int) or not 0 <= final_state < K:
            raise ValueError(f"final_state: expected an int in 0..{K - 1} or None, got {final_state!r}")
    batch_shape, T = log_emission.shape[:-2], log_emission.shape[-2]
    inputs = _compiled_inputs(dynamics, log_emission.reshape(-1, T, K), D)
    if inputs is not None:
        from .. import _kernels

        emission, log_duration, _, log_initial, log_transition, _ = inputs
        delta = torch.empty(emission.shape, dtype=torch.float64)
        states = torch.empty(emission.shape[:2], dtype=torch.int64)
        _kernels.hsmm_viterbi(emission, log_duration, log_initial, log_transition, LOG_ZERO,
                              -1 if final_state is None else final_state, delta.numpy(), states.numpy())
        log_joint = delta[:, -1].max(dim=-1).values if final_state is None else delta[:, -1, final_state]
        states[log_joint <= _ZERO_THRESHOLD] = -1
        return ViterbiResult(states.reshape(*batch_shape, T), _unfloor(log_joint).reshape(batch_shape))
    delta, best_duration, best_previous = _explicit_duration_recursion(
        dynamics, log_emission.reshape(-1, T, K), D, maximise=True)
    B = delta.shape[0]
    if final_state is None:
        log_joint, state = delta[:, -1].max(dim=-1)
    else:
        state = torch.full((B,), final_state, dtype=torch.int64, device=delta.device)
        log_joint = delta[:, -1, final_state]

    # Backtrack all batch items at once, one time step at a time: `start` is the first time step
    # of the current segment; stepping past it jumps to the best previous state.
    batch = torch.arange(B, device=delta.device)
    states = torch.empty((B, T), dtype=torch.int64, device=delta.device)
    start = T - best_duration[batch, T - 1, state]
    for t in range(T - 1, -1, -1):
        moved = t < start
        previous = best_previous[batch, start.clamp(min=0, max=T - 1), state]
        state = torch.where(moved, previous, state)
        start = torch.where(moved, t - best_duration[batch, t, state] + 1, start)
        states[:, t] = state
    impossible = log_joint <= _ZERO_THRESHOLD
    states[impossible] = -1
    return ViterbiResult(states.reshape(*batch_shape, T), _unfloor(log_joint).reshape(batch_shape))


def most_likely_states(dynamics: HSMMDynamics, horizon: int, log_emission: Tensor | None = None, *,
                       method: str = "viterbi", max_duration: int | None = None,
                       final_state: int | None = None) -> Tensor:
    """The most likely state sequence of length ``horizon``.

    Methods:

    - ``"viterbi"`` (default): :func:`viterbi` — one segmentation maximising the joint, durations
      summing to ``horizon`` (observation-free when ``log_emission`` is None).
    - ``"forward"``: Calinon's tutorial approach, argmax_k of the normalised forward variable at
      each step (observation-free when ``log_emission`` is None). Neighbouring duration
      distributions that overlap can make that argmax step back; a left-to-right model cannot
      step back, so for it the running maximum of the argmax is returned.

    Args:
        horizon: T.
        log_emission: None, or Tensor of shape (..., T, K) with T = horizon.
        final_state: ``"viterbi"`` only; see :func:`viterbi`.

    Returns:
        Tensor of int64, shape (..., T) (``(T,)`` without emissions).

    Raises:
        ValueError: when no state sequence of this length has nonzero probability (e.g. a
            horizon longer than the chain's summed ``max_duration`` — pass a larger one).
    """
    T = _check_positive_int(horizon, "horizon")
    if log_emission is None:
        log_emission = torch.zeros(T, dynamics.n_states, dtype=dynamics.log_transition.dtype,
                                   device=dynamics.log_transition.device)
    elif isinstance(log_emission, Tensor) and log_emission.dim() >= 2 and log_emission.shape[-2] != T:
        raise ValueError(
            f"log_emission: expected T = horizon = {T} time steps (shape (..., {T}, K)), got shape "
            f"{tuple(log_emission.shape)}"
        )
    if method == "viterbi":
        result = viterbi(dynamics, log_emission, max_duration, final_state=final_state)
        if bool((result.log_joint == -math.inf).any()):
            raise ValueError(
                f"horizon: no state sequence of length {T} has nonzero probability under the model "
                f"(max_duration = {_resolve_max_duration(dynamics, max_duration)}, final_state = "
                f"{final_state}); pass a larger max_duration or a shorter horizon"
            )
        return result.states
    if method == "forward":
        if final_state is not None:
            raise ValueError("final_state: only supported with method='viterbi', got method='forward'")
        log_h = forward_log(dynamics, log_emission, max_duration, normalise=True)
        if bool((log_h == -math.inf).all(dim=-1).any()):
            raise ValueError(
                f"horizon: at some of the {T} steps no segment can end under the model (max_duration = "
                f"{_resolve_max_duration(dynamics, max_duration)}); pass a larger max_duration or a "
                "shorter horizon"
            )
        states = log_h.argmax(dim=-1)
        if dynamics.is_left_to_right:
            states = torch.cummax(states, dim=-1).values
        return states
    raise ValueError(f"method: expected 'viterbi' or 'forward', got {method!r}")


# --------------------------------------------------------------------------------------------
# sampling
# --------------------------------------------------------------------------------------------


def sample_states(dynamics: HSMMDynamics, horizon: int, generator: torch.Generator,
                  num_sequences: int | None = None, max_duration: int | None = None) -> Tensor:
    """Sample state sequences from the model: initial state, its duration, next state, …

    Sequences are cut at ``horizon`` (the last segment is usually incomplete); after a terminal
    state's segment ends, the sequence stays in that state up to the horizon.

    Args:
        horizon: T.
        generator: the source of randomness.
        num_sequences: N, or None for a single sequence.
        max_duration: D (default ``dynamics.max_duration``).

    Returns:
        Tensor of int64, shape (N, T), or (T,) when ``num_sequences`` is None.
    """
    T = _check_positive_int(horizon, "horizon")
    N = 1 if num_sequences is None else _check_positive_int(num_sequences, "num_sequences")
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator: expected a torch.Generator, got {type(generator).__name__}")
    initial = _exp(dynamics.log_initial).cpu()
    transition = _exp(dynamics.log_transition).cpu()
    duration = _exp(dynamics.log_duration_probabilities(max_duration)).cpu()  # (K, D)
    terminal = dynamics.terminal_states.cpu()

    state = torch.multinomial(initial.expand(N, -1), 1, generator=generator).squeeze(1)
    remaining = torch.multinomial(duration[state], 1, generator=generator).squeeze(1) + 1
    out = torch.empty((N, T), dtype=torch.int64)
    # Loop over time, vectorised over sequences; draws happen only for sequences whose segment ended.
    for t in range(T):
        ended = remaining == 0
        if bool(ended.any()):
            current = state[ended]
            rows = transition[current]
            stays = terminal[current]
            # A terminal state has no row to draw from: it "draws" itself.
            rows[stays] = torch.nn.functional.one_hot(current[stays], dynamics.n_states).to(rows.dtype)
            following = torch.multinomial(rows, 1, generator=generator).squeeze(1)
            state[ended] = following
            remaining[ended] = torch.multinomial(duration[following], 1, generator=generator).squeeze(1) + 1
        out[:, t] = state
        remaining -= 1
    out = out.to(dynamics.log_transition.device)
    return out[0] if num_sequences is None else out
