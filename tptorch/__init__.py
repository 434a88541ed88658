"""tptorch: task-parameterized skill models on Riemannian manifolds and skill-sequence planning."""

__version__ = "0.1.0"
