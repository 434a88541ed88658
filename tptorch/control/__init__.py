"""From a learned skill to a reference trajectory: HSMM state sequence → LQT on the manifold."""

from .lqt import double_integrator, lqt
from .reference import Reference, reference_trajectory

__all__ = ["double_integrator", "lqt", "Reference", "reference_trajectory"]
