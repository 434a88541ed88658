"""Tests of tptorch.models.hsmm: the temporal part of the HSMM, checked against brute-force
enumeration of all segmentations (written independently, in plain Python floats)."""

from __future__ import annotations

import itertools
import math
import warnings

import pytest
import torch

from tptorch.models.hsmm import (
    HSMMDynamics,
    MIN_DURATION_STD,
    forward_log,
    log_likelihood,
    log_state_probabilities,
    most_likely_states,
    sample_states,
    viterbi,
)
from tptorch.settings import NumericalWarning

DTYPE = torch.float64


# ---------------------------------------------------------------------------------------------
# brute force: enumerate every (state, duration) segment sequence
# ---------------------------------------------------------------------------------------------


def _duration_pmf(mean: float, std: float, max_duration: int) -> list[float]:
    """p(d), d = 1..D: the Gaussian density at the integers, renormalised."""
    weights = [math.exp(-0.5 * ((d - mean) / std) ** 2) for d in range(1, max_duration + 1)]
    total = sum(weights)
    return [w / total for w in weights]


def _compositions(total: int, max_part: int):
    """All tuples of positive ints <= max_part summing to total."""
    if total == 0:
        yield ()
        return
    for first in range(1, min(total, max_part) + 1):
        for rest in _compositions(total - first, max_part):
            yield (first,) + rest


def _segmentations(initial, transition, mean, std, max_duration, emission, length):
    """Yield (per-step states, joint probability) of every segmentation of steps 0..length-1.

    initial (K,), transition (K, K) probabilities as nested lists; emission[t][k] = log density.
    """
    K = len(initial)
    pmf = [_duration_pmf(mean[k], std[k], max_duration) for k in range(K)]
    for durations in _compositions(length, max_duration):
        for states in itertools.product(range(K), repeat=len(durations)):
            p = initial[states[0]]
            for a, b in zip(states[:-1], states[1:]):
                p *= transition[a][b]
            t = 0
            per_step = []
            for state, d in zip(states, durations):
                p *= pmf[state][d - 1]
                for _ in range(d):
                    p *= math.exp(emission[t][state])
                    per_step.append(state)
                    t += 1
            yield per_step, p


def _safe_log(p: float) -> float:
    return math.log(p) if p > 0 else -math.inf


def _brute_force_forward(initial, transition, mean, std, max_duration, emission):
    """log α_t(i) for t = 0..T-1: total probability of prefixes 0..t whose last segment is i and ends at t."""
    T, K = len(emission), len(initial)
    alpha = [[0.0] * K for _ in range(T)]
    for t in range(T):
        for per_step, p in _segmentations(initial, transition, mean, std, max_duration, emission, t + 1):
            alpha[t][per_step[-1]] += p
    return torch.tensor([[_safe_log(p) for p in row] for row in alpha], dtype=DTYPE)


def _brute_force_viterbi(initial, transition, mean, std, max_duration, emission):
    best_states, best_p = None, 0.0
    for per_step, p in _segmentations(initial, transition, mean, std, max_duration, emission, len(emission)):
        if p > best_p:
            best_states, best_p = per_step, p
    return best_states, _safe_log(best_p)


def _random_model(K: int, generator: torch.Generator, zero_transitions: int = 0) -> HSMMDynamics:
    initial = torch.rand(K, generator=generator, dtype=DTYPE) + 0.1
    transition = (torch.rand(K, K, generator=generator, dtype=DTYPE) + 0.1) * (1 - torch.eye(K, dtype=DTYPE))
    if zero_transitions:
        # zero out some off-diagonal entries while keeping one exit per row
        transition[0, 1] = 0.0
    transition = transition / transition.sum(1, keepdim=True)
    mean = 1.0 + 3.0 * torch.rand(K, generator=generator, dtype=DTYPE)
    std = 1.0 + torch.rand(K, generator=generator, dtype=DTYPE)
    return HSMMDynamics.from_probabilities(initial / initial.sum(), transition, mean, std)


