#!/usr/bin/env bash
# Creates .venv (if missing) and installs tptorch with all extras and the test extra into it (a
# quick no-op when everything is already there). torch comes first, pinned to 2.13.0 (the CPU
# build the project is measured with): left to pip, the `torch` range in pyproject.toml could pull
# the newest multi-GB CUDA build. --no-compile: pip compiles no bytecode (see below).
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ ! -x .venv/bin/python ]]; then
  python3 -m venv .venv
fi
filter() { grep -v "is ignored: it is neither a file nor a directory" || true; }
if ! .venv/bin/python -c "import importlib.metadata as m, sys; sys.exit(m.version('torch').split('+')[0] != '2.13.0')" 2>/dev/null; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-compile torch==2.13.0 2>&1 | filter
fi
# The rest with uv (an installer from PyPI that downloads and unpacks in parallel): in a fresh venv
# here 12 s against pip's 90 s, the same 80 packages at the same versions; with everything present
# 6 s (a slow hour) against pip's 35 s (measured on another day; pip rebuilds the editable install
# each time). Like --no-compile, uv writes
# no bytecode. pip does it where uv cannot be installed or fails.
if [[ ! -x .venv/bin/uv ]]; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-compile "uv==0.13.15" 2>&1 | filter
fi
if ! { [[ -x .venv/bin/uv ]] && .venv/bin/uv pip install --python .venv/bin/python --quiet -e ".[all,test]"; }; then
  echo "setup: installing with pip instead of uv" >&2
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --no-compile -e ".[all,test]" 2>&1 | filter
fi
# Bytecode: pip --no-compile skips it (pip compiles every file of every package one after another,
# torch's thousands included), and where PYTHONDONTWRITEBYTECODE is set (it is in this project's
# development sessions) Python would never write it on import either, so every process would
# compile each module it imports again (torch, lightning and tptorch: 17-19 s instead of 8-10 s, in
# each of the test suite's hundred-odd subprocesses). scripts/test.sh and scripts/main.sh unset it:
# the first process to import a module writes its bytecode, the others read it. tptorch's own
# modules are compiled here on both cores (a no-op when current).
unset PYTHONDONTWRITEBYTECODE  # the import check below writes the big packages' bytecode
.venv/bin/python -m compileall -q -j 0 tptorch > /dev/null 2>&1 || true
.venv/bin/python -c "import tptorch, pytest, xdist, sklearn, pybullet, pytorch_kinematics, lightning, yaml, tqdm, h5py, matplotlib" \
  || { echo "setup: the installation is incomplete (see the installer's messages above)" >&2; exit 1; }
