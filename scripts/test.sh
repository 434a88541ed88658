#!/usr/bin/env bash
# Sets up the environment if needed, then runs the whole test suite (slow tests included).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Bytecode written on first import and reused by every later process (see scripts/setup.sh).
unset PYTHONDONTWRITEBYTECODE
# Two worker processes (pytest-xdist), whole files per worker (module fixtures are computed once):
# on the 2-core machine the suite takes about half the wall time of one process. Files run in the order
# tests/conftest.py collects them (the longest first). TPTORCH_TEST_WORKERS=0
# runs it in this process instead.
WORKERS=${TPTORCH_TEST_WORKERS:-2}
# numba's kernels compiled once, on both cores, before any test process starts: otherwise the two
# workers and the commands the tests start (plan.py, train.py, process pools) each compile them.
.venv/bin/python -m tptorch.warmup --jobs "$(( WORKERS > 0 ? WORKERS : 1 ))"
if [ "$WORKERS" = 0 ]; then
    exec .venv/bin/python -m pytest -q "$@"
fi
exec .venv/bin/python -m pytest -q -n "$WORKERS" --dist loadfile --no-loadscope-reorder "$@"
