#!/usr/bin/env bash
# Creates .venv (if missing) and installs tptorch with its test extra into it.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ ! -x .venv/bin/python ]]; then
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import tptorch, pytest, sklearn, pybullet, pytorch_kinematics, lightning" 2>/dev/null; then
  .venv/bin/pip install --quiet --upgrade pip
  .venv/bin/pip install --quiet -e ".[test]"
fi
