"""Public demonstration data sets (optional dependencies, loaded on demand)."""
