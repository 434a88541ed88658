"""Running the repository's command-line scripts in a fresh interpreter, as a user would."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run_plan(*args, timeout=600):
    """``python plan.py ARGS...`` from the repository root; the completed process (text output)."""
    return subprocess.run([sys.executable, "plan.py", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)
