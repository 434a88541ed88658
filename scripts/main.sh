#!/usr/bin/env bash
# The main job, end to end on the shipped default demonstrations.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m tptorch.pipeline "$@"
