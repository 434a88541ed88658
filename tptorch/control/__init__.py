"""From a learned skill to a reference trajectory: HSMM state sequence → LQT on the manifold."""

from .lqt import (Tracking, default_control_cost, default_velocity_control_cost, double_integrator, lqt, reproduce,
                  state_marginals, track_gaussians, track_state_gaussians)
from .reference import Reference, reference_trajectory

__all__ = ["double_integrator", "lqt", "Tracking", "default_control_cost", "default_velocity_control_cost", "reproduce", "state_marginals", "track_gaussians", "track_state_gaussians", "Reference", "reference_trajectory"]
