"""Tests written to kill mutants that survived scripts/mutation.sh (see docs/testing.md)."""