def _as_lists(model: HSMMDynamics):
    return (model.log_initial.exp().tolist(), model.log_transition.exp().tolist(),
            model.duration_mean.tolist(), model.duration_std.tolist())


# ---------------------------------------------------------------------------------------------
# forward variable and likelihood
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("K, T, max_duration, seed",
                         [(2, 6, 6, 0), (3, 5, 3, 1), (3, 6, 4, 2), (2, 4, 2, 3), (3, 4, 7, 4)])
def test_forward_and_likelihood_match_brute_force(K, T, max_duration, seed):
    generator = torch.Generator().manual_seed(seed)
    model = _random_model(K, generator)
    emission = -2.0 + 3.0 * torch.rand(T, K, generator=generator, dtype=DTYPE)
    expected = _brute_force_forward(*_as_lists(model), max_duration, emission.tolist())

    alpha = forward_log(model, emission, max_duration)
    assert alpha.shape == (T, K)
    torch.testing.assert_close(alpha, expected, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(log_likelihood(model, emission, max_duration),
                               torch.logsumexp(expected[-1], 0), rtol=1e-10, atol=1e-10)


def test_forward_with_zero_probabilities_matches_brute_force_without_nan():
    generator = torch.Generator().manual_seed(7)
    K, T, D = 3, 6, 4
    model = _random_model(K, generator, zero_transitions=1)
    emission = -2.0 + 3.0 * torch.rand(T, K, generator=generator, dtype=DTYPE)
    emission[2, 1] = -math.inf
    emission[4, :2] = -math.inf
    expected = _brute_force_forward(*_as_lists(model), D, emission.tolist())
    alpha = forward_log(model, emission, D)
    assert not torch.isnan(alpha).any()
    assert torch.isinf(expected).any()  # the test does exercise zero probabilities
    torch.testing.assert_close(alpha, expected, rtol=1e-10, atol=1e-10)


def test_batched_forward_equals_loop_over_items():
    generator = torch.Generator().manual_seed(3)
    model = _random_model(3, generator)
    emission = torch.randn(2, 4, 7, 3, generator=generator, dtype=DTYPE)
    batched = forward_log(model, emission, 5)
    likelihood = log_likelihood(model, emission, 5)
    assert batched.shape == (2, 4, 7, 3) and likelihood.shape == (2, 4)
    for i in range(2):
        for j in range(4):
            torch.testing.assert_close(batched[i, j], forward_log(model, emission[i, j], 5), rtol=0, atol=0)
            torch.testing.assert_close(likelihood[i, j], log_likelihood(model, emission[i, j], 5),
                                       rtol=0, atol=0)


def test_observation_free_state_probabilities_are_normalised_forward():
    model = HSMMDynamics.left_to_right(3, torch.tensor([4.0, 6.0, 5.0]), 1.5)
    log_h = log_state_probabilities(model, 12)
    assert log_h.shape == (12, 3)
    torch.testing.assert_close(log_h.exp().sum(-1), torch.ones(12, dtype=DTYPE))
    alpha = forward_log(model, torch.zeros(12, 3, dtype=DTYPE))
    torch.testing.assert_close(log_h, alpha - torch.logsumexp(alpha, -1, keepdim=True))


def test_impossible_sequence_gives_minus_inf_and_finite_gradients():
    # left-to-right, 2 states of at most 3 steps each: 10 steps cannot be explained
    model = HSMMDynamics.left_to_right(2, 2.0, 1.0)
    emission = torch.zeros(10, 2, dtype=DTYPE)
    assert log_likelihood(model, emission, 3) == -math.inf
    alpha = forward_log(model, emission, 3, normalise=True)
    assert not torch.isnan(alpha).any()
    assert (alpha[6:] == -math.inf).all()
    result = viterbi(model, emission, 3)
    assert result.log_joint == -math.inf and (result.states == -1).all()
    with pytest.raises(ValueError, match="horizon"):
        most_likely_states(model, 10, max_duration=3)

    # gradients through -inf emissions and zero transitions stay finite
    emission = torch.randn(6, 2, dtype=DTYPE)
    emission[1, 1] = -math.inf
    emission.requires_grad_(True)
    log_likelihood(model, emission, 4).backward()
    assert torch.isfinite(emission.grad).all()


def test_log_likelihood_gradcheck():
    generator = torch.Generator().manual_seed(5)
    model = _random_model(2, generator)
    emission = torch.randn(5, 2, generator=generator, dtype=DTYPE, requires_grad=True)
    assert torch.autograd.gradcheck(lambda e: log_likelihood(model, e, 3), (emission,))


# ---------------------------------------------------------------------------------------------
# Viterbi and most likely states
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("K, T, max_duration, seed",
                         [(2, 6, 4, 10), (3, 6, 4, 11), (3, 5, 5, 12), (3, 6, 3, 13)])
def test_viterbi_matches_brute_force(K, T, max_duration, seed):
    generator = torch.Generator().manual_seed(seed)
    model = _random_model(K, generator)
    emission = -2.0 + 3.0 * torch.rand(T, K, generator=generator, dtype=DTYPE)
    expected_states, expected_log_joint = _brute_force_viterbi(*_as_lists(model), max_duration,
                                                               emission.tolist())
    result = viterbi(model, emission, max_duration)
    assert result.states.tolist() == expected_states
    assert result.log_joint.item() == pytest.approx(expected_log_joint, abs=1e-10)


def test_observation_free_viterbi_matches_brute_force():
    model = _random_model(3, torch.Generator().manual_seed(4))
    emission = torch.zeros(6, 3, dtype=DTYPE)
    expected_states, expected_log_joint = _brute_force_viterbi(*_as_lists(model), 4, emission.tolist())
    assert most_likely_states(model, 6, max_duration=4).tolist() == expected_states
    assert viterbi(model, emission, 4).log_joint.item() == pytest.approx(expected_log_joint, abs=1e-10)


def test_batched_viterbi_equals_loop_over_items():
    generator = torch.Generator().manual_seed(8)
    model = _random_model(3, generator)
    emission = torch.randn(5, 9, 3, generator=generator, dtype=DTYPE)
    result = viterbi(model, emission, 4)
    assert result.states.shape == (5, 9) and result.log_joint.shape == (5,)
    for b in range(5):
        single = viterbi(model, emission[b], 4)
        assert torch.equal(result.states[b], single.states)
        torch.testing.assert_close(result.log_joint[b], single.log_joint, rtol=0, atol=0)


def _runs(states: torch.Tensor) -> tuple[list[int], list[int]]:
    values, counts = torch.unique_consecutive(states, return_counts=True)
    return values.tolist(), counts.tolist()


def test_left_to_right_state_sequences_are_monotone_and_fill_the_horizon():
    generator = torch.Generator().manual_seed(9)
    K = 5
    mean = 5.0 + 10.0 * torch.rand(K, generator=generator, dtype=DTYPE)
    std = 1.0 + 3.0 * torch.rand(K, generator=generator, dtype=DTYPE)
    model = HSMMDynamics.left_to_right(K, mean, std)
    assert model.is_left_to_right
    horizon = int(mean.sum().round())
    for method in ("viterbi", "forward"):
        states = most_likely_states(model, horizon, method=method)
        assert states.shape == (horizon,)
        assert (states.diff() >= 0).all(), method
        assert states[0] == 0
    # horizon version: the segments' durations add up to the horizon and each fits max_duration
    states = most_likely_states(model, horizon, final_state=K - 1)
    values, durations = _runs(states)
    assert values == list(range(K))
    assert sum(durations) == horizon and max(durations) <= model.max_duration
    # with emissions as well (segmenting a demonstration)
    emission = torch.randn(3, horizon, K, generator=generator, dtype=DTYPE)
    assert (viterbi(model, emission).states.diff(dim=-1) >= 0).all()


# ---------------------------------------------------------------------------------------------
# sampling and fitting
# ---------------------------------------------------------------------------------------------


def _drop_last_segment(sequence: torch.Tensor) -> torch.Tensor:
    """Cut a sampled sequence before its last (horizon-truncated) segment."""
    changes = (sequence[1:] != sequence[:-1]).nonzero().flatten()
    return sequence[: int(changes[-1]) + 1]


def test_sampler_is_reproducible_and_respects_the_model():
    model = HSMMDynamics.left_to_right(3, 4.0, 1.0)
    a = sample_states(model, 30, torch.Generator().manual_seed(1), num_sequences=4)
    b = sample_states(model, 30, torch.Generator().manual_seed(1), num_sequences=4)
    assert torch.equal(a, b) and a.shape == (4, 30)
    assert (a[:, 0] == 0).all() and (a.diff(dim=1) >= 0).all() and (a.diff(dim=1) <= 1).all()
    assert sample_states(model, 7, torch.Generator().manual_seed(2)).shape == (7,)


def test_fit_recovers_known_parameters():
    initial = torch.tensor([0.5, 0.3, 0.2], dtype=DTYPE)
    transition = torch.tensor([[0.0, 0.7, 0.3], [0.2, 0.0, 0.8], [0.5, 0.5, 0.0]], dtype=DTYPE)
    mean = torch.tensor([6.0, 10.0, 14.0], dtype=DTYPE)
    std = torch.tensor([1.5, 2.0, 2.5], dtype=DTYPE)
    truth = HSMMDynamics.from_probabilities(initial, transition, mean, std)
    sequences = sample_states(truth, 200, torch.Generator().manual_seed(0), num_sequences=400)
    fitted = HSMMDynamics.fit([_drop_last_segment(s) for s in sequences], 3)
    torch.testing.assert_close(fitted.log_initial.exp(), initial, atol=0.07, rtol=0)
    torch.testing.assert_close(fitted.log_transition.exp(), transition, atol=0.03, rtol=0)
    torch.testing.assert_close(fitted.duration_mean, mean, atol=0.15, rtol=0)
    torch.testing.assert_close(fitted.duration_std, std, atol=0.15, rtol=0)


def test_fit_counts_exactly_on_a_hand_made_example():
    sequences = [torch.tensor([0, 0, 1, 1, 1, 2]), torch.tensor([0, 0, 0, 0, 2, 2])]
    with pytest.warns(RuntimeWarning, match="min_duration_std"):  # state 1's segments: 3 and 3
        fitted = HSMMDynamics.fit(sequences, 3, transition_pseudocount=0.0, initial_pseudocount=0.0,
                                  min_duration_std=1e-3)
    torch.testing.assert_close(fitted.log_initial.exp(), torch.tensor([1.0, 0.0, 0.0], dtype=DTYPE))
    expected = torch.tensor([[0.0, 0.5, 0.5], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]], dtype=DTYPE)
    torch.testing.assert_close(fitted.log_transition.exp(), expected)
    assert fitted.terminal_states.tolist() == [False, False, True]
    torch.testing.assert_close(fitted.duration_mean, torch.tensor([3.0, 3.0, 1.5], dtype=DTYPE))
    torch.testing.assert_close(fitted.duration_std, torch.tensor([1.0, 1e-3, 0.5], dtype=DTYPE))


