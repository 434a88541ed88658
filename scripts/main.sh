#!/usr/bin/env bash
# The main job, end to end on the shipped default demonstrations.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Bytecode written on first import and reused by every later process (see scripts/setup.sh).
unset PYTHONDONTWRITEBYTECODE
exec .venv/bin/python -m tptorch.pipeline "$@"
