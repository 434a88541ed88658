#!/usr/bin/env bash
# Creates .venv (if missing) and installs tptorch with its test extra into it (a quick no-op when
# everything is already there).
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ ! -x .venv/bin/python ]]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[test]" 2>&1 \
  | grep -v "is ignored: it is neither a file nor a directory" || true
.venv/bin/python -c "import tptorch, pytest, sklearn, pybullet, pytorch_kinematics, lightning, yaml, tqdm" \
  || { echo "setup: the installation is incomplete (see pip's messages above)" >&2; exit 1; }