def test_fit_left_to_right():
    truth = HSMMDynamics.left_to_right(4, torch.tensor([5.0, 8.0, 6.0, 7.0]), 1.5)
    sequences = list(sample_states(truth, 26, torch.Generator().manual_seed(3), num_sequences=50))
    fitted = HSMMDynamics.fit(sequences, 4, left_to_right=True)
    assert fitted.is_left_to_right
    assert fitted.log_initial.exp()[0] == pytest.approx(1.0)
    assert fitted.log_transition.exp().diagonal(1).min() > 0.95
    # a backward flicker (as from a noisy argmax) is dropped with a warning
    flicker = sequences[0].clone()
    flicker[10] = 0
    with pytest.warns(RuntimeWarning, match="backward"):
        refitted = HSMMDynamics.fit(sequences + [flicker], 4, left_to_right=True)
    assert refitted.is_left_to_right


def test_fit_from_responsibilities_equals_fit_on_argmax():
    generator = torch.Generator().manual_seed(6)
    responsibilities = [torch.softmax(3 * torch.randn(T, 3, generator=generator, dtype=DTYPE), -1)
                        for T in (20, 25)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # random states may have one-step segments only
        a = HSMMDynamics.fit_from_responsibilities(responsibilities)
        b = HSMMDynamics.fit([r.argmax(-1) for r in responsibilities], 3)
    for name, buffer in a.state_dict().items():
        torch.testing.assert_close(buffer, b.state_dict()[name])


def test_fit_warns_for_unvisited_state_and_small_std():
    with pytest.warns(RuntimeWarning) as record:
        fitted = HSMMDynamics.fit([torch.tensor([0, 0, 0, 1, 1, 1])], 3)
    messages = " ".join(str(w.message) for w in record)
    assert "never occur" in messages and "min_duration_std" in messages
    assert (fitted.duration_std >= MIN_DURATION_STD).all()
    torch.testing.assert_close(fitted.duration_mean[2], torch.tensor(3.0, dtype=DTYPE))


def test_min_duration_std_warns_only_when_it_clamps():
    with pytest.warns(NumericalWarning, match="min_duration_std"):
        model = HSMMDynamics.left_to_right(2, 5.0, 0.2)
    assert model.duration_std.tolist() == [MIN_DURATION_STD, MIN_DURATION_STD]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        HSMMDynamics.left_to_right(2, 5.0, 2.0)


def test_state_dict_round_trip():
    model = _random_model(3, torch.Generator().manual_seed(2))
    copy = HSMMDynamics.left_to_right(3, 1.0, 1.0)
    copy.load_state_dict(model.state_dict())
    emission = torch.randn(8, 3, dtype=DTYPE)
    torch.testing.assert_close(forward_log(copy, emission), forward_log(model, emission), rtol=0, atol=0)


def test_duration_probabilities_are_normalised():
    model = HSMMDynamics.left_to_right(3, torch.tensor([3.0, 10.0, 30.0]), 2.0)
    log_p = model.log_duration_probabilities(12)
    assert log_p.shape == (3, 12)
    torch.testing.assert_close(log_p.exp().sum(-1), torch.ones(3, dtype=DTYPE))
    assert model.max_duration == math.ceil(30.0 + 4 * 2.0)


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------


def _good():
    return dict(initial=torch.tensor([0.6, 0.4]), transition=torch.tensor([[0.0, 1.0], [1.0, 0.0]]),
                duration_mean=torch.tensor([3.0, 4.0]), duration_std=torch.tensor([1.0, 1.0]))


@pytest.mark.parametrize("change, match", [
    (dict(transition=torch.tensor([[0.0, 0.9], [1.0, 0.0]])), r"log_transition: row 0 exp\(\) must sum to 1.*got 0\.9"),
    (dict(transition=torch.tensor([[0.5, 0.5], [1.0, 0.0]])), r"log_transition: expected zero self-transitions"),
    (dict(transition=torch.ones(3, 3) / 3), r"log_transition: expected shape \(2, 2\).*got \(3, 3\)"),
    (dict(initial=torch.tensor([0.6, 0.6])), r"log_initial:.*sum to 1.*got 1\.2"),
    (dict(duration_mean=torch.tensor([3.0, 4.0, 5.0])), r"duration_mean: expected shape \(2,\).*got \(3,\)"),
    (dict(duration_mean=torch.tensor([3.0, -1.0])), r"duration_mean: expected finite values > 0"),
    (dict(duration_std=torch.tensor([1.0, math.nan])), r"duration_std: expected finite"),
    (dict(transition=torch.tensor([[math.nan, 1.0], [1.0, 0.0]])), r"log_transition: expected log-probabilities"),
])
def test_constructor_raises(change, match):
    arguments = {**_good(), **change}
    with pytest.raises(ValueError, match=match):
        HSMMDynamics.from_probabilities(arguments["initial"], arguments["transition"],
                                        arguments["duration_mean"], arguments["duration_std"])


def test_recursions_raise_on_bad_emissions():
    model = HSMMDynamics.from_probabilities(**_good())
    nan = torch.zeros(5, 2, dtype=DTYPE)
    nan[2, 1] = math.nan
    for function in (forward_log, log_likelihood, viterbi):
        with pytest.raises(ValueError, match=r"log_emission: expected shape \(\.\.\., T, K\).*K = 2.*got \(5, 3\)"):
            function(model, torch.zeros(5, 3, dtype=DTYPE))
        with pytest.raises(ValueError, match=r"log_emission: expected shape.*got \(5,\)"):
            function(model, torch.zeros(5, dtype=DTYPE))
        with pytest.raises(ValueError, match=r"log_emission: expected no NaN.*got 1 NaN"):
            function(model, nan)
        with pytest.raises(ValueError, match=r"log_emission: expected log-densities < \+inf"):
            function(model, torch.full((5, 2), math.inf, dtype=DTYPE))
        with pytest.raises(TypeError, match="log_emission"):
            function(model, [[0.0, 0.0]])
    with pytest.raises(ValueError, match=r"max_duration: expected a positive int, got 0"):
        forward_log(model, torch.zeros(5, 2, dtype=DTYPE), 0)
    with pytest.raises(ValueError, match=r"log_emission: expected T = horizon = 4.*got shape \(5, 2\)"):
        most_likely_states(model, 4, torch.zeros(5, 2, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"method: expected 'viterbi' or 'forward', got 'argmax'"):
        most_likely_states(model, 4, method="argmax")
    with pytest.raises(ValueError, match=r"final_state: expected an int in 0\.\.1"):
        viterbi(model, torch.zeros(4, 2, dtype=DTYPE), final_state=2)
    with pytest.raises(ValueError, match=r"horizon: expected a positive int, got 0"):
        log_state_probabilities(model, 0)


def test_fit_raises_on_bad_sequences():
    with pytest.raises(ValueError, match=r"state_sequences\[1\]: expected states in 0\.\.2 "
                                         r"\(n_states = 3\), got values in 0\.\.3"):
        HSMMDynamics.fit([torch.tensor([0, 1]), torch.tensor([0, 3])], 3)
    with pytest.raises(ValueError, match=r"state_sequences\[0\]: expected shape \(T_m,\).*got \(2, 2\)"):
        HSMMDynamics.fit([torch.zeros(2, 2, dtype=torch.int64)], 3)
    with pytest.raises(ValueError, match=r"state_sequences: expected a non-empty list.*length 0"):
        HSMMDynamics.fit([], 3)
    with pytest.raises(TypeError, match=r"state_sequences\[0\]: expected an integer tensor, got dtype torch.float"):
        HSMMDynamics.fit([torch.tensor([0.0, 1.0])], 3)
    with pytest.raises(ValueError, match=r"responsibilities\[1\]: expected K = 3 columns.*got 2"):
        HSMMDynamics.fit_from_responsibilities([torch.rand(4, 3), torch.rand(4, 2)])
    with pytest.raises(ValueError, match=r"responsibilities\[0\]: expected no NaN"):
        HSMMDynamics.fit_from_responsibilities([torch.full((4, 3), math.nan)])
