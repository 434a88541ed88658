"""Console scripts (entry points in pyproject.toml): ``tptorch-train``, ``tptorch-plan``, ``tptorch-validate``, ``tptorch-convert``.

``tptorch-train`` and ``tptorch-plan`` run the repository's ``train.py`` and ``plan.py`` (the
same programs, with the same options); they need the source checkout that ``pip install -e .``
installs from, since the configs and demonstrations they default to live there too.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str) -> int:
    path = ROOT / f"{name}.py"
    if not path.exists():
        print(f"tptorch-{name}: {path} not found; the command-line tools run from a source checkout "
              "(git clone ... && pip install -e '.[all]')", file=sys.stderr)
        return 2
    spec = importlib.util.spec_from_file_location(f"_tptorch_{name}_script", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return int(module.main() or 0)


def train() -> int:
    return _script("train")


def plan() -> int:
    return _script("plan")


def validate() -> int:
    from .experiments.validate import main

    return int(main() or 0)


def convert() -> int:
    from .data.convert import main

    return int(main() or 0)
