#!/usr/bin/env bash
# Creates .venv (if missing) and installs tptorch with all extras and the test extra into it (a
# quick no-op when everything is already there). torch comes first, pinned to 2.13.0 (the CPU
# build the project is measured with): left to pip, the `torch` range in pyproject.toml could pull
# the newest multi-GB CUDA build. --no-compile: Python writes each module's bytecode on its first
# import instead of pip compiling every file of every package (the set-up 158 s instead of 217 s).
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ ! -x .venv/bin/python ]]; then
  python3 -m venv .venv
fi
filter() { grep -v "is ignored: it is neither a file nor a directory" || true; }
if ! .venv/bin/python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-compile torch==2.13.0 2>&1 | filter
fi
.venv/bin/python -m pip install --quiet --disable-pip-version-check --no-compile -e ".[all,test]" 2>&1 | filter
.venv/bin/python -c "import tptorch, pytest, xdist, sklearn, pybullet, pytorch_kinematics, lightning, yaml, tqdm, h5py, matplotlib" \
  || { echo "setup: the installation is incomplete (see pip's messages above)" >&2; exit 1; }
