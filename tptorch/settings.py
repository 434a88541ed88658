"""Numerical settings shared by the whole library, in one place.

Every floor or clamp that can change a result is named here; code that applies one warns
(:class:`NumericalWarning`) when it actually changes something, so nothing is silently patched.
Change a value for a session with ``tptorch.settings.NUMERICS.<name> = ...``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass


class NumericalWarning(RuntimeWarning):
    """A numerical floor or clamp changed a value, or an iteration did not converge."""


@dataclass
class Numerics:
    #: Largest accepted deviation of a quaternion's norm from 1 at the public boundary.
    quaternion_tolerance: float = 1e-3
    #: Log-values are clamped to this before ``exp`` (float64 ``exp`` below ~-708 is denormal/slow).
    log_floor: float = -700.0
    #: Responsibilities with a log below this are set to exactly 0: e^-230 ≈ 1e-100 is negligible
    #: next to any row's largest (≥ 1/K), and products of tiny weights with data would otherwise
    #: produce subnormal numbers, which are 10-100x slower on many CPUs.
    log_zero: float = -230.0
    #: Tolerance (tangent norm) at which iterative means and Gaussian products stop.
    iteration_tolerance: float = 1e-10
    #: Iteration cap for iterative means and Gaussian products.
    max_iterations: int = 50
    #: Default ridge added to every fitted covariance's diagonal (tangent units squared).
    covariance_ridge: float = 1e-8
    #: Gaussian products and frame transforms that need no autograd run compiled kernels
    #: (:mod:`tptorch._kernels`, same algorithms) for float64 CPU tensors on poses, robot
    #: states and S^3; False keeps everything on the torch path.
    compiled_kernels: bool = True


NUMERICS = Numerics()


def warn(message: str, stacklevel: int = 3) -> None:
    """Issue a :class:`NumericalWarning` attributed to the caller of the function that warns
    (``stacklevel`` 3; one more per helper in between)."""
    warnings.warn(message, NumericalWarning, stacklevel=stacklevel)


def thread_count(variable: str = "TPTORCH_NUM_THREADS", default: int = 1) -> int:
    """The thread count from environment variable ``variable`` (a positive integer; unset or
    empty: ``default``); :class:`ValueError` naming the variable otherwise."""
    import os

    text = os.environ.get(variable)
    if text is None or text.strip() == "":
        return default
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{variable}: expected a positive integer (number of threads), got {text!r}")
    return n


def apply_thread_setting() -> None:
    """``TPTORCH_NUM_THREADS`` (environment), when set: torch's intra-op threads for the library
    (read once, when tptorch is imported; small batched ops often run faster on one thread)."""
    n = thread_count(default=0)
    if n:
        import torch

        torch.set_num_threads(n)


apply_thread_setting()
