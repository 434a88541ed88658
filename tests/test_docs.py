"""docs/design.md is the project's design document: every file it names exists, and nothing in the
repository points at a design or style file outside it."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_design_doc_names_only_existing_files():
    text = (ROOT / "docs" / "design.md").read_text()
    paths = set(re.findall(r"`((?:tptorch|configs|assets|examples|benchmarks|tests|scripts)/[\w./]*)`", text))
    paths |= {p.split(":")[0] for p in re.findall(r"`(tptorch/[\w/]+\.py)(?::[^`]*)?`", text)}
    assert len(paths) > 20
    missing = sorted(p for p in paths if not (ROOT / p.rstrip("/")).exists())
    assert not missing, missing


def test_no_pointers_to_files_outside_the_repository():
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    pattern = re.compile(r"DESIGN(\.md| §)|STYLE\.md|\.\./shared/")
    hits = []
    for name in files:
        path = ROOT / name
        if name == "tests/test_docs.py" or not path.is_file() or path.suffix not in (".py", ".md", ".yaml", ".sh", ".toml", ".txt"):
            continue
        for i, line in enumerate(path.read_text(errors="ignore").splitlines(), 1):
            if pattern.search(line):
                hits.append(f"{name}:{i}: {line.strip()}")
    assert not hits, hits
